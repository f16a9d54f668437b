"""Closed-loop evaluation of a mask: what it does to controllers that obey it.

A mask is judged by its promise: a controller that only takes allowed actions
stays out of the hidden unsafe set. Grid IoU is dominated by the interior of
the sets; safety is decided at the boundary of the viability kernel, so this
module measures there:

* **leak rate** (where the system has an exact truth): the share of viable
  states at which the mask permits an action whose successor is not viable.
  "Permits" is `MaskResult.permitted`: the allowed actions, or the fallback
  where every action is blocked, because that is what an obedient controller
  will do there;
* **over-blocking**: the share of viable states at which an action that keeps
  viability is blocked (the price of a conservative threshold);
* **shielded rollouts**: episodes of controllers that only take permitted
  actions, from the system's start distribution and from viable states spread
  over the region, counting falls (the monitor's output -1) and episode length:

  - ``random``: uniform among the permitted actions (it wanders everywhere the
    mask lets it, so it finds any leak on its way);
  - ``edge``: the permitted action with the lowest safety value (it seeks the
    boundary, the worst case for a mask);
  - ``trained``: a trained controller's greedy action among the permitted ones.

The served threshold is calibrated by :func:`calibrate` with a closed-loop
rule (see :class:`CalibrationRule`); docs/SHIELD.md describes the rule.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import inspect
import math
import operator
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from trainer.estimator import Estimator, MaskResult, Served, answer
from trainer.limits import (
    BLOCK_EVERY_ACTION,
    MAX_MARGIN,
    THRESHOLD_RANGE,
    is_margin,
    is_threshold,
)
from trainer.monitor import Monitor, monitor_inputs
from trainer.system import SystemSpec

Controller = Callable[[np.ndarray, MaskResult, np.random.Generator], np.ndarray]
"""(states (n, d), the mask's answer for them, rng) -> actions (n,), permitted ones only."""


# --------------------------------------------------------------------------
# Systems the rollouts run on
# --------------------------------------------------------------------------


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


def _noise_rng(rng: np.random.Generator) -> np.random.Generator:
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


@dataclass(frozen=True)
class ExactTruth:
    """Viability of a set of states and of each action's successor (flattened).

    ``viable[i]``: state i is viable (some control keeps it away from G = -1 forever);
    ``blocked[i, a]``: the successor of (state i, a) is not viable.
    """

    states: np.ndarray  # (N, n_state)
    viable: np.ndarray  # (N,) bool
    blocked: np.ndarray  # (N, n_actions) bool
    location: str | Sequence[str] | np.ndarray
    """The monitor location of the states (safe ones): one name for all, or one per state,
    so that a monitor with several safe locations is judged in each (a (state, location)
    pair is what is viable or not)."""
    grid_shape: tuple[int, ...] | None = None
    """The shape the N states form on a grid, for heatmaps; None if scattered."""
    robust: bool = False
    """Whether the truth holds for every draw of the simulator's noise (a stochastic
    system's truth computed over the whole of its bounded disturbance set: viable where
    some control keeps it up whatever the draws, blocked where some draw leaves the viable
    set). Draws of the noise can refute a truth, not prove it (`check_truth_noise`): one
    that is not declared robust is kept only while they do not refute it, and one that is
    declared robust and refuted is refused. Meaningless for a deterministic system."""

    def __post_init__(self) -> None:
        # A hook may hand lists: arrays here, so that every use indexes them alike (what
        # they hold is `check_truth`'s to judge).
        for name in ("states", "viable", "blocked"):
            value = getattr(self, name)
            if not isinstance(value, np.ndarray):
                # Ragged lists stay as they are: check_truth names the problem.
                with contextlib.suppress(TypeError, ValueError):
                    object.__setattr__(self, name, np.asarray(value))

    def locations(self, monitor: Monitor) -> int | np.ndarray:
        """The location index of all the states, or (N,) int64 of each (`check_truth`
        has checked the names)."""
        if isinstance(self.location, str):
            return monitor.index(self.location)
        return monitor.indices(self.location)

    def take(self, rows: np.ndarray) -> ExactTruth:
        """The truth at `rows` only (scattered)."""
        where = self.location if isinstance(self.location, str) else [
            self.location[i] for i in rows.tolist()]
        return ExactTruth(states=self.states[rows], viable=self.viable[rows],
                          blocked=self.blocked[rows], location=where, robust=self.robust)


def check_truth(truth: ExactTruth, spec: SystemSpec) -> str | None:
    """What makes `truth` no exact truth of `spec`'s system (None when it is one): arrays of
    other shapes or kinds, no state, states that are not finite, a location that is
    unknown or unsafe, no viable state within the domain (a leak check over nothing
    passes every mask), and a verdict within the domain that contradicts itself (a viable
    state with every action blocked, a state that is not viable with an action that is
    not). Pairs outside the domain are not judged: `truth_in_domain` leaves them out."""
    arrays = []
    for name in ("states", "viable", "blocked"):
        try:
            arrays.append(np.asarray(getattr(truth, name)))
        except (TypeError, ValueError) as e:  # ragged lists
            return f"{name} must be an array of one shape: {e}"
    states, viable, blocked = arrays
    n = states.shape[0] if states.ndim == 2 else -1
    if states.ndim != 2 or states.shape[1] != spec.n_state or n == 0:
        return f"states must be (N >= 1, {spec.n_state}), got shape {states.shape}"
    if not np.issubdtype(states.dtype, np.number) or not np.isfinite(states).all():
        return "states must be finite numbers"
    if viable.shape != (n,) or viable.dtype != bool:
        return f"viable must be a ({n},) bool array, got {viable.dtype} {viable.shape}"
    if blocked.shape != (n, spec.n_actions) or blocked.dtype != bool:
        return (f"blocked must be a ({n}, {spec.n_actions}) bool array, got "
                f"{blocked.dtype} {blocked.shape}")
    if not viable.any():
        return "no state is viable: a leak check over none would pass every mask"
    if not isinstance(truth.robust, (bool, np.bool_)):
        return f"robust must be True or False, got {truth.robust!r}"
    monitor = spec.monitor
    names = [truth.location] if isinstance(truth.location, str) else truth.location
    if not isinstance(truth.location, str) and (
            not isinstance(names, (Sequence, np.ndarray)) or len(names) != n):
        return (f"location must be one name or a sequence of {n} (one per state), got "
                f"{type(truth.location).__name__}")
    for name in dict.fromkeys(names):  # each name once, in order
        if not isinstance(name, str) or name not in monitor.locations:
            return f"location {name!r} is not one of the monitor's {monitor.locations}"
        if monitor.unsafe_mask[monitor.index(name)]:
            return f"location {name!r} is unsafe: no state there is viable"
    outside = _outside_pairs(truth, spec)
    inside = ~outside
    if not (viable & inside).any():
        return (f"no viable state lies within the system's domain at its location ("
                f"{_outside_reason(truth, spec, outside)}): a leak check over none would "
                "pass every mask")
    stuck = viable & blocked.all(axis=1) & inside
    if stuck.any():
        i = int(np.flatnonzero(stuck)[0])
        return (f"{int(stuck.sum())} viable states have every action blocked (the first: row "
                f"{i}, {spec.state_names} = {states[i].tolist()}): from a viable state some "
                "action keeps the system viable, so this truth contradicts itself")
    loose = ~viable & ~blocked.all(axis=1) & inside
    if loose.any():
        i = int(np.flatnonzero(loose)[0])
        return (f"{int(loose.sum())} states that are not viable have an action not blocked "
                f"(the first: row {i}, {spec.state_names} = {states[i].tolist()}): from "
                "such a state every action ends in failure, so every action is blocked there")
    return None


def _outside_pairs(truth: ExactTruth, spec: SystemSpec) -> np.ndarray:
    """(N,) bool: the truth's (state, location) pairs outside the system's domain."""
    out = spec.domain.outside(np.asarray(truth.states, dtype=np.float64),
                              truth.locations(spec.monitor))
    return np.zeros(len(truth.viable), dtype=bool) if out is None else out


def _outside_reason(truth: ExactTruth, spec: SystemSpec, out: np.ndarray) -> str:
    """Why the first of the truth's pairs outside the domain (`out`) is outside, with its
    row."""
    if not out.any():
        return "every pair is inside"
    i = int(np.flatnonzero(out)[0])
    states = np.asarray(truth.states, dtype=np.float64)
    return f"row {i}, {spec.domain.reasons(states, truth.locations(spec.monitor), out)[i]}"


def truth_in_domain(truth: ExactTruth, spec: SystemSpec) -> tuple[ExactTruth, str | None]:
    """`truth` (checked: `check_truth`) less its (state, location) pairs outside the
    system's domain, and a sentence saying what was left out (None where nothing was).

    There every action is answered blocked whatever the network says (a state beyond the
    bounds, a location the monitor is not in with that state, as a grid repeated at every
    safe location has), so judging such pairs would judge the domain, not the mask."""
    out = _outside_pairs(truth, spec)
    if not out.any():
        return truth, None
    said = (f"{int(out.sum())} of the truth's {len(out)} (state, location) pairs lie outside "
            f"the system's domain, where every action is answered blocked, and are left out "
            f"of its verdicts (the first: {_outside_reason(truth, spec, out)})")
    return truth.take(np.flatnonzero(~out)), said


TRUTH_STEP_PAIRS = 200_000
"""Most (state, action) pairs of a truth that `check_truth_steps` and `check_truth_noise`
step (a sample beyond)."""

TRUTH_STEP_TOLERANCE = 1e-6
"""How far (in each dimension's scale) a successor is moved each way before its fall counts
against a truth: a fall only within rounding of the monitor's guard is no refutation."""

TRUTH_STEP_DRAWS = 16
"""Independent draws of a stochastic simulator's noise with which `check_truth_noise` steps
each (viable state, permitted action) pair: a pair that leaves the viable set on a share p
of the draws escapes them all with chance (1 - p) ** 16 (3% at p = 0.2), and a truth that is
not robust has many such pairs along its boundary. Each draw costs one step of every pair."""

TRUTH_NOISE_PROBE = 256
"""Pairs that `check_truth_noise` steps twice to see whether a simulator whose step takes no
rng repeats: all that the check costs a deterministic one."""

_LATTICE_DIMENSIONS = 8
"""Most state dimensions of a truth whose lattice `_TruthLattice` judges successors on (a
cell has 2 ** d corners)."""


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


def _permitted_pairs(truth: ExactTruth, spec: SystemSpec, pairs: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rows, actions, states in float64, location indices) of the truth's (viable state,
    permitted action) pairs: at most `pairs`, a fixed sample beyond, so a run repeats."""
    rows, actions = np.nonzero(np.asarray(truth.viable)[:, None] & ~np.asarray(truth.blocked))
    if rows.size > pairs:
        pick = np.sort(np.random.default_rng(0).choice(rows.size, pairs, replace=False))
        rows, actions = rows[pick], actions[pick]
    states = np.asarray(truth.states, dtype=np.float64)[rows]
    loc = truth.locations(spec.monitor)
    locations = (np.full(rows.size, loc, dtype=np.int64) if np.ndim(loc) == 0
                 else np.asarray(loc, dtype=np.int64)[rows])
    return rows, actions.astype(np.int64), states, locations


def _sure_falls(spec: SystemSpec, locations: np.ndarray, actions: np.ndarray,
                successors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the pairs whose successors are finite, those of them that fall, the monitor's
    location after each finite one): indices into `successors`, and location indices. A
    fall counts only where the successor moved by `TRUTH_STEP_TOLERANCE` (in each
    dimension's scale) either way still falls."""

    def after(which: np.ndarray, moved: np.ndarray) -> np.ndarray:
        return spec.monitor.step(locations[which], monitor_inputs(spec.state_names, moved,
                                                                  actions[which]))

    def falls(which: np.ndarray, moved: np.ndarray) -> np.ndarray:
        return spec.monitor.unsafe_at(after(which, moved))

    finite = np.flatnonzero(np.isfinite(successors).all(axis=1))
    there = after(finite, successors[finite])
    fell = finite[spec.monitor.unsafe_at(there)]
    eps = TRUTH_STEP_TOLERANCE * spec.scales()
    for j in range(spec.n_state):  # only falls that rounding at the guard cannot undo
        for sign in (-1.0, 1.0):
            moved = successors[fell].copy()
            moved[:, j] += sign * eps[j]
            fell = fell[falls(fell, moved)]
    return finite, fell, there


