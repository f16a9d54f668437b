"""The batched MLP: members are independent, and the hand-written gradient equals autograd's."""

import numpy as np
import pytest
import torch

from trainer.nets import FlatAdam, MemberMLP, numpy_forward


@pytest.mark.parametrize("activation,out_tanh", [("relu", False), ("tanh", True), ("relu", True)])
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
