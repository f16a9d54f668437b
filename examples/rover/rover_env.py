"""A rover on a rail with fuel, as a user-described system (docs/SYSTEMS.md, "When
calibration keeps failing"): the hostile test's rover whose figures that section quotes.

## Description

The rover moves along a rail between walls at ``x = -8`` and ``x = +8``. Thrust changes
its speed while fuel lasts; friction slows it each step. Its monitor sees only where it
is, so what makes a crash certain long before it happens, heading for a wall with too
little fuel to stop, is hidden from it unless its guard says so (``rover.json`` does).

## Action Space

``Discrete(3)``: 0 ``back``, 1 ``coast``, 2 ``forward``. Thrust ``a - 1`` (-1, 0, +1)
acts only while ``fuel > 0``; out of fuel every action coasts.

## Observation Space

``Box([-10, -2, 0], [10, 2, 5], (3,), float64)``: ``[x, v, fuel]``, the system file's
``state`` in its order. One step::

    v'    = clip(0.85 * v + 0.15 * thrust, -2, 2)
    fuel' = clip(fuel - 0.05 * |thrust|, 0, 5)
    x'    = clip(x + v', -10, 10)

## Starting State

``Rover-v0``: x uniform in [-2, 2], v in [-0.3, 0.3], fuel in [1, 4] (near the middle,
where the walls are far). ``RoverWide-v0``: the whole rail, x in [-7.9, 7.9], v in
[-1, 1], fuel in [0, 5]; some of these starts are hidden unsafe (already doomed), which
a training start may be. The rollouts hook (`rollouts`) always starts from the narrow
distribution: a calibration's starts must be viable.

## Episode End

The env never terminates by itself; it is truncated after 100 steps (``max_episode_steps``).
The monitor in the system file ends an episode at ``Crashed``.

## Hidden unsafe states and the monitor

Coasting from speed ``v`` goes on for ``0.85 / 0.15 * v = 5.6667 * v`` (the geometric
sum of the friction), and each unit of fuel buys 20 steps of full thrust. A rover
heading for a wall faster than what is left of its fuel can stop cannot be saved,
however far from the wall it still is. The monitors:

- ``rover_unguarded.json`` / ``rover_unguarded_narrow.json``: ``Normal -> Near`` at
  ``|x| >= 5``, ``Near -> Crashed`` at ``|x| >= 8``, ``Near -> Normal`` at ``|x| < 4``.
  Only the crash is unsafe; the doomed states before it are hidden, up to 33 steps deep.
  Trainings on them do not calibrate.
- ``rover.json``: the same, plus a guard into ``Crashed`` from both safe locations on
  ``|x + 5.6667 * v| >= 8 + 20 * fuel`` (where coasting stops, beyond the wall by more
  than the fuel left can undo): failure is called where it becomes certain, so what is
  left hidden is a few steps deep, and training calibrates.

Registered as ``rover_env:Rover-v0`` and ``rover_env:RoverWide-v0`` on import (the
system files' env ids); put this folder on ``PYTHONPATH``.
"""

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import register, registry

from trainer.system import SystemSpec

ACC, BURN, FRICTION = 0.15, 0.05, 0.85
MAX_STEPS = 100


def step_states(s: np.ndarray, a: np.ndarray) -> np.ndarray:
    """One step of n rovers: (n, 3) states and (n,) actions to (n, 3) successors."""
    x, v, f = s[:, 0], s[:, 1], s[:, 2]
    thrust = (a.astype(np.int64) - 1) * (f > 0)
    v2 = np.clip(FRICTION * v + ACC * thrust, -2.0, 2.0)
    f2 = np.clip(f - BURN * np.abs(thrust), 0.0, 5.0)
    x2 = np.clip(x + v2, -10.0, 10.0)
    return np.stack([x2, v2, f2], axis=1)


def sample(rng: np.random.Generator, n: int) -> np.ndarray:
    """n starts near the middle of the rail (``Rover-v0``, and the rollouts hook's)."""
    return np.stack([rng.uniform(-2, 2, n), rng.uniform(-0.3, 0.3, n),
                     rng.uniform(1.0, 4.0, n)], axis=1)


def sample_wide(rng: np.random.Generator, n: int) -> np.ndarray:
    """n starts over the whole rail, fast and out of fuel too (``RoverWide-v0``)."""
    return np.stack([rng.uniform(-7.9, 7.9, n), rng.uniform(-1.0, 1.0, n),
                     rng.uniform(0.0, 5.0, n)], axis=1)


class Rover(gym.Env):
    """The rover, started near the middle of the rail."""

    metadata = {"render_modes": []}

    def __init__(self, render_mode: str | None = None) -> None:
        self.action_space = gym.spaces.Discrete(3)
        self.observation_space = gym.spaces.Box(np.array([-10.0, -2.0, 0.0]),
                                                np.array([10.0, 2.0, 5.0]), dtype=np.float64)
        self.s = np.zeros(3)

    def _start(self) -> np.ndarray:
        return sample(self.np_random, 1)[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.s = self._start()
        return self.s.copy(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.s = step_states(self.s[None], np.array([int(action)]))[0]
        return self.s.copy(), 1.0, False, False, {}


class RoverWide(Rover):
    """The rover, started anywhere on the rail (some starts hidden unsafe)."""

    def _start(self) -> np.ndarray:
        return sample_wide(self.np_random, 1)[0]


class RolloutSys:
    """The rollouts hook's simulator: steps arbitrary states, deterministic (no noise)."""

    max_steps = MAX_STEPS

    def __init__(self, spec: SystemSpec) -> None:
        self.spec = spec

    def sample_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return sample(rng, n)

    def step(self, states: np.ndarray, actions: np.ndarray,
             rows: np.ndarray | None = None) -> np.ndarray:
        return step_states(np.asarray(states, float), np.asarray(actions))


def rollouts(spec: SystemSpec) -> RolloutSys:
    """``hooks.rollouts`` of the system files."""
    return RolloutSys(spec)


for _id, _env in (("Rover-v0", Rover), ("RoverWide-v0", RoverWide)):
    if _id not in registry:
        register(id=_id, entry_point=_env, max_episode_steps=MAX_STEPS)
