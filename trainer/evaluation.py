"""Accuracy of an estimator against the exact ground truth, and its heatmap grid.

The region (default |theta| < 0.35, |omega| <= 2, 141 x 161 states, see
`trainer.groundtruth.Region`) is where the figures and the experiment's accuracy
are measured; the closed loop's verdicts (leaks, over-blocking, calibration, the
accuracy `evaluate` prints) on `closed_loop_region`, finer and wide enough to hold
every viable state. Positive = blocked: an (s, a) pair counts as
predicted blocked where the served answer blocks it (eq. 15 at the threshold,
Q(s, Upright, a) <= threshold; every action of a state out of the domain).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from trainer.calibration import Calibration, CalibrationRule, calibrate
from trainer.checkpoint import Provenance
from trainer.closed_loop import CONTROLLERS, ClosedLoopReport, closed_loop, greedy_controller
from trainer.envs.pendulum import PendulumParams, PendulumRollouts
from trainer.estimator import Estimator, state_value
from trainer.exact_truth import ExactTruth
from trainer.groundtruth import (
    DEFAULT_LIMIT,
    Accuracy,
    GroundTruth,
    Region,
    blocked_accuracy,
    compute_ground_truth,
)
from trainer.registry import System, is_the_pendulum, system_of
from trainer.rollout_system import RolloutSystem
from trainer.system import SystemSpec

log = logging.getLogger(__name__)

SAFE_LOCATION = "Upright"
CLOSED_LOOP_REFINEMENT = 4
"""The pendulum's closed-loop verdicts (leaks, over-blocking, the region start set, the
calibration that rests on them) are judged on `closed_loop_region`, at this many times the
figures' resolution per dimension (the figures' 141 x 161 grid among its points): a mask
can leak in a patch smaller than the coarser grid's cells (docs/SHIELD.md)."""


@dataclass(frozen=True)
class Evaluation:
    accuracy: Accuracy
    safety: np.ndarray
    """(n_theta, n_omega, n_actions) Q(s, Upright, a) on the ground-truth grid."""
    threshold: float

    @property
    def state_value(self) -> np.ndarray:
        """(n_theta, n_omega) mean_a Q: the paper's heatmap quantity (Figures 5-6)."""
        return state_value(self.safety)


def evaluate(
    estimator: Estimator, gt: GroundTruth | None = None, threshold: float | None = None
) -> Evaluation:
    """Blocked-set precision, recall and IoU of `estimator`'s answer on the ground-truth
    grid (`truth_accuracy`: its domain included), and its safety values there."""
    gt = gt or compute_ground_truth()
    tau = estimator.threshold if threshold is None else threshold
    safety = estimator.safety_values(gt.region.states(), SAFE_LOCATION)
    return Evaluation(truth_accuracy(estimator, exact_truth(gt), tau),
                      safety.reshape(*gt.blocked.shape), tau)


