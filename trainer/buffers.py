"""Preallocated ring buffers with a leading member axis.

Every field is one tensor of shape (K, capacity, ...) allocated up front;
member k writes at its own position and wraps at its own capacity, so members
with different buffer sizes (the single buffer holds 2N, U_s and U_v N each)
live in the same tensors. Sampling draws, per member, uniform indices below
that member's fill level.

* `RingBuffer`: the plain store (the DQN's replay U, and each half below).
* `SafetyReplay`: the estimator's replay. Double mode is the paper's double
  buffer: U_s takes transitions with G(l') = +1, U_v those with G(l') = -1,
  each of capacity N, and a minibatch is half from each (1:1). Rule while
  U_v is still empty: the whole batch comes from U_s (there is nothing
  unsafe to show yet, and a batch must not repeat a missing half).
  Single mode stores everything in one FIFO ring of capacity 2N (the same
  memory as U_s + U_v), where rare unsafe transitions get overwritten: the
  failure the paper describes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np
import torch

from trainer.checkpoint import ReplayCore
from trainer.estimator import SafetyBatch, encode_inputs_torch
from trainer.rng import MemberRandom
from trainer.system import SystemSpec
from trainer.transitions import COLUMNS, NAMES, PLACES, Transitions, routes_to_unsafe

FieldSpec = tuple[tuple[int, ...], torch.dtype]

RETENTIONS = ("fifo", "reservoir")
"""How a full U_s of the double buffer may retain: overwrite the oldest, or keep a uniform
sample of all it saw (`TrainConfig.est_retention`)."""
DEFAULT_RETENTION: Literal["fifo", "reservoir"] = "reservoir"
"""How a full U_s retains by default, offline (`TrainConfig.est_retention`) and online
where a checkpoint records nothing (`trainer.online.trained_rule`): a uniform sample of all
it saw."""
DEFAULT_CAPACITY = 10_000
"""N, the capacity of U_s and of U_v by default, offline (`TrainConfig.est_buffer`) and online
(`OnlineConfig.buffer_capacity`)."""
DEFAULT_BATCH = 64
"""The estimator's minibatch by default (double buffer: half from U_s, half from U_v),
offline (`TrainConfig.est_batch`) and online (`OnlineConfig.batch_size`)."""
DEFAULT_CORE_SIZE = 5_000
"""Transitions per buffer a checkpoint's replay core keeps by default, offline
(`trainer.loop.train`'s `core_size`) and online (`OnlineEstimator.replay_core`; the
service passes its setting REPLAY_CORE_SIZE)."""


class RingBuffer:
    """K ring buffers as one preallocated float32 tensor (K, capacity, columns).

    All fields of an item are packed into columns of one tensor so that a
    minibatch is a single gather (integer fields are exact in float32 below
    2**24, far beyond any location or action index).
    """

    def __init__(
        self, capacities: Sequence[int], fields: Mapping[str, FieldSpec],
        reservoir: Sequence[bool] | bool = False,
    ) -> None:
        caps = torch.as_tensor(list(capacities), dtype=torch.int64)
        if caps.numel() == 0 or int(caps.min()) < 1:
            raise ValueError(f"capacities must be >= 1, got {list(capacities)}")
        self.n_members = caps.numel()
        self.capacity = caps  # (K,)
        self.fields = dict(fields)
        self._columns: dict[str, slice] = {}
        col = 0
        for name, (shape, _) in self.fields.items():
            width = int(np.prod(shape)) if shape else 1
            self._columns[name] = slice(col, col + width)
            col += width
        self.width = col
        self.data = torch.zeros((self.n_members, int(caps.max()), col), dtype=torch.float32)
        self.pos = torch.zeros(self.n_members, dtype=torch.int64)
        self.size = torch.zeros(self.n_members, dtype=torch.int64)
        self.seen = torch.zeros(self.n_members, dtype=torch.int64)
        flags = [reservoir] * self.n_members if isinstance(reservoir, bool) else list(reservoir)
        if len(flags) != self.n_members:
            raise ValueError(f"need {self.n_members} reservoir flags, got {len(flags)}")
        self.reservoir = torch.as_tensor(flags, dtype=torch.bool)
        self._any_reservoir = bool(self.reservoir.any())
        """Per member: once full, keep a uniform sample of everything seen (Vitter's
        algorithm R) instead of overwriting the oldest item (FIFO)."""
        self._rows = torch.arange(self.n_members)
        self._row_offsets = (self._rows * int(caps.max())).unsqueeze(-1)

    def pack(self, values: Mapping[str, torch.Tensor], n_lead: int) -> torch.Tensor:
        """Fields -> (n_lead, columns) float32 rows."""
        parts = [values[name].reshape(n_lead, -1).to(torch.float32) for name in self.fields]
        return torch.cat(parts, dim=1)

    def unpack(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """(..., columns) rows -> fields with their shapes and dtypes."""
        lead = rows.shape[:-1]
        out = {}
        for name, (shape, dtype) in self.fields.items():
            out[name] = rows[..., self._columns[name]].reshape(*lead, *shape).to(dtype)
        return out

    def add(
        self, values: Mapping[str, torch.Tensor], where: torch.Tensor | None = None,
        generator: MemberRandom | None = None,
    ) -> None:
        """Append values[name][k] for every member k where `where[k]` (all if None)."""
        self.add_packed(self.pack(values, self.n_members), where, generator)

    def add_packed(
        self, rows: torch.Tensor, where: torch.Tensor | None = None,
        generator: MemberRandom | None = None,
    ) -> None:
        """Store rows[k] for the selected members; FIFO, or reservoir once a member is full.

        Reservoir members that are full replace a uniform slot with probability
        capacity / seen (or drop the row), which needs `generator`.
        """
        sel = torch.ones(self.n_members, dtype=torch.bool) if where is None else where
        if not (self._any_reservoir
                and bool((sel & self.reservoir & (self.size >= self.capacity)).any())):
            # FIFO for every selected member (the common case): masks, no gathers.
            members = self._rows if where is None else torch.nonzero(sel).squeeze(-1)
            if members.numel() == 0:
                return
            self.data[members, self.pos[members]] = rows[members]
            self.seen += sel
            self.pos = torch.where(sel, (self.pos + 1) % self.capacity, self.pos)
            self.size = torch.where(sel, torch.minimum(self.size + 1, self.capacity), self.size)
            return
        # Some selected reservoir member is full: it replaces a uniform slot or drops the row.
        if generator is None:
            raise ValueError("reservoir buffers need a generator once full")
        members = torch.nonzero(sel).squeeze(-1)
        self.seen[members] += 1
        cap = self.capacity[members]
        slots = self.pos[members]
        full_res = self.reservoir[members] & (self.size[members] >= cap)
        # Only the full reservoir members draw (a member's draws must not depend on whether
        # another member is full: trainer.rng).
        draw = slots.clone()
        draw[full_res] = (generator.rand_of(members[full_res])
                          * self.seen[members[full_res]]).long()
        keep = ~full_res | (draw < cap)
        members, slots, cap = members[keep], draw[keep], cap[keep]
        advance = ~full_res[keep]
        self.data[members, slots] = rows[members]
        moved = members[advance]
        self.pos[moved] = (self.pos[moved] + 1) % self.capacity[moved]
        self.size[members] = torch.minimum(self.size[members] + 1, cap)

    def extend_member(
        self, k: int, items: Mapping[str, np.ndarray], generator: MemberRandom | None = None
    ) -> None:
        """Append many items to member k at once, oldest first, as that many `add`s would.

        FIFO: only the newest `capacity` fit. Reservoir: free slots fill first, then
        item number t (counting all ever offered) replaces a uniform slot with
        probability capacity / t (needs `generator`).
        """
        n = len(next(iter(items.values()))) if items else 0
        cap = int(self.capacity[k])
        if n == 0:
            return
        free = cap - int(self.size[k])
        if bool(self.reservoir[k]) and n > free:
            if generator is None:
                raise ValueError("reservoir buffers need a generator once full")
            rows = self.pack({f: torch.as_tensor(np.asarray(items[f])) for f in self.fields}, n)
            head = min(n, free)
            if head:
                start = int(self.size[k])
                self.data[k, start:start + head] = rows[:head]
                self.size[k] = cap
            t = int(self.seen[k]) + head + torch.arange(1, n - head + 1)
            draw = (torch.rand(n - head, generator=generator.member(k)) * t).long()
            hit = torch.nonzero(draw < cap).squeeze(-1)
            # A slot drawn twice keeps the later item, as sequential adds would.
            slots, items_idx = draw[hit].flip(0), hit.flip(0) + head
            uniq, first = np.unique(slots.numpy(), return_index=True)
            self.data[k, torch.from_numpy(uniq)] = rows[items_idx[torch.from_numpy(first)]]
            self.seen[k] += n
            return
        start = max(0, n - cap)
        rows = self.pack({f: torch.as_tensor(np.asarray(items[f])[start:]) for f in self.fields},
                         n - start)
        slots = (int(self.pos[k]) + torch.arange(n - start)) % cap
        self.data[k, slots] = rows
        self.pos[k] = (int(self.pos[k]) + n - start) % cap
        self.size[k] = min(int(self.size[k]) + n - start, cap)
        self.seen[k] += n

    def sample_indices(self, batch_size: int, generator: MemberRandom) -> torch.Tensor:
        """(K, B) uniform indices below each member's fill level (0 where empty)."""
        u = generator.rand(batch_size)
        return (u * self.size.clamp(min=1).unsqueeze(-1)).long()

    def sample_rows(self, batch_size: int, generator: MemberRandom) -> torch.Tensor:
        """(K, B, columns) packed rows."""
        idx = self.sample_indices(batch_size, generator)
        # One index_select on the flattened store: cheaper than 2-D advanced indexing.
        flat_idx = (idx + self._row_offsets).view(-1)
        return self.data.view(-1, self.width).index_select(0, flat_idx).view(
            self.n_members, batch_size, self.width)

    def sample(self, batch_size: int, generator: MemberRandom) -> dict[str, torch.Tensor]:
        return self.unpack(self.sample_rows(batch_size, generator))

    def contents(self, k: int) -> dict[str, np.ndarray]:
        """Member k's stored items, oldest first (for checkpoints' replay core)."""
        n, cap, pos = int(self.size[k]), int(self.capacity[k]), int(self.pos[k])
        order = torch.arange(n) if n < cap else (torch.arange(cap) + pos) % cap
        return {name: v.numpy().copy() for name, v in self.unpack(self.data[k, order]).items()}


