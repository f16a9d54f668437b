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

from collections.abc import Sequence

import numpy as np
import torch


def member_seed(base_seed: int, seed: int) -> int:
    """The generator seed of one member, from the run's seed and the member's."""
    return int(np.random.SeedSequence([int(base_seed), int(seed)]).generate_state(
        1, np.uint64)[0] >> np.uint64(1))


class MemberRandom:
    """One torch generator per member; draws come back stacked on a leading member axis."""

    def __init__(self, base_seed: int, seeds: Sequence[int]) -> None:
        self.generators = [torch.Generator().manual_seed(member_seed(base_seed, s))
                           for s in seeds]

    @property
    def n_members(self) -> int:
        return len(self.generators)

    def rand(self, *shape: int) -> torch.Tensor:
        """(K, *shape) uniform [0, 1): each member's slice from its own generator."""
        return torch.stack([torch.rand(shape, generator=g) for g in self.generators])

    def rand_of(self, members: torch.Tensor) -> torch.Tensor:
        """One uniform draw for each listed member index, from that member's generator."""
        return torch.stack([torch.rand((), generator=self.generators[k])
                            for k in members.tolist()]) if members.numel() else \
            torch.zeros(0)

    def member(self, k: int) -> torch.Generator:
        """Member k's generator (for draws that concern that member alone)."""
        return self.generators[k]