def closed_loop_region(params: PendulumParams | None = None) -> Region:
    """Where the pendulum's closed-loop verdicts are judged: the figures' region widened in
    omega, at its grid step, to one row past every viable state, at
    `CLOSED_LOOP_REFINEMENT` times its resolution.

    Why wider: the viable set of the default physics reaches |omega| of about 2.09, past
    the figures' +-2, and those states are in the domain a checkpoint serves (its trained
    range); a leak check that never looks at them vouches for nothing there. The viable
    rows are found on the figures' coarse step over every speed a viable state can have,
    then confirmed on the fine grid: its outermost rows must hold no viable state, or it
    widens by another coarse step. Raises ValueError where the truth calls a state viable
    past that speed (it cannot be: no grid would then hold the viable set)."""
    params = params or PendulumParams()
    figures = Region()
    step = (figures.omega_max - figures.omega_min) / (figures.n_omega - 1)
    # A viable state's successor is in the strip too, so |omega| * dt < 2 * limit: the
    # physics bound every viable speed, not `max_speed`, which bounds the observation space
    # only (the dynamics do not clip omega, and a checkpoint's domain is the default
    # |omega| <= 8 whatever physics it trained with).
    top = int(np.ceil(2 * DEFAULT_LIMIT / (params.dt * step))) + 1

    def spanning(k: int) -> Region:  # +-k coarse steps, symmetric about 0
        return replace(figures, omega_min=-k * step, omega_max=k * step, n_omega=2 * k + 1)

    scan = spanning(top)
    viable_rows = np.flatnonzero(compute_ground_truth(params, scan).viable.any(axis=0))
    reach = int(np.abs(viable_rows - top).max()) if viable_rows.size else 0
    k = max(reach + 1, (figures.n_omega - 1) // 2)
    while True:
        region = spanning(k).refined(CLOSED_LOOP_REFINEMENT)
        viable = compute_ground_truth(params, region).viable
        if not (viable[:, 0].any() or viable[:, -1].any()):
            return region
        if k >= top:
            raise ValueError(f"the pendulum's truth calls a state of |omega| >= "
                             f"{k * step:g} viable, past the speed any viable state can "
                             f"have (dt {params.dt:g}): no closed-loop grid holds its "
                             "viable set")
        k += 1


def pendulum_ground_truth(params: PendulumParams | None = None) -> GroundTruth:
    """The pendulum's exact truth on the closed-loop grid (`closed_loop_region`)."""
    return compute_ground_truth(params, closed_loop_region(params))


def exact_truth(gt: GroundTruth) -> ExactTruth:
    """The pendulum's ground-truth grid in the closed loop's flat form."""
    n_act = gt.blocked.shape[-1]
    return ExactTruth(states=gt.region.states(), viable=gt.viable.reshape(-1),
                      blocked=gt.blocked.reshape(-1, n_act), location=SAFE_LOCATION,
                      grid_shape=gt.viable.shape)


def trained_physics(spec: SystemSpec, provenance: Provenance) -> PendulumParams | None:
    """The pendulum physics a checkpoint's run trained on (`Provenance.config`), so that
    calibration and evaluation judge the plant the network learned, not the default one;
    None for another system or a provenance that does not say (the defaults then).

    Raises ValueError for stored physics this trainer cannot simulate (a field it does
    not know, a value of the wrong kind): judging another plant would vouch for nothing.
    """
    stored = (provenance.config or {}).get("pendulum") if is_the_pendulum(spec) \
        else None
    if stored is None:
        return None
    unknown = (sorted(set(stored) - {f.name for f in fields(PendulumParams)})
               if isinstance(stored, dict) else "not an object")
    if unknown:
        raise ValueError(f"the checkpoint's provenance config.pendulum is no pendulum physics "
                         f"this trainer knows ({unknown})")
    try:
        return PendulumParams(**stored)
    except (TypeError, ValueError) as e:
        raise ValueError(f"the checkpoint's provenance config.pendulum: {e}") from None


def closed_loop_setup(
    spec: SystemSpec, params: PendulumParams | None = None, loaded: System | None = None,
) -> tuple[RolloutSystem | None, ExactTruth | None, GroundTruth | None]:
    """Simulator, exact truth and (pendulum only) ground-truth grid of a checkpoint's system.

    The pendulum's rollouts start from the paper's start box whatever box a run
    trained with: a wide training box holds hidden unsafe starts, which no mask can
    save (the region start set covers the rest of the viable states). Other systems
    come from `trainer.registry.system_of`: the hooks of `loaded` (a system file the
    user gave), else of the bundled system of that name, else the checkpoint's env.
    Raises ValueError naming the system when it has neither a simulator nor a truth
    here, or when `loaded` is another system. Pendulum physics for which the exact truth
    is not proven (`trainer.groundtruth.proof_problem`) get none, and a warning: their
    masks are judged by rollouts alone, as a system without a truth hook.
    """
    if is_the_pendulum(spec):
        defaults = PendulumParams()
        params = replace(params or defaults, start_range=defaults.start_range,
                         start_omega_range=defaults.start_omega_range)
        try:
            gt = pendulum_ground_truth(params)
        except ValueError as e:
            log.warning("%s: judged by closed-loop rollouts alone", e)
            return PendulumRollouts(params), None, None
        return PendulumRollouts(params), exact_truth(gt), gt
    system = system_of(spec, loaded)
    rollouts, truth = system.rollouts(), system.truth()
    if rollouts is None and truth is None:
        raise ValueError(f"system {spec.name!r} has neither an env nor an exact truth here: "
                         "nothing can vouch for its mask in closed loop")
    return rollouts, truth, None


def truth_accuracy(est: Estimator, truth: ExactTruth, threshold: float) -> Accuracy:
    """Blocked-set accuracy of `est`'s answer at `threshold` (domain included: a state
    out of its domain is answered all blocked) against an exact truth."""
    res = est.query(truth.states, truth.locations(est.spec.monitor), threshold)
    return blocked_accuracy(~res.mask.astype(bool), truth.blocked)


def shield_report(
    est: Estimator, threshold: float | None = None, episodes: int = 1000,
    controller_q: Callable[[np.ndarray], np.ndarray] | None = None, seed: int = 0,
    params: PendulumParams | None = None, loaded: System | None = None,
) -> ClosedLoopReport:
    """Closed-loop figures of `est` at `threshold`: leaks, over-blocking, shielded falls of
    the random, edge-seeking and (if given) trained controller (`loaded`: see
    `closed_loop_setup`)."""
    system, truth, _ = closed_loop_setup(est.spec, params, loaded)
    ctrl = dict(CONTROLLERS)
    if controller_q is not None:
        ctrl["trained"] = greedy_controller(controller_q)
    return closed_loop(est, system, truth, threshold, episodes, ctrl, seed)


def calibrate_estimator(
    est: Estimator, rule: CalibrationRule | None = None, params: PendulumParams | None = None,
    loaded: System | None = None,
) -> Calibration:
    """The closed-loop calibration (`trainer.calibration.calibrate`) on the system's truth
    (`loaded`: see `closed_loop_setup`)."""
    system, truth, _ = closed_loop_setup(est.spec, params, loaded)
    return calibrate(est, system, truth, rule)


def checkpoint_metrics(
    est: Estimator, report: ClosedLoopReport, training_threshold: float,
    extra: dict[str, Any] | None = None, loaded: System | None = None,
    params: PendulumParams | None = None,
) -> dict[str, Any]:
    """The metrics a checkpoint carries: accuracy at both thresholds (where the system has
    an exact truth) and the closed loop (`params`, `loaded`: see `closed_loop_setup`)."""
    out: dict[str, Any] = dict(extra or {})
    _, truth, gt = closed_loop_setup(est.spec, params, loaded)
    raw = est.with_margin(0.0)
    if truth is not None:
        region = gt.region.text() if gt is not None else "the exact truth's states"
        out["groundtruth"] = {"region": region, "threshold": training_threshold, "margin": 0.0,
                              **truth_accuracy(raw, truth, training_threshold).as_dict()}
        out["groundtruth_served"] = {"region": region, "threshold": report.threshold,
                                     "margin": est.margin,
                                     **truth_accuracy(est, truth, report.threshold).as_dict()}
    out["closed_loop"] = report.as_dict()
    return out
