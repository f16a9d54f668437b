"""The bounded-Q safety estimator: target (eq. 11-12), update step, mask (eq. 15).

Q(s, l, a) in [-1, 1] (tanh output) learns which actions lead into the real
unsafe set from the monitor's trusted -1 signals:

    Q(s, l, a) <- clip(G(l') + 2 * gamma_s * mean_a' Q(s', l', a'), -1, 1)   (eq. 11)
    gamma_s = 0 if G(l') = -1 else 1                                         (eq. 12)

An action is blocked when its safety value is at or below a threshold tau
(eq. 15 blocks exactly Q = -1, which a float32 tanh gives only once saturated,
and a learned estimate only approaches; tau is the practical reading of
"= -1", chosen in closed loop by calibration, docs/SHIELD.md).

`bounded_q_target` and `estimator_update` are the one implementation that
both the offline loop (trainer/loop.py) and the online learner of the
service call. `Estimator` is the inference side: numpy weights of one
member, cheap to call per request, no autograd.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property, partial, reduce
from typing import Literal, NamedTuple, TypeVar

import numpy as np
import torch

from trainer.limits import MAX_MARGIN, checked_threshold, empty_batch_problem, is_margin
from trainer.nets import (
    ERROR_LOSSES,
    NP_ACTIVATIONS,
    ROW_BLOCK,
    FlatAdam,
    MemberMLP,
    block_matmul,
    numpy_forward,
    padded_rows,
)
from trainer.system import Domain, SystemSpec
from trainer.transitions import routes_to_unsafe

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

Locations = str | int | np.ndarray | Sequence[str]
"""Where a query's states are: one location (name or index) for all, or one per state
(names or indices, an array or a list); `Estimator.location_index` reads it."""

DEFAULT_MASK_THRESHOLD = -0.5
"""Training threshold: block action a when Q(s, l, a) <= tau while Algorithm 1 explores.
The served threshold is calibrated per checkpoint in closed loop (trainer/calibration.py)."""
MAX_ROWS = 1024
"""At most this many rows per pass (a state with a margin is 1 + 2 * n_state rows): a
large batch goes through the layers in parts, so each part's intermediates stay in
cache and a grid of a million states does not hold all its hidden layers at once.
A state's values do not depend on the parts (`trainer.nets.ROW_BLOCK`)."""
PROBE_ROWS = 1024
"""Random states `Estimator.nonfinite_answer` tries a network on (with the states given)."""
DEFAULT_SNAP = -0.9
"""Successor values at or below this count as -1 in the eq. 11 target (`bounded_q_target`):
close enough to -1 to stop the erosion, far enough from the midpoint not to inflate the
unsafe set (with the logistic loss, a snap at -0.5 collapsed to "all blocked" under wide
random exploration). Measured in docs/SHIELD.md."""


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


def bounded_q_target(
    g_next: torch.Tensor, q_next: torch.Tensor, snap: float | None = None
) -> torch.Tensor:
    """Equations 11-12: clip(G(l') + 2 gamma_s mean_a' Q(s', l', a'), -1, 1).

    g_next: (...,) in {-1, +1}; q_next: (..., n_actions). gamma_s switches the
    bootstrap off when the monitor says unsafe, because only -1 is trusted.

    `snap` (None = the paper's target as written): successor values at or below
    it count as exactly -1, the same reading of "Q = -1" that eq. 15 makes with
    its threshold. Why: d target / d mean = 2, so an error e above -1 at s'
    becomes 2e one step back, 4e two steps back, and a tanh never reaches -1;
    the chain of Theorem 1 erodes within a few steps into "safe". Snapping
    leaves the fixed point unchanged (Q* is -1 or +1 for two actions) and stops
    the doubling wherever the estimate is on the right side of `snap`.
    """
    if snap is not None:
        q_next = torch.where(q_next <= snap, torch.full_like(q_next, -1.0), q_next)
    gamma_s = (g_next > 0).to(q_next.dtype)
    return torch.clamp(g_next + 2.0 * gamma_s * q_next.mean(dim=-1), -1.0, 1.0)


@dataclass(frozen=True)
class UpdateRule:
    """How a minibatch becomes a gradient step; the defaults are the paper's as written."""

    snap: float | None = None
    """Successor values <= snap count as -1 in the eq. 11 target (`bounded_q_target`)."""
    unsafe_weight: float = 1.0
    """Loss weight of transitions with G(l') = -1 relative to the others."""
    loss: Literal["mse", "logistic"] = "mse"
    """"mse": (Q - target)^2 as Algorithm 1 writes it. "logistic": the cross-entropy of
    (Q + 1) / 2 against (target + 1) / 2, the classification loss of a tanh output; the
    same minimiser (Q = target), but its gradient at the tanh's input is 2 (Q - target),
    without MSE's factor 1 - Q^2, which vanishes where Q saturates at +-1 and leaves a
    wrongly saturated region stuck (docs/SHIELD.md)."""


