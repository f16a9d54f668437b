"""The query engine of one snapshot: `Estimator.query`'s answer, with less work per call.

The forward pass is the estimator's own (`Estimator.forward_checked`: folded
first layer, the served margin), so the service answers bit for bit what
`load_estimator()` answers; tests check it. The answer itself is the
estimator's (`Estimator.answer_checked`, `trainer.estimator.answer`); what
this adds is the two response shapes. Input checks are skipped here because
`service.validation` has done them.

Fail closed: every query first asks the served domain (`Estimator.domain`: the
system's, narrowed to the trained range where the checkpoint records one);
a batch with a state out of domain is answered by the estimator's own
`answer_checked` (all blocked, `out_of_domain`, the reason), so the service
and `load_estimator().query` give the same out-of-domain answers.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

import numpy as np

from trainer.estimator import Estimator, MaskResult

log = logging.getLogger(__name__)


@functools.cache
def _say_not_invariant() -> None:  # once per process, not at every publication
    log.warning("this machine's BLAS answers a state differently in different batches: "
                "single-state mask queries get a forward pass each (slower, not less safe)")


class OutOfDomain(Exception):
    """Raised instead of answering when out-of-domain queries are refused (a setting)."""

    def __init__(self, rows: list[int], reasons: list[str]) -> None:
        super().__init__(reasons[0])
        self.rows = rows
        self.reasons = reasons


class QueryEngine:
    """Immutable view of one estimator for the request path."""

    def __init__(self, estimator: Estimator, batch_invariant: bool | None = None) -> None:
        self.estimator = estimator
        self.threshold = estimator.threshold
        self.margin = estimator.margin
        self.batch_invariant = (estimator.batch_invariant() if batch_invariant is None
                                else batch_invariant)
        """Whether queries may share a forward pass (`service.coalesce`)."""
        if not self.batch_invariant:
            _say_not_invariant()

    def answer(self, states: np.ndarray, locations: int | np.ndarray,
               threshold: float | np.ndarray, refuse: bool = False) -> MaskResult:
        """The estimator's own answer (`Estimator.answer_checked`: domain, forward pass,
        `answer`) for states already checked by `service.validation`, at one threshold or
        one per state, shape (n, 1); with `refuse`, a batch with a state out of domain
        raises OutOfDomain instead."""
        # The forward pass casts to float32 itself; the domain is judged on the states sent.
        res = self.estimator.answer_checked(states, states, locations, np.float32(threshold))
        if refuse and res.out_of_domain is not None:
            rows = [int(i) for i in np.flatnonzero(res.out_of_domain)]
            raise OutOfDomain(rows, [str(res.reasons[i]) for i in rows])  # type: ignore[index]
        return res

    def rows(self, states: np.ndarray, locations: int | np.ndarray, thresholds: list[float]
             ) -> list[dict[str, Any]]:
        """The MaskResult fields of n single-state queries answered in one pass.

        `states` (n, S) float64; `locations` one index for all or (n,) int64, and
        `thresholds` each query's own. The forward pass is batch-invariant
        (`trainer.nets.ROW_BLOCK`), so each answer is the one its state gets
        alone; out-of-domain states are answered all blocked with the reason.
        """
        first = thresholds[0]
        # One threshold for all is the common case, and a scalar is the cheaper rule.
        tau = first if all(t == first for t in thresholds) else np.array(thresholds)[:, None]
        res = self.answer(states, locations, tau)
        n = len(thresholds)
        outside = res.out_of_domain.tolist() if res.out_of_domain is not None else [False] * n
        reasons = res.reasons or (None,) * n
        return [{"mask": mask, "safety": safety, "all_blocked": blocked, "fallback": fallback,
                 "state_value": value, "threshold": t, "out_of_domain": out, "reason": why}
                for mask, safety, blocked, fallback, value, t, out, why in zip(
                    res.mask.tolist(), res.safety, res.all_blocked.tolist(),
                    res.fallback.tolist(), res.state_value, thresholds, outside, reasons,
                    strict=True)]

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
