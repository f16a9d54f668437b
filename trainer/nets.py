"""MLPs with a leading member axis: K independent networks as one batched net.

Training many seeds (and the three variants of the paper) is one computation:
every weight has shape (K, fan_in, fan_out) and a forward pass is a batched
matmul, so the members share one step's dispatch overhead (docs/BENCH_TRAINING.md). The
members never mix: the loss is a sum of per-member losses and Adam is
element-wise, so each member follows the trajectory it would alone (given the
same minibatch draws; a member excluded from a step still shares Adam's step
count).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class Activation:
    """One activation in every form the code needs: torch, numpy, and its derivative.

    The derivative is a function of the activation's *output* h = f(z), because the
    hand-written backward pass (`MemberMLP.backward_into`) keeps only layer outputs.
    An activation whose derivative is not a function of its output cannot be added
    here without caching pre-activations; `tests/test_nets.py` holds every entry's
    derivative to autograd's.
    """

    torch: Callable[[torch.Tensor], torch.Tensor]
    numpy: Callable[..., np.ndarray]
    """numpy form taking `out=`, so inference layers can run in place."""
    derivative: Callable[[torch.Tensor], torch.Tensor]
    """f'(z) written in h = f(z)."""


ACTIVATIONS: dict[str, Activation] = {
    "relu": Activation(torch.relu, lambda x, out=None: np.maximum(x, 0.0, out=out),
                       lambda h: h > 0),
    "tanh": Activation(torch.tanh, np.tanh, lambda h: 1.0 - h * h),
}
"""The one table of activations: hidden layers take any entry; a bounded output is "tanh"."""
NP_ACTIVATIONS: dict[str, Callable[..., np.ndarray]] = {
    name: a.numpy for name, a in ACTIVATIONS.items()
}
"""The numpy forms of `ACTIVATIONS`, by name."""
_TANH = ACTIVATIONS["tanh"]


@dataclass(frozen=True)
class ErrorLoss:
    """A loss of the error e = prediction - target, element-wise, with its derivative."""

    value: Callable[[torch.Tensor], torch.Tensor]
    derivative: Callable[[torch.Tensor], torch.Tensor]
    """d value / d e."""


ERROR_LOSSES: dict[str, ErrorLoss] = {
    "mse": ErrorLoss(lambda e: e * e, lambda e: 2.0 * e),
    # Mnih et al.'s clipped TD error: smooth L1 with beta 1 (torch's smooth_l1_loss).
    "huber": ErrorLoss(lambda e: torch.where(e.abs() < 1.0, 0.5 * e * e, e.abs() - 0.5),
                       lambda e: e.clamp(-1.0, 1.0)),
}
"""The one table of error losses and their derivatives (the controller's TD loss; the
estimator's MSE through `trainer.estimator.ESTIMATOR_LOSSES`); `tests/test_nets.py` holds
each derivative to autograd's."""


