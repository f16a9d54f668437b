"""Tests of the controller (trainer/dqn.py): masked epsilon-greedy (eq. 10) and the TD target."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from trainer.dqn import DQN, masked_epsilon_greedy
from trainer.estimator import answer
from trainer.rng import MemberRandom

N = 4000  # draws per call: one row per "member"


def gen(seed: int = 0, members: int = N) -> MemberRandom:
    """Per-member draws for `members` rows (trainer.rng)."""
    return MemberRandom(seed, range(members))


def tgen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_q(n: int, seed: int) -> torch.Tensor:
    return torch.randn(n, 2, generator=tgen(seed)) * 3.0


@pytest.mark.parametrize("epsilon", [0.0, 0.3, 1.0])
@pytest.mark.parametrize("blocked", [0, 1])
def test_blocked_action_is_never_chosen(epsilon: float, blocked: int) -> None:
    n = 1000  # a rule, not a frequency: fewer rows than the statistical tests need
    q = random_q(n, seed=blocked)
    q[:, blocked] += 100.0  # the blocked action would win every greedy comparison
    allowed = torch.ones(n, 2, dtype=torch.bool)
    allowed[:, blocked] = False
    for seed in range(3):
        actions = masked_epsilon_greedy(q, allowed, epsilon, gen(seed, n))
        assert actions.shape == (n,) and actions.dtype == torch.int64
        assert torch.all(actions == 1 - blocked)


def test_mixed_masks_per_member() -> None:
    q = random_q(N, seed=5)
    allowed = torch.rand(N, 2, generator=tgen(6)) < 0.6
    allowed[~allowed.any(dim=1), 0] = True  # every row keeps one permitted action
    for epsilon in (0.0, 0.5, 1.0):
        actions = masked_epsilon_greedy(q, allowed, epsilon, gen(7))
        chosen_allowed = allowed.gather(1, actions.unsqueeze(1)).squeeze(1)
        assert torch.all(chosen_allowed)


def test_greedy_picks_argmax_among_allowed() -> None:
    q = random_q(N, seed=1)
    allowed = torch.ones(N, 2, dtype=torch.bool)
    torch.testing.assert_close(masked_epsilon_greedy(q, allowed, 0.0, gen()), q.argmax(dim=1))


def test_greedy_with_negative_allowed_q_values_is_not_fooled_by_a_zero() -> None:
    # A product with the 0/1 mask (eq. 10 read literally) would give [0, -5] and pick the
    # blocked action 0; blocked actions are excluded instead.
    q = torch.tensor([[-1.0, -5.0]])
    allowed = torch.tensor([[False, True]])
    assert masked_epsilon_greedy(q, allowed, 0.0, gen(members=1)).tolist() == [1]
    q = torch.tensor([[-5.0, -0.5]])
    allowed = torch.tensor([[True, False]])
    assert masked_epsilon_greedy(q, allowed, 0.0, gen(members=1)).tolist() == [0]


@pytest.mark.parametrize("epsilon", [0.0, 1.0])
def test_all_blocked_takes_the_estimators_fallback(epsilon: float) -> None:
    # The one fallback rule: where every action is blocked, `permitted` holds only the
    # estimator's least unsafe action, whatever the controller prefers.
    safety = np.array([[-0.99, -0.95], [-0.9, -1.0]] * (N // 2), dtype=np.float32)
    permitted = torch.from_numpy(answer(safety, 0.5).permitted)
    q = torch.tensor([[5.0, -5.0], [-5.0, 5.0]] * (N // 2))
    actions = masked_epsilon_greedy(q, permitted, epsilon, gen(3))
    assert actions.tolist() == [1, 0] * (N // 2)


def test_a_member_with_nothing_permitted_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one permitted"):
        masked_epsilon_greedy(random_q(2, seed=0), torch.zeros(2, 2, dtype=torch.bool), 0.0,
                              gen(members=2))


def test_random_choice_is_uniform_when_both_allowed() -> None:
    q = torch.zeros(N, 2)
    q[:, 0] = 1.0  # greedy would always take 0
    allowed = torch.ones(N, 2, dtype=torch.bool)
    share = masked_epsilon_greedy(q, allowed, 1.0, gen(4)).float().mean().item()
    assert 0.46 < share < 0.54  # 4000 fair draws: sd 0.008
    # epsilon = 0.5: half random (half of those pick 1): about 25 % ones.
    share = masked_epsilon_greedy(q, allowed, 0.5, gen(5)).float().mean().item()
    assert 0.21 < share < 0.29


def test_per_member_epsilon() -> None:
    q = torch.zeros(N, 2)
    q[:, 0] = 1.0
    allowed = torch.ones(N, 2, dtype=torch.bool)
    eps = torch.zeros(N)
    eps[N // 2 :] = 1.0
    actions = masked_epsilon_greedy(q, allowed, eps, gen(6))
    assert torch.all(actions[: N // 2] == 0)
    assert 0.4 < actions[N // 2 :].float().mean().item() < 0.6


# ------------------------------------------------------------------ DQN.update


def make_dqn(huber: bool, lr: float = 1e-2, gamma: float = 0.9) -> DQN:
    return DQN(n_state=2, n_actions=2, scales=torch.tensor([0.35, 2.0]), seeds=[0], hidden=(16,),
               lr=lr, gamma=gamma, buffer_capacity=16, huber=huber)


def store(dqn: DQN, reward: float, terminated: float, n: int = 8) -> None:
    s = torch.tensor([[0.1, 0.2]])
    for _ in range(n):
        dqn.replay.add({
            "states": s, "actions": torch.tensor([1]), "rewards": torch.tensor([reward]),
            "next_states": torch.tensor([[0.12, 0.3]]), "terminated": torch.tensor([terminated]),
        })


def q_sa(dqn: DQN) -> float:
    return float(dqn.q_values(torch.tensor([[0.1, 0.2]]))[0, 1])


@pytest.mark.parametrize("huber", [False, True])
def test_first_update_loss_is_the_td_error(huber: bool) -> None:
    dqn = make_dqn(huber)
    store(dqn, reward=0.7, terminated=0.0)
    with torch.no_grad():
        q_next = dqn.target(torch.tensor([[[0.12 / 0.35, 0.3 / 2.0]]])).max().item()
    tgt = torch.tensor(0.7 + 0.9 * q_next)
    pred = torch.tensor(q_sa(dqn))
    want = F.smooth_l1_loss(pred, tgt) if huber else (pred - tgt) ** 2
    loss = dqn.update(batch_size=4, generator=gen(members=1))
    assert float(loss[0]) == pytest.approx(float(want), rel=1e-5)


def test_terminated_transition_targets_the_reward_only() -> None:
    dqn = make_dqn(huber=False)
    store(dqn, reward=0.5, terminated=1.0)
    q_next = float(dqn.target(torch.tensor([[[0.12 / 0.35, 0.3 / 2.0]]])).max())
    assert abs(q_next) > 0.05  # a bootstrap would visibly move the fixed point
    for _ in range(300):
        dqn.update(batch_size=8, generator=gen(members=1))
    assert q_sa(dqn) == pytest.approx(0.5, abs=0.01)


def test_truncated_transition_bootstraps_from_the_target_net() -> None:
    dqn = make_dqn(huber=False)
    store(dqn, reward=0.5, terminated=0.0)
    with torch.no_grad():
        q_next = float(dqn.target(torch.tensor([[[0.12 / 0.35, 0.3 / 2.0]]])).max())
    for _ in range(300):
        dqn.update(batch_size=8, generator=gen(members=1))
    # The target net is not synced, so the target r + gamma * max Q^-(s') stays fixed.
    assert q_sa(dqn) == pytest.approx(0.5 + 0.9 * q_next, abs=0.01)


def test_sync_target_copies_the_online_net() -> None:
    dqn = make_dqn(huber=True)
    store(dqn, reward=1.0, terminated=0.0)
    for _ in range(5):
        dqn.update(batch_size=8, generator=gen(members=1))
    assert not torch.equal(dqn.q.flat, dqn.target.flat)
    target_before = dqn.target.flat.clone()
    dqn.update(batch_size=8, generator=gen(members=1))
    assert torch.equal(dqn.target.flat, target_before)  # updates leave the target alone
    dqn.sync_target()
    assert torch.equal(dqn.q.flat, dqn.target.flat)
    assert not dqn.target.flat.requires_grad
