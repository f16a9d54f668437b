"""The paper's inverse pendulum (Figure 1) as a Gymnasium environment.

A bar of mass ``m`` and length ``d`` rotates about a fixed anchor at its lower
end. Gravity pulls it away from upright; a horizontal force of constant
magnitude ``|F|`` at the tip, whose direction is the action, holds it back.

Dynamics (``theta`` in radians, positive = tilted to the right)::

    alpha = (F d cos(theta) + m |g| (d/2) sin(theta)) / (m d^2 / 3)

with ``F = -|F|`` for action 0 (push left) and ``F = +|F|`` for action 1
(push right). Gravity accelerates the bar away from 0; pushing against the
tilt holds it up to the equilibrium ``|F| d cos(theta) = m |g| (d/2) sin(theta)``,
``|theta| = 0.201`` rad for the paper's parameters. Integration is explicit
Euler with time step ``dt`` (the paper gives neither; 0.1 s is our default)::

    theta' = theta + dt * omega
    omega' = omega + dt * alpha(theta, a)

## Spaces
* Action: ``Discrete(2)``: 0 = force to the left (-|F|), 1 = force to the right (+|F|).
* Observation: ``Box(2,)`` float32 ``[theta, omega]``; theta within
  ``[-pi, pi]`` and omega within ``[-max_speed, max_speed]`` (bounds are for
  the space only; the bar falls long before reaching them).

## Reward
1 for every step after which the bar is still upright, 0 on the step it falls.
The episode return is therefore the number of upright steps (200 at most).

## Start state
``theta`` and ``omega`` uniform in ``[-start_range, start_range]`` (0.15 by
default; omega's range can be set apart with ``start_omega_range``), from
``reset(seed=...)``, which is deterministic for a given seed.

## Termination and truncation
The episode terminates when the safety monitor's output becomes -1 (the
paper's Upright/Fallen monitor by default: ``abs(theta) >= 0.35``, read on the
float32 observation); it is truncated after ``max_steps`` (200) steps.
``info`` carries the monitor's ``location`` and ``output`` G(l) so that the
caller can train the estimator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from trainer.envs.outcome import episode_end, survival_reward
from trainer.monitor import Monitor, monitor_inputs, upright_fallen_monitor

ENV_ID = "safety_estimator/InversePendulum-v0"
STATE_NAMES = ("theta", "omega")
ACTION_NAMES = ("push_left", "push_right")


@dataclass(frozen=True)
class PendulumParams:
    """Physical and simulation parameters of the inverse pendulum."""

    mass: float = 2.0
    """Mass of the bar m in kg."""
    length: float = 1.0
    """Length of the bar d in m."""
    gravity: float = 9.81
    """Magnitude of gravity |g| in m/s^2."""
    force: float = 2.0
    """Magnitude of the horizontal force |F| at the tip in N."""
    dt: float = 0.1
    """Integration time step in s (explicit Euler)."""
    start_range: float = 0.15
    """Start theta is uniform in [-start_range, start_range] (and omega, unless set below)."""
    start_omega_range: float | None = None
    """Start omega is uniform in +-this; None = start_range. Wide starts cover more states."""
    max_steps: int = 200
    """Episodes are truncated after this many steps."""
    max_speed: float = 8.0
    """Bound of the observation space on omega (not enforced by dynamics)."""

    def __post_init__(self) -> None:
        # A physics that is no pendulum (NaN, a negative time step, starts beyond the
        # observation space) would train for its whole run and be judged on nothing.
        positive = {"mass": self.mass, "length": self.length, "gravity": self.gravity,
                    "force": self.force, "dt": self.dt, "max_speed": self.max_speed}
        for name, value in positive.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"pendulum.{name} must be a positive number, got {value!r}")
        if not (isinstance(self.max_steps, int) and self.max_steps >= 1):
            raise ValueError(f"pendulum.max_steps must be a whole number >= 1, got "
                             f"{self.max_steps!r}")
        for name, value, most in (("start_range", self.start_range, math.pi),
                                  ("start_omega_range", self.start_omega_range,
                                   self.max_speed)):
            if value is None and name == "start_omega_range":
                continue
            if not (isinstance(value, (int, float)) and 0 <= value <= most):
                raise ValueError(f"pendulum.{name} (--{name.replace('_', '-')}) must be a "
                                 f"number in [0, {most:g}], got {value!r}")

    def start_high(self) -> np.ndarray:
        """Upper corner of the start box (theta, omega); the lower is its negative."""
        w = self.start_range if self.start_omega_range is None else self.start_omega_range
        return np.array([self.start_range, w])

    def equilibrium_angle(self) -> float:
        """Angle where the force just balances gravity: tan(theta) = 2F / (m |g|)."""
        return math.atan(2.0 * self.force / (self.mass * self.gravity))


def angular_acceleration(
    theta: np.ndarray | float, action: np.ndarray | int, params: PendulumParams
) -> np.ndarray:
    """alpha = (F d cos(theta) + m |g| (d/2) sin(theta)) / (m d^2 / 3)."""
    force = np.where(np.asarray(action) == 1, params.force, -params.force)
    inertia = params.mass * params.length**2 / 3.0
    torque = force * params.length * np.cos(theta) + params.mass * params.gravity * (
        params.length / 2.0
    ) * np.sin(theta)
    return torque / inertia


def dynamics(
    theta: np.ndarray, omega: np.ndarray, action: np.ndarray, params: PendulumParams
) -> tuple[np.ndarray, np.ndarray]:
    """One explicit-Euler step for any batch shape; the single rule every user calls."""
    alpha = angular_acceleration(theta, action, params)
    return theta + params.dt * omega, omega + params.dt * alpha


class InversePendulumEnv(gym.Env[np.ndarray, np.int64]):
    """Gymnasium env of the paper's inverse pendulum; see the module docstring."""

    metadata = {"render_modes": ["ansi"], "render_fps": 10}

    def __init__(
        self, params: PendulumParams | None = None, monitor: Monitor | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        self.render_mode = render_mode
        self.params = params or PendulumParams()
        self.monitor = monitor or upright_fallen_monitor()
        self.action_space = spaces.Discrete(2)
        high = np.array([math.pi, self.params.max_speed], dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self._state = np.zeros(2, dtype=np.float64)
        self._location = self.monitor.initial_index
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        high = self.params.start_high()
        self._state = self.np_random.uniform(-high, high)
        self._location = self.monitor.initial_index
        self._steps = 0
        return self._obs(), self._info()

    def step(
        self, action: np.int64 | int
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 or 1, got {action!r}")
        theta, omega = dynamics(
            np.float64(self._state[0]), np.float64(self._state[1]), np.int64(action), self.params
        )
        self._state = np.array([theta, omega], dtype=np.float64)
        inputs = monitor_inputs(STATE_NAMES, observed(self._state[None, :]), np.array([action]))
        self._location = int(self.monitor.step(np.array([self._location]), inputs)[0])
        self._steps += 1
        fell, terminated, truncated = episode_end(
            self.monitor.output(self._location), self._steps, self.params.max_steps)
        return (self._obs(), float(survival_reward(fell)), bool(terminated), bool(truncated),
                self._info())

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        theta, omega = self._state
        return (f"theta {theta:+.3f} rad, omega {omega:+.3f} rad/s, "
                f"{self.monitor.locations[self._location]}")

    def _obs(self) -> np.ndarray:
        return self._state.astype(np.float32)

    def _info(self) -> dict[str, Any]:
        return {
            "location": self.monitor.locations[self._location],
            "output": self.monitor.output(self._location),
        }


def observed(states: np.ndarray) -> np.ndarray:
    """The states as the monitor reads them: the observation the controller gets (float32),
    back in float64. So a transition a client builds from what it sees is labelled as the
    service's monitor labels it, and the batched trainer labels as the env does."""
    return states.astype(np.float32).astype(np.float64)


class VectorPendulum:
    """K pendulums stepped as arrays, for the batched trainer (no Python loop over members).

    Each member draws its start states from its own generator seeded by its
    seed, so a member's sequence of start states does not depend on the others.
    The semantics (reward, termination, truncation) are those of
    `InversePendulumEnv`; `tests/test_pendulum.py` checks that they agree.
    """

    def __init__(
        self, seeds: list[int], params: PendulumParams | None = None, monitor: Monitor | None = None
    ) -> None:
        self.params = params or PendulumParams()
        self.monitor = monitor or upright_fallen_monitor()
        self.n = len(seeds)
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]
        self.states = np.zeros((self.n, 2), dtype=np.float64)
        self.locations = np.full(self.n, self.monitor.initial_index, dtype=np.int64)
        self.steps = np.zeros(self.n, dtype=np.int64)
        self.reset(np.ones(self.n, dtype=bool))

    def reset(self, which: np.ndarray) -> None:
        high = self.params.start_high()
        for k in np.flatnonzero(which):
            self.states[k] = self._rngs[k].uniform(-high, high)
        self.locations[which] = self.monitor.initial_index
        self.steps[which] = 0

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Advance every member; returns next states/locations, G(l'), reward, flags."""
        theta, omega = dynamics(self.states[:, 0], self.states[:, 1], actions, self.params)
        next_states = np.stack([theta, omega], axis=1)
        next_locations = self.monitor.step(
            self.locations, monitor_inputs(STATE_NAMES, observed(next_states), actions))
        g_next = self.monitor.outputs_of(next_locations).astype(np.float64)
        self.steps += 1
        fell, terminated, truncated = episode_end(g_next, self.steps, self.params.max_steps)
        self.states = next_states
        self.locations = next_locations
        return {
            "next_states": next_states,
            "next_locations": next_locations,
            "g_next": g_next,
            "rewards": survival_reward(fell),
            "terminated": terminated,
            "truncated": truncated,
        }


@dataclass(frozen=True)
class PendulumRollouts:
    """The pendulum as a `trainer.rollout_system.RolloutSystem`: stateless vector steps."""

    params: PendulumParams = PendulumParams()

    @property
    def spec(self):  # noqa: ANN201  (SystemSpec; imported lazily: system.py imports this module)
        from trainer.system import pendulum_spec

        return pendulum_spec()

    @property
    def max_steps(self) -> int:
        return self.params.max_steps

    def sample_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        high = self.params.start_high()
        return rng.uniform(-high, high, size=(n, 2))

    def step(self, states: np.ndarray, actions: np.ndarray,
             rows: np.ndarray | None = None) -> np.ndarray:
        theta, omega = dynamics(states[:, 0], states[:, 1], actions, self.params)
        return np.stack([theta, omega], axis=1)

    def observe(self, states: np.ndarray) -> np.ndarray:
        """What the env's controller and monitor read of its float64 states (`observed`)."""
        return observed(states)