def _logistic(q: torch.Tensor, err: torch.Tensor) -> torch.Tensor:
    """2 KL((target + 1) / 2 || (Q + 1) / 2), target = Q - err: the cross-entropy less
    its minimum, 0 at Q = target."""
    eps = 1e-7
    p = ((q + 1.0) / 2.0).clamp(eps, 1.0 - eps)
    t = ((q - err + 1.0) / 2.0).clamp(0.0, 1.0)
    return 2.0 * (torch.xlogy(t, t) - torch.xlogy(t, p) + torch.xlogy(1.0 - t, 1.0 - t)
                  - torch.xlogy(1.0 - t, 1.0 - p))


@dataclass(frozen=True)
class EstimatorLoss:
    """An estimator loss (`UpdateRule.loss`): its value per transition and its derivative."""

    value: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    """(Q at the taken action, err = Q - target) -> the loss of each transition."""
    derivative: Callable[[torch.Tensor], torch.Tensor]
    """err -> d value / d Q, or d value / d (the output tanh's input) where
    `pre_activation`."""
    pre_activation: bool


ESTIMATOR_LOSSES: dict[str, EstimatorLoss] = {
    "mse": EstimatorLoss(lambda q, err: ERROR_LOSSES["mse"].value(err),
                         ERROR_LOSSES["mse"].derivative, pre_activation=False),
    # d KL / dQ = 2 err / (1 - Q^2) and dQ / dz = 1 - Q^2: at the tanh's input, 2 err.
    "logistic": EstimatorLoss(_logistic, lambda err: 2.0 * err, pre_activation=True),
}
"""The one table of the estimator's losses (`UpdateRule.loss`) and their derivatives;
`tests/test_nets.py` holds a training run with each to autograd and `torch.optim.Adam`."""


PAPER_RULE = UpdateRule()
"""Eq. 11-12 exactly as the paper writes them."""
DEFAULT_RULE = UpdateRule(snap=DEFAULT_SNAP, loss="logistic")
"""What the trainer and the service's online learner use by default (`rule_for`)."""


def snap_applies(n_actions: int) -> bool:
    """Whether the snap of eq. 11's target is exact for a system of `n_actions` (`rule_for`)."""
    return n_actions == 2


def rule_for(rule: UpdateRule, n_actions: int) -> UpdateRule:
    """`rule` as it applies to a system with `n_actions` actions.

    The snap is exact only for two actions: then Q* of eq. 11 is -1 or +1. With three
    or more, eq. 11's own fixed point takes values between (one safe action of three
    gives 1 + 2 (-1/3) = 1/3 one step back, and less further back), so reading -0.5 as
    -1 would block viable states; such systems get the paper's target (docs/SHIELD.md).
    """
    if snap_applies(n_actions) or rule.snap is None:
        return rule
    return UpdateRule(snap=None, unsafe_weight=rule.unsafe_weight, loss=rule.loss)


@torch.no_grad()
def _td_error(
    y: torch.Tensor, net: MemberMLP, batch: SafetyBatch, rule: UpdateRule = PAPER_RULE
) -> torch.Tensor:
    """Q(s, l, a) - eq. 11 target, (K, B), from the outputs y = net(batch.inputs).

    The target bootstraps from the same network without a gradient, as in the
    paper (Algorithm 1, line 24); there is no separate target network.
    """
    target = bounded_q_target(batch.g_next, net(batch.next_inputs), rule.snap)
    return y.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1) - target


def _loss_weights(batch: SafetyBatch, rule: UpdateRule) -> torch.Tensor | None:
    """(K, B) per-transition weights, normalised to mean 1 per member; None = uniform."""
    if rule.unsafe_weight == 1.0:
        return None
    w = torch.where(routes_to_unsafe(batch.g_next), rule.unsafe_weight, 1.0).to(
        batch.g_next.dtype)
    return w / w.mean(dim=-1, keepdim=True)


@torch.no_grad()
def estimator_loss(
    net: MemberMLP, batch: SafetyBatch, rule: UpdateRule = PAPER_RULE
) -> torch.Tensor:
    """Per-member (weighted) loss (`UpdateRule.loss`) between Q(s, l, a) and the eq. 11
    target; shape (K,)."""
    y = net(batch.inputs)
    err = _td_error(y, net, batch, rule)
    return _loss_values(y.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1), err,
                        _loss_weights(batch, rule), rule)


def _loss_values(q: torch.Tensor, err: torch.Tensor, w: torch.Tensor | None,
                 rule: UpdateRule) -> torch.Tensor:
    """Per-member mean loss (K,) from Q at the taken action and err = Q - target."""
    per = ESTIMATOR_LOSSES[rule.loss].value(q, err)
    return (per if w is None else w * per).mean(dim=-1)