def safety_fields(n_state: int, input_dim: int) -> dict[str, FieldSpec]:
    """Fields of one estimator transition: the record's columns (trainer.transitions),
    G(l'), and the encoded inputs of s and s'."""
    fields: dict[str, FieldSpec] = {
        c.name: (((n_state,), torch.float32) if c.is_state else ((), torch.int64))
        for c in COLUMNS}
    fields["g_next"] = ((), torch.float32)
    fields["inputs"] = ((input_dim,), torch.float32)
    fields["next_inputs"] = ((input_dim,), torch.float32)
    return fields


RAW_FIELDS = (*NAMES, "g_next")
"""What a live `SafetyReplay.add` is given: the record plus G(l') (the rest is encoded)."""


def _encode(values: Mapping[str, torch.Tensor], scales: torch.Tensor, n_locations: int
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Network inputs of s and s' (the one encoding, `encode_inputs_torch`)."""
    inputs, next_inputs = (
        encode_inputs_torch(torch.as_tensor(values[st]).float(),
                            torch.as_tensor(values[loc]).long(), scales, n_locations)
        for st, loc in ((s.name, p.name) for s, p in PLACES))
    return inputs, next_inputs


def safety_batch(t: Transitions, spec: SystemSpec) -> SafetyBatch:
    """One member's minibatch (leading axis 1) of exactly these transitions, e.g. to
    evaluate the loss on rows before they enter the buffers."""
    scales = torch.as_tensor(spec.scales(), dtype=torch.float32)
    inputs, next_inputs = _encode(t.stored().columns(), scales, spec.n_locations)
    g = torch.as_tensor(t.g_next(spec.monitor))
    return SafetyBatch(inputs[None], torch.as_tensor(t.actions, dtype=torch.int64)[None],
                       g[None], next_inputs[None])


class SafetyReplay:
    """The estimator's replay for K members, each in single or double mode."""

    def __init__(
        self, double: Sequence[bool], capacity: int, spec: SystemSpec,
        reservoir: bool = False,
    ) -> None:
        """`reservoir`: U_s of double members keeps a uniform sample of all it was offered
        once full, so the exploration phase's near-boundary transitions are not all
        overwritten by a converged controller's; single members stay the paper's FIFO."""
        self.double = torch.as_tensor(list(double), dtype=torch.bool)
        self.scales = torch.as_tensor(spec.scales(), dtype=torch.float32)
        self.n_locations = spec.n_locations
        self.monitor = spec.monitor
        fields = safety_fields(spec.n_state, spec.input_dim)
        # Single members keep everything in U_s with capacity 2N (same memory as U_s + U_v).
        self.safe = RingBuffer([capacity if d else 2 * capacity for d in double], fields,
                               reservoir=[reservoir and d for d in double])
        self.unsafe = RingBuffer([capacity] * len(double), fields)

    def _encoded(self, values: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {f: torch.as_tensor(values[f]) for f in RAW_FIELDS}
        out["inputs"], out["next_inputs"] = _encode(out, self.scales, self.n_locations)
        return out

    @property
    def n_members(self) -> int:
        return self.safe.n_members

    def add(
        self, values: Mapping[str, torch.Tensor], where: torch.Tensor | None = None,
        generator: MemberRandom | None = None,
    ) -> None:
        """Route each member's transition: double members by G(l'), single members to U_s."""
        where = torch.ones(self.n_members, dtype=torch.bool) if where is None else where
        to_unsafe = where & self.double & routes_to_unsafe(values["g_next"])
        rows = self.safe.pack(self._encoded(values), self.n_members)
        self.safe.add_packed(rows, where & ~to_unsafe, generator)
        self.unsafe.add_packed(rows, to_unsafe)

    def size(self) -> torch.Tensor:
        return self.safe.size + self.unsafe.size

    def sample(self, batch_size: int, generator: MemberRandom) -> SafetyBatch:
        """Double members: B/2 from U_s and B/2 from U_v; all from one of them while the
        other is empty (a batch never contains unfilled slots)."""
        half = batch_size // 2
        safe = self.safe.sample_rows(batch_size, generator)
        unsafe = self.unsafe.sample_rows(batch_size, generator)
        has_unsafe = self.double & (self.unsafe.size > 0)
        only_unsafe = has_unsafe & (self.safe.size == 0)
        head = torch.where(only_unsafe.view(-1, 1, 1), unsafe[:, : batch_size - half],
                           safe[:, : batch_size - half])
        tail = torch.where(has_unsafe.view(-1, 1, 1), unsafe[:, batch_size - half :],
                           safe[:, batch_size - half :])
        rows = torch.cat([head, tail], dim=1)
        cols = self.safe._columns
        return SafetyBatch(
            inputs=rows[..., cols["inputs"]],
            actions=rows[..., cols["actions"]].squeeze(-1).long(),
            g_next=rows[..., cols["g_next"]].squeeze(-1),
            next_inputs=rows[..., cols["next_inputs"]],
        )

    def seed_member(
        self, k: int, t: Transitions, generator: MemberRandom | None = None
    ) -> None:
        """Load transitions into member k (a replay core, a posted batch), routed as `add`
        with G(l') from the system's monitor."""
        raw = t.stored().columns()
        raw["g_next"] = t.g_next(self.monitor)
        enc = {n: v.numpy() for n, v in self._encoded(
            {f: torch.as_tensor(v) for f, v in raw.items()}).items()}
        unsafe = routes_to_unsafe(enc["g_next"]) & bool(self.double[k])
        self.safe.extend_member(k, {n: v[~unsafe] for n, v in enc.items()}, generator)
        self.unsafe.extend_member(k, {n: v[unsafe] for n, v in enc.items()})

    def core(self, k: int, max_per_buffer: int) -> ReplayCore:
        """Member k's newest transitions of U_s and U_v (raw fields), for a checkpoint."""
        groups = []
        for ring in (self.safe, self.unsafe):
            items = ring.contents(k)
            start = max(0, len(items["actions"]) - max_per_buffer)  # [-0:] would keep all
            groups.append(Transitions.from_columns({f: items[f][start:] for f in NAMES}))
        return ReplayCore(safe=groups[0], unsafe=groups[1])
