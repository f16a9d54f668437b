"""A water tank with a valve: a second system, with three actions and an exact truth.

The level ``h`` of a tank changes by the net inflow ``q`` each step; the
controller moves the valve, and so ``q``, by at most one unit per step. The
tank fails when it runs dry or overflows. The monitor sees exactly that (the
level at a bound) and nothing else, so states from which the valve cannot be
turned in time (a high level with a strong inflow) are *hidden unsafe*: the
monitor still says Normal although every path ends in a spill.

Dynamics (integers, stored as float32 observations)::

    q' = clip(q + (action - 1), -max_flow, max_flow)
    h' = h + q'

## Spaces
* Action: ``Discrete(3)``: 0 = close the valve a notch (q - 1), 1 = hold, 2 = open (q + 1).
* Observation: ``Box(2,)`` float32 ``[level, flow]``; level in ``[0, capacity]``
  (a level at a bound is a failure), flow in ``[-max_flow, max_flow]``.

## Reward
1 for every step after which the tank is still Normal, 0 on the step it fails.

## Start state
Level uniform among the integers of ``[start_low, start_high]``, flow uniform
among ``[-start_flow, start_flow]``, from ``reset(seed=...)``.

## Termination and truncation
The episode terminates when the monitor's output becomes -1 (``level <= 0`` or
``level >= capacity``); it is truncated after ``max_steps`` steps. ``info``
carries the monitor's ``location`` and ``output``.

## Exact truth
The state space inside the bounds is finite (``(capacity - 1) * (2 max_flow + 1)``
states), so the viability kernel is computed exactly by the greatest fixed
point "viable iff some action leads to a viable state" (:func:`tank_truth`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from trainer.envs.outcome import episode_end, survival_reward
from trainer.monitor import Monitor, MonitorTransition, monitor_inputs

ENV_ID = "safety_estimator/Tank-v0"
STATE_NAMES = ("level", "flow")
ACTION_NAMES = ("close", "hold", "open")


@dataclass(frozen=True)
class TankParams:
    """Size of the tank and of its valve, start box and episode length."""

    capacity: int = 50
    """The tank fails at level <= 0 or level >= capacity."""
    max_flow: int = 6
    """|net inflow| per step is at most this."""
    start_low: int = 15
    """Start level is uniform among start_low..start_high."""
    start_high: int = 35
    """See start_low."""
    start_flow: int = 1
    """Start flow is uniform among -start_flow..start_flow."""
    max_steps: int = 200
    """Episodes are truncated after this many steps."""

    def start_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n start states (n, 2) as float64: n levels drawn, then n flows."""
        return np.column_stack([rng.integers(self.start_low, self.start_high + 1, n),
                                rng.integers(-self.start_flow, self.start_flow + 1, n)]
                               ).astype(np.float64)


def tank_monitor(capacity: int = TankParams.capacity) -> Monitor:
    """Normal / Failed, Failed absorbing: the level at a bound is all the monitor sees."""
    return Monitor(
        locations=("Normal", "Failed"),
        initial="Normal",
        outputs={"Normal": 1, "Failed": -1},
        transitions=(MonitorTransition("Normal", "Failed",
                                       f"level <= 0 or level >= {int(capacity)}"),),
        inputs=("level", "flow", "action"),
    )


def tank_dynamics(states: np.ndarray, actions: np.ndarray, params: TankParams) -> np.ndarray:
    """One step for a batch (n, 2) of (level, flow); the single rule every user calls."""
    flow = np.clip(states[:, 1] + (np.asarray(actions) - 1), -params.max_flow, params.max_flow)
    return np.stack([states[:, 0] + flow, flow], axis=1)


@dataclass(frozen=True, eq=False)
class TankTruth:
    """The exact viability kernel on every in-bounds state of the tank."""

    states: np.ndarray  # (N, 2) float64: every (level, flow) with 0 < level < capacity
    viable: np.ndarray  # (N,) bool
    blocked: np.ndarray  # (N, 3) bool: the action's successor is not viable
    grid_shape: tuple[int, int]  # (levels, flows), level-major


