"""The systems closed-loop rollouts run on: what a simulator offers, how it is stepped, and
whether it steps as a simulator of its system must (finite states, repeatable draws).

A simulator is any object with the methods of `RolloutSystem`; a rollouts hook of a
system file returns one (docs/SYSTEMS.md).
"""

from __future__ import annotations

import functools
import inspect
import operator
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from trainer.system import SystemSpec


class RolloutSystem(Protocol):
    """A simulator that steps many states at once (the rollouts' only need of a system).

    One that can only start from its own start distribution (a Gymnasium env, which
    cannot be put into a given state) says so with a class attribute
    ``starts_anywhere = False`` (`starts_anywhere`); it is then rolled out from
    `sample_starts` alone, never from states of the exact truth. One whose episodes can
    end without a fall (a goal, its own time limit) says which with an optional method
    ``ended(rows)`` (`system_ended`). One whose controller and monitor read less than the
    state it steps (an env that keeps float64 and observes float32) says what they read
    with an optional method ``observe(states)`` (`system_observed`). One that draws random
    process noise takes a keyword ``rng`` in `step` and draws it from that generator alone
    (`system_step`), so that the rollouts' seed decides the noise too.
    """

    spec: SystemSpec
    max_steps: int

    def sample_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, n_state) start states from the system's start distribution."""
        ...

    def step(self, states: np.ndarray, actions: np.ndarray,
             rows: np.ndarray | None = None) -> np.ndarray:
        """(n, n_state) successor states of (states, actions); `rows` are the episodes'
        indices in the start batch (a simulator that keeps one env per episode needs them)."""
        ...


def takes_rng(system: RolloutSystem) -> bool:
    """Whether `system`'s `step` takes a keyword ``rng`` (a stochastic simulator's noise)."""
    step = system.step
    func = getattr(step, "__func__", step)  # a method: its function, the same every step
    try:
        return _takes_rng(func)
    except TypeError:  # an unhashable callable: asked afresh
        return _takes_rng.__wrapped__(func)


@functools.lru_cache(maxsize=64)
def _takes_rng(step: Callable[..., object]) -> bool:
    # Cached: `system_step` asks at every step of every rollout, and reading a signature
    # costs about as much as a vectorised step of a small system.
    try:
        return "rng" in inspect.signature(step).parameters
    except (TypeError, ValueError):  # a builtin or C step without a signature
        return False


