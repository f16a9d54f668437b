"""The query engine of one snapshot: `Estimator.query`'s answer, with less work per call.

The forward pass is the estimator's own (`Estimator.forward_checked`: folded
first layer, the served margin), so the service answers bit for bit what
`load_estimator()` answers; tests check it. What this adds is cheaper
reductions for the two response shapes. Input checks are skipped here
because `service.validation` has done them.

Fail closed: every query first asks the spec's domain (`SystemSpec.domain`);
a batch with a state out of domain is answered by the estimator's own
`answer_checked` (all blocked, `out_of_domain`, the reason), so the service
and `load_estimator().query` give the same out-of-domain answers.
"""

from __future__ import annotations

from functools import reduce
from typing import Any

import numpy as np

from trainer.estimator import Estimator, MaskResult, allowed, fallback_action


class OutOfDomain(Exception):
    """Raised instead of answering when out-of-domain queries are refused (a setting)."""

    def __init__(self, rows: list[int], reasons: list[str]) -> None:
        super().__init__(reasons[0])
        self.rows = rows
        self.reasons = reasons


class QueryEngine:
    """Immutable view of one estimator for the request path."""

    def __init__(self, estimator: Estimator) -> None:
        self.estimator = estimator
        self.values = estimator.forward_checked
        """(served safety values, Q at the states): each (n, n_actions) float32;
        `locations` one index or one per state."""
        self.threshold = estimator.threshold
        self.margin = estimator.margin
        self.outside = estimator.spec.domain.outside
        """(n,) bool where out of domain, or None when every state is inside."""

    def _out_of_domain(self, states: np.ndarray, locations: int | np.ndarray,
                       threshold: float, outside: np.ndarray, refuse: bool) -> MaskResult:
        """The estimator's own answer for a batch with states out of domain."""
        res = self.estimator.answer_checked(states, states.astype(np.float32), locations,
                                            np.float32(threshold))
        if refuse:
            rows = [int(i) for i in np.flatnonzero(outside)]
            raise OutOfDomain(rows, [str(res.reasons[i]) for i in rows])  # type: ignore[index]
        return res

    def one(self, state: np.ndarray, location: int, threshold: float, refuse: bool = False
            ) -> dict[str, Any]:
        """The MaskResult fields for a single state (shape (1, S) or (S,))."""
        state = state.reshape(1, -1)
        outside = self.outside(state, location)
        if outside is not None:
            res = self._out_of_domain(state, location, threshold, outside, refuse)
            return {
                "mask": res.mask[0].tolist(), "safety": res.safety[0],
                "all_blocked": True, "fallback": int(res.fallback[0]),
                "state_value": res.state_value[0], "threshold": threshold,
                "out_of_domain": True, "reason": res.reasons[0],  # type: ignore[index]
            }
        served, q_at = self.values(state, location)
        q = served[0]  # (A,) float32
        mask = allowed(q, np.float32(threshold)).view(np.int8).tolist()  # bool -> 0/1
        return {
            "mask": mask,
            "safety": q,
            "all_blocked": not any(mask),  # builtins on a short list: no numpy wrappers
            "fallback": int(fallback_action(q_at[0])),
            # == q.mean() (float32 sum, then divide), without mean's Python-level overhead
            "state_value": np.add.reduce(q) / np.float32(q.shape[0]),
            "threshold": threshold,
            "out_of_domain": False,
            "reason": None,
        }

    def many(self, states: np.ndarray, locations: int | np.ndarray, threshold: float,
             refuse: bool = False) -> dict[str, Any]:
        """The MasksResult fields, column by column.

        Reductions over the action axis run as A - 1 elementwise operations on
        the columns: numpy reduces a short inner axis row by row, 10-20x slower
        at (1024, 2). "Some action allowed" is "the best action is allowed";
        the mean is the float32 sum over A (in order, as `ndarray.mean` sums
        fewer than 8 values) divided by A.
        """
        outside = self.outside(states, locations)
        if outside is not None:
            res = self._out_of_domain(states, locations, threshold, outside, refuse)
            return {
                "count": int(res.safety.shape[0]), "mask": res.mask, "safety": res.safety,
                "all_blocked": res.all_blocked, "fallback": res.fallback,
                "state_value": res.state_value, "threshold": threshold,
                "out_of_domain": res.out_of_domain, "reason": list(res.reasons or ()),
            }
        q, q_at = self.values(states, locations)
        tau = np.float32(threshold)
        columns = list(q.T)
        n = int(q.shape[0])
        return {
            "count": n,
            "mask": allowed(q, tau).view(np.int8),  # bool -> 0/1 without a copy
            "safety": q,
            # fmax skips a NaN value, as the mask (NaN > tau is False) does
            "all_blocked": ~allowed(reduce(np.fmax, columns), tau),
            "fallback": fallback_action(q_at),
            "state_value": reduce(np.add, columns) / np.float32(q.shape[1]),
            "threshold": threshold,
            "out_of_domain": np.zeros(n, dtype=bool),
            "reason": [None] * n,
        }