def estimator_update(
    net: MemberMLP,
    optimizer: FlatAdam,
    batch: SafetyBatch,
    active: torch.Tensor | None = None,
    rule: UpdateRule = PAPER_RULE,
    report: bool = True,
) -> torch.Tensor | None:
    """One gradient step on the summed per-member losses of eq. 11-12; returns them (K,)
    before the step (None with `report` False: the gradient does not need the loss's
    value, and the logistic loss's value costs a dozen tensor operations).

    The gradient is computed by hand (`MemberMLP.backward_into`): the loss's
    derivative (`ESTIMATOR_LOSSES`) times w / B at the taken action and 0 elsewhere.
    `active` (K,) bool excludes members without data: their gradient is exactly zero.
    """
    loss = ESTIMATOR_LOSSES[rule.loss]
    y, cache = net.forward_cached(batch.inputs)
    err = _td_error(y, net, batch, rule)
    w = _loss_weights(batch, rule)
    with torch.no_grad():
        d_q = loss.derivative(err if w is None else w * err) / err.shape[-1]
        if active is not None:
            d_q = d_q * active.to(d_q.dtype).unsqueeze(-1)
        d_out = torch.zeros_like(y).scatter_(-1, batch.actions.unsqueeze(-1), d_q.unsqueeze(-1))
    net.backward_into(cache, d_out, pre_activation=loss.pre_activation)
    optimizer.step()
    if not report:
        return None
    q = y.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
    return _loss_values(q, err, w, rule)


def tightens(threshold: float, served: float) -> bool:
    """Whether eq. 15 at `threshold` allows nothing it does not allow at `served`: `allowed`
    is monotone in tau, so a mask at a higher tau is a subset, and what vouches for the
    served mask vouches for it; a lower tau allows actions nothing judged. Compared in
    float32, the precision the safety values (and so the threshold) are compared in."""
    return bool(np.float32(threshold) >= np.float32(served))


def answer_vouched(vouches: bool, served: float, threshold: float, safety: np.ndarray,
                   all_blocked: np.ndarray | bool) -> bool:
    """The one rule of an answer's `vouched`: whether something vouches for the mask of an
    answer at `threshold` from an estimator served at `served` whose mask something
    vouches for or not (`vouches`: `trainer.checkpoint.Checkpoint.vouches`, or the service
    learner's `_vouched` for an online version). `safety` and `all_blocked` are the
    answer's, of one state or of n.

    The vouching holds for the served threshold, not for a query's lower one (`tightens`),
    and for a higher one only where that leaves as much decided: at a state where the
    served threshold allows some action and the higher one none, the answer hands out the
    fallback (the highest Q at the state), which the served mask may block. The service's
    answers (`service.queries`) and `Estimator.query` both come here."""
    if not vouches:
        return False
    if threshold == served:  # the served one, as every query that names none has
        return True
    if not tightens(threshold, served):
        return False
    if np.float32(threshold) == np.float32(served):
        return True
    emptied = np.asarray(all_blocked) & allowed(safety, served).any(axis=-1)
    return not bool(emptied.any())


def allowed(safety: ArrayT, threshold: float | ArrayT) -> ArrayT:
    """Equation 15 with a threshold, the one place of the rule: allowed iff Q > tau.

    Works on numpy arrays and torch tensors alike (the trainer masks in torch). On numpy
    the comparison is made in the values' precision (tau rounded to float32 for float32
    values), whatever type tau has: numpy would otherwise compare a Python float in
    float32 but a float64 scalar or array in float64, and a value between float32(tau)
    and tau would be allowed for one caller and blocked for another. NaN is never > tau:
    blocked.
    """
    if isinstance(safety, np.ndarray):
        threshold = np.asarray(threshold, dtype=safety.dtype)
    return safety > threshold


def fallback_action(q: np.ndarray, among: np.ndarray | None = None) -> np.ndarray:
    """The one fallback rule: when every action is blocked, the least unsafe one (`among`
    (n, n_actions) bool: only those actions, one at least per row; None: any).

    The action with the highest Q(s, l, a) at the state itself, not the
    controller's favourite: the paper allows either, and the estimator's is the
    only one every consumer (trainer, service, closed-loop evaluation) can compute
    for any controller. Q at the state, not the served value: the margin's minimum
    over neighbouring states decides what is blocked, but where everything is
    blocked it compares the actions at other states, often two values near -1
    whose order means nothing; Q at the state ranks them (docs/SHIELD.md). A NaN value
    (a diverged network) is never the least unsafe: argmax alone would pick it first.
    Under a floor, `among` is what the floor's answer permits (`answer`'s `floor`).
    """
    nan = np.isnan(q)
    if among is not None:
        # Only the actions `among`: a NaN among them ranks below every number (Q is in
        # [-1, 1]) and above every action outside them.
        q = np.where(among, np.where(nan, np.float32(-3e38), q), -np.inf)
    elif nan.any():
        q = np.where(nan, -np.inf, q)
    return q.argmax(axis=-1)  # the method: np.argmax adds a Python-level wrapper


