"""The batched MLP: members are independent, and the hand-written gradient equals autograd's.

The hand-written backward pass, the loss derivatives and `FlatAdam` are pinned end to end:
150 training steps of the estimator and of the controller (3 target syncs) equal a plain
nn.Sequential + autograd + torch.optim.Adam loop.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from trainer.dqn import DQN
from trainer.estimator import (
    DEFAULT_RULE,
    DEFAULT_SNAP,
    PAPER_RULE,
    SafetyBatch,
    UpdateRule,
    bounded_q_target,
    encode_inputs_torch,
    estimator_update,
)
from trainer.loop import TrainConfig
from trainer.nets import ACTIVATIONS, ERROR_LOSSES, FlatAdam, MemberMLP, make_adam, numpy_forward
from trainer.rng import MemberRandom
from trainer.system import SystemSpec, pendulum_spec


@pytest.mark.parametrize("out_tanh", [False, True])
@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_backward_into_matches_autograd(activation: str, out_tanh: bool) -> None:
    torch.manual_seed(0)
    net = MemberMLP(3, 4, (8, 6), 2, activation=activation, out_tanh=out_tanh)
    x = torch.randn(3, 16, 4)
    d_out = torch.randn(3, 16, 2)
    (net(x) * d_out).sum().backward()
    expected = net.flat.grad.clone()
    net.flat.grad = None
    _, cache = net.forward_cached(x)
    got = net.backward_into(cache, d_out)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)


def test_members_are_independent_and_seeded() -> None:
    a = MemberMLP(3, 4, (8,), 2, seeds=[7, 8, 9])
    b = MemberMLP(1, 4, (8,), 2, seeds=[8])
    x = torch.randn(1, 5, 4)
    # Member 1 of a (seed 8) equals the lone member of b (seed 8) on the same input.
    torch.testing.assert_close(a(x.expand(3, 5, 4))[1], b(x)[0])


def test_numpy_forward_matches_torch() -> None:
    net = MemberMLP(2, 4, (8, 8), 2, activation="tanh", out_tanh=True)
    x = torch.randn(2, 10, 4)
    for k in range(2):
        np.testing.assert_allclose(
            numpy_forward(net.member_arrays(k), x[k].numpy(), "tanh", True),
            net(x)[k].detach().numpy(), rtol=1e-5, atol=1e-6,
        )


def test_flat_adam_matches_torch_adam() -> None:
    p1 = torch.nn.Parameter(torch.randn(20))
    p2 = torch.nn.Parameter(p1.detach().clone())
    ours = FlatAdam(p1, lr=1e-2)
    ref = torch.optim.Adam([p2], lr=1e-2)
    for step in range(5):
        g = torch.randn(20, generator=torch.Generator().manual_seed(step))
        p1.grad = g.clone()
        p2.grad = g.clone()
        ours.step()
        ref.step()
    torch.testing.assert_close(p1, p2)


# ---------------------------------------------------------------- the activation table


@pytest.mark.parametrize("name", sorted(ACTIVATIONS))
def test_every_activation_has_its_own_derivative(name: str) -> None:
    """Each entry's derivative (written in the output h) equals autograd's f'(z), and its
    numpy form equals its torch form: a new entry cannot borrow another's gradient."""
    act = ACTIVATIONS[name]
    z = torch.linspace(-3.0, 3.0, 601, dtype=torch.float64)
    z = z[z != 0]  # relu has no derivative at 0
    z.requires_grad_(True)
    h = act.torch(z)
    (want,) = torch.autograd.grad(h.sum(), z)
    got = act.derivative(h.detach()).to(torch.float64)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    x = z.detach().numpy().copy()
    np.testing.assert_allclose(act.numpy(x.copy()), h.detach().numpy(), rtol=1e-12)
    out = np.empty_like(x)
    assert act.numpy(x, out=out) is out  # in place, as numpy_forward uses it


@pytest.mark.parametrize("name", sorted(ERROR_LOSSES))
def test_every_error_loss_has_its_own_derivative(name: str) -> None:
    """value and derivative of each error loss against autograd and torch's own losses."""
    loss = ERROR_LOSSES[name]
    e = torch.linspace(-3.0, 3.0, 601, dtype=torch.float64)
    e = e[e.abs() != 1.0]  # Huber's derivative is not defined at the kink
    e.requires_grad_(True)
    v = loss.value(e)
    (want,) = torch.autograd.grad(v.sum(), e)
    torch.testing.assert_close(loss.derivative(e.detach()), want, rtol=1e-12, atol=1e-12)
    zero = torch.zeros_like(e)
    ref = {"mse": torch.nn.functional.mse_loss, "huber": torch.nn.functional.smooth_l1_loss}
    torch.testing.assert_close(v.detach(), ref[name](e.detach(), zero, reduction="none"))


