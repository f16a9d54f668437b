"""The bounded-Q safety estimator: target (eq. 11-12), update step, mask (eq. 15).

Q(s, l, a) in [-1, 1] (tanh output) learns which actions lead into the real
unsafe set from the monitor's trusted -1 signals:

    Q(s, l, a) <- clip(G(l') + 2 * gamma_s * mean_a' Q(s', l', a'), -1, 1)   (eq. 11)
    gamma_s = 0 if G(l') = -1 else 1                                         (eq. 12)

An action is blocked when its safety value is at or below a threshold tau
(eq. 15 blocks exactly Q = -1, which a tanh never reaches; tau is the
practical reading of "= -1", chosen by the threshold sweep in docs/).

`bounded_q_target` and `estimator_update` are the one implementation that
both the offline loop (trainer/loop.py) and the online learner of the
service call. `Estimator` is the inference side: numpy weights of one
member, cheap to call per request, no autograd.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, TypeVar

import numpy as np
import torch

from trainer.nets import FlatAdam, MemberMLP, numpy_forward
from trainer.system import SystemSpec

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

DEFAULT_MASK_THRESHOLD = -0.5
"""Block action a when Q(s, l, a) <= tau. Chosen by measurement: see docs/RESULTS.md (sweep)."""


class SafetyBatch(NamedTuple):
    """A minibatch of estimator transitions with a leading member axis (K, B, ...).

    States arrive already encoded (`encode_inputs_torch`): the replay encodes
    once at insertion instead of at every one of the many samples.
    """

    inputs: torch.Tensor  # (K, B, input_dim): encoded (s, l)
    actions: torch.Tensor  # (K, B) int64
    g_next: torch.Tensor  # (K, B) float32 in {-1, +1}: G(l')
    next_inputs: torch.Tensor  # (K, B, input_dim): encoded (s', l')


def encode_inputs_torch(
    states: torch.Tensor, locations: torch.Tensor, scales: torch.Tensor, n_locations: int
) -> torch.Tensor:
    """Network input: state / scale, then a one-hot of the location (torch, for training)."""
    one_hot = torch.nn.functional.one_hot(locations, n_locations).to(states.dtype)
    return torch.cat([states / scales, one_hot], dim=-1)


def encode_inputs_numpy(
    states: np.ndarray, location: int, scales: np.ndarray, n_locations: int
) -> np.ndarray:
    """Same encoding as `encode_inputs_torch` for one location (numpy, for queries)."""
    x = np.zeros((states.shape[0], states.shape[1] + n_locations), dtype=np.float32)
    x[:, : states.shape[1]] = states / scales
    x[:, states.shape[1] + location] = 1.0
    return x


def bounded_q_target(g_next: torch.Tensor, q_next: torch.Tensor) -> torch.Tensor:
    """Equations 11-12: clip(G(l') + 2 gamma_s mean_a' Q(s', l', a'), -1, 1).

    g_next: (...,) in {-1, +1}; q_next: (..., n_actions). gamma_s switches the
    bootstrap off when the monitor says unsafe, because only -1 is trusted.
    """
    gamma_s = (g_next > 0).to(q_next.dtype)
    return torch.clamp(g_next + 2.0 * gamma_s * q_next.mean(dim=-1), -1.0, 1.0)


@torch.no_grad()
def _td_error(y: torch.Tensor, net: MemberMLP, batch: SafetyBatch) -> torch.Tensor:
    """Q(s, l, a) - eq. 11 target, (K, B), from the outputs y = net(batch.inputs).

    The target bootstraps from the same network without a gradient, as in the
    paper (Algorithm 1, line 24); there is no separate target network.
    """
    target = bounded_q_target(batch.g_next, net(batch.next_inputs))
    return y.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1) - target


@torch.no_grad()
def estimator_loss(net: MemberMLP, batch: SafetyBatch) -> torch.Tensor:
    """Per-member MSE between Q(s, l, a) and the eq. 11 target; shape (K,)."""
    err = _td_error(net(batch.inputs), net, batch)
    return (err * err).mean(dim=-1)


def estimator_update(
    net: MemberMLP,
    optimizer: FlatAdam,
    batch: SafetyBatch,
    active: torch.Tensor | None = None,
) -> torch.Tensor:
    """One gradient step on the summed per-member losses of eq. 11-12; returns them (K,).

    The gradient is computed by hand (`MemberMLP.backward_into`): d/dQ of the
    MSE is 2 (Q - target) / B at the taken action and 0 elsewhere. `active`
    (K,) bool excludes members without data: their gradient is exactly zero.
    """
    y, cache = net.forward_cached(batch.inputs)
    err = _td_error(y, net, batch)
    with torch.no_grad():
        d_q = err * (2.0 / err.shape[-1])
        if active is not None:
            d_q = d_q * active.to(d_q.dtype).unsqueeze(-1)
        d_out = torch.zeros_like(y).scatter_(-1, batch.actions.unsqueeze(-1), d_q.unsqueeze(-1))
    net.backward_into(cache, d_out)
    optimizer.step()
    return (err * err).mean(dim=-1)


def allowed(safety: ArrayT, threshold: float | ArrayT) -> ArrayT:
    """Equation 15 with a threshold, the one place of the rule: allowed iff Q > tau.

    Works on numpy arrays and torch tensors alike (the trainer masks in torch).
    """
    return safety > threshold


def mask_from_safety(safety: np.ndarray, threshold: float) -> np.ndarray:
    """The 0/1 mask of eq. 15: 1 = allowed, 0 = blocked when Q <= threshold."""
    return allowed(safety, threshold).astype(np.int8)


def fallback_action(safety: np.ndarray) -> np.ndarray:
    """When every action is blocked: the least unsafe one (highest safety value)."""
    return safety.argmax(axis=-1)  # the method: np.argmax adds a Python-level wrapper


@dataclass(frozen=True)
class MaskResult:
    """The answer to a mask query for n states at one location."""

    safety: np.ndarray  # (n, n_actions) float32
    mask: np.ndarray  # (n, n_actions) int8, 1 = allowed
    all_blocked: np.ndarray  # (n,) bool
    fallback: np.ndarray  # (n,) int64: least unsafe action; meaningful where all_blocked
    state_value: np.ndarray  # (n,) mean over actions of Q: the paper's heatmap quantity


class Estimator:
    """Inference with one trained estimator: numpy weights, a spec and a threshold."""

    def __init__(
        self,
        spec: SystemSpec,
        layers: Sequence[tuple[np.ndarray, np.ndarray]],
        activation: str,
        threshold: float = DEFAULT_MASK_THRESHOLD,
    ) -> None:
        self.spec = spec
        self.layers = [(np.ascontiguousarray(w), np.ascontiguousarray(b)) for w, b in layers]
        self.activation = activation
        self.threshold = float(threshold)
        self._scales = spec.scales().astype(np.float32)
        self._n_loc = spec.n_locations
        if self.layers[0][0].shape[0] != spec.input_dim:
            raise ValueError(
                f"network input size {self.layers[0][0].shape[0]} does not match the spec "
                f"({spec.n_state} state dims + {spec.n_locations} locations = {spec.input_dim})"
            )
        if self.layers[-1][0].shape[1] != spec.n_actions:
            raise ValueError(
                f"network output size {self.layers[-1][0].shape[1]} does not match "
                f"{spec.n_actions} actions"
            )

    def _location_index(self, location: str | int) -> int:
        if isinstance(location, str):
            return self.spec.monitor.index(location)
        if not 0 <= int(location) < self._n_loc:
            raise ValueError(f"location index {location} out of range 0..{self._n_loc - 1}")
        return int(location)

    def _states(self, states: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
        arr = np.asarray(states, dtype=np.float32)
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != self.spec.n_state:
            raise ValueError(
                f"states must have shape (n, {self.spec.n_state}) for {self.spec.state_names}, "
                f"got {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError("states contain non-finite values")
        return arr

    def safety_values(self, states: np.ndarray, location: str | int) -> np.ndarray:
        """Q(s, l, a) for every state and action: shape (n, n_actions)."""
        x = encode_inputs_numpy(
            self._states(states), self._location_index(location), self._scales, self._n_loc
        )
        return numpy_forward(self.layers, x, self.activation, out_tanh=True)

    def mask(
        self, states: np.ndarray, location: str | int, threshold: float | None = None
    ) -> np.ndarray:
        """0/1 array (n, n_actions): 1 = allowed (eq. 15 with the threshold)."""
        return self.query(states, location, threshold).mask

    def query(
        self, states: np.ndarray, location: str | int, threshold: float | None = None
    ) -> MaskResult:
        safety = self.safety_values(states, location)
        mask = mask_from_safety(safety, self.threshold if threshold is None else threshold)
        return MaskResult(
            safety=safety,
            mask=mask,
            all_blocked=~mask.any(axis=-1).astype(bool),
            fallback=fallback_action(safety),
            state_value=safety.mean(axis=-1),
        )

    @classmethod
    def from_member(
        cls, net: MemberMLP, k: int, spec: SystemSpec, threshold: float = DEFAULT_MASK_THRESHOLD
    ) -> Estimator:
        return cls(spec, net.member_arrays(k), net.activation, threshold)