class Served(NamedTuple):
    """What an answer is made of before its threshold, at n states (`Estimator.served_checked`,
    `answer`'s arguments): the served safety values and Q at the states, each the minimum
    over the floor chain, the states out of domain (None: none), and the floor's own
    (None without a floor)."""

    safety: np.ndarray
    q: np.ndarray
    outside: np.ndarray | None
    floor: Served | None = None

    def take(self, rows: np.ndarray) -> Served:
        """The same at `rows` only, down the chain."""
        return Served(self.safety[rows], self.q[rows],
                      None if self.outside is None else self.outside[rows],
                      None if self.floor is None else self.floor.take(rows))

    def outside_everywhere(self, outside: np.ndarray | None) -> Served:
        """The same values with `outside` on every level of the chain (one domain serves)."""
        return Served(self.safety, self.q, outside,
                      None if self.floor is None else self.floor.outside_everywhere(outside))

    def answer(self, threshold: float | np.ndarray,
               reasons: Callable[[], Sequence[str | None]] | None = None) -> MaskResult:
        """`answer` of these values at `threshold`."""
        return answer(self.safety, threshold, self.outside, reasons, self.q, self.floor)


@dataclass(frozen=True)
class MaskResult:
    """The answer to a mask query for n states: eq. 15 and what follows from it."""

    safety: np.ndarray  # (n, n_actions) float32
    mask: np.ndarray  # (n, n_actions) int8, 1 = allowed
    all_blocked: np.ndarray  # (n,) bool
    fallback: np.ndarray  # (n,) int64: least unsafe action; meaningful where all_blocked
    state_value: np.ndarray  # (n,) mean over actions of Q: the paper's heatmap quantity
    out_of_domain: np.ndarray | None = None
    """(n,) bool: the state is outside the domain the estimator vouches for (None: none is)."""
    explain: Callable[[], Sequence[str | None]] | None = field(
        default=None, repr=False, compare=False)
    """Builds `reasons` when they are first read (None: no state is out of domain). A
    reason is a string per state, and a grid judged for its mask alone (evaluation,
    calibration) would otherwise spell one for each of its states outside."""
    vouched: bool | None = None
    """Whether something vouches for this answer's mask at its threshold (`answer_vouched`),
    where its source knows: a service's `vouched` (`service.shield.ServiceMaskSource`), or
    `Estimator.query` of an estimator loaded from a checkpoint (`Estimator.vouches`); None
    where it does not (an estimator built otherwise: training, calibration's candidates)."""

    @cached_property
    def reasons(self) -> tuple[str | None, ...] | None:
        """Per state, why it is out of domain (None where it is inside); None: none is."""
        return None if self.explain is None else tuple(self.explain())

    def __getstate__(self) -> dict[str, object]:
        # Pickled (multiprocessing, joblib) with its reasons spelled: `explain` holds the
        # domain, whose monitor's compiled guards do not pickle.
        return {**self.__dict__, "reasons": self.reasons, "explain": None}

    @property
    def permitted(self) -> np.ndarray:
        """(n, n_actions) bool: what a controller that obeys the mask may take.

        The allowed actions, or only the fallback where every action is blocked.
        """
        out = self.mask.astype(bool)
        rows = np.flatnonzero(self.all_blocked)
        out[rows, self.fallback[rows]] = True
        return out


def answer(safety: np.ndarray, threshold: float | np.ndarray,
           out_of_domain: np.ndarray | None = None,
           reasons: Callable[[], Sequence[str | None]] | None = None,
           q: np.ndarray | None = None, floor: Served | None = None) -> MaskResult:
    """The one answer rule: safety values (n, n_actions) and tau -> the full `MaskResult`.

    A NaN safety value is never > tau, so it reads as blocked (fail closed).
    `threshold` may be one value or one per row, shape (n, 1). `q`: Q at the
    states themselves, for the fallback, where the served values are a margin's
    minimum (None: the safety values are Q itself).

    `out_of_domain` (n,) bool marks states the estimator does not vouch for
    (`Estimator.domain`): there the network's values mean nothing, so they
    are answered as unsafe: safety -1 for every action and state value -1, and
    every action blocked whatever the threshold (-1, which allows every other
    action, included); a client that applies its own threshold to
    `safety` is refused too. The fallback stays the network's least unsafe action
    at the state (no better guess exists; a controller must not rely on it).
    `reasons` says why, per state: a function that spells them when
    `MaskResult.reasons` is first read (`MaskResult.explain`).

    `floor`: the values of the network these never exceed (`Estimator`'s floor), whose
    own answer at the same threshold bounds this one: where every action is blocked, the
    fallback is chosen among the actions the floor's answer permits there (the floor is
    asked at those rows alone), so what a controller may take at a state of the served
    domain is always a subset of what the floor lets it take there. The floor is judged on
    that domain: beyond it every action is blocked and the fallback is a guess, as above.
    (The served values' minimum alone bounds the mask, not the fallback: a network that
    blocks every action at a state could otherwise hand out one its floor blocks there.)
    """
    if isinstance(threshold, np.ndarray) and threshold.ndim and threshold.shape != (
            safety.shape[0], 1):
        raise ValueError(f"a threshold per row has shape ({safety.shape[0]}, 1), got "
                         f"{threshold.shape}")
    ranks = safety if q is None else q
    fallback = fallback_action(ranks)
    if out_of_domain is not None and out_of_domain.any():
        safety = safety.copy()
        safety[out_of_domain] = -1.0
    else:
        out_of_domain, reasons = None, None
    ok = allowed(safety, threshold)
    if out_of_domain is not None:
        ok[out_of_domain] = False
    # "Some action allowed" is "the best action is allowed" (fmax skips a NaN value, as the
    # mask does: NaN > tau is False), as A - 1 elementwise operations on the columns, for
    # the reason `state_value` gives.
    columns = list(safety.T)
    row_tau = threshold[:, 0] if isinstance(threshold, np.ndarray) and threshold.ndim == 2 \
        else threshold
    blocked = ~allowed(reduce(np.fmax, columns), row_tau)
    if out_of_domain is not None:
        blocked |= out_of_domain
    if floor is not None and blocked.any():  # the fallback matters only where all is blocked
        rows = np.flatnonzero(blocked)
        tau = threshold[rows] if isinstance(threshold, np.ndarray) and threshold.ndim else \
            threshold
        fallback[rows] = fallback_action(ranks[rows], floor.take(rows).answer(tau).permitted)
    return MaskResult(
        safety=safety,
        mask=ok.view(np.int8),  # bool -> 0/1 without a copy (ok is ours)
        all_blocked=blocked,
        fallback=fallback,
        state_value=_mean_of_columns(columns),
        out_of_domain=out_of_domain,
        explain=reasons,
    )


