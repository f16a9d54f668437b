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

The served threshold is calibrated on these measures by `trainer.calibration`
(docs/SHIELD.md describes the rule). The simulators the rollouts run on are
`trainer.rollout_system`'s, the truth the leak rate is measured against
`trainer.exact_truth`'s.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from enum import IntEnum
from typing import Any

import numpy as np

from trainer.estimator import Estimator, MaskResult, Served, answer
from trainer.exact_truth import ExactTruth
from trainer.monitor import Monitor, monitor_inputs
from trainer.rollout_system import (
    RolloutSystem,
    noise_rng,
    starts_anywhere,
    system_ended,
    system_observed,
    system_step,
    takes_rng,
)
from trainer.stats import fixed

Controller = Callable[[np.ndarray, MaskResult, np.random.Generator], np.ndarray]
"""(states (n, d), the mask's answer for them, rng) -> actions (n,), permitted ones only."""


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
        if not len(self.rows):
            # Nothing to judge (`boundary_safety` counts no viable state as no leak), and
            # the estimator refuses an empty batch as the service does.
            none = np.zeros((0, est.spec.n_actions), dtype=np.float32)
            return Served(none, none, None)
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
    noise = noise_rng(rng) if takes_rng(system) else rng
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


class Draws(IntEnum):
    """The random streams of a closed loop's seed (`rollout_rng`)."""

    STARTS = 1
    """The start states: the start distribution's, then the region's viable states."""
    CONTROLS = 2
    """A controller's draws on one start set (and its simulator's noise, `noise_rng`)."""
    UNSHIELDED = 3
    """The draws of `unshielded_rollouts`."""


ROLLOUT_STREAMS = 0x636C6F6F  # "cloo": any nonzero tag; it only has to be the rollouts' own
"""The tag beside a seed that makes a closed loop's streams its own."""


def rollout_rng(seed: int, draws: Draws, *index: int) -> np.random.Generator:
    """The generator of one stream of the closed loop of `seed` (`index`: which start set,
    which controller).

    Never a bare seed's (`default_rng(seed)`, the stream a training member's env draws its
    start states from) nor another stream's: numpy pads a seed's entropy with zeros
    (`default_rng([s, 0, 0])` is `default_rng(s)`), so the tag and the stream come second
    and third, and indices count from 1. Otherwise the report of an experiment member (its
    seed 3s + 1) would run on the very episodes member 3s + 1 trained on, and a
    controller would draw its actions from the numbers its start states were made of.
    """
    return np.random.default_rng([int(seed), ROLLOUT_STREAMS, int(draws),
                                  *(int(i) + 1 for i in index)])


def first_starts(system: RolloutSystem, episodes: int, seed: int) -> np.ndarray:
    """The start distribution's states a closed loop of `seed` draws first (the same for
    every threshold, so that thresholds are compared on equal terms)."""
    return system.sample_starts(episodes, rollout_rng(seed, Draws.STARTS))


def start_sets(system: RolloutSystem, truth: ExactTruth | None, episodes: int, seed: int,
               monitor: Monitor) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """The start sets of the closed loop of `seed`: "start" (`first_starts`) and, where
    `truth` exists and the simulator can be put into given states, "region" (its viable
    states, `region_starts`); each with the monitor's location at every start (None: the
    initial one)."""
    rng = rollout_rng(seed, Draws.STARTS)
    sets: dict[str, tuple[np.ndarray, np.ndarray | None]] = {
        "start": (system.sample_starts(episodes, rng), None)}
    if truth is not None and starts_anywhere(system):
        sets["region"] = region_starts(truth, episodes, rng, monitor)
    return sets


def controls_rng(seed: int, start_set: int, controller: int) -> np.random.Generator:
    """The draws of controller number `controller` on start set number `start_set` of the
    closed loop of `seed` (in `start_sets`' and the controllers' order)."""
    return rollout_rng(seed, Draws.CONTROLS, start_set, controller)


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

    return shielded_rollouts(est, system, random_controller, first_starts(system, episodes, seed),
                             0.0, rollout_rng(seed, Draws.UNSHIELDED), query=nothing_blocked)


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
        sets = start_sets(system, truth, episodes, seed, est.spec.monitor)
        for j, (set_name, (starts, where)) in enumerate(sets.items()):
            rollouts[set_name] = {}
            for i, (name, c) in enumerate(ctrl.items()):
                if set_name == "start" and i > 0:
                    # The same starts again, drawn afresh: a simulator that keeps one env
                    # per episode (`GymRollouts`) was moved by the last controller's run,
                    # and its episodes ended there.
                    starts = first_starts(system, episodes, seed)
                stats = shielded_rollouts(est, system, c, starts, tau, controls_rng(seed, j, i),
                                          stop_on_fall, start_locations=where)
                rollouts[set_name][name] = stats
                if stop_on_fall and stats.falls:
                    return ClosedLoopReport(threshold=tau, margin=est.margin,
                                            boundary=boundary, rollouts=rollouts)
    return ClosedLoopReport(threshold=tau, margin=est.margin, boundary=boundary,
                            rollouts=rollouts)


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
            return fixed(v, 4) if not math.isnan(v) else "nan"
        return "-" if v is None else str(v)
    widths = {k: max(len(k), *(len(cell(r.get(k))) for r in rows)) for k in keys}
    lines = ["  ".join(k.rjust(widths[k]) for k in keys)]
    lines += ["  ".join(cell(r.get(k)).rjust(widths[k]) for k in keys) for r in rows]
    return "\n".join(lines)