# ------------------------------------------- hand-written training vs autograd + torch Adam
# Float64 on both sides: in float32 the two sides round differently (bmm vs addmm, our Adam
# vs torch's), and Adam amplifies rounding where gradients are near zero, so after a few
# hundred steps only a loose tolerance would hold; float64 keeps the tolerance tight enough
# that any wrong derivative, loss factor or Adam term shows.
STEPS = 150
TOL = {"rtol": 1e-9, "atol": 1e-10}


@pytest.fixture
def float64() -> Iterator[None]:
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _sequential(net: MemberMLP, k: int) -> nn.Sequential:
    """Member k of `net` as a plain nn.Sequential with a copy of its weights."""
    acts = {"relu": nn.ReLU, "tanh": nn.Tanh}
    layers: list[nn.Module] = []
    views = net.layer_views()
    with torch.no_grad():
        for i, (w, b) in enumerate(views):
            lin = nn.Linear(w.shape[1], w.shape[2])
            lin.weight.copy_(w[k].T)
            lin.bias.copy_(b[k, 0])
            layers.append(lin)
            if i < len(views) - 1:
                layers.append(acts[net.activation]())
    if net.out_tanh:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def _assert_same_weights(net: MemberMLP, refs: list[nn.Sequential]) -> None:
    for k, ref in enumerate(refs):
        linears = [m for m in ref if isinstance(m, nn.Linear)]
        for (w, b), lin in zip(net.layer_views(), linears, strict=True):
            torch.testing.assert_close(w[k].detach(), lin.weight.detach().T, **TOL)
            torch.testing.assert_close(b[k, 0].detach(), lin.bias.detach(), **TOL)


def _safety_batches(k: int, b: int, n: int, spec: SystemSpec) -> Iterator[SafetyBatch]:
    """n minibatches drawn from one fixed pool of transitions, unsafe ones included."""
    gen = torch.Generator().manual_seed(0)
    pool = 512
    states = torch.rand(pool, spec.n_state, generator=gen) * 0.8 - 0.4
    nxt = states + 0.05 * torch.randn(pool, spec.n_state, generator=gen)
    g = torch.where(nxt[:, 0].abs() > 0.3, -1.0, 1.0)
    scales = torch.as_tensor(spec.scales())
    x = encode_inputs_torch(states, torch.zeros(pool, dtype=torch.int64), scales,
                            spec.n_locations)
    xn = encode_inputs_torch(nxt, (g < 0).long(), scales, spec.n_locations)
    actions = torch.randint(0, spec.n_actions, (pool,), generator=gen)
    for _ in range(n):
        idx = torch.randint(0, pool, (k, b), generator=gen)
        yield SafetyBatch(x[idx], actions[idx], g[idx], xn[idx])


@pytest.mark.parametrize("rule", [DEFAULT_RULE, PAPER_RULE,
                                  UpdateRule(snap=DEFAULT_SNAP, unsafe_weight=4.0),
                                  UpdateRule(snap=DEFAULT_SNAP, loss="logistic"),
                                  UpdateRule(snap=DEFAULT_SNAP, unsafe_weight=4.0,
                                             loss="logistic")],
                         ids=["default", "paper-mse", "weighted-mse", "logistic",
                              "weighted-logistic"])