def member_forward(
    layers: Sequence[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor, activation: str,
    out_tanh: bool, cache: list[torch.Tensor] | None = None,
) -> torch.Tensor:
    """The torch forward pass of stacked MLPs: layers of (weight (K, in, out), bias
    (K, 1, out)), input (K, B, in) -> (K, B, out). With `cache`, every layer's output is
    appended to it (after the input), as `MemberMLP.backward_into` needs."""
    act = ACTIVATIONS[activation].torch
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        x = torch.baddbmm(b, x, w)
        if i < last:
            x = act(x)
        elif out_tanh:
            x = _TANH.torch(x)
        if cache is not None:
            cache.append(x)
    return x


class MemberMLP(nn.Module):
    """K MLPs in one: input (K, B, in) -> output (K, B, out).

    All weights live in one flat parameter (`flat`); each layer's weight
    (K, in, out) and bias (K, 1, out) are contiguous views of it, so a
    gradient step is one fused Adam update on a single tensor.
    """

    def __init__(
        self,
        n_members: int,
        in_dim: int,
        hidden: Sequence[int],
        out_dim: int,
        activation: str = "relu",
        out_tanh: bool = False,
        seeds: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        self.n_members = n_members
        self.sizes = [in_dim, *list(hidden), out_dim]
        self.activation = activation
        self.out_tanh = out_tanh
        self._slices: list[tuple[slice, tuple[int, ...], slice, tuple[int, ...]]] = []
        offset = 0
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            w_n, b_n = n_members * fan_in * fan_out, n_members * fan_out
            self._slices.append((slice(offset, offset + w_n), (n_members, fan_in, fan_out),
                                 slice(offset + w_n, offset + w_n + b_n), (n_members, 1, fan_out)))
            offset += w_n + b_n
        self.flat = nn.Parameter(torch.empty(offset))
        # Views for the no-grad paths, made once: all updates to `flat` are in place, so
        # they stay valid, and slicing 2 x n_layers views per call was a measurable cost.
        with torch.no_grad():
            self._views = self._make_views(self.flat)
            self._grad = torch.zeros(offset)
            self._grad_views = self._make_views(self._grad)
        self.reset_parameters(seeds)

    def layer_views(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight, bias) views of the parameters per layer."""
        # Autograd needs views made in grad mode; the cached ones carry no gradient.
        return self._make_views(self.flat) if torch.is_grad_enabled() else self._views

    def _make_views(self, src: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [(src[ws].view(wsh), src[bs].view(bsh)) for ws, wsh, bs, bsh in self._slices]

    @torch.no_grad()
    def reset_parameters(self, seeds: Sequence[int] | None = None) -> None:
        """nn.Linear's default init, each member drawn from its own seed (reproducible alone)."""
        seeds = list(seeds) if seeds is not None else list(range(self.n_members))
        if len(seeds) != self.n_members:
            raise ValueError(f"need {self.n_members} seeds, got {len(seeds)}")
        layers = self.layer_views()
        for k, seed in enumerate(seeds):
            gen = torch.Generator().manual_seed(int(seed))
            for w, b in layers:
                bound = 1.0 / math.sqrt(w.shape[1])
                w[k].uniform_(-bound, bound, generator=gen)
                b[k].uniform_(-bound, bound, generator=gen)

    @torch.no_grad()
    def forward_cached(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Forward pass that keeps each layer's input for `backward_into` (no autograd)."""
        cache = [x]
        out = member_forward(self.layer_views(), x, self.activation, self.out_tanh, cache)
        return out, cache

    @torch.no_grad()
    def backward_into(self, cache: list[torch.Tensor], d_out: torch.Tensor,
                      pre_activation: bool = False) -> torch.Tensor:
        """Gradient of sum(d_out * output) w.r.t. `flat`, by hand; stored as `flat.grad`.

        `pre_activation`: `d_out` is already the gradient at the output layer's input to its
        tanh (a loss on the logit scale), so the tanh's derivative is not applied.

        Hand-written backprop through a K-member MLP is a dozen batched ops; the
        autograd engine's bookkeeping costs more than that at these sizes
        (tests/test_nets.py checks it against autograd).
        """
        grad = self._grad  # reused buffer: every element is overwritten below
        layers = self._views
        g_layers = self._grad_views
        out = cache[-1]
        dz = d_out * _TANH.derivative(out) if self.out_tanh and not pre_activation else d_out
        derivative = ACTIVATIONS[self.activation].derivative
        for i in range(len(layers) - 1, -1, -1):
            w, _ = layers[i]
            gw, gb = g_layers[i]
            torch.bmm(cache[i].transpose(1, 2), dz, out=gw)
            torch.sum(dz, dim=1, keepdim=True, out=gb)
            if i > 0:
                h = cache[i]
                dh = torch.bmm(dz, w.transpose(1, 2))
                dz = dh * derivative(h)
        self.flat.grad = grad
        return grad

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return member_forward(self.layer_views(), x, self.activation, self.out_tanh)

    def member_arrays(self, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Member k's (weight (in, out), bias (out,)) pairs as float32 numpy copies."""
        return [
            (w[k].detach().numpy().copy(), b[k, 0].detach().numpy().copy())
            for w, b in self.layer_views()
        ]

    @torch.no_grad()
    def load_member_arrays(self, k: int, layers: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        views = self.layer_views()
        if len(layers) != len(views):
            raise ValueError(f"expected {len(views)} layers, got {len(layers)}")
        for (w_np, b_np), (w, b) in zip(layers, views, strict=True):
            if tuple(w_np.shape) != tuple(w.shape[1:]) or tuple(b_np.shape) != (b.shape[2],):
                raise ValueError(
                    f"layer shape {w_np.shape}/{b_np.shape} does not match "
                    f"{tuple(w.shape[1:])}/{(b.shape[2],)}"
                )
            w[k].copy_(torch.from_numpy(np.asarray(w_np, dtype=np.float32)))
            b[k, 0].copy_(torch.from_numpy(np.asarray(b_np, dtype=np.float32)))


class FlatAdam:
    """Adam (Kingma & Ba) on one flat parameter, with no per-step bookkeeping beyond the math.

    torch.optim.Adam does the same arithmetic but its per-call overhead (hooks,
    profiling records, state groups) exceeds the cost of the update itself for
    networks of a few thousand weights stepped 100k times. Element-wise, so
    members stacked in one tensor are updated exactly as if apart.
    """

    def __init__(
        self, param: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.param = param
        self.lr = lr
        self.b1, self.b2 = betas
        self.eps = eps
        self.m = torch.zeros_like(param)
        self.v = torch.zeros_like(param)
        self.t = 0

    @torch.no_grad()
    def step(self) -> None:
        grad = self.param.grad
        if grad is None:
            return
        self.t += 1
        self.m.lerp_(grad, 1.0 - self.b1)
        self.v.mul_(self.b2).addcmul_(grad, grad, value=1.0 - self.b2)
        bc1 = 1.0 - self.b1**self.t
        bc2 = 1.0 - self.b2**self.t
        denom = (self.v / bc2).sqrt_().add_(self.eps)
        self.param.addcdiv_(self.m, denom, value=-self.lr / bc1)


ROW_BLOCK = 8
"""The numpy forward hands BLAS exactly this many rows per call, whatever the batch.

What a row's result is depends on the kernel that BLAS picks for it, and the kernels
depend on the call's shape and on the row's place in it: OpenBLAS on an AMD Zen 2
computes calls of 12 rows and more with a kernel that rounds each of 12 places in
its own way, and a call's last few rows with yet others, while it computes every row
of an 8-row call alike; on the machines of the project's earlier sessions, any
multiple of 8 rows was computed alike. With one call shape for every row, a state's
values do not depend on how many states share its batch or where it sits in it, so
coalesced queries, a 1024-state query and calibration's grid all see what the state
alone gets. Verified on the machine that runs it (`tests/test_estimator.py`, and
`Estimator.batch_invariant` at the service's start)."""


def padded_rows(x: np.ndarray) -> np.ndarray:
    """`x` with zero rows appended up to a whole number of `ROW_BLOCK` blocks (x itself
    when it has one): the forward pass takes whole blocks, and the padding is dropped."""
    n = x.shape[0]
    if n and n % ROW_BLOCK == 0:
        return x
    out = np.zeros((max(1, -(-n // ROW_BLOCK)) * ROW_BLOCK, *x.shape[1:]), dtype=x.dtype)
    out[:n] = x
    return out


def block_matmul(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``x @ w`` as one BLAS call per `ROW_BLOCK` rows (numpy's stacked matmul), into a
    new array; x has a whole number of blocks (`padded_rows`)."""
    n, k = x.shape
    return np.matmul(x.reshape(n // ROW_BLOCK, ROW_BLOCK, k), w).reshape(n, w.shape[1])


def numpy_forward(
    layers: Sequence[tuple[np.ndarray, np.ndarray]], x: np.ndarray, activation: str, out_tanh: bool
) -> np.ndarray:
    """Forward pass of one member in numpy: the query path needs no autograd or tensors.

    Batch-invariant (`ROW_BLOCK`): each row's output is the one it gets alone."""
    if not layers:
        return _TANH.numpy(x) if out_tanh else x
    n = x.shape[0]
    if n % ROW_BLOCK or n == 0:
        return numpy_forward(layers, padded_rows(x), activation, out_tanh)[:n]
    act = ACTIVATIONS[activation].numpy
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        x = block_matmul(x, w)  # a new array: the caller's input is never written
        x += b
        if i < last:
            act(x, out=x)
    return _TANH.numpy(x, out=x) if out_tanh else x


MAX_HIDDEN = 4096
"""The widest hidden layer a network may have: the estimator is a few thousand weights,
and a width of billions would be an allocation failure in torch, not a network."""


def hidden_sizes_problem(sizes: Sequence[int], name: str) -> str | None:
    """Why `sizes` cannot be a network's hidden layers, naming them; None where they can."""
    if sizes and all(1 <= h <= MAX_HIDDEN for h in sizes):
        return None
    return f"{name} must be one or more sizes in [1, {MAX_HIDDEN}], got {tuple(sizes)!r}"


def make_adam(net: MemberMLP, lr: float) -> FlatAdam:
    return FlatAdam(net.flat, lr)


CONTROLLER_ACTIVATION = "relu"
"""The hidden activation of every controller the trainer builds (`trainer.dqn.DQN`);
checkpoints record it beside the controller's weights."""


def controller_q(
    layers: Sequence[tuple[np.ndarray, np.ndarray]], scales: np.ndarray,
    activation: str = CONTROLLER_ACTIVATION,
) -> Callable[[np.ndarray], np.ndarray]:
    """A trained controller's Q-network (input state / scale, linear output) as a function
    states (n, n_state) -> Q (n, n_actions), in numpy (closed-loop rollouts call it)."""
    scale = np.asarray(scales).astype(np.float32)  # divided, as training encodes it

    def q(states: np.ndarray) -> np.ndarray:
        return numpy_forward(layers, np.asarray(states, np.float32) / scale, activation,
                             out_tanh=False)

    return q
