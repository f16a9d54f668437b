"""The exact truth of a system, and its checks: which (state, location) pairs are viable
and which actions leave the viable set, as a truth hook gives them (docs/SYSTEMS.md).

A truth is judged before it judges a mask: its arrays and verdicts (`check_truth`), the
part within the domain (`truth_in_domain`), its verdicts against the simulator's steps
(`check_truth_steps`) and, for a stochastic system, against draws of its noise
(`check_truth_noise`).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from trainer.monitor import Monitor, monitor_inputs
from trainer.rollout_system import (
    TRUTH_STEP_TOLERANCE,
    RolloutSystem,
    same_states,
    starts_anywhere,
    step_apart,
    takes_rng,
)
from trainer.system import SystemSpec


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
    """The shape the N states form on a grid; None if scattered. Only recorded: no command
    reads it (the heatmaps are the pendulum's, `check_truth_noise` finds a lattice from the
    states themselves)."""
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
