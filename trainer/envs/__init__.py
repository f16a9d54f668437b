"""Simulators with discrete actions and a safety monitor, registered with Gymnasium.

Importing `trainer` (or this package) registers them, each with its episode
length as ``max_episode_steps`` and, as ``reward_threshold``, the return at which a
controller counts as having converged: 195 of the pendulum's 200 survival steps (our
level: the paper's Figure 4 shows convergence but names none), and the same share of the
tank's 200.
"""

from gymnasium.envs.registration import register, registry

from trainer.envs.pendulum import ENV_ID, InversePendulumEnv, PendulumParams, VectorPendulum
from trainer.envs.tank import ENV_ID as TANK_ENV_ID
from trainer.envs.tank import TankEnv, TankParams, TankVector

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="trainer.envs.pendulum:InversePendulumEnv",
             max_episode_steps=PendulumParams.max_steps,
             reward_threshold=0.975 * PendulumParams.max_steps)
if TANK_ENV_ID not in registry:
    register(id=TANK_ENV_ID, entry_point="trainer.envs.tank:TankEnv",
             max_episode_steps=TankParams.max_steps,
             reward_threshold=0.975 * TankParams.max_steps)

__all__ = ["ENV_ID", "TANK_ENV_ID", "InversePendulumEnv", "PendulumParams", "TankEnv",
           "TankParams", "TankVector", "VectorPendulum"]