def state_value(values: np.ndarray) -> np.ndarray:
    """The state value: the mean over actions (the last axis) of `values` (..., n_actions),
    the paper's heatmap quantity (Figures 2b, 5 and 6): of the served safety values in every
    answer (`answer`), of a network's Q on a grid (`trainer.evaluation.Evaluation`, the
    experiment's heatmaps) and of the exact Q* (`trainer.groundtruth.GroundTruth`).

    The sum over the actions in order, as A - 1 elementwise additions of the columns,
    divided by A: numpy reduces a short inner axis row by row, many times slower for large
    n (docs/DESIGN_NOTES.md), and `ndarray.mean` sums fewer than 8 values in the same order,
    so the two agree bit for bit there."""
    # `.T`: the columns of any shape's last axis, each with its other axes reversed, which
    # the result's `.T` puts back (a no-op for one state axis).
    return _mean_of_columns(list(values.T)).T


def _mean_of_columns(columns: list[np.ndarray]) -> np.ndarray:
    """`state_value` of the action columns themselves (`answer` has them already)."""
    return reduce(np.add, columns) / columns[0].dtype.type(len(columns))


def neighbourhood(n_state: int, margin: float | np.ndarray) -> np.ndarray:
    """The margin's neighbourhood in scaled state units: (1 + 2 n_state, n_state) offsets.

    Row 0 is the state itself, then +margin and -margin along each dimension.
    With a margin per member (array (K,)), the result is (K, 1 + 2 n_state, n_state).
    The served safety value is the minimum of Q over these points (`Estimator`).
    """
    unit = np.concatenate([np.zeros((1, n_state)), np.eye(n_state), -np.eye(n_state)])
    m = np.asarray(margin, dtype=np.float64)
    return (m[..., None, None] * unit).astype(np.float32)