def test_estimator_training_equals_autograd_and_torch_adam(rule: UpdateRule, float64) -> None:
    """STEPS of `estimator_update` (the loop's estimator) equal a plain loop: nn.Sequential
    per member, autograd of the (weighted) MSE or logistic loss to the eq. 11 target,
    torch.optim.Adam."""
    spec = pendulum_spec()
    cfg = TrainConfig()
    net = MemberMLP(2, spec.input_dim, cfg.est_hidden, spec.n_actions,
                    activation=cfg.est_activation, out_tanh=True, seeds=[0, 1])
    opt = make_adam(net, cfg.est_lr)
    refs = [_sequential(net, k) for k in range(2)]
    ref_opt = torch.optim.Adam([p for r in refs for p in r.parameters()], lr=cfg.est_lr)
    for batch in _safety_batches(2, cfg.est_batch, STEPS, spec):
        losses = estimator_update(net, opt, batch, rule=rule)
        ref_losses = []
        for k, ref in enumerate(refs):
            q = ref(batch.inputs[k]).gather(1, batch.actions[k].unsqueeze(1)).squeeze(1)
            with torch.no_grad():
                target = bounded_q_target(batch.g_next[k], ref(batch.next_inputs[k]), rule.snap)
                w = torch.where(batch.g_next[k] < 0, rule.unsafe_weight, 1.0)
                w = w / w.mean()  # the rule's weights: mean 1 per member
            if rule.loss == "mse":
                ref_losses.append((w * (q - target) ** 2).mean())
            else:  # 2 KL of the Bernoulli (target + 1) / 2 against (Q + 1) / 2, on logits
                z = ref[:-1](batch.inputs[k]).gather(1, batch.actions[k].unsqueeze(1)).squeeze(1)
                t = (target + 1.0) / 2.0
                ce = t * nn.functional.softplus(-2 * z) + (1 - t) * nn.functional.softplus(2 * z)
                ent = -(torch.xlogy(t, t) + torch.xlogy(1 - t, 1 - t))
                ref_losses.append((w * 2.0 * (ce - ent)).mean())
        ref_opt.zero_grad()
        torch.stack(ref_losses).sum().backward()
        ref_opt.step()
        torch.testing.assert_close(losses, torch.stack(ref_losses).detach(), **TOL)
    _assert_same_weights(net, refs)
    assert opt.t == STEPS


@pytest.mark.parametrize("huber", [True, False], ids=["huber", "mse"])
def test_dqn_training_equals_autograd_and_torch_adam(huber: bool, float64) -> None:
    """STEPS of `DQN.update` with target syncs equal a plain loop: nn.Sequential per member,
    autograd of F.smooth_l1_loss (or the MSE of eq. 6), torch.optim.Adam, a target copy."""
    cfg = TrainConfig()
    spec = pendulum_spec()
    scales = torch.as_tensor(spec.scales())
    dqn = DQN(spec.n_state, spec.n_actions, scales, [0, 1], cfg.dqn_hidden, cfg.dqn_lr,
              cfg.gamma, 1000, huber)
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):  # a full buffer of random transitions, falls included
        s = torch.rand(2, 250, spec.n_state, generator=gen) * 0.8 - 0.4
        for i in range(250):
            s2 = s[:, i] + 0.05 * torch.randn(2, spec.n_state, generator=gen)
            dqn.replay.add({"states": s[:, i], "actions": torch.randint(0, 2, (2,), generator=gen),
                            "rewards": torch.ones(2), "next_states": s2,
                            "terminated": (s2[:, 0].abs() > 0.35).to(torch.float64)})
    refs = [_sequential(dqn.q, k) for k in range(2)]
    targets = [_sequential(dqn.q, k) for k in range(2)]
    ref_opt = torch.optim.Adam([p for r in refs for p in r.parameters()], lr=cfg.dqn_lr)
    drawn: list[dict[str, torch.Tensor]] = []
    sample = dqn.replay.sample
    dqn.replay.sample = lambda n, g: drawn.append(sample(n, g)) or drawn[-1]  # type: ignore
    draws = MemberRandom(0, [0, 1])
    for step in range(1, STEPS + 1):
        losses = dqn.update(cfg.dqn_batch, draws)
        b = drawn[-1]
        ref_losses = []
        for k, (ref, tgt_net) in enumerate(zip(refs, targets, strict=True)):
            s, a, r = b["states"][k] / scales, b["actions"][k], b["rewards"][k]
            q = ref(s).gather(1, a.unsqueeze(1)).squeeze(1)
            with torch.no_grad():
                q_next = tgt_net(b["next_states"][k] / scales).max(dim=1).values
                target = r + cfg.gamma * (1.0 - b["terminated"][k]) * q_next
            ref_losses.append(F.smooth_l1_loss(q, target) if huber
                              else ((q - target) ** 2).mean())
        ref_opt.zero_grad()
        torch.stack(ref_losses).sum().backward()
        ref_opt.step()
        torch.testing.assert_close(losses, torch.stack(ref_losses).detach(), **TOL)
        if step % 50 == 0:  # the target network's copy, as the loop's target_period does
            dqn.sync_target()
            for ref, tgt_net in zip(refs, targets, strict=True):
                tgt_net.load_state_dict(ref.state_dict())
    _assert_same_weights(dqn.q, refs)
    assert len(drawn) == STEPS