def tank_truth(params: TankParams | None = None) -> TankTruth:
    """Greatest fixed point of "viable iff some action leads to a viable in-bounds state"."""
    p = params or TankParams()
    levels = np.arange(1, p.capacity)
    flows = np.arange(-p.max_flow, p.max_flow + 1)
    lv, fl = np.meshgrid(levels, flows, indexing="ij")
    states = np.column_stack([lv.ravel(), fl.ravel()]).astype(np.float64)
    n_flow = flows.size

    def index(s: np.ndarray) -> np.ndarray:
        inside = (s[:, 0] > 0) & (s[:, 0] < p.capacity)
        i = (s[:, 0].astype(np.int64) - 1) * n_flow + (s[:, 1].astype(np.int64) + p.max_flow)
        return np.where(inside, i, -1)

    succ = np.stack([index(tank_dynamics(states, np.full(len(states), a), p))
                     for a in range(3)], axis=1)
    viable = np.ones(len(states), dtype=bool)
    while True:
        ok = (succ >= 0) & viable[np.maximum(succ, 0)]
        new = ok.any(axis=1)
        if np.array_equal(new, viable):
            break
        viable = new
    blocked = ~((succ >= 0) & viable[np.maximum(succ, 0)])
    for arr in (states, viable, blocked):
        arr.setflags(write=False)
    return TankTruth(states=states, viable=viable, blocked=blocked,
                     grid_shape=(levels.size, n_flow))


class TankEnv(gym.Env[np.ndarray, np.int64]):
    """Gymnasium env of the tank; see the module docstring."""

    metadata = {"render_modes": ["ansi"], "render_fps": 10}

    def __init__(self, params: TankParams | None = None, render_mode: str | None = None) -> None:
        self.params = params or TankParams()
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        self.render_mode = render_mode
        self.monitor = tank_monitor(self.params.capacity)
        self.action_space = spaces.Discrete(3)
        p = self.params
        self.observation_space = spaces.Box(np.array([0, -p.max_flow], np.float32),
                                            np.array([p.capacity, p.max_flow], np.float32),
                                            dtype=np.float32)
        self._state = np.zeros(2)
        self._location = self.monitor.initial_index
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self.params.start_states(self.np_random, 1)[0]
        self._location = self.monitor.initial_index
        self._steps = 0
        return self._state.astype(np.float32), self._info()

    def step(self, action: np.int64 | int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0, 1 or 2, got {action!r}")
        self._state = tank_dynamics(self._state[None, :], np.array([action]), self.params)[0]
        inputs = monitor_inputs(STATE_NAMES, self._state[None, :], np.array([action]))
        self._location = int(self.monitor.step(np.array([self._location]), inputs)[0])
        self._steps += 1
        fell, terminated, truncated = episode_end(
            self.monitor.output(self._location), self._steps, self.params.max_steps)
        return (self._state.astype(np.float32), float(survival_reward(fell)), bool(terminated),
                bool(truncated), self._info())

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        level, flow = self._state
        return f"level {level:.0f}/{self.params.capacity} flow {flow:+.0f}"

    def _info(self) -> dict[str, Any]:
        return {"location": self.monitor.locations[self._location],
                "output": self.monitor.output(self._location)}


@dataclass(frozen=True)
class TankRollouts:
    """The tank as a `trainer.rollout_system.RolloutSystem`."""

    params: TankParams = TankParams()
    spec: Any = None  # the SystemSpec (set by the system registry)

    @property
    def max_steps(self) -> int:
        return self.params.max_steps

    def sample_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.params.start_states(rng, n)

    def step(self, states: np.ndarray, actions: np.ndarray,
             rows: np.ndarray | None = None) -> np.ndarray:
        return tank_dynamics(states, actions, self.params)


class TankVector:
    """K tanks stepped as arrays for the batched trainer (`VectorPendulum`'s interface)."""

    def __init__(self, seeds: list[int], params: TankParams | None = None,
                 monitor: Monitor | None = None) -> None:
        self.params = params or TankParams()
        self.monitor = monitor or tank_monitor(self.params.capacity)
        self.n = len(seeds)
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]
        self.states = np.zeros((self.n, 2), dtype=np.float64)
        self.locations = np.full(self.n, self.monitor.initial_index, dtype=np.int64)
        self.steps = np.zeros(self.n, dtype=np.int64)
        self.reset(np.ones(self.n, dtype=bool))

    def reset(self, which: np.ndarray) -> None:
        for k in np.flatnonzero(which):
            self.states[k] = self.params.start_states(self._rngs[k], 1)[0]
        self.locations[which] = self.monitor.initial_index
        self.steps[which] = 0

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        nxt = tank_dynamics(self.states, actions, self.params)
        inputs = monitor_inputs(STATE_NAMES, nxt, np.asarray(actions))
        new_loc = self.monitor.step(self.locations, inputs)
        g = self.monitor.outputs_of(new_loc).astype(np.float64)
        self.steps += 1
        fell, terminated, truncated = episode_end(g, self.steps, self.params.max_steps)
        self.states, self.locations = nxt, new_loc
        return {"next_states": nxt, "next_locations": new_loc, "g_next": g,
                "rewards": survival_reward(fell), "terminated": terminated,
                "truncated": truncated, "fell": fell}
