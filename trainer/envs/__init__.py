"""Simulators with discrete actions and a safety monitor, registered with Gymnasium."""

from gymnasium.envs.registration import register, registry

from trainer.envs.pendulum import ENV_ID, InversePendulumEnv, PendulumParams, VectorPendulum

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="trainer.envs.pendulum:InversePendulumEnv")

__all__ = ["ENV_ID", "InversePendulumEnv", "PendulumParams", "VectorPendulum"]