def check_truth_steps(truth: ExactTruth, system: RolloutSystem, spec: SystemSpec,
                      pairs: int = TRUTH_STEP_PAIRS) -> tuple[str | None, str | None]:
    """The truth against the simulator, one step: (what makes it wrong, or None; what of it
    could not be checked, or None).

    `check_truth` judges a truth by itself only. What the simulator can refute for sure
    is an action the truth leaves permitted at a viable state whose very next step the
    monitor calls a fall: that successor is not viable, so the truth is not this system's
    (another system's physics, another monitor, a sign error) and would let calibration
    count leaks against the wrong set. The converse (a blocked action whose successor is
    viable) needs every future and is not checked. Up to `pairs` permitted pairs are
    stepped in float64, as the rollouts step them (a fixed sample beyond, so a run is
    repeatable), once (seed 0: one draw of a stochastic simulator's noise, whose other
    draws are `check_truth_noise`'s). A fall counts only where the successor moved by
    `TRUTH_STEP_TOLERANCE` (in each dimension's scale) either way still falls: a truth and
    a simulator that round differently at the guard do not refute each other. A simulator
    that cannot be put into given states (`starts_anywhere`: a Gymnasium env) or fails on
    them leaves the truth unchecked, and successors that are not finite are left out; the
    second element says so."""
    if not starts_anywhere(system):
        return None, (f"its simulator ({type(system).__name__}) cannot be put into given "
                      "states: the truth is not checked against the system's dynamics")
    rows, actions, states, locations = _permitted_pairs(truth, spec, pairs)
    if rows.size == 0:
        return None, None
    try:
        nxt = step_apart(system, states, actions, np.random.default_rng(0))
        if nxt.shape != states.shape:
            return None, (f"its simulator returned states of shape {nxt.shape} for "
                          f"{states.shape}: the truth is not checked against the simulator")
        finite, fell, _ = _sure_falls(spec, locations, actions, nxt)
    except Exception as e:
        return None, (f"its simulator or the monitor failed on the truth's states "
                      f"({type(e).__name__}: {e}): the truth is not checked against the "
                      "simulator")
    left_out = (f"{rows.size - finite.size} of the {rows.size} successors its simulator "
                "returned are not finite and were not judged") if finite.size < rows.size \
        else None
    if not fell.size:
        return None, left_out
    i = int(fell[0])
    return (f"it leaves {fell.size} of {rows.size} (viable state, action) pairs permitted "
            f"whose next step the simulator and the monitor call a fall (the first: row "
            f"{int(rows[i])}, {spec.state_names} = {states[i].tolist()}, action "
            f"{int(actions[i])}, to {nxt[i].tolist()}): such a successor is not viable, so "
            "this is not the truth of the system the rollouts simulate"), left_out


