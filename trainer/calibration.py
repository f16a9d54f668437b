"""Calibration of the served threshold: the smallest candidate (τ, margin) whose closed
loop holds (`CalibrationRule`; docs/SHIELD.md describes the rule).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from typing import Any

from trainer.closed_loop import (
    CONTROLLERS,
    BoundarySafety,
    ClosedLoopReport,
    RolloutStats,
    ViableStates,
    closed_loop,
    unshielded_rollouts,
)
from trainer.estimator import Estimator
from trainer.exact_truth import ExactTruth
from trainer.limits import (
    BLOCK_EVERY_ACTION,
    MAX_MARGIN,
    THRESHOLD_RANGE,
    is_margin,
    is_threshold,
)
from trainer.rollout_system import RolloutSystem

DEFAULT_CANDIDATES: tuple[float, ...] = (
    -0.5, -0.25, 0.0, 0.25, 0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.925, 0.95, 0.965, 0.98, 0.99,
)
DEFAULT_MARGINS: tuple[float, ...] = (
    0.0, 0.0025, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.065, 0.08, 0.1,
    0.125, 0.15,
)

DRAW_SEEDS = 3
"""Rollout seeds one calibration owns: `seed` (picks), `seed + 1` (`report_seed`) and
`seed + 2` (`holdout_seed`); `CalibrationRule.for_member` spaces members by as many."""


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
    """Seed of start states and controllers' draws (`report_seed` and `holdout_seed` follow
    from it; an experiment's member gets its own, `for_member`)."""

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

    def for_member(self, member_seed: int) -> CalibrationRule:
        """This rule as the experiment applies it to its member of seed `member_seed`
        (`trainer.shield_experiment.closed_loop_final`): the same grid and episodes, with
        `seed` moved to `seed + DRAW_SEEDS * member_seed`, so that its `report_seed` and
        `holdout_seed` (seed + 1, seed + 2) move with it. Members of distinct seeds
        (whole numbers >= 0) then draw their calibration, hold-out and report episodes
        from seeds that are pairwise distinct, across members and across the three roles:
        the members' episodes are independent trials, and zero falls over all of them are
        one exact binomial bound on their mean fall rate (`trainer.stats.zero_event_trials`).
        Member seed 0 keeps this rule's own seeds (0, 1, 2 by default: what train and
        calibrate use for a single checkpoint). The draws depend on the member's seed
        alone, not its variant: the members of seed s of every variant are judged and
        reported on the same draws, as they train from the same starts, so per-seed
        comparisons between variants stay paired (the draws' luck cancels), while a
        variant's own members never share a draw."""
        return replace(self, seed=self.seed + DRAW_SEEDS * int(member_seed))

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
                "holdout_seed": self.holdout_seed, "report_seed": self.report_seed,
                "controllers": sorted(CONTROLLERS),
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
