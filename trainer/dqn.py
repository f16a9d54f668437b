"""The controller: DQN after Mnih et al. 2015, batched over members, with masking.

Replay buffer U, a target network copied every k steps, epsilon-greedy
exploration, and the Huber loss (Mnih et al. clip the TD error to [-1, 1],
which is the Huber loss; the paper's eq. 6 is the squared error, selectable).

Masking (eq. 9-10): the paper multiplies Q by the 0/1 mask and ignores the
zeros. We set blocked actions to -inf instead of 0, which is what "ignored"
means; a product with 0 would let a blocked action win whenever every
allowed Q-value is negative. The caller passes what the mask permits
(`trainer.estimator.MaskResult.permitted`): the allowed actions, or only the
estimator's fallback where every action is blocked, so a blocked action is
never chosen, greedy or random, and the fallback rule lives in one place.

Termination vs. truncation: a fall terminates (no bootstrap, the target is
just r); the 200-step limit truncates (the target still bootstraps from s').
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from trainer.buffers import RingBuffer
from trainer.nets import CONTROLLER_ACTIVATION, ERROR_LOSSES, MemberMLP, make_adam
from trainer.rng import MemberRandom


def masked_epsilon_greedy(
    q: torch.Tensor, permitted: torch.Tensor, epsilon: torch.Tensor | float,
    generator: MemberRandom,
) -> torch.Tensor:
    """Eq. 10 action selection for K members: q and permitted are (K, A); returns (K,).

    Every row of `permitted` must hold at least one action (see the module docstring).
    """
    if not bool(permitted.any(dim=-1).all()):
        raise ValueError("every member needs at least one permitted action (the fallback)")
    greedy = q.masked_fill(~permitted, float("-inf")).argmax(dim=-1)
    # A uniform draw among the permitted actions: the argmax of random keys, others at -1.
    keys = generator.rand(q.shape[-1]).masked_fill(~permitted, -1.0)
    random = keys.argmax(dim=-1)
    explore = generator.rand() < epsilon
    return torch.where(explore, random, greedy)


class DQN:
    """K DQN controllers as one batched network with its replay and target net."""

    def __init__(
        self,
        n_state: int,
        n_actions: int,
        scales: torch.Tensor,
        seeds: Sequence[int],
        hidden: Sequence[int],
        lr: float,
        gamma: float,
        buffer_capacity: int,
        huber: bool = True,
    ) -> None:
        k = len(seeds)
        self.q = MemberMLP(k, n_state, hidden, n_actions, CONTROLLER_ACTIVATION,
                           seeds=[s + 1_000_003 for s in seeds])
        self.target = MemberMLP(k, n_state, hidden, n_actions, CONTROLLER_ACTIVATION,
                                seeds=seeds)
        self.target.requires_grad_(False)
        self.sync_target()
        self.optimizer = make_adam(self.q, lr)
        self.scales = scales
        self.gamma = gamma
        self.huber = huber
        self.replay = RingBuffer(
            [buffer_capacity] * k,
            {
                "states": ((n_state,), torch.float32),
                "actions": ((), torch.int64),
                "rewards": ((), torch.float32),
                "next_states": ((n_state,), torch.float32),
                "terminated": ((), torch.float32),
            },
        )

    @torch.no_grad()
    def q_values(self, states: torch.Tensor) -> torch.Tensor:
        """(K, n_state) -> (K, A): Q^s of eq. 9 for each member's current state."""
        return self.q((states / self.scales).unsqueeze(1)).squeeze(1)

    def update(self, batch_size: int, generator: MemberRandom) -> torch.Tensor:
        """One step on eq. 6-8 for every member; returns the per-member losses (K,).

        Gradient by hand (see `MemberMLP.backward_into`), with the loss's derivative
        from `ERROR_LOSSES`.
        """
        b = self.replay.sample(batch_size, generator)
        y, cache = self.q.forward_cached(b["states"] / self.scales)
        with torch.no_grad():
            q_next = self.target(b["next_states"] / self.scales).max(dim=-1).values
            target = b["rewards"] + self.gamma * (1.0 - b["terminated"]) * q_next
            idx = b["actions"].unsqueeze(-1)
            err = y.gather(-1, idx).squeeze(-1) - target
            loss = ERROR_LOSSES["huber" if self.huber else "mse"]
            d_q = loss.derivative(err) / batch_size
            losses = loss.value(err).mean(dim=-1)
            d_out = torch.zeros_like(y).scatter_(-1, idx, d_q.unsqueeze(-1))
        self.q.backward_into(cache, d_out)
        self.optimizer.step()
        return losses

    @torch.no_grad()
    def sync_target(self) -> None:
        self.target.flat.copy_(self.q.flat)
