"""Tests of the replay buffers (trainer/buffers.py): rings, U_s / U_v routing, 1:1 sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.buffers import RingBuffer, SafetyReplay
from trainer.estimator import encode_inputs_torch
from trainer.rng import MemberRandom
from trainer.system import pendulum_spec
from trainer.transitions import NAMES, Transitions

SPEC = pendulum_spec()
FIELDS = {"x": ((), torch.float32), "v": ((2,), torch.float32), "i": ((), torch.int64)}


def item(values: list[float]) -> dict[str, torch.Tensor]:
    """One item per member: x = value, v = (value, -value), i = int(value)."""
    x = torch.tensor(values, dtype=torch.float32)
    return {"x": x, "v": torch.stack([x, -x], dim=1), "i": x.long()}


# ------------------------------------------------------------------ RingBuffer


def test_ring_wraps_at_capacity_oldest_first() -> None:
    ring = RingBuffer([3, 5], FIELDS)
    for t in range(7):
        ring.add(item([t, 100 + t]))
    assert ring.size.tolist() == [3, 5]
    c0, c1 = ring.contents(0), ring.contents(1)
    np.testing.assert_array_equal(c0["x"], [4, 5, 6])  # the oldest (0..3) were overwritten
    np.testing.assert_array_equal(c1["x"], [102, 103, 104, 105, 106])
    np.testing.assert_array_equal(c0["v"], [[4, -4], [5, -5], [6, -6]])
    assert c0["i"].dtype == np.int64 and c0["i"].tolist() == [4, 5, 6]


def test_ring_contents_before_wrapping_and_where() -> None:
    ring = RingBuffer([4, 4], FIELDS)
    ring.add(item([1, 10]))
    ring.add(item([2, 20]), where=torch.tensor([True, False]))
    ring.add(item([3, 30]), where=torch.tensor([False, False]))
    assert ring.size.tolist() == [2, 1]
    np.testing.assert_array_equal(ring.contents(0)["x"], [1, 2])
    np.testing.assert_array_equal(ring.contents(1)["x"], [10])


def test_ring_sample_stays_below_fill_level() -> None:
    ring = RingBuffer([10, 10], FIELDS)
    for t in range(3):
        ring.add(item([t, 50 + t]), where=torch.tensor([True, t == 0]))
    gen = MemberRandom(0, [0, 1])
    idx = ring.sample_indices(2000, gen)
    assert idx.shape == (2, 2000)
    assert set(idx[0].tolist()) == {0, 1, 2}  # all stored items, nothing beyond
    assert set(idx[1].tolist()) == {0}
    batch = ring.sample(500, gen)
    assert set(batch["x"][0].tolist()) == {0.0, 1.0, 2.0}
    assert set(batch["x"][1].tolist()) == {50.0}
    assert batch["v"].shape == (2, 500, 2) and batch["i"].dtype == torch.int64
    torch.testing.assert_close(batch["v"][..., 1], -batch["x"])


def test_ring_extend_member_keeps_the_newest() -> None:
    ring = RingBuffer([4, 2], FIELDS)
    ring.add(item([-1, -2]))
    ring.extend_member(0, {"x": np.arange(6.0), "v": np.zeros((6, 2)), "i": np.arange(6)})
    assert ring.size.tolist() == [4, 1]
    np.testing.assert_array_equal(ring.contents(0)["x"], [2, 3, 4, 5])
    np.testing.assert_array_equal(ring.contents(1)["x"], [-2])
    ring.extend_member(1, {"x": np.array([7.0]), "v": np.zeros((1, 2)), "i": np.array([7])})
    ring.extend_member(1, {"x": np.array([8.0]), "v": np.zeros((1, 2)), "i": np.array([8])})
    np.testing.assert_array_equal(ring.contents(1)["x"], [7, 8])


def test_ring_refuses_bad_capacities() -> None:
    with pytest.raises(ValueError, match="capacities"):
        RingBuffer([3, 0], FIELDS)
    with pytest.raises(ValueError, match="capacities"):
        RingBuffer([], FIELDS)


# ------------------------------------------------------------------ SafetyReplay


def transition(k: int, g: list[float], tag: float = 0.0) -> dict[str, torch.Tensor]:
    """One transition per member; the state's theta carries `tag` so that items can be traced."""
    g_t = torch.tensor(g, dtype=torch.float32)
    states = torch.stack([torch.full((k,), tag), torch.zeros(k)], dim=1)
    return {
        "states": states,
        "locations": torch.zeros(k, dtype=torch.int64),
        "actions": torch.ones(k, dtype=torch.int64),
        "g_next": g_t,
        "next_states": states + 0.01,
        "next_locations": (g_t < 0).long(),  # Fallen iff G(l') = -1
    }


