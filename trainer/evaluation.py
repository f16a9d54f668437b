"""Accuracy of an estimator against the exact ground truth, and its heatmap grid.

The region (default |theta| < 0.35, |omega| <= 2, 141 x 161 states, see
`trainer.groundtruth.Region`) is where every figure and accuracy number of
the project is measured. Positive = blocked: an (s, a) pair counts as
predicted blocked when Q(s, Upright, a) <= threshold (eq. 15).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from trainer.closed_loop import (
    CONTROLLERS,
    Calibration,
    CalibrationRule,
    ClosedLoopReport,
    ExactTruth,
    calibrate,
    closed_loop,
    greedy_controller,
)
from trainer.envs.pendulum import PendulumParams, PendulumRollouts
from trainer.estimator import Estimator, allowed
from trainer.groundtruth import Accuracy, GroundTruth, blocked_accuracy, compute_ground_truth
from trainer.system import SystemSpec

SAFE_LOCATION = "Upright"


@dataclass(frozen=True)
class Evaluation:
    accuracy: Accuracy
    safety: np.ndarray
    """(n_theta, n_omega, n_actions) Q(s, Upright, a) on the ground-truth grid."""
    threshold: float

    @property
    def state_value(self) -> np.ndarray:
        """(n_theta, n_omega) mean_a Q: the paper's heatmap quantity (Figures 5-6)."""
        return self.safety.mean(axis=-1)


def evaluate(
    estimator: Estimator, gt: GroundTruth | None = None, threshold: float | None = None
) -> Evaluation:
    """Blocked-set precision, recall and IoU of `estimator` on the ground-truth grid."""
    gt = gt or compute_ground_truth()
    tau = estimator.threshold if threshold is None else threshold
    safety = estimator.safety_values(gt.region.states(), SAFE_LOCATION)
    safety = safety.reshape(*gt.blocked.shape)
    return Evaluation(blocked_accuracy(~allowed(safety, tau), gt.blocked), safety, tau)


def exact_truth(gt: GroundTruth) -> ExactTruth:
    """The pendulum's ground-truth grid in the closed loop's flat form."""
    n_act = gt.blocked.shape[-1]
    return ExactTruth(states=gt.region.states(), viable=gt.viable.reshape(-1),
                      blocked=gt.blocked.reshape(-1, n_act), location=SAFE_LOCATION,
                      grid_shape=gt.viable.shape)


def closed_loop_setup(
    spec: SystemSpec, params: PendulumParams | None = None
) -> tuple[PendulumRollouts, ExactTruth, GroundTruth]:
    """Simulator and exact truth for a checkpoint's system (the inverse pendulum).

    The rollouts start from the paper's start box whatever box a run trained with: a
    wide training box holds hidden unsafe starts, which no mask can save. (The region
    start set covers the rest of the viable states.) Raises ValueError naming the
    system when it has neither here.
    """
    if spec.name != "inverse_pendulum":
        raise ValueError(f"no simulator or exact truth is known for system {spec.name!r}")
    defaults = PendulumParams()
    params = replace(params or defaults, start_range=defaults.start_range,
                     start_omega_range=defaults.start_omega_range)
    gt = compute_ground_truth(params)
    return PendulumRollouts(params), exact_truth(gt), gt


def shield_report(
    est: Estimator, threshold: float | None = None, episodes: int = 1000,
    controller_q: Callable[[np.ndarray], np.ndarray] | None = None, seed: int = 0,
    params: PendulumParams | None = None,
) -> ClosedLoopReport:
    """Closed-loop figures of `est` at `threshold`: leaks, over-blocking, shielded falls of
    the random, edge-seeking and (if given) trained controller."""
    system, truth, _ = closed_loop_setup(est.spec, params)
    ctrl = dict(CONTROLLERS)
    if controller_q is not None:
        ctrl["trained"] = greedy_controller(controller_q)
    return closed_loop(est, system, truth, threshold, episodes, ctrl, seed)


def calibrate_estimator(
    est: Estimator, rule: CalibrationRule | None = None, params: PendulumParams | None = None
) -> Calibration:
    """The closed-loop calibration (`trainer.closed_loop.calibrate`) on the system's truth."""
    system, truth, _ = closed_loop_setup(est.spec, params)
    return calibrate(est, system, truth, rule)


def checkpoint_metrics(
    est: Estimator, report: ClosedLoopReport, training_threshold: float,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The metrics a checkpoint carries: accuracy at both thresholds and the closed loop."""
    gt = compute_ground_truth()
    region = "|theta| < 0.35, |omega| <= 2"
    out: dict[str, Any] = dict(extra or {})
    raw = est.with_margin(0.0)
    out["groundtruth"] = {"region": region, "threshold": training_threshold, "margin": 0.0,
                          **evaluate(raw, gt, training_threshold).accuracy.as_dict()}
    out["groundtruth_served"] = {"region": region, "threshold": report.threshold,
                                 "margin": est.margin,
                                 **evaluate(est, gt, report.threshold).accuracy.as_dict()}
    out["closed_loop"] = report.as_dict()
    return out
