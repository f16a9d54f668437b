"""Random draws per member: a member's run depends on its own seed only.

PureJaxRL splits one key per seed, so a seed trained alone and the same seed
batched with others are the same run. Here each member owns a torch
generator seeded from (`TrainConfig.seed`, the member's seed); every draw of
the batched loop (exploration, minibatch indices, reservoir replacement) takes
each member's values from its own generator, in an order that depends only
on that member's own history. The networks' initialisation and the start
states are per member already (`MemberMLP`, the vectorised envs), and the
batched matmuls compute each member's slice exactly as alone, so
`train(cfg, [m])` and member m inside `train(cfg, [..., m, ...])` agree bit
for bit (tests/test_training.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch


def member_seed(base_seed: int, seed: int, stream: int = 0) -> int:
    """The generator seed of one member's stream, from the run's seed and the member's."""
    return int(np.random.SeedSequence([int(base_seed), int(seed), int(stream)]).generate_state(
        1, np.uint64)[0] >> np.uint64(1))


class MemberRandom:
    """Per-member uniform streams; draws come back stacked on a leading member axis.

    `rand` draws the same number of values from every member's main stream, so the
    streams stay aligned and are drawn ahead in blocks (`ahead`: one torch call per
    member per block instead of one per draw); a member's values are
    its own generator's, in order, whatever else shares the batch. `rand_of` (a draw
    for some members only: reservoir replacement) and `member` use a second stream per
    member, so they never shift the first.
    """

    BLOCK = 4096
    """Most values drawn ahead per member."""
    BLOCK_VALUES = 1 << 16
    """Values drawn ahead for all members together, shared out (`BLOCK` each at most,
    `MIN_AHEAD` at least): with thousands of members (a test's statistical draws) a full
    `BLOCK` each would be millions never used. A stream's uniform values do not depend on
    how it is drawn ahead (torch's CPU generator fills `rand` in order; `randn` would not)."""
    MIN_AHEAD = 1024
    """Fewest values drawn ahead per member, so that many members refill rarely too."""

    def __init__(self, base_seed: int, seeds: Sequence[int]) -> None:
        seeds = list(seeds)
        self._main = [torch.Generator().manual_seed(member_seed(base_seed, s)) for s in seeds]
        self._side = [torch.Generator().manual_seed(member_seed(base_seed, s, 1))
                      for s in seeds]
        self._block = torch.empty(len(seeds), 0)
        self._pos = 0

    @property
    def n_members(self) -> int:
        return len(self._main)

    @property
    def ahead(self) -> int:
        """Values drawn ahead per member at a refill (`rand` draws more if asked for more)."""
        return max(self.MIN_AHEAD, min(self.BLOCK, self.BLOCK_VALUES // max(1, self.n_members)))

    def rand(self, *shape: int) -> torch.Tensor:
        """(K, *shape) uniform [0, 1): each member's slice from its own main stream."""
        n = math.prod(shape)  # not np.prod: this runs several times per step
        if self._pos + n > self._block.shape[1]:
            ahead = max(n, self.ahead)
            fresh = torch.stack([torch.rand(ahead, generator=g) for g in self._main])
            self._block = torch.cat([self._block[:, self._pos:], fresh], dim=1)
            self._pos = 0
        out = self._block[:, self._pos:self._pos + n]
        self._pos += n
        return out.reshape(self.n_members, *shape)

    def rand_of(self, members: torch.Tensor) -> torch.Tensor:
        """One uniform draw for each listed member index, from that member's side stream."""
        if members.numel() == 0:
            return torch.zeros(0)
        return torch.stack([torch.rand((), generator=self._side[k]) for k in members.tolist()])

    def member(self, k: int) -> torch.Generator:
        """Member k's side stream (for bulk draws that concern that member alone)."""
        return self._side[k]