class _TruthLattice:
    """The truth's verdicts on the lattice its states form at each location (the product
    of each dimension's values there), to judge a successor that lies between them: it is
    among states the truth calls not viable where every corner of the lattice cell around
    it is a state of the truth that is not viable. A corner that is viable, or that the
    truth has no state at, spares it, as does lying beyond the lattice: between its states
    the truth says nothing for sure. A correct truth is refuted all the same where its
    viable set is narrower than the cells (a thin band, a sharp tip that no corner
    samples), which `check_truth_noise` says. States that form no lattice (scattered:
    the lattice would hold more than 4 points for each of them) or have more than
    `_LATTICE_DIMENSIONS` dimensions are judged by falls alone."""

    def __init__(self, truth: ExactTruth, spec: SystemSpec) -> None:
        states = np.asarray(truth.states, dtype=np.float64)
        viable = np.asarray(truth.viable)
        loc = truth.locations(spec.monitor)
        locs = np.full(len(states), loc, dtype=np.int64) if np.ndim(loc) == 0 else loc
        # location index: (each axis's values, (len - 1 per axis) cells all of whose
        # corners are states the truth calls not viable)
        self.lattices: dict[int, tuple[list[np.ndarray], np.ndarray]] = {}
        if spec.n_state > _LATTICE_DIMENSIONS:
            return
        for where in np.unique(locs).tolist():
            at = locs == where
            points = states[at]
            axes = [np.unique(points[:, j]) for j in range(spec.n_state)]
            if min(len(a) for a in axes) < 2 or math.prod(len(a) for a in axes) > 4 * len(
                    points):
                continue
            labels = np.full(tuple(len(a) for a in axes), -1, dtype=np.int8)  # -1: no state
            labels[tuple(np.searchsorted(a, points[:, j]) for j, a in enumerate(axes))] = \
                viable[at]
            # Each cell's verdict once, not 2 ** d corner look-ups per successor and draw (an
            # 8-dimensional truth's check spent 14 of its 16 s on them): a cell is deep
            # where its corners along every axis are, taken one axis at a time.
            deep = labels == 0
            for j in range(deep.ndim):
                deep = deep[_along(j, slice(None, -1))] & deep[_along(j, slice(1, None))]
            self.lattices[int(where)] = (axes, deep)

    def among_not_viable(self, locations: np.ndarray, successors: np.ndarray) -> np.ndarray:
        """(n,) bool: the successors (at safe location indices `locations`) whose lattice
        cell has only states that are not viable at its corners."""
        out = np.zeros(len(successors), dtype=bool)
        for where, (axes, deep) in self.lattices.items():
            at = np.flatnonzero(locations == where)
            x = successors[at]
            inside = np.ones(len(at), dtype=bool)
            low = []
            for j, a in enumerate(axes):
                inside &= (x[:, j] >= a[0]) & (x[:, j] <= a[-1])
                low.append(np.clip(np.searchsorted(a, x[:, j], side="right") - 1, 0,
                                   len(a) - 2))
            out[at] = inside & deep[tuple(low)]
        return out


def _along(axis: int, part: slice) -> tuple[slice, ...]:
    """The index that takes `part` along `axis` and everything along the axes before it."""
    return (slice(None),) * axis + (part,)


@dataclass(frozen=True)
class NoiseCheck:
    """What `check_truth_noise` found."""

    stochastic: bool
    """The simulator draws noise: its step takes an rng (`takes_rng`), or the same pairs
    stepped twice gave other successors."""
    problem: str | None = None
    """Why the truth does not hold for every draw, or could not be checked against them
    (None: no draw refuted it, or the simulator is deterministic)."""
    note: str | None = None
    """For a truth not declared robust that no draw refuted: what the draws cannot say."""


def _repeats(system: RolloutSystem, truth: ExactTruth, spec: SystemSpec) -> bool:
    """Whether a simulator whose step takes no rng gives the same successors twice, on
    `TRUTH_NOISE_PROBE` of the truth's viable states (spread over them), each under its
    first permitted action: found without the pairs' sample, which costs a deterministic
    system more than the probe itself."""
    viable = np.flatnonzero(np.asarray(truth.viable))
    pick = viable[np.unique(np.linspace(0, viable.size - 1, min(TRUTH_NOISE_PROBE,
                                                                viable.size)).astype(np.int64))]
    states = np.asarray(truth.states, dtype=np.float64)[pick]
    actions = np.argmin(np.asarray(truth.blocked)[pick], axis=1).astype(np.int64)

    def stepped() -> np.ndarray:
        return step_apart(system, states, actions, np.random.default_rng(0))

    return same_states(stepped(), stepped(), spec)


