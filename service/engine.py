"""The query engine of one snapshot: `Estimator.query`'s answer, with less work per call.

The network's input is (state / scale, one-hot(location)), so the first
layer splits into a product with the scaled state plus a per-location bias
row: `x @ W1 = (s / scale) @ W1[:S] + W1[S + l]`. Folding the one-hot into
precomputed biases removes the encoding step; the remaining layers run
through the trainer's own `numpy_forward`, and mask, fallback and state
value use the trainer's rules (eq. 15 with the threshold, argmax, mean).
Input checks are skipped here because `service.validation` has done them.
At batch 1 this halves the cost of `Estimator.query`, which is most of
what a mask query costs beyond HTTP; tests check that both agree.
"""

from __future__ import annotations

from functools import reduce
from typing import Any

import numpy as np

from trainer.estimator import Estimator, allowed, fallback_action
from trainer.nets import NP_ACTIVATIONS, numpy_forward


class QueryEngine:
    """Immutable, precomputed view of one estimator for the request path."""

    def __init__(self, estimator: Estimator) -> None:
        spec = estimator.spec
        n_state = spec.n_state
        w1, b1 = estimator.layers[0]
        self.inv_scale = (1.0 / spec.scales()).astype(np.float32)
        self.w_state = np.ascontiguousarray(w1[:n_state], dtype=np.float32)
        self.loc_bias = np.ascontiguousarray(w1[n_state:] + b1, dtype=np.float32)  # (L, H)
        self.rest = estimator.layers[1:]
        self.activation = estimator.activation
        self._act = NP_ACTIVATIONS[estimator.activation]
        self.threshold = estimator.threshold

    def safety(self, states: np.ndarray, locations: int | np.ndarray) -> np.ndarray:
        """Q(s, l, a): (n, n_actions) float32; `locations` one index or one per state."""
        x = states.astype(np.float32)
        x *= self.inv_scale
        h = x @ self.w_state
        h += self.loc_bias[locations]
        if not self.rest:
            return np.tanh(h, out=h)
        return numpy_forward(self.rest, self._act(h, out=h), self.activation, out_tanh=True)

    def one(self, state: np.ndarray, location: int, threshold: float) -> dict[str, Any]:
        """The MaskResult fields for a single state (shape (1, S) or (S,))."""
        q = self.safety(state.reshape(-1), location).reshape(-1)  # (A,) float32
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
