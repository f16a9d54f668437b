"""A boat on a river in a current with gusts, as a user-described stochastic system
(docs/SYSTEMS.md, "Stochastic systems"): the boat whose calibration figures that section
and docs/SHIELD.md quote.

## Description

The boat moves between a dam at ``x = -10`` and a waterfall at ``x = +10``. Rowing
changes its speed; the current pushes it downstream, and a gust, random process noise,
adds to its speed every step. The position moves by the new speed, so a gust never
decides the very next step's fall, only later ones.

## Action Space

``Discrete(3)``: 0 ``upstream`` (push -0.1 on the speed), 1 ``drift`` (0), 2
``downstream`` (+0.1).

## Observation Space

``Box([-11, -1], [11, 1], (2,), float64)``: ``[x, v]``, the system file's ``state`` in
its order. One step, with ``gust`` uniform in [-0.04, 0.04]::

    v' = clip(v + 0.1 * (a - 1) + 0.02 + gust, -1, 1)
    x' = x + v'

## Starting State

x uniform in [-9.5, 9.5], v in [-0.9, 0.9]: the whole river, fast starts too, some of
them hidden unsafe (a training start may be). The rollouts hooks (``boat_hooks.py``)
start from x in [-8, 8], v in [-0.3, 0.3], where every start is viable.

## Episode End

The env never terminates by itself; it is truncated after 100 steps (``max_episode_steps``).
The monitor in the system files (``Afloat -> Wrecked`` at ``|x| >= 10``) ends an episode
at ``Wrecked``.

## Hidden unsafe states and the noise

Braking against downstream motion nets at worst -0.1 + 0.02 + 0.04 = -0.04 a step, so a
boat heading for the waterfall faster than about ``sqrt(0.08 * (10 - x))`` may go over
whatever it does, and for a band below that it goes over on some draws of the gusts and
not on others: failure is likely there, not certain. The monitor sees only the fall.

The env draws its gusts from ``self.np_random``, so its noise follows the seeds the
trainer resets it with. Registered as ``boat_env:Boat-v0`` on import (the system files'
env id); put this folder on ``PYTHONPATH``.
"""

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import register, registry

PUSH, DRIFT, GUST, VMAX = 0.1, 0.02, 0.04, 1.0
MAX_STEPS = 100


def step_many(s: np.ndarray, a: np.ndarray, gust: np.ndarray | float) -> np.ndarray:
    """One step of n boats: (n, 2) states, (n,) actions and gusts to (n, 2) successors."""
    x, v = s[:, 0], s[:, 1]
    v = np.clip(v + PUSH * (np.asarray(a) - 1) + DRIFT + gust, -VMAX, VMAX)
    return np.stack([x + v, v], axis=1)


class Boat(gym.Env):
    """The boat, started anywhere on the river."""

    metadata = {"render_modes": []}

    def __init__(self, render_mode: str | None = None) -> None:
        self.action_space = gym.spaces.Discrete(3)
        self.observation_space = gym.spaces.Box(np.array([-11.0, -1.0]), np.array([11.0, 1.0]),
                                                dtype=np.float64)
        self.s = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.s = np.array([self.np_random.uniform(-9.5, 9.5), self.np_random.uniform(-0.9, 0.9)])
        return self.s.copy(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        gust = self.np_random.uniform(-GUST, GUST)
        self.s = step_many(self.s[None, :], np.array([int(action)]), gust)[0]
        return self.s.copy(), 1.0, False, False, {}


if "Boat-v0" not in registry:
    register(id="Boat-v0", entry_point=Boat, max_episode_steps=MAX_STEPS)