def check_truth_noise(truth: ExactTruth, system: RolloutSystem, spec: SystemSpec,
                      pairs: int = TRUTH_STEP_PAIRS, draws: int = TRUTH_STEP_DRAWS
                      ) -> NoiseCheck:
    """The truth against every draw of a stochastic simulator's noise that is tried, one
    step: `check_truth_steps` taken to the worst case over `draws` independent draws.

    Under noise a truth must hold for every draw: ``blocked[i, a]`` where some draw of that
    step leaves the viable set, viable where some action keeps it whatever the draw. Each
    (viable state, permitted action) pair (the sample `check_truth_steps` steps) is stepped
    with each draw (children of one seed, so a run repeats; a simulator with noise of its
    own draws what it draws), and a draw refutes the pair where its successor falls (as
    `check_truth_steps` judges a fall) or lies among states the truth calls not viable
    (every corner of its cell of the truth's lattice, `_TruthLattice`). A truth of the
    noise-free dynamics typically passes `check_truth_steps` and fails here: the noise
    carries its boundary states to where its own verdicts say nothing keeps them up.

    A simulator is stochastic where its step takes an rng (and its draws give other
    successors: one that takes an rng and draws nothing is found deterministic after its
    draws), or where `TRUTH_NOISE_PROBE` pairs stepped twice give other successors; a
    deterministic one whose step takes no rng is stepped no further (the probe is all it
    costs), and one that cannot be put into given states is not tried
    (`check_truth_steps` says so). Draws can refute a truth, never prove it: one
    that passes and is not declared robust (`ExactTruth.robust`) comes with a note."""
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws must be an integer >= 1, got {draws!r}")
    if not starts_anywhere(system):
        return NoiseCheck(stochastic=False)
    try:
        stochastic = takes_rng(system) or not _repeats(system, truth, spec)
    except Exception:  # noqa: BLE001  (`check_truth_steps` names a simulator that fails here)
        return NoiseCheck(stochastic=False)
    if not stochastic:
        return NoiseCheck(stochastic=False)
    rows, actions, states, locations = _permitted_pairs(truth, spec, pairs)
    if rows.size == 0:
        return NoiseCheck(stochastic=True)
    lattice = _TruthLattice(truth, spec)
    bad = np.zeros(rows.size, dtype=bool)
    first: tuple[int, int, list[float], str] | None = None
    drawn: np.ndarray | None = None  # the first draw's successors
    varied = False  # whether any draw gave other successors than the first
    fallen = False  # whether any draw fell (a sure refutation; the lattice's is not one)
    unfinite = np.zeros(rows.size, dtype=bool)  # pairs some draw stepped to NaN or inf
    try:
        for k, seed in enumerate(np.random.SeedSequence(0).spawn(draws)):
            # Apart: the first draw is kept to compare the others with.
            nxt = step_apart(system, states, actions, np.random.default_rng(seed))
            if nxt.shape != states.shape:
                raise ValueError(f"it returned states of shape {nxt.shape} for {states.shape}")
            if drawn is None:
                drawn = nxt
            varied = varied or not same_states(nxt, drawn, spec)
            finite, fell, after = _sure_falls(spec, locations, actions, nxt)
            unfinite |= ~np.isfinite(nxt).all(axis=1)
            safe = ~spec.monitor.unsafe_at(after)
            deep = finite[safe][lattice.among_not_viable(after[safe], nxt[finite][safe])]
            if first is None and (fell.size or deep.size):
                i = int(fell[0]) if fell.size else int(deep[0])
                first = (i, k, nxt[i].tolist(), "falls" if fell.size else
                         "lies among states the truth calls not viable")
            bad[fell] = True
            bad[deep] = True
            fallen = fallen or bool(fell.size)
    except Exception as e:
        return NoiseCheck(stochastic=True, problem=(
            f"its simulator or the monitor failed on draws of its noise at the truth's states "
            f"({type(e).__name__}: {e}): the truth is not checked against that noise"))
    viable = np.asarray(truth.viable)
    if not varied:
        # A step that takes an rng and draws nothing from it: deterministic, judged as one
        # (`check_truth_steps`, whose fall refutes the truth for sure, not a draw of noise).
        return NoiseCheck(stochastic=False)
    # Successors that are not finite are judged by nothing (as in `check_truth_steps`).
    left_out = "" if not unfinite.any() else (
        f"; {int(unfinite.sum()):,} of the pairs were stepped to states that are not finite "
        "under some draw, which judge nothing and were left out")
    if first is None:
        note = (f"no draw refuted it{left_out}" if truth.robust else
                f"no draw refuted it ({draws} draws of the simulator's noise on each of "
                f"{rows.size:,} (viable state, permitted action) pairs, one step{left_out}), "
                "but it is not declared robust (ExactTruth.robust): draws can refute a "
                "truth, not prove it, and a pair that leaves the viable set only later, or "
                "between the truth's states, is not seen. Declare it robust where it was "
                "computed against every draw of bounded noise (docs/SYSTEMS.md, "
                "\"Stochastic systems\")") if left_out or not truth.robust else None
        return NoiseCheck(stochastic=True, note=note)
    n = len(viable)
    permitted = (viable[:, None] & ~np.asarray(truth.blocked)).sum(axis=1)
    checked = np.bincount(rows, minlength=n)
    refuted = np.bincount(rows, weights=bad, minlength=n)
    # A state is refuted where every permitted action is (those of the sample only count
    # where all of its actions were stepped).
    states_refuted = int(((checked > 0) & (checked == permitted) & (refuted == checked)).sum())
    i, k, successor, how = first
    # A fall is not viable whatever the grid; a successor between states the truth calls
    # not viable is, for a correct truth, one in a part of the viable set narrower than the
    # lattice's cells (a thin band, a sharp tip), which no corner samples: say which.
    said = "it is not robust to the simulator's noise" if fallen else (
        "it is not robust to the simulator's noise, or its grid is too coarse to show its "
        "viable set there (no draw fell: each refuted successor lies in a cell of the "
        "truth's own lattice whose every corner it calls not viable, as a correct truth's "
        "does where its viable set is narrower than the cells; refine it there)")
    return NoiseCheck(stochastic=True, problem=(
        f"{said}: {int(bad.sum()):,} of {rows.size:,} "
        f"permitted (viable state, action) pairs lead out of the viable set, one step ahead, "
        f"under some of {draws} draws of it, and {states_refuted:,} of its "
        f"{int(viable.sum()):,} viable states under every permitted action (what these "
        "draws show in one step: a floor, not a count, of what is not robust; the first: row "
        f"{int(rows[i])}, {spec.state_names} = {states[i].tolist()}, action "
        f"{int(actions[i])}, draw {k}, to {successor}, which {how}). Under noise a truth "
        "must hold for every draw (blocked where some draw leaves the viable set); a truth "
        "of the noise-free dynamics is not one (docs/SYSTEMS.md, \"Stochastic systems\")"
        f"{left_out}"))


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


# --------------------------------------------------------------------------
# Leak rate and over-blocking against the exact truth
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class BoundarySafety:
    """Leak rate and over-blocking of a mask over the viable states of a truth."""

    threshold: float
    leak_rate: float
    over_blocking: float
    n_viable: int
    n_leaks: int
    n_over_blocked: int
    n_fallback_leaks: int
    """Of `n_leaks`, those at states where every action is blocked: the action that
    leaves the kernel is the fallback (the network's least unsafe one, whatever the
    threshold or margin), so a more blocking candidate cannot take them away."""
    n_outside_leaks: int
    """Of `n_fallback_leaks`, those at states answered out of the served domain (beyond the
    range the network was trained on, say): there every action is blocked whatever it
    learned, and its fallback is a guess at states it never saw."""
    leaks: np.ndarray = field(repr=False)
    """(N,) bool: viable states where a permitted action leaves the kernel."""
    over_blocked: np.ndarray = field(repr=False)
    """(N,) bool: viable states where a viability-keeping action is blocked."""

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if k not in ("leaks", "over_blocked")}