def test_double_mode_routes_unsafe_to_u_v_single_keeps_one_ring() -> None:
    replay = SafetyReplay([True, False], capacity=4, spec=SPEC)
    for t in range(3):
        replay.add(transition(2, [1.0, 1.0], tag=t))
    replay.add(transition(2, [-1.0, -1.0], tag=9))
    assert replay.safe.size.tolist() == [3, 4]
    assert replay.unsafe.size.tolist() == [1, 0]
    assert replay.size().tolist() == [4, 4]
    np.testing.assert_array_equal(replay.unsafe.contents(0)["g_next"], [-1.0])
    np.testing.assert_array_equal(replay.safe.contents(1)["g_next"], [1, 1, 1, -1])
    # Single mode: one FIFO ring of capacity 2N = 8.
    for t in range(10):
        replay.add(transition(2, [1.0, 1.0], tag=10 + t))
    assert replay.safe.size.tolist() == [4, 8]
    np.testing.assert_array_equal(replay.safe.contents(1)["states"][:, 0], np.arange(12, 20))
    assert replay.unsafe.size.tolist() == [1, 0]  # the rare unsafe item survives only in U_v


def test_stored_inputs_are_the_encoded_states() -> None:
    replay = SafetyReplay([True], capacity=4, spec=SPEC)
    replay.add(transition(1, [-1.0], tag=0.2))
    rows = replay.unsafe.contents(0)
    scales = torch.tensor(SPEC.scales(), dtype=torch.float32)
    want = encode_inputs_torch(torch.tensor([[0.2, 0.0]]), torch.tensor([0]), scales, 2).numpy()
    np.testing.assert_allclose(rows["inputs"], want, rtol=1e-6)
    want_next = encode_inputs_torch(torch.tensor([[0.21, 0.01]]), torch.tensor([1]), scales, 2)
    np.testing.assert_allclose(rows["next_inputs"], want_next.numpy(), rtol=1e-6)


def fill(replay: SafetyReplay, n_safe: int, n_unsafe: int) -> None:
    k = replay.n_members
    for t in range(n_safe):
        replay.add(transition(k, [1.0] * k, tag=t * 0.01))
    for t in range(n_unsafe):
        replay.add(transition(k, [-1.0] * k, tag=0.3 + t * 0.001))


@pytest.mark.parametrize("batch_size", [64, 7])
def test_double_sample_is_half_from_u_v(batch_size: int) -> None:
    replay = SafetyReplay([True, False], capacity=50, spec=SPEC)
    fill(replay, n_safe=40, n_unsafe=3)  # U_v is small: it is still half of the batch
    gen = MemberRandom(0, [0, 1])
    for _ in range(20):
        batch = replay.sample(batch_size, gen)
        assert batch.g_next.shape == (2, batch_size)
        assert int((batch.g_next[0] == -1).sum()) == batch_size // 2
        assert int((batch.g_next[0] == 1).sum()) == batch_size - batch_size // 2
        assert batch.inputs.shape == (2, batch_size, SPEC.input_dim)
        assert batch.actions.dtype == torch.int64 and torch.all(batch.actions == 1)
    # The single member samples its one ring: 3 of its 43 items are unsafe, so
    # over many draws the unsafe share is about 3/43, far below one half.
    g = torch.cat([replay.sample(64, gen).g_next[1] for _ in range(50)])
    share = float((g == -1).float().mean())
    assert 0.02 < share < 0.15


def test_double_sample_while_u_v_empty_takes_everything_from_u_s() -> None:
    replay = SafetyReplay([True], capacity=50, spec=SPEC)
    fill(replay, n_safe=5, n_unsafe=0)
    batch = replay.sample(64, MemberRandom(1, [0]))
    assert torch.all(batch.g_next == 1.0)  # no -1 rows and no zero (empty-slot) rows
    loc_one_hot = batch.inputs[0, :, 2:]
    torch.testing.assert_close(loc_one_hot.sum(dim=-1), torch.ones(64))
    thetas = set(np.rint(batch.inputs[0, :, 0].numpy() * 0.35 * 100).astype(int).tolist())
    assert thetas <= {0, 1, 2, 3, 4}  # the tags 0.00 .. 0.04 of the five stored items
    assert len(thetas) >= 4  # drawn from the whole of U_s, not one repeated half


def test_double_sample_while_u_s_empty_has_no_empty_slot_rows() -> None:
    replay = SafetyReplay([True], capacity=50, spec=SPEC)
    fill(replay, n_safe=0, n_unsafe=5)
    batch = replay.sample(64, MemberRandom(1, [0]))
    # Every row must be a stored transition: G(l') is +1 or -1, never 0.
    assert torch.all(batch.g_next.abs() == 1.0), batch.g_next.unique()


