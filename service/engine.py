"""The query engine of one snapshot: `Estimator.query`'s answer, with less work per call.

The forward pass is the estimator's own (`Estimator.forward_checked`: folded
first layer, the served margin), so the service answers bit for bit what
`load_estimator()` answers; tests check it. What this adds is cheaper
reductions for the two response shapes. Input checks are skipped here
because `service.validation` has done them.
"""

from __future__ import annotations

from functools import reduce
from typing import Any

import numpy as np

from trainer.estimator import Estimator, allowed, fallback_action


class QueryEngine:
    """Immutable view of one estimator for the request path."""

    def __init__(self, estimator: Estimator) -> None:
        self.estimator = estimator
        self.safety = estimator.forward_checked
        """Q(s, l, a): (n, n_actions) float32; `locations` one index or one per state."""
        self.threshold = estimator.threshold
        self.margin = estimator.margin

    def one(self, state: np.ndarray, location: int, threshold: float) -> dict[str, Any]:
        """The MaskResult fields for a single state (shape (1, S) or (S,))."""
        q = self.safety(state.reshape(1, -1), location)[0]  # (A,) float32
        mask = allowed(q, np.float32(threshold)).view(np.int8).tolist()  # bool -> 0/1
        return {
            "mask": mask,
            "safety": q,
            "all_blocked": not any(mask),  # builtins on a short list: no numpy wrappers
            "fallback": int(q.argmax()),
            # == q.mean() (float32 sum, then divide), without mean's Python-level overhead
            "state_value": np.add.reduce(q) / np.float32(q.shape[0]),
            "threshold": threshold,
        }

    def many(self, states: np.ndarray, locations: int | np.ndarray, threshold: float
             ) -> dict[str, Any]:
        """The MasksResult fields, column by column.

        Reductions over the action axis run as A - 1 elementwise operations on
        the columns: numpy reduces a short inner axis row by row, 10-20x slower
        at (1024, 2). "Some action allowed" is "the best action is allowed";
        the mean is the float32 sum over A (in order, as `ndarray.mean` sums
        fewer than 8 values) divided by A.
        """
        q = self.safety(states, locations)
        tau = np.float32(threshold)
        columns = list(q.T)
        return {
            "count": int(q.shape[0]),
            "mask": allowed(q, tau).view(np.int8),  # bool -> 0/1 without a copy
            "safety": q,
            # fmax skips a NaN value, as the mask (NaN > tau is False) does
            "all_blocked": ~allowed(reduce(np.fmax, columns), tau),
            "fallback": fallback_action(q),
            "state_value": reduce(np.add, columns) / np.float32(q.shape[1]),
            "threshold": threshold,
        }