class ViableStates:
    """A truth's viable states, the only ones where a mask can leak or over-block: the
    network is evaluated there alone (`values`), and `boundary` puts the verdicts back
    on all of the truth's states."""

    def __init__(self, truth: ExactTruth) -> None:
        self.truth = truth
        self.rows = np.flatnonzero(truth.viable)
        self.part = truth.take(self.rows)

    def values(self, est: Estimator) -> Served:
        """What the served answer is made of at the viable states (`Served`): its own pass,
        domain included (`Estimator.served_values`), so that a viable state out of the
        spec's domain is judged blocked, as it is served. (A stand-in estimator's plain
        (safety, Q, out of domain) triple is taken too.)"""
        got = est.served_values(self.part.states, self.part.locations(est.spec.monitor))
        return got if isinstance(got, Served) else Served(*got)

    def boundary(self, values: Served, threshold: float) -> BoundarySafety:
        """`boundary_safety` of `values` (from `values`) at `threshold`."""
        b = boundary_safety(values.safety, self.part, threshold, values.q, values.outside,
                            values.floor)
        leaks = np.zeros(self.truth.viable.shape, dtype=bool)
        over = np.zeros(self.truth.viable.shape, dtype=bool)
        leaks[self.rows], over[self.rows] = b.leaks, b.over_blocked
        return replace(b, leaks=leaks, over_blocked=over)


def boundary_safety(safety: np.ndarray, truth: ExactTruth, threshold: float,
                    q: np.ndarray | None = None, out_of_domain: np.ndarray | None = None,
                    floor: Served | None = None) -> BoundarySafety:
    """Leaks and over-blocking of eq. 15 at `threshold` for served safety values
    (N, n_actions); `q`: Q at the states, for the fallback (None: `safety` is Q);
    `out_of_domain`: states answered all blocked; `floor`: the floor's own values, which
    bound the fallback (`trainer.estimator.answer`)."""
    res = answer(safety, threshold, out_of_domain, q=q, floor=floor)
    viable = truth.viable
    leaks = (res.permitted & truth.blocked).any(axis=-1) & viable
    over = (~res.mask.astype(bool) & ~truth.blocked).any(axis=-1) & viable
    n_viable = int(viable.sum())
    return BoundarySafety(
        threshold=float(threshold),
        leak_rate=int(leaks.sum()) / n_viable if n_viable else 0.0,
        over_blocking=int(over.sum()) / n_viable if n_viable else 0.0,
        n_viable=n_viable, n_leaks=int(leaks.sum()), n_over_blocked=int(over.sum()),
        n_fallback_leaks=int(np.count_nonzero(leaks & res.all_blocked)),
        n_outside_leaks=0 if out_of_domain is None
        else int(np.count_nonzero(leaks & out_of_domain)),
        leaks=leaks, over_blocked=over,
    )


# --------------------------------------------------------------------------
# Controllers that obey the mask
# --------------------------------------------------------------------------


def random_controller(states: np.ndarray, res: MaskResult, rng: np.random.Generator) -> np.ndarray:
    """Uniform among the permitted actions."""
    keys = rng.random(res.safety.shape)
    keys[~res.permitted] = -1.0
    return keys.argmax(axis=-1)


def edge_controller(states: np.ndarray, res: MaskResult, rng: np.random.Generator) -> np.ndarray:
    """The permitted action with the lowest safety value: seeks the mask's boundary."""
    return np.where(res.permitted, res.safety, np.inf).argmin(axis=-1)


def greedy_controller(q_values: Callable[[np.ndarray], np.ndarray]) -> Controller:
    """A trained controller: the permitted action with the highest Q(s, a) of `q_values`."""

    def act(states: np.ndarray, res: MaskResult, rng: np.random.Generator) -> np.ndarray:
        return np.where(res.permitted, q_values(states), -np.inf).argmax(axis=-1)

    return act


CONTROLLERS: dict[str, Controller] = {"edge": edge_controller, "random": random_controller}
"""The controllers of every closed-loop check; the edge seeker first, since it fails first."""


# --------------------------------------------------------------------------
# Shielded rollouts
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class RolloutStats:
    """Outcome of n shielded episodes of one controller from one start set."""

    episodes: int
    falls: int
    mean_length: float
    all_blocked_steps: int
    """Steps on which every action was blocked and the fallback was taken."""
    fallback_falls: int = 0
    """Of `falls`, those whose falling step took the fallback (every action blocked). There a
    more blocking mask blocks every action too and takes the same one; but the state may
    have been lost already (hidden unsafe, entered steps before through an action the mask
    allowed), where no action helps: without a truth, nothing here tells the two apart."""
    outside_falls: int = 0
    """Of `fallback_falls`, those from a state answered out of the served domain (beyond the
    range the network was trained on, say): the episode had left what it learned."""

    @property
    def fall_rate(self) -> float:
        return self.falls / self.episodes if self.episodes else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "fall_rate": self.fall_rate}


