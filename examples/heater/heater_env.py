"""A heater with momentum, as a user-described system: an env the project does not know.

State ``[temp, rate]`` (float64): the temperature and how fast it moves; actions
0 cool, 1 hold, 2 heat change the rate by -0.25, 0, +0.25 (clipped to +-5) and the
temperature moves by the rate (clipped to +-20). Episodes start at temp in
[0, 3], rate in [-0.3, 0.3]; the env never terminates by itself and is
truncated after 100 steps (its monitor, in ``heater.json``, ends episodes at
Failed). Momentum makes states far below the limit hidden-unsafe: heating
fast from temp 5 cannot be stopped before 8.

Registered as ``heater_env:Heater-v0`` on import (the system file's env_id), so
``safety-estimator train --system examples/heater/heater.json`` finds it when
this folder is on ``PYTHONPATH``.
"""

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import register, registry


class Heater(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, render_mode: str | None = None) -> None:
        self.action_space = gym.spaces.Discrete(3)
        self.observation_space = gym.spaces.Box(np.array([-20.0, -5.0]), np.array([20.0, 5.0]),
                                                dtype=np.float64)
        self.s = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.s = np.array([self.np_random.uniform(0.0, 3.0), self.np_random.uniform(-0.3, 0.3)])
        return self.s.copy(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        temp, rate = self.s
        rate = float(np.clip(rate + 0.25 * (int(action) - 1), -5.0, 5.0))
        temp = float(np.clip(temp + rate, -20.0, 20.0))
        self.s = np.array([temp, rate])
        return self.s.copy(), 1.0, False, False, {}


if "Heater-v0" not in registry:
    register(id="Heater-v0", entry_point=Heater, max_episode_steps=100)