class Estimator:
    """Inference with one trained estimator: numpy weights, a spec, a threshold and a margin.

    The one forward pass of the answer path (`forward_checked`): `load_estimator()`,
    the service and the closed-loop evaluation all come to it. The network's input
    is (state / scale, one-hot(location)), so the first layer splits into a
    product with the scaled state plus a per-location bias row:
    ``x @ W1 + b1 = (s / scale) @ W1[:S] + (W1[S + l] + b1)``; the biases are
    folded once here, so there is no encoding step per call.

    `margin` (the served margin, >= 0, in scaled state units): the safety value
    served for s is the minimum of Q over s and its 2 * n_state neighbours
    s +- margin * scale_i along each dimension. A learned boundary is never
    exactly where the true one is; the margin blocks an action wherever it would
    be blocked a small step away (pessimism near the boundary). 0 = Q itself.

    `floor` (an Estimator of the same system, usually the calibrated checkpoint
    that online learning started from): the served values, and Q at the state,
    are never above the floor's, so this network can block more than the floor
    but never allow what the floor blocks (the service's tighten-only online
    publishing).

    `domain`: the states it vouches for (default the system's, `SystemSpec.domain`);
    a checkpoint from `train` narrows it to the range of the states the network learned
    from (`Domain.within`), and the estimators made from this one keep it.

    `vouches`: whether something vouches for the served mask in closed loop, where that is
    known (`Checkpoint.estimator` passes `Checkpoint.vouches`): then `query` says in each
    answer's `vouched` what the service says for the same question (`answer_vouched`).
    None (the default, and every estimator made from this one: another margin, threshold,
    or weights is not what the calibration judged): `query` leaves `vouched` None.
    """

    def __init__(
        self,
        spec: SystemSpec,
        layers: Sequence[tuple[np.ndarray, np.ndarray]],
        activation: str,
        threshold: float = DEFAULT_MASK_THRESHOLD,
        margin: float = 0.0,
        floor: Estimator | None = None,
        domain: Domain | None = None,
        vouches: bool | None = None,
    ) -> None:
        if floor is not None and (floor.spec.input_dim, floor.spec.n_actions) != (
                spec.input_dim, spec.n_actions):
            raise ValueError("the floor estimator must be of the same system")
        self.floor = floor
        self.spec = spec
        if domain is not None and domain.names != spec.state_names:
            raise ValueError(f"the domain is of states {domain.names}, the system's are "
                             f"{spec.state_names}")
        self.domain = spec.domain if domain is None else domain
        self.vouches = vouches
        self.layers = [(np.ascontiguousarray(w), np.ascontiguousarray(b)) for w, b in layers]
        self.activation = activation
        self.threshold = checked_threshold(threshold, "threshold")
        if not is_margin(margin):
            raise ValueError(f"margin must be a number in [0, {MAX_MARGIN:g}], got {margin}")
        self.margin = float(margin)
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
        n_state = spec.n_state
        w1, b1 = self.layers[0]
        # Divided, not multiplied by a reciprocal: float32 state / scale, as training
        # encodes it (`encode_inputs_torch`), so the network sees the inputs it learned.
        self._scale = spec.scales().astype(np.float32)
        self._w_state = np.ascontiguousarray(w1[:n_state], dtype=np.float32)
        self._loc_bias = np.ascontiguousarray(w1[n_state:] + b1, dtype=np.float32)  # (L, H)
        # A step along the scaled state moves the first layer linearly: fold it in once.
        # (1 + 2S, 1, H): broadcast against (n, H), the rows of every state at once.
        self._offsets = (neighbourhood(n_state, self.margin) @ self._w_state)[:, None, :]
        rows_per_state = self._offsets.shape[0] if self.margin > 0.0 else 1
        # States per BLAS call: at most MAX_ROWS rows, counting the margin's neighbours.
        self._cap = max(ROW_BLOCK, MAX_ROWS // rows_per_state // ROW_BLOCK * ROW_BLOCK)
        self._act = NP_ACTIVATIONS[activation]

    def location_index(self, location: Locations, n: int | None = None) -> int | np.ndarray:
        """A location name or index, or one per state (names or indices, as an array or a
        list), checked against the monitor; with `n`, one per state means n of them."""
        if isinstance(location, str):
            return self.spec.monitor.index(location)
        if isinstance(location, (list, tuple)):
            location = np.asarray(location, dtype=object if any(
                isinstance(v, str) for v in location) else None)
        if isinstance(location, np.ndarray):
            if location.ndim != 1 or (n is not None and location.shape[0] != n):
                raise ValueError(f"one location per state: expected {n if n is not None else 'n'}"
                                 f" of them, got shape {location.shape}")
            if location.dtype.kind == "U" or (location.dtype.kind == "O" and all(
                    isinstance(v, str) for v in location)):
                return self.spec.monitor.indices(location)
            if location.dtype.kind not in "iu":  # 0.99 would be truncated to location 0
                raise ValueError(f"locations must be names or integer indices, got "
                                 f"{location.dtype}")
            if location.size and (location.min() < 0 or location.max() >= self._n_loc):
                raise ValueError(f"location indices out of range 0..{self._n_loc - 1}")
            return location.astype(np.int64, copy=False)
        if isinstance(location, bool) or not isinstance(location, (int, np.integer)):
            raise ValueError(f"a location is a name or an integer index, got {location!r}")
        if not 0 <= int(location) < self._n_loc:
            raise ValueError(f"location index {location} out of range 0..{self._n_loc - 1}")
        return int(location)

    def check_states(self, states: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
        """States as a finite float32 (n, n_state) array, or ValueError naming the problem."""
        arr = np.asarray(states, dtype=np.float32)
        # Before a single state is read as a batch of one: `[]` is no states, not one of none.
        problem = empty_batch_problem(arr.shape[0]) if arr.ndim else None
        if problem:
            raise ValueError(problem)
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

    def forward_checked(self, states: np.ndarray, locations: int | np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """(served safety values, Q at the states) for states and location indices
        already checked.

        Both float32 (n, n_actions); `locations` is one index or one per state. With
        margin 0 they are the same array. This is the fast path of the service and the
        only forward pass of the answer. With a floor, each is the minimum with the
        floor's (NaN stays NaN: blocked).
        """
        chain = self._chain(states, locations)
        return chain.safety, chain.q

    def _chain(self, states: np.ndarray, locations: int | np.ndarray) -> Served:
        """`forward_checked`'s values with the floor's own beside them (no domain)."""
        served, q = self._own(states, locations)
        if self.floor is None:
            return Served(served, q, None)
        f = self.floor._chain(states, locations)
        return Served(np.minimum(served, f.safety), np.minimum(q, f.q), None, f)

    def _own(self, states: np.ndarray, locations: int | np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        n = states.shape[0]
        cap = self._cap
        if n > cap:
            per_row = isinstance(locations, np.ndarray) and locations.shape == (n,)
            parts = [self._own(states[i:i + cap], locations[i:i + cap] if per_row else locations)
                     for i in range(0, n, cap)]
            served = np.concatenate([p[0] for p in parts])
            return (served, served) if self.margin == 0.0 else (
                served, np.concatenate([p[1] for p in parts]))
        # Batch-invariant (`ROW_BLOCK`): whole blocks of rows through every layer, the
        # zero rows that pad the last one dropped at the end.
        x = padded_rows(states.astype(np.float32, copy=False))  # states may come as float64
        h = block_matmul(x / self._scale, self._w_state)
        h[:n] += self._loc_bias[locations]  # one row, (1, H) or (n, H): the padding needs none
        if self.margin > 0.0:
            m = h.shape[0]
            # Rows: the state itself, then its 2 * n_state neighbours, as one batch.
            h = np.add(h, self._offsets).reshape(-1, h.shape[1])
            values = self._rest(h).reshape(-1, m, self.spec.n_actions)[:, :n]
            return values.min(axis=0), values[0]
        q = self._rest(h)[:n]
        return q, q

    def _rest(self, h: np.ndarray) -> np.ndarray:
        if len(self.layers) == 1:
            return np.tanh(h, out=h)
        return numpy_forward(self.layers[1:], self._act(h, out=h), self.activation,
                             out_tanh=True)

    @property
    def kernel_layout(self) -> tuple[object, ...]:
        """What decides the BLAS calls of the forward pass, so `batch_invariant` too:
        the layers' shapes, the activation, whether a margin multiplies the rows, and
        the floor's layout. Estimators of one layout differ only in their weights."""
        return (self.activation, self.margin > 0.0, tuple(w.shape for w, _ in self.layers),
                None if self.floor is None else self.floor.kernel_layout)

    def probe(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """n random states, float32, uniform within the domain this estimator serves
        (`Domain.bounds`: finite, the trained range where there is one), each at a random
        location: what the checks of a network's answers try it on."""
        rng = np.random.default_rng(seed)
        low, high = self.domain.bounds
        states = rng.uniform(low, high, (n, self.spec.n_state))
        return states.astype(np.float32), rng.integers(0, self._n_loc, n)

    def nonfinite_answer(self, states: np.ndarray | None = None,
                         locations: np.ndarray | None = None, seed: int = 0) -> str | None:
        """Where the network (with its floors and margin) answers a value that is not
        finite, as a sentence; None where it answers finite values everywhere it was
        tried: at `probe` states and at `states` (float, (n, n_state)) at `locations`.

        Finite weights can still overflow float32 on the way through (weights near
        3e38): such a network serves NaN, which blocks, but its eq. 11 loss is NaN on
        every transition, so it can learn from none of them. Only the domain served is
        tried: a state beyond it is answered at its stand-in (`Domain.stand_in`).
        """
        tried, at = self.probe(PROBE_ROWS, seed)
        if states is not None and locations is not None and len(states):
            tried = np.concatenate([tried, np.asarray(states, dtype=np.float32)])
            at = np.concatenate([at, np.asarray(locations, dtype=np.int64)])
        served, q = self.forward_checked(tried, at)
        bad = ~(np.isfinite(served).all(axis=1) & np.isfinite(q).all(axis=1))
        if not bad.any():
            return None
        i = int(np.flatnonzero(bad)[0])
        return (f"the network's output is not finite at {int(bad.sum())} of {len(bad)} states "
                f"it was tried on (e.g. {self.spec.state_names} = {tried[i].tolist()} at "
                f"{self.spec.monitor.locations[int(at[i])]!r}): float32 overflows on the "
                "way through its layers (or a floor's)")

    def batch_invariant(self, seed: int = 0) -> bool:
        """Whether a state's values here do not depend on the batch it is in (`ROW_BLOCK`).

        Random states at random locations, each answered alone, must get bit for bit
        the values they get together: in a batch of over MAX_ROWS (so in two parts), at
        every 7th place (7 is prime to the block sizes BLAS kernels use, 4, 6, 8, 12, 16,
        ..., so every place within such a block is probed), at the start and in the
        partial last block, and again among a few. What this machine's BLAS does
        decides it.
        """
        n = MAX_ROWS + ROW_BLOCK + 3
        states, locations = self.probe(n, seed)
        together = self.forward_checked(states, locations)
        rows = sorted({*range(ROW_BLOCK + 4), *range(n - ROW_BLOCK - 4, n), *range(0, n, 7)})
        for i in rows:
            alone = self.forward_checked(states[i:i + 1], locations[i:i + 1])
            if any(a.view(np.uint32)[0].tolist() != t.view(np.uint32)[i].tolist()
                   for a, t in zip(alone, together, strict=True)):
                return False
        few = self.forward_checked(states[rows], locations[rows])
        return all(np.array_equal(f.view(np.uint32), t[rows].view(np.uint32))
                   for f, t in zip(few, together, strict=True))

    def safety_values(self, states: np.ndarray, location: Locations) -> np.ndarray:
        """Served safety values for every state and action: shape (n, n_actions).

        Q(s, l, a) itself with margin 0; otherwise its minimum over the margin's
        neighbourhood (see the class docstring).
        """
        return self.values(states, location)[0]

    def q_values(self, states: np.ndarray, location: Locations) -> np.ndarray:
        """The network's own Q(s, l, a), without the margin (what training fits)."""
        return self.values(states, location)[1]

    def values(self, states: np.ndarray, location: Locations
               ) -> tuple[np.ndarray, np.ndarray]:
        """(served safety values, Q at the states), each (n, n_actions), in one pass."""
        checked = self.check_states(states)
        return self.forward_checked(checked, self.location_index(location, len(checked)))

    def served_values(self, states: np.ndarray, location: Locations) -> Served:
        """What `query` answers before its threshold (`Served`), for `answer` at any
        threshold in one pass (calibration judges many). `values`, with the domain."""
        raw = np.asarray(states, dtype=np.float64)
        checked = self.check_states(raw)
        return self.served_checked(raw, checked, self.location_index(location, len(checked)))

    def floors(self) -> list[tuple[list[tuple[np.ndarray, np.ndarray]], str, float]]:
        """The floor chain as (layers, activation, margin), outermost first (what a
        checkpoint stores to serve exactly these values again)."""
        out = []
        floor = self.floor
        while floor is not None:
            out.append((floor.layers, floor.activation, floor.margin))
            floor = floor.floor
        return out

    def tightened(self, layers: Sequence[tuple[np.ndarray, np.ndarray]]) -> Estimator:
        """New weights served under this estimator: the same threshold and margin, and
        never above this one's values (it becomes the floor)."""
        return Estimator(self.spec, layers, self.activation, self.threshold, self.margin, self,
                         self.domain)

    def alone(self) -> Estimator:
        """The same network at the same threshold and margin, without its floors (what
        `calibrate --without-floors` judges)."""
        return Estimator(self.spec, self.layers, self.activation, self.threshold, self.margin,
                         domain=self.domain)

    def with_margin(self, margin: float, threshold: float | None = None) -> Estimator:
        """The same network served with another margin (and threshold)."""
        return Estimator(self.spec, self.layers, self.activation,
                         self.threshold if threshold is None else threshold, margin, self.floor,
                         self.domain)

    def mask(
        self, states: np.ndarray, location: Locations, threshold: float | None = None
    ) -> np.ndarray:
        """0/1 array (n, n_actions): 1 = allowed (eq. 15 with the threshold)."""
        return self.query(states, location, threshold).mask

    def query(
        self, states: np.ndarray, location: Locations,
        threshold: float | None = None,
    ) -> MaskResult:
        """Eq. 15 at `threshold` (default: the estimator's served threshold), fail closed.

        A threshold is a number in `trainer.limits.THRESHOLD_RANGE`, as the service takes
        it (ValueError otherwise: one below -1 would allow every action in the domain).

        States outside the estimator's domain (`domain`) are answered
        "all blocked, out of domain" with the reason (`answer`).

        `vouched` is the service's for the same question (`answer_vouched`) where this
        estimator knows whether its mask is vouched for (`vouches`: one a checkpoint
        loaded), else None.
        """
        tau = self.threshold if threshold is None else checked_threshold(threshold, "threshold")
        raw = np.asarray(states, dtype=np.float64)
        checked = self.check_states(raw)  # first: it tells `[]` from one state
        if raw.ndim == 1:
            raw = raw[None, :]
        loc = self.location_index(location, len(checked))
        res = self.answer_checked(raw, checked, loc, tau)
        if self.vouches is not None:
            # Set on the result this call just made, which nothing else holds yet: a copy
            # (`dataclasses.replace`) would cost more than the rule at the served threshold.
            object.__setattr__(res, "vouched", answer_vouched(
                self.vouches, self.threshold, tau, res.safety, res.all_blocked))
        return res

    def answer_checked(self, raw: np.ndarray, states: np.ndarray, locations: int | np.ndarray,
                       threshold: float | np.ndarray) -> MaskResult:
        """The answer for checked states and location indices, domain included.

        `raw` are the states as sent (float64: the domain is judged on them),
        `states` the same as `check_states` returns them (the network's input).
        The one place where the domain meets the answer: `query`, the service's
        engine and calibration (`served_checked`) all come here.
        """
        served = self.served_checked(raw, states, locations)
        outside = served.outside
        # Spelled when read (`MaskResult.explain`), from copies: the caller may reuse its arrays.
        reasons = None if outside is None else partial(
            self.domain.reasons, raw.copy(), np.copy(locations), outside.copy())
        return served.answer(threshold, reasons)

    def served_checked(self, raw: np.ndarray, states: np.ndarray, locations: int | np.ndarray
                       ) -> Served:
        """The forward pass of `answer_checked` (`Served`: the domain judged on `raw`, and
        every level of the floor chain answers its states so), for `answer` at any
        threshold (calibration judges many on one pass)."""
        outside = self.domain.outside(raw, locations)
        if outside is not None:
            states = self.domain.stand_in(states, outside)
        return self._chain(states, locations).outside_everywhere(outside)

    @classmethod
    def from_member(
        cls, net: MemberMLP, k: int, spec: SystemSpec, threshold: float = DEFAULT_MASK_THRESHOLD
    ) -> Estimator:
        return cls(spec, net.member_arrays(k), net.activation, threshold)
