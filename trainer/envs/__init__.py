"""Simulators with discrete actions and a safety monitor, registered with Gymnasium.

Importing `trainer` (or this package) registers them, each with its episode
length as ``max_episode_steps``.
"""

from gymnasium.envs.registration import register, registry

from trainer.envs.pendulum import ENV_ID, InversePendulumEnv, PendulumParams, VectorPendulum
from trainer.envs.tank import ENV_ID as TANK_ENV_ID
from trainer.envs.tank import TankEnv, TankParams, TankVector

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="trainer.envs.pendulum:InversePendulumEnv",
             max_episode_steps=PendulumParams.max_steps)
if TANK_ENV_ID not in registry:
    register(id=TANK_ENV_ID, entry_point="trainer.envs.tank:TankEnv",
             max_episode_steps=TankParams.max_steps)

__all__ = ["ENV_ID", "TANK_ENV_ID", "InversePendulumEnv", "PendulumParams", "TankEnv",
           "TankParams", "TankVector", "VectorPendulum"]
