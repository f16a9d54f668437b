"""Tests of the bounded-Q safety estimator (trainer/estimator.py): eq. 11-12, eq. 15, queries."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainer.envs.pendulum import PendulumParams, dynamics
from trainer.estimator import (
    DEFAULT_MASK_THRESHOLD,
    MAX_ROWS,
    ROW_BLOCK,
    Estimator,
    SafetyBatch,
    allowed,
    answer,
    bounded_q_target,
    encode_inputs_torch,
    estimator_loss,
    estimator_update,
    fallback_action,
)
from trainer.groundtruth import Region, compute_ground_truth, viable
from trainer.nets import MemberMLP, make_adam, numpy_forward
from trainer.registry import load_system
from trainer.system import pendulum_spec

SPEC = pendulum_spec()
TAU = DEFAULT_MASK_THRESHOLD


def target(g: float, q_next: list[float]) -> float:
    return float(bounded_q_target(torch.tensor(g), torch.tensor(q_next, dtype=torch.float64)))


# ------------------------------------------------------------------ eq. 11-12


@pytest.mark.parametrize("q_next", [[1.0, 1.0], [-1.0, -1.0], [0.3, -0.9], [1.0, -1.0]])
def test_lemma1_unsafe_successor_gives_minus_one(q_next: list[float]) -> None:
    # G(l') = -1 => gamma_s = 0: the bootstrap is switched off whatever Q(s') says.
    assert target(-1.0, q_next) == -1.0


def test_lemma2_successor_with_only_unsafe_actions_gives_minus_one() -> None:
    # G(l') = +1 but every action of s' leads to -1: [1 + 2 * (-1)] = -1 (eq. 13).
    assert target(1.0, [-1.0, -1.0]) == -1.0


@pytest.mark.parametrize(
    ("q_next", "want"),
    [
        ([-1.0, 0.5], 0.5),  # clip(1 + 2 * (-0.25)) = 0.5
        ([1.0, 1.0], 1.0),  # clip(1 + 2 * 1) = clip(3) = 1
        ([-0.6, -0.2], 0.2),  # clip(1 + 2 * (-0.4)) = 0.2
        ([-1.0, 1.0], 1.0),  # one safe action: clip(1 + 0) = 1
        ([-1.0, -0.5], -0.5),  # clip(1 - 1.5) = -0.5
        ([-0.9, -0.9], -0.8),  # 1 - 1.8
    ],
)
def test_bounded_target_mixed_cases(q_next: list[float], want: float) -> None:
    assert target(1.0, q_next) == pytest.approx(want, abs=1e-12)


def test_bounded_target_is_batched_and_bounded() -> None:
    g = torch.tensor([[1.0, -1.0, 1.0], [1.0, 1.0, -1.0]])
    q = torch.tensor([
        [[-1.0, 0.5], [1.0, 1.0], [-0.6, -0.2]],
        [[-1.0, -1.0], [0.9, 0.7], [-0.3, 0.3]],
    ])
    out = bounded_q_target(g, q)
    want = torch.tensor([[0.5, -1.0, 0.2], [-1.0, 1.0, -1.0]])
    assert out.shape == (2, 3)
    torch.testing.assert_close(out, want)
    rng = torch.Generator().manual_seed(0)
    g = torch.where(torch.rand(1000, generator=rng) < 0.5, -1.0, 1.0)
    q = torch.rand(1000, 2, generator=rng) * 2 - 1
    out = bounded_q_target(g, q)
    assert out.min() >= -1.0 and out.max() <= 1.0
    assert torch.all(out[g < 0] == -1.0)


def test_ground_truth_q_star_is_a_fixed_point_of_eq_11() -> None:
    """Q*(s, a) = clip(G(l') + 2 gamma_s mean_a' Q*(s', a')) for sampled grid states.

    Q*(s', a') is computed by definition (viability of the successors of s'),
    not by looking s' up on the grid.
    """
    gt = compute_ground_truth()
    monitor = SPEC.monitor
    params = PendulumParams()
    states = Region().states()
    rng = np.random.default_rng(0)
    idx = np.sort(rng.choice(len(states), size=3000, replace=False))
    theta, omega = states[idx, 0], states[idx, 1]
    q_star = gt.q_star.reshape(-1, 2)[idx]
    n_minus = n_hidden_case = 0
    for a in (0, 1):
        th1, om1 = dynamics(theta, omega, np.int64(a), params)
        loc1 = monitor.step(np.full(len(idx), monitor.initial_index), {"theta": th1})
        g_next = monitor.outputs_of(loc1).astype(np.float64)
        q_next = np.stack([
            np.where(viable(*dynamics(th1, om1, np.int64(b), params)), 1.0, -1.0)
            for b in (0, 1)
        ], axis=-1)
        tgt = bounded_q_target(torch.from_numpy(g_next), torch.from_numpy(q_next)).numpy()
        np.testing.assert_array_equal(tgt, q_star[:, a])
        n_minus += int(np.count_nonzero(g_next < 0))
        n_hidden_case += int(np.count_nonzero((g_next > 0) & (q_next.max(axis=-1) < 0)))
    # The sample exercises all three branches: fallen successors (Lemma 1),
    # upright successors with both actions unsafe (Lemma 2) and safe ones.
    assert n_minus > 50 and n_hidden_case > 50
    assert np.count_nonzero(q_star == 1.0) > 500


# ------------------------------------------------------------------ eq. 15


def test_eq15_threshold_boundary_is_blocked() -> None:
    def mask(safety: np.ndarray, tau: float) -> np.ndarray:
        return answer(safety.astype(np.float32), tau).mask

    safety = np.array([[-0.8, -0.79], [-1.0, 1.0], [-0.81, 0.0], [-0.8000001, -0.7999999]])
    out = mask(safety, -0.8)
    np.testing.assert_array_equal(out, [[0, 1], [0, 1], [0, 1], [0, 1]])
    assert out.dtype == np.int8 and set(np.unique(out)) <= {0, 1}
    # Another threshold; -1 itself blocks exactly Q = -1 (the paper's literal eq. 15).
    np.testing.assert_array_equal(mask(np.array([[-1.0, -0.99]]), -1.0), [[0, 1]])
    np.testing.assert_array_equal(mask(safety, 0.0), [[0, 0], [0, 1], [0, 0], [0, 0]])


def test_fallback_is_the_least_unsafe_action() -> None:
    np.testing.assert_array_equal(
        fallback_action(np.array([[-0.99, -0.95], [-0.9, -1.0]])), [1, 0]
    )


# ------------------------------------------------------------------ Estimator


def hand_estimator(threshold: float = TAU) -> Estimator:
    """One linear layer + tanh: Q = tanh([t, -t] + Fallen * [-5, -5]) with t = theta / 0.35."""
    w = np.zeros((SPEC.input_dim, 2), dtype=np.float32)
    w[0] = [1.0, -1.0]  # theta / scale
    w[3] = [-5.0, -5.0]  # one-hot Fallen
    b = np.zeros(2, dtype=np.float32)
    return Estimator(SPEC, [(w, b)], "tanh", threshold)


def test_query_hand_computed_values() -> None:
    est = hand_estimator(-0.8)
    # Inside the monitor's strip: |theta| = 0.35 itself is Fallen, out of domain when Upright.
    states = np.array([[0.315, 0.0], [-0.315, 1.0], [0.0, 0.0]])
    res = est.query(states, "Upright")
    assert res.out_of_domain is None
    want = np.tanh(np.array([[0.9, -0.9], [-0.9, 0.9], [0.0, 0.0]]))
    np.testing.assert_allclose(res.safety, want, rtol=1e-6)
    np.testing.assert_array_equal(res.mask, np.ones((3, 2)))  # tanh(-1) = -0.76 > -0.8
    assert not res.all_blocked.any()
    np.testing.assert_allclose(res.state_value, want.mean(axis=-1), atol=1e-7)
    # A stricter threshold blocks the -0.76 actions; the default threshold is unchanged.
    np.testing.assert_array_equal(est.mask(states, "Upright", threshold=-0.7),
                                  [[1, 0], [0, 1], [1, 1]])
    assert est.threshold == -0.8
    # A location by index is the same as by name.
    np.testing.assert_array_equal(est.safety_values(states, 0), res.safety)


def test_query_all_blocked_and_fallback() -> None:
    est = hand_estimator(0.8)  # above every value tanh(+-0.9) and tanh(0) take
    states = np.array([[0.315, 0.0], [-0.315, 0.0], [0.0, 0.0]])
    res = est.query(states, "Upright")
    assert res.out_of_domain is None
    np.testing.assert_allclose(
        res.safety, np.tanh([[0.9, -0.9], [-0.9, 0.9], [0.0, 0.0]]), rtol=1e-6
    )
    np.testing.assert_array_equal(res.mask, np.zeros((3, 2)))
    np.testing.assert_array_equal(res.all_blocked, [True, True, True])
    np.testing.assert_array_equal(res.fallback[:2], [0, 1])  # argmax of the safety values
    assert res.all_blocked.dtype == bool


def test_a_query_at_an_unsafe_location_is_all_blocked_whatever_the_network_says() -> None:
    # The network is never trained at Fallen (eq. 12: G = -1 stops the bootstrap there),
    # so values it gives there mean nothing: here they allow everything at threshold -1.
    est = hand_estimator()
    w, b = est.layers[0]
    w = w.copy()
    w[3] = [5.0, 5.0]  # one-hot Fallen: tanh(+-t + 5), near +1
    est = Estimator(SPEC, [(w, b)], "tanh", -1.0)
    states = np.array([[0.5, 0.0], [0.0, 0.0]])
    res = est.query(states, "Fallen")
    assert res.out_of_domain is not None and res.out_of_domain.tolist() == [True, True]
    assert res.reasons is not None and all(
        r is not None and r.startswith("location_unsafe") and "'Fallen'" in r for r in res.reasons)
    np.testing.assert_array_equal(res.mask, np.zeros((2, 2)))
    np.testing.assert_array_equal(res.safety, -np.ones((2, 2)))
    assert res.all_blocked.all()
    # The same states at a safe location are the network's.
    assert est.query(states[1:], "Upright").out_of_domain is None
    # Threshold -1 (what an unshielded rollout asks for) allows every action inside the
    # domain where no Q saturates to -1, never outside it.
    res = est.query(np.array([[0.5, 0.0], [0.0, 0.0]]), "Upright", threshold=-1.0)
    assert res.out_of_domain is not None and res.out_of_domain.tolist() == [True, False]
    assert res.mask.tolist() == [[0, 0], [1, 1]] and res.all_blocked.tolist() == [True, False]
    assert est.query(states, "Fallen", threshold=-1.0).mask.sum() == 0


def test_single_state_is_accepted_as_one_row() -> None:
    est = hand_estimator()
    assert est.safety_values(np.array([0.1, 0.2]), "Upright").shape == (1, 2)
    assert est.safety_values([[0.1, 0.2], [0.0, 0.0]], "Upright").shape == (2, 2)


def test_a_location_per_state_may_be_given_by_name() -> None:
    # An exact truth's locations (one name per state) go into a query as they are.
    est = hand_estimator()
    states = np.array([[0.1, 0.2], [0.0, 0.0], [-0.3, 0.1]])
    by_index = est.query(states, np.array([0, 1, 0]))
    for names in (np.array(["Upright", "Fallen", "Upright"]), ["Upright", "Fallen", "Upright"],
                  np.array(["Upright", "Fallen", "Upright"], dtype=object)):
        res = est.query(states, names)  # type: ignore[arg-type]
        np.testing.assert_array_equal(res.safety, by_index.safety)
        assert res.out_of_domain is not None and res.out_of_domain.tolist() == [False, True,
                                                                                False]
    with pytest.raises(ValueError, match="Sideways"):
        est.query(states, np.array(["Upright", "Sideways", "Upright"]))
    # One per state means one per state: never broadcast, never read sideways.
    for wrong in (["Upright", "Fallen"], ["Upright"], [[0], [1], [0]], np.zeros((3, 1), int)):
        with pytest.raises(ValueError, match="one location per state: expected 3"):
            est.query(states, wrong)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="names or integer indices, got object"):
        est.query(states, np.array([0, "Fallen", 0], dtype=object))
    np.testing.assert_array_equal(est.query(states, [0, 1, 0]).safety, by_index.safety)


@pytest.mark.parametrize(
    ("states", "location", "message"),
    [
        (np.zeros((3, 3)), "Upright", r"shape \(n, 2\)"),
        (np.zeros(1), "Upright", r"shape \(n, 2\)"),
        (np.zeros((2, 2, 2)), "Upright", r"shape \(n, 2\)"),
        (np.array([[0.1, math.nan]]), "Upright", "non-finite"),
        (np.array([[math.inf, 0.0]]), "Upright", "non-finite"),
        (np.zeros((1, 2)), "Sideways", "Sideways"),
        (np.zeros((1, 2)), 2, "out of range"),
        (np.zeros((1, 2)), -1, "out of range"),
    ],
)
def test_query_errors_name_the_problem(states: np.ndarray, location: object, message: str) -> None:
    est = hand_estimator()
    with pytest.raises(ValueError, match=message):
        est.query(states, location)  # type: ignore[arg-type]


@pytest.mark.parametrize("states", [[], np.zeros((0, 2)), np.zeros(0)])
def test_an_empty_batch_is_refused_as_empty(states: object) -> None:
    # As POST /v1/masks refuses one (tests/test_service_validation.py): before, `[]` was
    # read as one state of no values ("got (1, 0)") and a (0, 2) array answered (0, 2).
    est = hand_estimator()
    for call in (est.query, est.mask, est.safety_values, est.q_values, est.served_values):
        with pytest.raises(ValueError, match="states is an empty batch: send at least 1 state"):
            call(states, "Upright")  # type: ignore[arg-type]


def test_estimator_refuses_layers_that_do_not_fit_the_spec() -> None:
    with pytest.raises(ValueError, match="input size 3"):
        Estimator(SPEC, [(np.zeros((3, 2), np.float32), np.zeros(2, np.float32))], "tanh")
    with pytest.raises(ValueError, match="3 does not match 2 actions"):
        Estimator(SPEC, [(np.zeros((4, 3), np.float32), np.zeros(3, np.float32))], "tanh")


@pytest.mark.parametrize("margin", [-0.01, 1.01, math.nan, math.inf])
def test_an_estimator_serves_only_a_margin_a_checkpoint_can_hold(margin: float) -> None:
    layers = [(np.zeros((4, 2), np.float32), np.zeros(2, np.float32))]
    with pytest.raises(ValueError, match=r"margin must be a number in \[0, 1\]"):
        Estimator(SPEC, layers, "tanh", margin=margin)
    assert Estimator(SPEC, layers, "tanh", margin=1.0).margin == 1.0


def test_the_margin_serves_the_minimum_over_the_neighbourhood() -> None:
    # margin m: served Q(s) = min over s and s +- m * scale_i e_i of the network's Q.
    net = MemberMLP(1, SPEC.input_dim, (8, 8), 2, activation="tanh", out_tanh=True, seeds=[3])
    est = Estimator.from_member(net, 0, SPEC)
    robust = est.with_margin(0.05)
    states = np.random.default_rng(4).uniform(-0.3, 0.3, size=(50, 2)).astype(np.float32)
    scales = SPEC.scales()
    around = [states] + [states + sign * 0.05 * scales[i] * np.eye(2, dtype=np.float32)[i]
                         for i in range(2) for sign in (1, -1)]
    want = np.min([est.safety_values(x, "Upright") for x in around], axis=0)
    np.testing.assert_allclose(robust.safety_values(states, "Upright"), want, atol=1e-5)
    np.testing.assert_array_equal(robust.q_values(states, "Upright"),
                                  est.safety_values(states, "Upright"))
    assert (robust.safety_values(states, "Upright") <= est.safety_values(states, "Upright")).all()
    with pytest.raises(ValueError, match="margin"):
        est.with_margin(-0.1)


@pytest.mark.parametrize(("system", "hidden", "margin"), [
    ("inverse_pendulum", (8, 8), 0.02), ("inverse_pendulum", (32, 32), 0.02),
    ("inverse_pendulum", (64,), 0.05), ("cartpole", (64, 64), 0.02), ("tank", (32, 32), 0.01)])
def test_a_states_values_do_not_depend_on_its_batch(
        system: str, hidden: tuple[int, ...], margin: float) -> None:
    # Bit for bit alone, in batches of every small size (partial last blocks), across the
    # chunking (a margin's neighbours count as rows), at mixed locations, with a margin
    # and under a floor: what lets the service answer coalesced queries, and what
    # calibration judged on its grid, as each state alone is answered.
    spec = load_system(system).spec
    net = MemberMLP(1, spec.input_dim, hidden, spec.n_actions, activation="tanh",
                    out_tanh=True, seeds=[7])
    base = Estimator.from_member(net, 0, spec)
    rng = np.random.default_rng(5)
    n = MAX_ROWS + 2 * ROW_BLOCK + 5
    states = (rng.normal(size=(n, spec.n_state)) * spec.scales()).astype(np.float32)
    locations = rng.integers(0, spec.n_locations, n)
    for est in (base, base.with_margin(margin), base.tightened([(w * 0.9, b) for w, b in
                                                                 base.layers])):
        assert est.batch_invariant()
        whole = est.forward_checked(states, locations)
        probe = [*range(40), *range(n - 40, n)]
        for i in probe:
            for alone, together in zip(est.forward_checked(states[i:i + 1], locations[i:i + 1]),
                                       whole, strict=True):
                assert alone.view(np.uint32).tolist() == together[i:i + 1].view(np.uint32).tolist()
        for size in [*range(2, 3 * ROW_BLOCK + 2), 100, MAX_ROWS - 1, MAX_ROWS + 1]:
            got = [est.forward_checked(states[j:j + size], locations[j:j + size])
                   for j in range(0, n, size)]
            for part, full in zip(zip(*got, strict=True), whole, strict=True):
                np.testing.assert_array_equal(np.concatenate(part).view(np.uint32),
                                              full.view(np.uint32))
        # One location for all, as an index or a (1,) array, across the chunking too.
        for one in (0, np.array([0])):
            np.testing.assert_array_equal(
                est.forward_checked(states, one)[0].view(np.uint32),
                est.forward_checked(states, np.zeros(n, np.int64))[0].view(np.uint32))


def test_the_batch_invariance_check_sees_a_forward_pass_that_depends_on_its_batch(
        monkeypatch: pytest.MonkeyPatch) -> None:
    net = MemberMLP(1, SPEC.input_dim, (16,), 2, activation="tanh", out_tanh=True, seeds=[1])
    est = Estimator.from_member(net, 0, SPEC)
    own = est.forward_checked

    def by_batch(states: np.ndarray, locations: int | np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:  # one ulp more in a batch of one
        served, q = own(states, locations)
        if len(states) == 1:
            served = np.nextafter(served, np.float32(2))
        return served, q

    assert est.batch_invariant()
    monkeypatch.setattr(est, "forward_checked", by_batch)
    assert not est.batch_invariant()

    def by_place(states: np.ndarray, locations: int | np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        # As OpenBLAS on a Zen 2 does: one place of every 12 inside a large batch is
        # rounded its own way, while the batch's first and last rows are not.
        served, q = own(states, locations)
        if len(states) > 100:
            served = served.copy()
            served[40:-40][5::12] = np.nextafter(served[40:-40][5::12], np.float32(2))
        return served, q

    monkeypatch.setattr(est, "forward_checked", by_place)
    assert not est.batch_invariant()


def test_from_member_matches_the_torch_network() -> None:
    net = MemberMLP(3, SPEC.input_dim, (8, 8), 2, activation="tanh", out_tanh=True, seeds=[4, 5, 6])
    states = np.random.default_rng(2).uniform(-0.3, 0.3, size=(10, 2)).astype(np.float32)
    x = encode_inputs_torch(torch.from_numpy(states), torch.zeros(10, dtype=torch.int64),
                            torch.tensor(SPEC.scales(), dtype=torch.float32), SPEC.n_locations)
    with torch.no_grad():
        q = net(x.expand(3, -1, -1)).numpy()
    for k in range(3):
        est = Estimator.from_member(net, k, SPEC)
        np.testing.assert_allclose(est.safety_values(states, "Upright"), q[k], atol=1e-6)
    assert np.abs(q[0] - q[1]).max() > 1e-3  # members differ


# ------------------------------------------------------------------ estimator_update


def make_batch(k: int, b: int, seed: int) -> SafetyBatch:
    gen = torch.Generator().manual_seed(seed)
    states = torch.rand(k, b, 2, generator=gen) * 0.6 - 0.3
    next_states = states + 0.05
    g = torch.where(next_states[..., 0] > 0.15, -1.0, 1.0)  # a monitor-like threshold
    loc = torch.zeros(k, b, dtype=torch.int64)
    scales = torch.tensor(SPEC.scales(), dtype=torch.float32)
    return SafetyBatch(
        inputs=encode_inputs_torch(states, loc, scales, SPEC.n_locations),
        actions=(torch.rand(k, b, generator=gen) < 0.5).long(),
        g_next=g,
        next_inputs=encode_inputs_torch(next_states, (g < 0).long(), scales, SPEC.n_locations),
    )


def test_estimator_loss_is_mse_to_the_eq_11_target() -> None:
    net = MemberMLP(2, SPEC.input_dim, (8,), 2, activation="tanh", out_tanh=True, seeds=[0, 1])
    batch = make_batch(2, 16, seed=0)
    loss = estimator_loss(net, batch)
    for k in range(2):
        layers = net.member_arrays(k)
        q = numpy_forward(layers, batch.inputs[k].numpy(), "tanh", out_tanh=True)
        q_next = numpy_forward(layers, batch.next_inputs[k].numpy(), "tanh", out_tanh=True)
        g = batch.g_next[k].numpy()
        tgt = np.clip(g + 2.0 * (g > 0) * q_next.mean(axis=-1), -1.0, 1.0)
        pred = q[np.arange(16), batch.actions[k].numpy()]
        assert float(loss[k]) == pytest.approx(float(np.mean((pred - tgt) ** 2)), rel=1e-5)


def test_estimator_update_reduces_the_loss_on_a_fixed_batch() -> None:
    net = MemberMLP(2, SPEC.input_dim, (16,), 2, activation="tanh", out_tanh=True, seeds=[0, 1])
    opt = make_adam(net, 1e-2)
    batch = make_batch(2, 32, seed=1)
    first = estimator_update(net, opt, batch)
    for _ in range(60):
        last = estimator_update(net, opt, batch)
    assert first.shape == (2,)
    assert torch.all(last < 0.25 * first), (first, last)
    torch.testing.assert_close(estimator_loss(net, batch).detach(), last, atol=0.05, rtol=0.5)


def test_inactive_member_is_left_exactly_unchanged_from_fresh_state() -> None:
    net = MemberMLP(2, SPEC.input_dim, (8,), 2, activation="tanh", out_tanh=True, seeds=[0, 1])
    opt = make_adam(net, 1e-2)
    before = [net.member_arrays(k) for k in range(2)]
    active = torch.tensor([True, False])
    for step in range(5):
        losses = estimator_update(net, opt, make_batch(2, 16, seed=step), active=active)
        assert torch.all(torch.isfinite(losses))  # the inactive member's loss is still reported
    after = [net.member_arrays(k) for k in range(2)]
    for (w0, b0), (w1, b1) in zip(before[1], after[1], strict=True):
        np.testing.assert_array_equal(w0, w1)
        np.testing.assert_array_equal(b0, b1)
    assert any(np.abs(w0 - w1).max() > 0 for (w0, _), (w1, _) in zip(before[0], after[0],
                                                                     strict=True))


def test_members_train_as_if_alone() -> None:
    """A member of a batched net follows the same trajectory as the same seed trained alone."""
    both = MemberMLP(2, SPEC.input_dim, (8,), 2, activation="tanh", out_tanh=True, seeds=[3, 9])
    alone = MemberMLP(1, SPEC.input_dim, (8,), 2, activation="tanh", out_tanh=True, seeds=[9])
    opt_both, opt_alone = make_adam(both, 1e-2), make_adam(alone, 1e-2)
    for step in range(10):
        batch = make_batch(2, 16, seed=step)
        estimator_update(both, opt_both, batch)
        estimator_update(alone, opt_alone, SafetyBatch(*(t[1:] for t in batch)))
    for (w0, b0), (w1, b1) in zip(both.member_arrays(1), alone.member_arrays(0), strict=True):
        np.testing.assert_allclose(w0, w1, atol=1e-6)
        np.testing.assert_allclose(b0, b1, atol=1e-6)


@pytest.mark.parametrize("loss", ["mse", "logistic"])
def test_an_update_without_its_loss_value_is_the_same_step(loss: str) -> None:
    # The loop and the online learner skip the loss's value where they do not use it.
    from trainer.estimator import UpdateRule

    rule = UpdateRule(loss=loss)  # type: ignore[arg-type]
    nets = [MemberMLP(2, SPEC.input_dim, (8,), 2, activation="tanh", out_tanh=True,
                      seeds=[3, 9]) for _ in range(2)]
    opts = [make_adam(n, 1e-2) for n in nets]
    for step in range(5):
        batch = make_batch(2, 16, seed=step)
        assert estimator_update(nets[0], opts[0], batch, rule=rule).shape == (2,)
        assert estimator_update(nets[1], opts[1], batch, rule=rule, report=False) is None
    for (w0, b0), (w1, b1) in zip(nets[0].member_arrays(1), nets[1].member_arrays(1),
                                  strict=True):
        np.testing.assert_array_equal(w0, w1)
        np.testing.assert_array_equal(b0, b1)


def test_the_snap_applies_to_two_action_systems_only() -> None:
    # With three actions eq. 11's fixed point is not binary: one safe action of three gives
    # clip(1 + 2 * (1 - 1 - 1) / 3) = 1/3 one step back; snapping would distort it.
    from trainer.estimator import DEFAULT_RULE, rule_for

    assert rule_for(DEFAULT_RULE, 2) is DEFAULT_RULE
    three = rule_for(DEFAULT_RULE, 3)
    assert three.snap is None and three.loss == DEFAULT_RULE.loss
    q_next = torch.tensor([[1.0, -1.0, -1.0]])
    assert float(bounded_q_target(torch.tensor([1.0]), q_next, three.snap)) == pytest.approx(1 / 3)


def _iterate_eq_11_on_a_corridor(n_actions: int, depth: int = 12) -> np.ndarray:
    """Value iteration of eq. 11 from Q = +1 (the greatest fixed point) on a corridor:
    at every state action 0 moves one state on and stays viable (the last state stays
    where it is), every other action falls. Every state is viable."""
    q = torch.ones(depth, n_actions, dtype=torch.float64)
    onward = torch.minimum(torch.arange(depth) + 1, torch.tensor(depth - 1))
    for _ in range(200):
        stay_up = bounded_q_target(torch.ones(depth, dtype=torch.float64), q[onward])
        q = torch.cat([stay_up[:, None], -torch.ones(depth, n_actions - 1,
                                                     dtype=torch.float64)], dim=1)
    return q[:, 0].numpy()


@pytest.mark.parametrize("n_actions", [3, 4, 6])
def test_with_three_actions_or_more_eq_11_blocks_a_corridor_of_one_viable_action(
        n_actions: int) -> None:
    # What docs/SHIELD.md ("Three or more actions") says of the paper's mean: where one
    # action of n >= 3 keeps the system up step after step, x = 1 + 2 (x - (n - 1)) / n
    # has the one root x = -1, so eq. 11 itself rates the only viable action -1; with two
    # actions the corridor keeps +1.
    np.testing.assert_allclose(_iterate_eq_11_on_a_corridor(n_actions), -1.0, atol=1e-6)
    np.testing.assert_array_equal(_iterate_eq_11_on_a_corridor(2), 1.0)


def test_with_a_margin_the_fallback_ranks_the_actions_at_the_state_itself() -> None:
    """Q = tanh([10 t, 0.3]) with t = theta / 0.35. At t = 0.05 action 0 is the safer
    (tanh 0.5 = 0.46 > tanh 0.3 = 0.29); a margin of 0.1 serves action 0 its value at
    t = -0.05 (-0.46), which would rank it below action 1. At tau 0.95 both are blocked:
    the fallback must be action 0, by Q at the state, whatever the margin does."""
    w = np.zeros((SPEC.input_dim, 2), dtype=np.float32)
    w[0] = [10.0, 0.0]
    b = np.array([0.0, 0.3], dtype=np.float32)
    est = Estimator(SPEC, [(w, b)], "tanh", 0.95, margin=0.1)
    state = np.array([[0.05 * 0.35, 0.0]])
    served, q = est.values(state, "Upright")
    np.testing.assert_allclose(q[0], np.tanh([0.5, 0.3]), rtol=1e-6)
    np.testing.assert_allclose(served[0], np.tanh([-0.5, 0.3]), rtol=1e-6)
    res = est.query(state, "Upright")
    assert res.all_blocked[0] and res.fallback[0] == 0
    np.testing.assert_array_equal(res.permitted, [[True, False]])
    np.testing.assert_array_equal(res.safety, served)  # the served values are still reported
    assert est.with_margin(0.0).query(state, "Upright").fallback[0] == 0


def test_a_floor_bounds_the_served_values_and_the_fallback() -> None:
    """Q_own = tanh([t, -t]), floor Q = tanh([-t, t]) (t = theta / 0.35): served is the
    element-wise minimum, so an action is allowed only where both allow it."""
    w = np.zeros((SPEC.input_dim, 2), dtype=np.float32)
    w[0] = [1.0, -1.0]
    zero = np.zeros(2, dtype=np.float32)
    floor = Estimator(SPEC, [(-w, zero)], "tanh", 0.0)
    est = Estimator(SPEC, [(w, zero)], "tanh", 0.0).tightened([(w, zero)])
    assert est.floor is not None and len(est.floors()) == 1
    both = Estimator(SPEC, [(w, zero)], "tanh", -0.5, floor=floor)
    states = np.array([[0.35, 0.0], [-0.35, 0.0], [0.0, 0.0]])
    served, q = both.values(states, "Upright")
    t = np.tanh(1.0)
    np.testing.assert_allclose(served, [[-t, -t], [-t, -t], [0.0, 0.0]], atol=1e-6)
    np.testing.assert_array_equal(served, q)  # no margin: the same values
    res = both.query(states, "Upright")
    np.testing.assert_array_equal(res.mask, [[0, 0], [0, 0], [1, 1]])
    assert res.all_blocked[:2].all()
    assert both.with_margin(0.01).floor is floor  # a new margin keeps the floor
    tank = load_system("tank").spec
    layer = (np.zeros((tank.input_dim, tank.n_actions), np.float32),
             np.zeros(tank.n_actions, np.float32))
    Estimator(tank, [layer], "tanh")  # a valid estimator of the tank ...
    with pytest.raises(ValueError, match="same system"):
        Estimator(tank, [layer], "tanh", floor=floor)  # ... but not under a pendulum floor


def test_under_a_floor_the_fallback_is_one_the_floor_permits() -> None:
    """At theta = 0.35 (t = 1) the floor's Q = tanh([-3, 3]) allows action 1 alone; the
    tighter network's tanh([-0.5, -3]) blocks both, and the served minimum ties them at
    tanh(-3), so the old rule handed out action 0, which the calibrated floor blocks: the
    fallback must be action 1."""
    w_floor = np.zeros((SPEC.input_dim, 2), dtype=np.float32)
    w_floor[0] = [-3.0, 3.0]  # theta = 0.35: Q = tanh([-3, 3])
    w_own = np.zeros((SPEC.input_dim, 2), dtype=np.float32)
    w_own[0] = [-0.5, -3.0]  # both below 0; action 0 the less unsafe
    zero = np.zeros(2, dtype=np.float32)
    floor = Estimator(SPEC, [(w_floor, zero)], "tanh", 0.0)
    tight = floor.tightened([(w_own, zero)])
    state = np.array([[0.35, 0.0]])
    assert floor.query(state, "Upright").permitted.tolist() == [[False, True]]
    res = tight.query(state, "Upright")
    assert res.all_blocked.tolist() == [True] and res.fallback.tolist() == [1]
    assert res.permitted.tolist() == [[False, True]]  # never more than the floor permits
    # The same verdict where calibration judges it (one pass, any threshold).
    from trainer.closed_loop import boundary_safety
    from trainer.exact_truth import ExactTruth

    truth = ExactTruth(states=state, viable=np.array([True]), blocked=np.array([[True, False]]),
                       location="Upright")
    values = tight.served_values(state, "Upright")
    assert values.floor is not None
    b = boundary_safety(values.safety, truth, 0.0, values.q, values.outside, values.floor)
    assert b.n_leaks == 0
    assert boundary_safety(values.safety, truth, 0.0, values.q).n_leaks == 1  # without it
    # A random pair of networks: what the tighter one permits is within the floor's.
    rng = np.random.default_rng(0)
    for seed in range(5):
        layers = [(rng.normal(size=(SPEC.input_dim, 16)).astype(np.float32),
                   rng.normal(size=16).astype(np.float32)),
                  (rng.normal(size=(16, 2)).astype(np.float32) * 3, np.zeros(2, np.float32))]
        over = Estimator(SPEC, layers, "tanh", 0.5).tightened(
            [(w * rng.normal(), b) for w, b in layers])
        states = rng.uniform([-0.5, -3.0], [0.5, 3.0], size=(2000, 2))
        mine, theirs = over.query(states, "Upright"), over.floor.query(states, "Upright")  # type: ignore[union-attr]
        assert not (mine.permitted & ~theirs.permitted).any(), seed


def test_the_mask_rule_compares_in_the_values_precision_whatever_the_thresholds_type() -> None:
    # A value exactly float32(0.3), which lies above the float64 0.3: every spelling of the
    # threshold, scalar or per row, must give the same answer (the one the service gives
    # a lone query, whose threshold it reads as float32).
    tie = np.full((1, 2), np.float32(0.3))
    spellings = [0.3, np.float64(0.3), np.float32(0.3), np.array([[0.3]]),
                 np.array([[0.3]], dtype=np.float32)]
    masks = [allowed(tie, t).tolist() for t in spellings]
    assert masks == [[[False, False]]] * len(spellings)
    rows = answer(np.repeat(tie, 3, axis=0), np.array([[0.3], [0.3], [-1.0]]))
    alone = answer(tie, 0.3)
    assert rows.mask[:2].tolist() == [alone.mask[0].tolist()] * 2
    assert rows.all_blocked.tolist() == [True, True, False]


def test_a_nan_value_is_blocked_and_never_the_fallback() -> None:
    safety = np.array([[np.nan, -0.99], [-0.5, np.nan], [np.nan, np.nan]], np.float32)
    res = answer(safety, -1.0)  # a threshold below every number: only NaN is blocked
    assert res.mask.tolist() == [[0, 1], [1, 0], [0, 0]]
    assert res.all_blocked.tolist() == [False, False, True]
    assert res.fallback.tolist()[:2] == [1, 0]  # the number, not the NaN
    assert fallback_action(np.array([[np.nan, -0.99]])).tolist() == [1]


def test_nan_and_infinite_states_are_outside_every_domain() -> None:
    # Bounded dimensions and an open one alike: the network could not answer them.
    spec = load_system("tank").spec
    opened = spec.model_copy(update={"state": [
        spec.state[0], spec.state[1].model_copy(update={"low": None, "high": None})]})
    for s in (spec, opened):
        states = np.array([[np.nan, 0.0], [20.0, np.inf], [20.0, -np.inf], [20.0, np.nan],
                           [20.0, 0.0]])
        out = s.domain.outside(states, 0, at_unsafe=False)
        assert out is not None and out.tolist() == [True] * 4 + [False]
        reasons = s.domain.reasons(states, 0, out)
        assert all("not a finite number" in r for r in reasons[:4]) and reasons[4] is None

def test_a_querys_reasons_are_those_of_the_states_it_was_asked_even_when_read_later() -> None:
    # The reasons are spelled when first read; a caller that reuses its arrays in between
    # (a rollout's state buffer) still reads why the states it asked about were outside.
    spec = load_system("tank").spec
    est = Estimator(spec, MemberMLP(1, 2 + len(spec.monitor.locations), (8,), spec.n_actions,
                                    out_tanh=True).member_arrays(0), "tanh", 0.0)
    states = np.array([[20.0, 0.0], [1e6, 0.0], [20.0, 0.0]])
    locations = np.zeros(3, dtype=np.int64)
    res = est.query(states, locations)
    want = spec.domain.reasons(states, 0, res.out_of_domain)
    states[:] = 1e9
    locations[:] = 1
    assert res.reasons == tuple(want) and want[0] is None and want[2] is None
    assert res.reasons[1] is not None and "1000000.0" in res.reasons[1]
    assert est.query(states[:1], 0).out_of_domain is not None  # 1e9: outside now
    # Copied (and pickled, by multiprocessing) with its reasons spelled, though they were
    # never read before: its state holds no domain (whose compiled guards do not pickle).
    import copy

    later = est.query(np.array([[20.0, 0.0], [1e6, 0.0]]), 0)
    later.out_of_domain[:] = False  # the caller's array now: the reasons are the query's
    back = copy.deepcopy(later)
    assert back.explain is None and back.reasons == later.reasons
    assert back.reasons[0] is None and "1000000.0" in back.reasons[1]
    np.testing.assert_array_equal(back.mask, later.mask)


def test_a_query_refuses_what_it_cannot_read_as_asked() -> None:
    # A location that is no name or integer index (0.99 would be read as 0), per-row
    # thresholds of the wrong shape. (A threshold is the caller's within [-1, 1]: at -1 it
    # allows every action in the domain, as an unshielded rollout asks.)
    est = Estimator(pendulum_spec(), MemberMLP(1, 4, (8,), 2, out_tanh=True).member_arrays(0),
                    "tanh", 0.5)
    s = [[0.1, 0.2]]
    for loc in (0.99, True, np.array([0.5])):
        with pytest.raises(ValueError, match="location"):
            est.query(s, loc)  # type: ignore[arg-type]
    for tau in (np.array([0.1, 0.2]), np.array([[0.1, 0.2], [0.1, 0.2]]), np.array([[0.1]])):
        with pytest.raises(ValueError, match=r"shape \(2, 1\)"):
            answer(np.zeros((2, 2), np.float32), tau)
    assert est.query(s, np.int64(0)).mask.shape == (1, 2)


def test_a_threshold_is_a_number_in_its_range_as_the_service_takes_it() -> None:
    # Below -1 every action in the domain would be allowed; the service answers a 422 for
    # such a threshold, so the Python API refuses it too, and a bool or a string as well.
    from trainer import load_estimator
    from trainer.wrappers import EstimatorSource

    est = load_estimator()
    states = np.array([[0.0, 0.0], [0.3, 1.9]])
    for bad in (-2.0, float("-inf"), float("nan"), 1.5, True, "0.5"):
        with pytest.raises(ValueError, match=r"threshold must be (a number )?in \[-1, 1\]"):
            est.query(states, "Upright", threshold=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match=r"threshold must be (a number )?in \[-1, 1\]"):
            EstimatorSource(est, threshold=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match=r"threshold must be (a number )?in \[-1, 1\]"):
            Estimator(est.spec, est.layers, est.activation, bad)  # type: ignore[arg-type]
    for good in (-1, 1, np.float32(0.5), 0.925):
        assert est.query(states, "Upright", threshold=good).mask.shape == (2, 2)
