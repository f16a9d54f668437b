"""Accuracy of an estimator against the exact ground truth, and its heatmap grid.

The region (default |theta| < 0.35, |omega| <= 2, 141 x 161 states, see
`trainer.groundtruth.Region`) is where every figure and accuracy number of
the project is measured. Positive = blocked: an (s, a) pair counts as
predicted blocked when Q(s, Upright, a) <= threshold (eq. 15).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trainer.estimator import Estimator, allowed
from trainer.groundtruth import Accuracy, GroundTruth, blocked_accuracy, compute_ground_truth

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
