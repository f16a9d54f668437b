"""The query engine of one snapshot: `Estimator.query`'s answer, with less work per call.

The forward pass is the estimator's own (`Estimator.forward_checked`: folded
first layer, the served margin), so the service answers bit for bit what
`load_estimator()` answers; tests check it. The answer itself is the
estimator's (`Estimator.answer_checked`, `trainer.estimator.answer`); what
this adds is the two response shapes. Input checks are skipped here because
`service.validation` has done them.

Fail closed: every query first asks the spec's domain (`SystemSpec.domain`);
a batch with a state out of domain is answered by the estimator's own
`answer_checked` (all blocked, `out_of_domain`, the reason), so the service
and `load_estimator().query` give the same out-of-domain answers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from trainer.estimator import Estimator, MaskResult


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
        self.threshold = estimator.threshold
        self.margin = estimator.margin

    def answer(self, states: np.ndarray, locations: int | np.ndarray, threshold: float,
               refuse: bool = False) -> MaskResult:
        """The estimator's own answer (`Estimator.answer_checked`: domain, forward pass,
        `answer`) for states already checked by `service.validation`; with `refuse`, a
        batch with a state out of domain raises OutOfDomain instead."""
        # The forward pass casts to float32 itself; the domain is judged on the states sent.
        res = self.estimator.answer_checked(states, states, locations, np.float32(threshold))
        if refuse and res.out_of_domain is not None:
            rows = [int(i) for i in np.flatnonzero(res.out_of_domain)]
            raise OutOfDomain(rows, [str(res.reasons[i]) for i in rows])  # type: ignore[index]
        return res

    def one(self, state: np.ndarray, location: int, threshold: float, refuse: bool = False
            ) -> dict[str, Any]:
        """The MaskResult fields for a single state (shape (1, S) or (S,))."""
        res = self.answer(state.reshape(1, -1), location, threshold, refuse)
        outside = res.out_of_domain is not None
        return {
            "mask": res.mask[0].tolist(),
            "safety": res.safety[0],
            "all_blocked": bool(res.all_blocked[0]),
            "fallback": int(res.fallback[0]),
            "state_value": res.state_value[0],
            "threshold": threshold,
            "out_of_domain": outside,
            "reason": res.reasons[0] if outside else None,  # type: ignore[index]
        }

    def many(self, states: np.ndarray, locations: int | np.ndarray, threshold: float,
             refuse: bool = False) -> dict[str, Any]:
        """The MasksResult fields, column by column."""
        res = self.answer(states, locations, threshold, refuse)
        n = int(res.safety.shape[0])
        outside = res.out_of_domain is not None
        return {
            "count": n, "mask": res.mask, "safety": res.safety,
            "all_blocked": res.all_blocked, "fallback": res.fallback,
            "state_value": res.state_value, "threshold": threshold,
            "out_of_domain": res.out_of_domain if outside else np.zeros(n, dtype=bool),
            "reason": list(res.reasons) if outside else [None] * n,  # type: ignore[arg-type]
        }