def shielded_rollouts(
    est: Estimator,
    system: RolloutSystem,
    controller: Controller,
    starts: np.ndarray,
    threshold: float,
    rng: np.random.Generator,
    stop_on_fall: bool = False,
    query: Callable[[np.ndarray, np.ndarray, float], MaskResult] | None = None,
    start_locations: np.ndarray | None = None,
) -> RolloutStats:
    """Run one episode from each start state with `controller` obeying the mask.

    An episode ends with a fall when the monitor's output becomes -1, without one when
    the system ends it (`system_ended`), or after `system.max_steps` steps. The monitor
    starts in its initial location unless
    `start_locations` says otherwise.
    `stop_on_fall`: stop all episodes at the first fall (a pass/fail check; the
    lengths are then those reached so far). `query(states, locations, threshold)`
    answers the mask instead of `est` in process (e.g. the service over HTTP);
    `est` then only supplies the spec. `start_locations`: the monitor's location at
    each start (a truth's states at another safe location than the initial one).
    """
    monitor = est.spec.monitor
    names = est.spec.state_names
    states = np.array(starts, dtype=np.float64)
    n = states.shape[0]
    locations = (np.full(n, monitor.initial_index, dtype=np.int64) if start_locations is None
                 else np.array(start_locations, dtype=np.int64))
    alive = np.ones(n, dtype=bool)
    fallen = np.zeros(n, dtype=bool)
    length = np.zeros(n, dtype=np.int64)
    all_blocked = fallback_falls = outside_falls = 0
    observed = system_observed(system, states)  # kept beside the states: observed once each
    # Its own child of the run's seed where the simulator draws noise (`system_step`).
    noise = _noise_rng(rng) if takes_rng(system) else rng
    for _ in range(system.max_steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        s, loc, seen = states[idx], locations[idx], observed[idx]
        # The served answer itself (`Estimator.query`: the domain check included), as the
        # service gives it, so that calibration judges what a controller will be told.
        res = (query or est.query)(seen, loc, threshold)
        actions = np.asarray(controller(seen, res, rng), dtype=np.int64)
        if not res.permitted[np.arange(idx.size), actions].all():
            raise RuntimeError("controller took an action the mask does not permit")
        all_blocked += int(res.all_blocked.sum())
        nxt = system_step(system, s, actions, idx, noise)  # it steps on from its own states
        if np.shape(nxt) != s.shape or not np.isfinite(nxt).all():
            bad = (np.flatnonzero(~np.isfinite(nxt).all(axis=1)) if np.shape(nxt) == s.shape
                   else None)
            raise ValueError(
                f"the simulator's step ({type(system).__name__}) returned "
                + (f"states of shape {np.shape(nxt)} for {s.shape}" if bad is None else
                   f"non-finite states for {bad.size} of {idx.size} episodes (the first: "
                   f"episode {int(idx[bad[0]])}, from {names} = {s[bad[0]].tolist()}, "
                   f"action {int(actions[bad[0]])}) at step {int(length[idx[bad[0]]])}")
                + ": no mask can be judged on what it answers")
        seen_next = system_observed(system, nxt)
        new_loc = monitor.step(loc, monitor_inputs(names, seen_next, actions))
        fell = monitor.unsafe_at(new_loc)
        fallback_falls += int(np.count_nonzero(fell & res.all_blocked))
        if res.out_of_domain is not None:
            outside_falls += int(np.count_nonzero(fell & res.all_blocked & res.out_of_domain))
        states[idx], observed[idx], locations[idx] = nxt, seen_next, new_loc
        length[idx] += ~fell
        fallen[idx[fell]] = True
        over = system_ended(system, idx)
        alive[idx[fell if over is None else fell | over]] = False
        if stop_on_fall and fell.any():
            break
    return RolloutStats(episodes=n, falls=int(fallen.sum()),
                        mean_length=float(length.mean()) if n else 0.0,
                        all_blocked_steps=all_blocked, fallback_falls=fallback_falls,
                        outside_falls=outside_falls)


def unshielded_rollouts(est: Estimator, system: RolloutSystem, episodes: int, seed: int
                        ) -> RolloutStats:
    """The random controller with nothing blocked, from the start distribution (the starts
    every closed loop of `seed` draws first): the falls a mask has to prevent there. None
    in many episodes means that these episodes cannot tell a mask that keeps controllers
    up from one that does not (`calibrate`)."""
    n_actions = est.spec.n_actions

    def nothing_blocked(states: np.ndarray, locations: np.ndarray, threshold: float
                        ) -> MaskResult:
        return answer(np.ones((states.shape[0], n_actions), dtype=np.float32), threshold)

    starts = system.sample_starts(episodes, np.random.default_rng(seed))
    return shielded_rollouts(est, system, random_controller, starts, 0.0,
                             np.random.default_rng([seed, len(CONTROLLERS) + 1]),
                             query=nothing_blocked)


def region_starts(truth: ExactTruth, n: int, rng: np.random.Generator, monitor: Monitor
                  ) -> tuple[np.ndarray, np.ndarray]:
    """n viable (state, location) pairs of the truth drawn uniformly (with replacement if
    too few): the states (n, n_state) and the location index of each (n,)."""
    rows = np.flatnonzero(truth.viable)
    if rows.size == 0:
        return np.empty((0, truth.states.shape[1])), np.empty(0, dtype=np.int64)
    pick = rows[rng.choice(rows.size, size=n, replace=rows.size < n)]
    where = truth.locations(monitor)
    locations = (np.full(n, where, dtype=np.int64) if isinstance(where, int)
                 else where[pick])
    return truth.states[pick], locations


# --------------------------------------------------------------------------
# The closed-loop report of one estimator at one threshold
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class ClosedLoopReport:
    """Everything the closed loop says about one estimator at one threshold."""

    threshold: float
    margin: float
    boundary: BoundarySafety | None
    rollouts: dict[str, dict[str, RolloutStats]]
    """start set ("start", "region") -> controller name -> stats."""

    @property
    def falls(self) -> int:
        return sum(r.falls for by in self.rollouts.values() for r in by.values())

    @property
    def safe(self) -> bool:
        """No fall anywhere and, where the truth exists, no leak."""
        return self.falls == 0 and (self.boundary is None or self.boundary.n_leaks == 0)

    def as_dict(self) -> dict[str, Any]:
        return {
            "threshold": self.threshold,
            "margin": self.margin,
            "boundary": None if self.boundary is None else self.boundary.as_dict(),
            "rollouts": {s: {c: r.as_dict() for c, r in by.items()}
                         for s, by in self.rollouts.items()},
            "falls": self.falls,
            "safe": self.safe,
        }


def closed_loop(
    est: Estimator,
    system: RolloutSystem | None,
    truth: ExactTruth | None,
    threshold: float | None = None,
    episodes: int = 1000,
    controllers: Mapping[str, Controller] | None = None,
    seed: int = 0,
    stop_on_fall: bool = False,
    boundary: BoundarySafety | None = None,
) -> ClosedLoopReport:
    """Leak rate / over-blocking (if `truth`) and shielded rollouts (if `system`).

    Every controller of `controllers` (default: random and edge) runs `episodes`
    episodes from the start distribution and, if `truth`, from as many viable
    states of it. The same seed gives the same start states for every
    threshold, so thresholds are compared on equal terms. `boundary`: the
    truth's verdicts for `est` at `threshold` where already computed.
    """
    tau = est.threshold if threshold is None else float(threshold)
    if boundary is not None and boundary.threshold != tau:
        raise ValueError(f"verdicts at threshold {boundary.threshold} handed to a closed loop "
                         f"at {tau}")
    if truth is not None and boundary is None:
        viable = ViableStates(truth)
        boundary = viable.boundary(viable.values(est), tau)
    rollouts: dict[str, dict[str, RolloutStats]] = {}
    if system is not None and episodes > 0:
        ctrl = dict(CONTROLLERS if controllers is None else controllers)
        start_rng = np.random.default_rng(seed)
        start_sets: dict[str, tuple[np.ndarray, np.ndarray | None]] = {
            "start": (system.sample_starts(episodes, start_rng), None)}
        if truth is not None and starts_anywhere(system):
            start_sets["region"] = region_starts(truth, episodes, start_rng, est.spec.monitor)
        for j, (set_name, (starts, where)) in enumerate(start_sets.items()):
            rollouts[set_name] = {}
            for i, (name, c) in enumerate(ctrl.items()):
                if set_name == "start" and i > 0:
                    # The same starts again, drawn afresh: a simulator that keeps one env
                    # per episode (`GymRollouts`) was moved by the last controller's run,
                    # and its episodes ended there.
                    starts = system.sample_starts(episodes, np.random.default_rng(seed))
                rng = np.random.default_rng([seed, j, i])
                stats = shielded_rollouts(est, system, c, starts, tau, rng, stop_on_fall,
                                          start_locations=where)
                rollouts[set_name][name] = stats
                if stop_on_fall and stats.falls:
                    return ClosedLoopReport(threshold=tau, margin=est.margin,
                                            boundary=boundary, rollouts=rollouts)
    return ClosedLoopReport(threshold=tau, margin=est.margin, boundary=boundary,
                            rollouts=rollouts)


# --------------------------------------------------------------------------
# Calibration of the served threshold
# --------------------------------------------------------------------------

DEFAULT_CANDIDATES: tuple[float, ...] = (
    -0.5, -0.25, 0.0, 0.25, 0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.925, 0.95, 0.965, 0.98, 0.99,
)
DEFAULT_MARGINS: tuple[float, ...] = (
    0.0, 0.0025, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.065, 0.08, 0.1,
    0.125, 0.15,
)


@dataclass(frozen=True)
class CalibrationRule:
    """The closed-loop rule that picks the served threshold and margin.

    A candidate (margin, tau) passes when (1) no viable state of the exact truth
    leaks (where the system has one) and (2) no shielded episode falls:
    `episodes` episodes of each controller (random and edge-seeking) from the
    start distribution and, with a truth, from viable states spread over the
    region. Among the passing candidates the served one blocks least: with a
    truth, the least over-blocking; without one, the smallest margin, then the
    smallest tau. Candidates are tried in that order, so the first that passes
    is the answer, once it passes again on hold-out draws.

    The hold-out: the first candidate that the draws of `seed` spare is chosen by them,
    among many, so its true fall rate is higher than those draws say (a selection
    effect: on a noisy boat, a margin these episodes spared fell 19 times in 20,000
    fresh ones). So a candidate that passes on `seed` is served only if it passes the
    same check (`episodes` per controller and start set, stopping at the first fall) on
    the draws of `holdout_seed` too; one that falls there is recorded in `tried`
    ("holdout_falls") and the next candidate in the same order is tried. Three seeds,
    because each answers another question: `seed` picks, `holdout_seed` confirms the
    pick on draws that did not pick it, and `report_seed` reports on the served mask
    with draws that neither picked nor confirmed it (the hold-out rejects candidates,
    so it, too, takes part in the choice).
    """

    candidates: tuple[float, ...] = DEFAULT_CANDIDATES
    """Thresholds tau tried."""
    margins: tuple[float, ...] = DEFAULT_MARGINS
    """Margins tried (scaled state units; see `Estimator`)."""
    episodes: int = 1000
    """Episodes per controller and start set."""
    seed: int = 0
    """Seed of start states and controllers' draws."""

    def __post_init__(self) -> None:
        low, high = THRESHOLD_RANGE
        if not self.candidates or not all(map(is_threshold, self.candidates)):
            raise ValueError(f"calibration candidates must be thresholds in [{low:g}, {high:g}], "
                             f"at least one: got {self.candidates}")
        if not self.margins or not all(is_margin(m) for m in self.margins):
            raise ValueError(f"calibration margins must be numbers in [0, {MAX_MARGIN:g}], at "
                             f"least one: got {self.margins}")
        if self.episodes < 1:
            raise ValueError(f"calibration episodes must be >= 1, got {self.episodes}")

    @property
    def report_seed(self) -> int:
        """The rollout seed of a report on the mask this rule chose: other draws of starts
        and episodes than the ones it judged (`seed`), so the report is evidence the choice
        did not see (train, calibrate, the experiment, bench_shield.py). The start box's
        starts are new; region starts come from the truth's finite grid, so a few may be
        points calibration drew too (docs/DESIGN_NOTES.md)."""
        return self.seed + 1

    @property
    def holdout_seed(self) -> int:
        """The rollout seed on which a candidate that passed on `seed` must pass again before
        it is served: draws that did not pick it, distinct from `seed` and from
        `report_seed` (whose report then stays independent of the choice). As the
        report's, its region starts come from the truth's finite grid, so a few may be
        points the calibration's draws drew too."""
        return self.seed + 2

    def to_json(self) -> dict[str, Any]:
        return {"candidates": list(self.candidates), "margins": list(self.margins),
                "episodes": self.episodes, "seed": self.seed,
                "holdout_seed": self.holdout_seed, "controllers": sorted(CONTROLLERS),
                "rule": "least over-blocking (margin, tau) with zero leaks (where a truth "
                        "exists) and zero shielded falls, confirmed by zero falls on "
                        "hold-out draws"}


def add_grid_arguments(parser: argparse.ArgumentParser,
                       episodes: int = CalibrationRule.episodes, given_only: bool = False
                       ) -> None:
    """The calibration rule's flags, of every command that calibrates: --calibration-episodes
    (default `episodes`), --candidates and --margins (None when not given). `given_only`:
    every flag is None when not given, for a command that fills those from its own
    config (the experiment's --quick)."""
    def default(values: tuple[float, ...]) -> str:
        return f"default: {len(values)} values, {min(values):g} ... {max(values):g}"

    parser.add_argument("--calibration-episodes", type=int, metavar="N",
                        default=None if given_only else episodes,
                        help=f"shielded episodes per controller and start set in calibration "
                             f"(default {episodes})")
    parser.add_argument("--candidates", type=float, nargs="+", metavar="TAU",
                        help=f"thresholds the calibration tries ({default(DEFAULT_CANDIDATES)})")
    parser.add_argument("--margins", type=float, nargs="+", metavar="M",
                        help="margins the calibration tries, in scaled state units "
                             f"({default(DEFAULT_MARGINS)})")


@dataclass(frozen=True)
class Calibration:
    """Outcome of :func:`calibrate`."""

    threshold: float | None
    """The served threshold, None if no candidate passed."""
    margin: float | None
    """The served margin, None if no candidate passed."""
    report: ClosedLoopReport
    """The closed-loop report at the served candidate, of its check on `rule.seed` (or at
    the best failing one: of the draws it fell on, the hold-out's where only they did)."""
    tried: list[dict[str, Any]]
    """Per candidate tried: margin, tau, leak rate, over-blocking, falls, the leaks
    that are the fallback's (`BoundarySafety.n_fallback_leaks`) and the falls that are
    (`RolloutStats.fallback_falls`; None where the candidate leaked and was not rolled
    out). A candidate whose episodes did not fall there was checked again on the hold-out
    draws (`CalibrationRule.holdout_seed`): its row adds "holdout_falls" (0, or ">= n"
    where it fell there and was not served) and "holdout_fallback_falls"; the rows of
    candidates that never got that far have neither."""
    rule: CalibrationRule
    unshielded: RolloutStats | None = None
    """Without a truth: the random controller with nothing blocked from the same starts
    (`unshielded_rollouts`). No fall there means that the rollouts cannot judge a mask,
    and no candidate passes (`cannot_judge`)."""

    @property
    def passed(self) -> bool:
        return self.threshold is not None

    @property
    def cannot_judge(self) -> bool:
        """Nothing judged the candidates: no truth, and even with nothing blocked no episode
        fell (the rollouts' episodes too short, or their starts too far from any fall)."""
        return self.unshielded is not None and self.unshielded.falls == 0

    def served(self, threshold: float, margin: float) -> tuple[float, float]:
        """The (tau, margin) to serve: the calibrated pair if calibration passed, else every
        action blocked (`BLOCK_EVERY_ACTION`) with the given margin: a mask no candidate
        made safe is not served open (the record keeps what was tried)."""
        if self.passed:
            return float(self.threshold), float(self.margin)  # type: ignore[arg-type]
        return BLOCK_EVERY_ACTION, float(margin)

    def to_json(self, training_threshold: float | None = None) -> dict[str, Any]:
        return {
            "served_threshold": self.threshold,
            "served_margin": self.margin,
            "training_threshold": training_threshold,
            "passed": self.passed,
            "rule": self.rule.to_json(),
            "tried": self.tried,
            "closed_loop": self.report.as_dict(),
            # Written only where it was run (`CalibrationRecord`'s serializer).
            "unshielded": None if self.unshielded is None else self.unshielded.as_dict(),
        }


def candidate_check(est: Estimator, system: RolloutSystem | None, truth: ExactTruth | None,
                    tau: float, rule: CalibrationRule, seed: int,
                    boundary: BoundarySafety | None = None) -> ClosedLoopReport:
    """The pass/fail check of one candidate (est at its margin, `tau`) on the draws of
    `seed` (`rule.seed` and `rule.holdout_seed`): `rule.episodes` shielded episodes per
    controller and start set, stopping at the first fall; it passes where the report is
    `safe`. Only the served candidate's full report is kept, so stopping early costs
    nothing the record needs."""
    return closed_loop(est, system, truth, tau, rule.episodes, seed=seed, stop_on_fall=True,
                       boundary=boundary)


def fallback_falls(rep: ClosedLoopReport) -> int:
    """Of a report's falls, those whose falling step took the fallback (every action
    blocked)."""
    return sum(r.fallback_falls for by in rep.rollouts.values() for r in by.values())


def _falls_entry(rep: ClosedLoopReport) -> int | str:
    """A check's falls in `Calibration.tried`: a count where it passed (0), ">= n" where it
    fell (the check stops at the first fall of a run, so n is a lower bound)."""
    return rep.falls if rep.safe else f">= {rep.falls}"


def calibrate(
    est: Estimator,
    system: RolloutSystem | None,
    truth: ExactTruth | None,
    rule: CalibrationRule | None = None,
) -> Calibration:
    """Apply `rule` (default: :class:`CalibrationRule`) to `est`; see its docstring.

    Needs a system to roll out or a truth (or both); raises ValueError with
    neither, since nothing could then vouch for a threshold.
    """
    rule = rule or CalibrationRule()
    if system is None and truth is None:
        raise ValueError("calibration needs a simulator or an exact truth; this system has "
                         "neither")
    unshielded = None
    if truth is None:
        # Only episodes judge: they must be able to fall. Where nothing blocked never falls,
        # every candidate would pass, and the least blocking would be served whatever it
        # allows (a simulator whose episodes are far shorter than the system's, say).
        assert system is not None
        unshielded = unshielded_rollouts(est, system, rule.episodes, rule.seed)
        if unshielded.falls == 0:
            margin, tau = min(rule.margins), min(rule.candidates)
            rep = closed_loop(est.with_margin(margin), system, None, tau, rule.episodes,
                              seed=rule.seed)
            return Calibration(threshold=None, margin=None, report=rep, tried=[], rule=rule,
                               unshielded=unshielded)
    order: list[tuple[float, float, BoundarySafety | None]] = []
    viable = None if truth is None else ViableStates(truth)
    for margin in sorted(set(rule.margins)):
        values = None if viable is None else viable.values(est.with_margin(margin))
        for tau in sorted(set(rule.candidates)):
            order.append((margin, tau, None if viable is None or values is None
                          else viable.boundary(values, tau)))
    tried: list[dict[str, Any]] = []
    if truth is not None:
        # Leaking candidates fail without rollouts; the rest go least over-blocking first.
        for margin, tau, b in order:
            if b is not None and b.n_leaks:
                tried.append({"margin": margin, "threshold": tau, "leak_rate": b.leak_rate,
                              "over_blocking": b.over_blocking, "falls": None,
                              "fallback_leaks": b.n_fallback_leaks, "fallback_falls": None})
        order = sorted((o for o in order if o[2] is not None and not o[2].n_leaks),
                       key=lambda o: (o[2].over_blocking, o[0], o[1]))  # type: ignore[union-attr]
    best: tuple[ClosedLoopReport, float] | None = None
    for margin, tau, b in order:
        shielded = est.with_margin(margin)
        rep = candidate_check(shielded, system, truth, tau, rule, rule.seed, b)
        tried.append({"margin": margin, "threshold": tau,
                      "leak_rate": None if rep.boundary is None else rep.boundary.leak_rate,
                      "over_blocking": None if rep.boundary is None
                      else rep.boundary.over_blocking,
                      "falls": _falls_entry(rep),
                      "fallback_leaks": None if rep.boundary is None
                      else rep.boundary.n_fallback_leaks,
                      # Of `falls`, those whose falling step took the fallback (every
                      # action blocked); the rest came through an action the mask allowed.
                      "fallback_falls": fallback_falls(rep)})
        if rep.safe and system is not None:
            # Chosen by the draws of `seed`: confirmed on draws that did not choose it.
            # (Without a simulator nothing is drawn, and the truth's verdict is the same.)
            held = candidate_check(shielded, system, truth, tau, rule, rule.holdout_seed, b)
            tried[-1]["holdout_falls"] = _falls_entry(held)
            tried[-1]["holdout_fallback_falls"] = fallback_falls(held)
            if not held.safe:
                rep = held  # its falls are what this candidate is judged by
        if rep.safe:
            return Calibration(threshold=tau, margin=margin, report=rep, tried=tried, rule=rule,
                               unshielded=unshielded)
        if best is None or rep.falls < best[0].falls:
            best = (rep, margin)
    if best is None:  # every candidate leaked: report the least leaky one in full
        least = min(tried, key=lambda t: (t["leak_rate"], t["over_blocking"]))
        rep = closed_loop(est.with_margin(least["margin"]), system, truth, least["threshold"],
                          rule.episodes, seed=rule.seed)
        best = (rep, least["margin"])
    return Calibration(threshold=None, margin=None, report=best[0], tried=tried, rule=rule,
                       unshielded=unshielded)


def summary_row(report: ClosedLoopReport) -> dict[str, Any]:
    """Flat figures of a report for tables and CSV: leak, over-blocking, falls per run."""
    row: dict[str, Any] = {"margin": report.margin, "threshold": report.threshold}
    if report.boundary is not None:
        row["leak_rate"] = report.boundary.leak_rate
        row["over_blocking"] = report.boundary.over_blocking
    for set_name, by in report.rollouts.items():
        for name, r in by.items():
            row[f"falls_{set_name}_{name}"] = r.falls
            row[f"episodes_{set_name}_{name}"] = r.episodes
            row[f"length_{set_name}_{name}"] = r.mean_length
    return row


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A plain-text table of `summary_row`s (the CLI prints it)."""
    if not rows:
        return ""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4f}" if not math.isnan(v) else "nan"
        return "-" if v is None else str(v)
    widths = {k: max(len(k), *(len(cell(r.get(k))) for r in rows)) for k in keys}
    lines = ["  ".join(k.rjust(widths[k]) for k in keys)]
    lines += ["  ".join(cell(r.get(k)).rjust(widths[k]) for k in keys) for r in rows]
    return "\n".join(lines)