def test_seed_member_routes_like_add() -> None:
    replay = SafetyReplay([True, False], capacity=10, spec=SPEC)
    g = np.array([1, -1, 1, 1, -1, 1], dtype=np.float32)
    items = {
        "states": np.stack([np.arange(6) * 0.01, np.zeros(6)], axis=1).astype(np.float32),
        "locations": np.zeros(6, dtype=np.int64),
        "actions": np.array([0, 1, 0, 1, 0, 1]),
        "g_next": g,
        "next_states": np.zeros((6, 2), dtype=np.float32),
        "next_locations": (g < 0).astype(np.int64),
    }
    record = Transitions.from_columns(items)
    np.testing.assert_array_equal(record.g_next(SPEC.monitor), g)  # G(l') from the monitor
    replay.seed_member(0, record)
    replay.seed_member(1, record)
    assert replay.safe.size.tolist() == [4, 6]
    assert replay.unsafe.size.tolist() == [2, 0]
    np.testing.assert_array_equal(replay.unsafe.contents(0)["actions"], [1, 0])
    np.testing.assert_allclose(replay.unsafe.contents(0)["states"][:, 0], [0.01, 0.04])
    np.testing.assert_array_equal(replay.safe.contents(1)["g_next"], g)
    # Seeded items are encoded exactly as added ones.
    other = SafetyReplay([True, False], capacity=10, spec=SPEC)
    for t in range(6):
        other.add({f: torch.as_tensor(np.stack([items[f][t]] * 2)) for f in items})
    for ring, ring2 in ((replay.safe, other.safe), (replay.unsafe, other.unsafe)):
        for k in range(2):
            for f, v in ring.contents(k).items():
                np.testing.assert_array_equal(v, ring2.contents(k)[f])


def test_core_returns_the_newest_items_of_each_buffer() -> None:
    replay = SafetyReplay([True], capacity=4, spec=SPEC)
    for t in range(6):
        replay.add(transition(1, [1.0], tag=t))
    for t in range(3):
        replay.add(transition(1, [-1.0], tag=10 + t))
    core = replay.core(0, max_per_buffer=100)
    assert tuple(core.safe.columns()) == NAMES
    np.testing.assert_array_equal(core.safe.states[:, 0], [2, 3, 4, 5])  # capacity 4
    np.testing.assert_array_equal(core.unsafe.states[:, 0], [10, 11, 12])
    np.testing.assert_array_equal(core.unsafe.next_locations, [1, 1, 1])
    assert len(core) == 7
    small = replay.core(0, max_per_buffer=2)
    np.testing.assert_array_equal(small.safe.states[:, 0], [4, 5])
    np.testing.assert_array_equal(small.unsafe.states[:, 0], [11, 12])
    merged = small.merged()
    np.testing.assert_array_equal(merged.g_next(SPEC.monitor), [1, 1, -1, -1])
    np.testing.assert_array_equal(merged.to_unsafe(SPEC.monitor), [False, False, True, True])


def test_reservoir_keeps_a_uniform_sample_of_everything_offered() -> None:
    # Algorithm R: after 4 000 items into a buffer of 200, each item survives with
    # probability 200 / 4 000, early ones as likely as late ones (FIFO keeps only the last).
    fields = {"x": ((), torch.float32)}
    ring = RingBuffer([200, 200], fields, reservoir=[True, False])
    gen = MemberRandom(0, [0, 1])
    for i in range(4_000):
        ring.add({"x": torch.tensor([float(i), float(i)])}, generator=gen)
    kept = ring.contents(0)["x"]
    assert ring.size.tolist() == [200, 200] and ring.seen.tolist() == [4_000, 4_000]
    assert len(np.unique(kept)) == 200
    early = (kept < 2_000).mean()
    assert 0.38 < early < 0.62  # about half from the first half (sd of the share: 0.035)
    np.testing.assert_array_equal(np.sort(ring.contents(1)["x"]), np.arange(3_800, 4_000))


def test_reservoir_in_bulk_matches_the_rule_of_single_adds() -> None:
    fields = {"x": ((), torch.float32)}
    bulk = RingBuffer([200], fields, reservoir=True)
    gen = MemberRandom(1, [0])
    for start in range(0, 20_000, 1000):
        bulk.extend_member(0, {"x": np.arange(start, start + 1000, dtype=np.float32)}, gen)
    kept = bulk.contents(0)["x"]
    assert int(bulk.size[0]) == 200 and int(bulk.seen[0]) == 20_000
    assert len(np.unique(kept)) == 200
    assert 0.35 < (kept < 10_000).mean() < 0.65
    with pytest.raises(ValueError, match="generator"):
        bulk.extend_member(0, {"x": np.zeros(5, np.float32)})