def system_step(system: RolloutSystem, states: np.ndarray, actions: np.ndarray,
                rows: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
    """`system.step(states, actions, rows)`, with ``rng=rng`` where it takes one
    (`takes_rng`): every step of the rollouts and the checks goes through here.

    A stochastic simulator must draw its noise from the rollouts' seed: with a generator
    of its own, calibration judges each candidate on other noise (the first whose draws
    happen to spare it is served, and another run serves another), and a report on other
    draws than the calibration's (`CalibrationRule.report_seed`) is not what its seed
    says. `unrepeatable` names one that does not.

    The simulator gets a copy of `actions` and `rows` (small integer arrays; numpy code
    may use what it is handed as scratch): the callers step the same actions again (each
    draw of `check_truth_noise`) and record them. `states` it may overwrite: the rollouts
    step on from their own states, and the checks hand it a copy."""
    actions, rows = np.array(actions), None if rows is None else np.array(rows)
    if takes_rng(system):
        return system.step(states, actions, rows, rng=rng)
    return system.step(states, actions, rows)


def step_apart(system: RolloutSystem, states: np.ndarray, actions: np.ndarray,
               rng: np.random.Generator) -> np.ndarray:
    """One step of the (n, n_state) `states` under `actions` (rows 0..n-1, `system_step`),
    the successors in float64 and apart from everything the simulator holds: the checks
    keep the states they hand over and compare the successors of several steps, and a
    simulator may move the states it is handed, or return one buffer from every step
    (compared with itself, it would pass as repeatable whatever it draws)."""
    return np.array(system_step(system, np.array(states, dtype=np.float64), actions,
                                np.arange(len(states)), rng), dtype=np.float64)


def noise_rng(rng: np.random.Generator) -> np.random.Generator:
    """The simulator's noise generator of a run whose controllers draw from `rng`: a child
    of its seed, so that the controllers' draws stay as they are without noise."""
    try:
        return rng.spawn(1)[0]
    except (TypeError, ValueError):  # a generator made from a bit generator's state alone
        return np.random.default_rng(rng.integers(2**63))


def starts_anywhere(system: RolloutSystem) -> bool:
    """Whether `system` steps the states it is given (True unless it says otherwise)."""
    return bool(getattr(system, "starts_anywhere", True))


def system_observed(system: RolloutSystem, states: np.ndarray) -> np.ndarray:
    """The states as the controller, the mask and the monitor read them: the system's
    optional ``observe(states)``, else the states themselves.

    An env that steps float64 states and observes float32 ones labels a step by what it
    observes; judging the float64 state instead calls a step within rounding of a guard a
    fall (or not) where the env does not, and asks the mask at a state no controller is
    ever in. The simulator steps on from its own states, not from the observed ones.
    """
    observe = getattr(system, "observe", None)
    if observe is None:
        return states
    out = np.asarray(observe(states), dtype=np.float64)
    if out.shape != np.shape(states):
        raise ValueError(f"{type(system).__name__}.observe(states) must return states of "
                         f"the shape it is given, {np.shape(states)}; it returned "
                         f"{out.shape}")
    if not np.isfinite(out).all():  # the monitor's guards are all False at NaN: no fall
        raise ValueError(f"{type(system).__name__}.observe(states) returned states that are "
                         f"not finite (for {int((~np.isfinite(out).all(axis=-1)).sum())} of "
                         f"{out.shape[0]}): no fall could be judged on them")
    return out


def system_ended(system: RolloutSystem, rows: np.ndarray) -> np.ndarray | None:
    """(len(rows),) bool: which of the episodes `rows` the system ended itself on its last
    step, or None for a system that never ends one.

    A simulator whose episodes can end without a fall (a Gymnasium env that terminates at
    its goal, or truncates at its own time limit) says which with an optional method
    ``ended(rows)``. Such an episode ends there, as in training (`episode_end`): stepping
    the monitor on after it would count falls that never happen (a guard that reads the
    action fires on a state the env no longer moves).
    """
    ended = getattr(system, "ended", None)
    if ended is None:
        return None
    out = np.asarray(ended(rows))
    # Broadcast, a scalar True would end every episode after one step with no fall.
    if out.shape != (len(rows),) or out.dtype != bool:
        raise ValueError(f"{type(system).__name__}.ended(rows) must return one bool per "
                         f"row, shape ({len(rows)},); it returned {out.dtype} of shape "
                         f"{out.shape}")
    return out


TRUTH_STEP_TOLERANCE = 1e-6
"""How far (in each dimension's scale) a successor is moved each way before its fall counts
against a truth: a fall only within rounding of the monitor's guard is no refutation."""


def same_states(a: np.ndarray, b: np.ndarray, spec: SystemSpec) -> bool:
    """Whether two arrays of states are the same to within `TRUTH_STEP_TOLERANCE` in each
    dimension's scale (NaN where the other is NaN): what "repeats" means for a simulator.
    A deterministic one may still differ in the last bits between two calls (threaded
    sums, a GPU's atomics), and that is no noise to draw, to seed or to be robust to."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return False
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    with np.errstate(invalid="ignore"):  # inf - inf: NaN, compared as what it is below
        close = np.abs(a - b) <= TRUTH_STEP_TOLERANCE * spec.scales()
    return bool(np.array_equal(nan_a, nan_b) and (close | nan_a | (a == b)).all())


def check_rollouts(system: RolloutSystem, spec: SystemSpec, n: int = 3) -> str | None:
    """What makes `system` no simulator of `spec`'s system (None when it steps as one
    must): a `max_steps` that is no count, starts or successors that are not finite
    (n, n_state) arrays. Tried on `n` starts of its own (seed 0), drawn afresh before each
    action's step (a simulator may keep its episodes' states, as `GymRollouts` does); it
    may move the simulator, so try one made for the check, not the one that then rolls
    out. What its methods raise is named as theirs."""
    try:
        max_steps = operator.index(system.max_steps)
    except TypeError:
        max_steps = 0
    if isinstance(system.max_steps, bool) or max_steps < 1:
        return f"max_steps must be an integer >= 1, got {system.max_steps!r}"
    shape = (n, spec.n_state)

    def problem(what: str, value: Any) -> str | None:
        if not isinstance(value, np.ndarray):
            return f"{what} returned {type(value).__name__}, not a numpy array {shape}"
        if value.shape != shape:
            return f"{what} returned shape {value.shape}, not {shape} ({spec.state_names})"
        if not np.issubdtype(value.dtype, np.number) or not np.isfinite(value).all():
            return f"{what} returned values that are not finite numbers"
        return None

    try:
        for a in range(spec.n_actions):
            starts = system.sample_starts(n, np.random.default_rng(0))
            bad = problem(f"sample_starts({n}, rng)", starts) or problem(
                f"step(starts, action {a})",
                system_step(system, starts.copy(), np.full(n, a, dtype=np.int64),
                            np.arange(n), np.random.default_rng(0)))
            if bad:
                return bad
    except Exception as e:
        return f"its simulator failed when tried on {n} starts: {type(e).__name__}: {e}"
    return None


def unrepeatable(system: RolloutSystem, spec: SystemSpec, n: int = 3) -> str | None:
    """What makes `system`'s starts or steps unrepeatable (None where they repeat): the
    same seed gives other starts, or the same states and actions, stepped twice (with the
    same seed where `step` takes an ``rng``), give other successors. Such a simulator
    draws what the rollouts do not seed, so no run of calibration or evaluation can be
    repeated, each calibration candidate is judged on other noise, and the report's
    "other draws" (`CalibrationRule.report_seed`) are not what its seed says. Tried on
    `n` of its own starts (seed 0), after `check_rollouts` passed; a simulator that
    cannot be put into given states (`starts_anywhere`: a Gymnasium env, seeded through
    its resets) is not tried."""
    if not starts_anywhere(system):
        return None

    def tried(a: int) -> tuple[np.ndarray, np.ndarray]:
        # Starts drawn afresh for each try, as `check_rollouts` draws them: a simulator
        # that keeps its episodes' states is put back before it is stepped again.
        starts = system.sample_starts(n, np.random.default_rng(0))
        drawn = np.array(starts, dtype=np.float64)
        return drawn, step_apart(system, drawn, np.full(n, a, dtype=np.int64),
                                 np.random.default_rng(0))

    for a in range(spec.n_actions):
        try:
            (starts, first), (starts_again, again) = tried(a), tried(a)
        except Exception:  # noqa: BLE001  (a warning's probe: the rollouts name a failure)
            return None
        if not same_states(starts, starts_again, spec):
            # Not the steps: the same seed gave other starts, so stepping them says nothing
            # of the step, and an rng for `step` would not make the runs repeatable.
            return (f"its starts are not repeatable: sample_starts({n}, rng) gave other "
                    "states for the same seed, so it draws them besides the rng it is "
                    "handed. Calibration then judges each candidate from other starts, "
                    "another run may serve another, and `evaluate --seed` does not choose "
                    "the starts: draw them from that numpy Generator alone "
                    "(docs/SYSTEMS.md, \"Stochastic systems\")")
        if not same_states(first, again, spec):
            drawn = ("draws noise besides the rng it is handed" if takes_rng(system) else
                     "draws noise of its own (its step takes no rng)")
            return (f"its steps are not repeatable: the same {n} states under action "
                    f"{spec.actions[a]!r} stepped twice gave other successors, so it {drawn}. "
                    "Calibration then judges each candidate on other noise and serves the "
                    "first that these draws spare, another run may serve another, and "
                    "`evaluate --seed` does not choose the noise: give its step a keyword "
                    "`rng` and draw the noise from that numpy Generator alone "
                    "(docs/SYSTEMS.md, \"Stochastic systems\")")
    return None
