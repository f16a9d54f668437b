"""Tests of the exact hidden-unsafe ground truth (trainer/groundtruth.py).

Besides hand-checked states, the dead rules are compared with an exhaustive
search over action sequences that uses nothing but ``dynamics`` (no
monotonicity argument), and the completeness certificate is run on a coarse
grid. Everything here runs in well under a second or two.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from trainer.envs.pendulum import PendulumParams, dynamics
from trainer.groundtruth import (
    Accuracy,
    GroundTruth,
    Region,
    blocked_accuracy,
    certify,
    check_monotonicity,
    compute_ground_truth,
    dead_steps,
    invariant_cells,
    monotonicity_margin,
    viable,
)

PARAMS = PendulumParams()
LIMIT = 0.35
COARSE = Region(n_theta=41, n_omega=41)


@pytest.fixture(scope="module")
def gt() -> GroundTruth:
    return compute_ground_truth()


def exhaustive_search(theta: float, omega: float, depth: int, cap: int = 1 << 16) -> int | None:
    """Search every action sequence of up to ``depth`` steps from one state.

    Level by level, keep every successor still in the strip (|theta| < limit)
    of every surviving prefix; no pruning other than leaving the strip.
    Returns the depth at which no prefix survives (all sequences have fallen),
    -1 if some sequence survives ``depth`` steps, or None if the tree grew
    past ``cap`` nodes at one level (undecided).
    """
    th = np.array([theta])
    om = np.array([omega])
    for d in range(1, depth + 1):
        children = [dynamics(th, om, np.int64(a), PARAMS) for a in (0, 1)]
        th = np.concatenate([c[0] for c in children])
        om = np.concatenate([c[1] for c in children])
        keep = np.abs(th) < LIMIT
        th, om = th[keep], om[keep]
        if th.size == 0:
            return d
        if th.size > cap:
            return None
    return -1


# --- proof precondition ------------------------------------------------------


def test_monotonicity_precondition_holds_for_default_params() -> None:
    margin = monotonicity_margin(PARAMS, LIMIT)
    # (m|g|(d/2)cos(0.35) - |F| d sin(0.35)) / I = 13.825 - 1.029
    assert margin == pytest.approx(14.715 * math.cos(0.35) - 3.0 * math.sin(0.35))
    assert margin > 0
    check_monotonicity(PARAMS, LIMIT)


def test_monotonicity_violation_raises() -> None:
    strong = PendulumParams(force=100.0)  # force term beats gravity's slope
    assert monotonicity_margin(strong, LIMIT) < 0
    with pytest.raises(ValueError, match="order-preserving"):
        check_monotonicity(strong, LIMIT)
    with pytest.raises(ValueError):
        viable(0.0, 0.0, strong)
    with pytest.raises(ValueError):
        check_monotonicity(PARAMS, 2.0)  # cos < 0 inside the strip


def test_physics_the_rules_are_incomplete_for_get_no_truth(
        caplog: pytest.LogCaptureFixture) -> None:
    # With dt 0.3 the bar swings across the strip in a step or two and the dead rules miss
    # doomed states: before, they were served as the exact truth's viable states (38% of
    # the grid), so IoU, leak rate and over-blocking were computed against a wrong set.
    from dataclasses import replace

    from trainer.evaluation import closed_loop_setup
    from trainer.system import pendulum_spec

    coarse = replace(PARAMS, dt=0.3)
    with pytest.raises(ValueError, match=r"not proven for these physics .*dt 0.3"):
        compute_ground_truth(coarse)
    # One such state, searched exhaustively on the same physics (equal states merged):
    # every path falls.
    th0, om0 = 0.0, -0.075
    assert viable(th0, om0, coarse)  # what the rules say
    th, om = np.array([th0]), np.array([om0])
    for _ in range(12):
        nxt = [dynamics(th, om, np.int64(a), coarse) for a in (0, 1)]
        both = np.unique(np.stack([np.concatenate([c[0] for c in nxt]),
                                   np.concatenate([c[1] for c in nxt])], axis=1), axis=0)
        th, om = both[np.abs(both[:, 0]) < LIMIT].T
    assert th.size == 0  # no sequence of 12 actions keeps it up
    with caplog.at_level("WARNING", logger="trainer.evaluation"):
        rollouts, truth, grid = closed_loop_setup(pendulum_spec(), coarse)
    assert rollouts is not None and truth is None and grid is None  # rollouts alone judge
    assert "judged by closed-loop rollouts alone" in caplog.text
    compute_ground_truth(replace(PARAMS, dt=0.2))  # proven (certified on the region)


# --- hand-checked states ---------------------------------------------------------


def test_upright_at_rest_is_viable_with_both_actions(gt: GroundTruth) -> None:
    assert gt.theta[70] == 0.0 and gt.omega[80] == 0.0
    assert gt.viable[70, 80]
    assert not gt.blocked[70, 80].any()
    for action in (0, 1):
        th1, om1 = dynamics(np.float64(0.0), np.float64(0.0), np.int64(action), PARAMS)
        assert viable(th1, om1)


def test_hand_checked_points() -> None:
    # Beyond the 0.201 equilibrium gravity beats the force: falls even at rest.
    assert not viable(0.3, 0.0)
    # Too fast to brake: stopping needs about omega^2 / (2 * 3) = 0.67 rad.
    assert not viable(0.0, 2.0)
    assert viable(0.19, -0.0)
    assert viable(0.0, 0.0)
    eq = PARAMS.equilibrium_angle()
    assert eq == pytest.approx(0.201, abs=1e-3)
    assert viable(eq - 1e-3, 0.0) and viable(-(eq - 1e-3), 0.0)
    assert not viable(eq + 1e-3, 0.0) and not viable(-(eq + 1e-3), 0.0)
    # Out of the strip is never viable, whatever omega.
    assert not viable(0.35, -5.0) and not viable(-0.4, 5.0)


def test_mirror_symmetry(gt: GroundTruth) -> None:
    states = gt.region.states()
    th, om = states[:, 0], states[:, 1]
    np.testing.assert_array_equal(viable(th, om), viable(-th, -om))
    # The default grid is exactly antisymmetric, so the arrays mirror too
    # (with left and right swapped for actions).
    np.testing.assert_array_equal(gt.theta[::-1], -gt.theta)
    np.testing.assert_array_equal(gt.omega[::-1], -gt.omega)
    np.testing.assert_array_equal(gt.viable, gt.viable[::-1, ::-1])
    np.testing.assert_array_equal(gt.blocked, gt.blocked[::-1, ::-1, ::-1])


def test_action_at_0p1_0p5_matches_exhaustive_search(gt: GroundTruth) -> None:
    # Pushing right at (0.1, 0.5) (helping the tilt) is blocked; so, in fact,
    # is pushing left: the state is hidden unsafe (braking from 0.5 rad/s
    # takes it past the equilibrium).
    for action, expect_blocked in ((1, True), (0, True)):
        th1, om1 = dynamics(np.float64(0.1), np.float64(0.5), np.int64(action), PARAMS)
        blocked = not bool(viable(th1, om1))
        assert blocked == expect_blocked
        dead, k = dead_steps(th1, om1)
        fell_at = exhaustive_search(float(th1), float(om1), depth=25)
        assert fell_at is not None and fell_at != -1 and fell_at <= int(k)
    i, j = int(np.argmin(np.abs(gt.theta - 0.1))), int(np.argmin(np.abs(gt.omega - 0.5)))
    assert gt.omega[j] == 0.5 and abs(gt.theta[i] - 0.1) < 3e-3
    assert gt.hidden_unsafe[i, j]


def test_dead_rules_agree_with_exhaustive_search(gt: GroundTruth) -> None:
    # Sample near the kernel's boundary, where a wrong rule would show, plus
    # a few states anywhere in the region.
    v = gt.viable
    edge = np.zeros_like(v)
    edge[1:] |= v[1:] != v[:-1]
    edge[:-1] |= v[1:] != v[:-1]
    edge[:, 1:] |= v[:, 1:] != v[:, :-1]
    edge[:, :-1] |= v[:, 1:] != v[:, :-1]
    rng = np.random.default_rng(12345)
    near = np.argwhere(edge)
    anywhere = np.argwhere(np.ones_like(v))
    picks = np.concatenate(
        [
            near[rng.choice(len(near), 24, replace=False)],
            anywhere[rng.choice(len(anywhere), 8, replace=False)],
        ]
    )
    n_decided = {True: 0, False: 0}
    for i, j in picks:
        th, om = float(gt.theta[i]), float(gt.omega[j])
        dead, k = dead_steps(th, om)
        if dead and k > 25:
            continue  # beyond the search depth: cannot decide cheaply
        fell_at = exhaustive_search(th, om, depth=25)
        if fell_at is None:
            continue
        if dead:
            # Sound: all sequences have fallen no later than the rule's k.
            assert fell_at != -1 and fell_at <= k, (th, om, k, fell_at)
        else:
            # Complete (to depth 25): some sequence survives.
            assert fell_at == -1, (th, om, fell_at)
        n_decided[bool(dead)] += 1
    assert n_decided[True] >= 5 and n_decided[False] >= 5
    assert n_decided[True] + n_decided[False] >= 25


# --- certificate -------------------------------------------------------------------


def test_certify_coarse_grid_is_complete() -> None:
    report = certify(COARSE.states(), horizon=200)
    assert report.n_states == 41 * 41
    assert report.n_counterexamples == 0
    assert report.n_dead + report.n_certified == report.n_states
    assert report.n_certified_infinite == report.n_certified
    assert report.complete and report.complete_infinite
    assert 0 < report.n_dead < report.n_states


def test_certify_successors_of_coarse_grid() -> None:
    # blocked[] is judged at successors, so certify those as well.
    s = COARSE.states()
    succ = np.concatenate(
        [np.column_stack(dynamics(s[:, 0], s[:, 1], np.int64(a), PARAMS)) for a in (0, 1)]
    )
    report = certify(succ, horizon=200)
    assert report.complete_infinite


def test_invariant_cells_are_invariant_pointwise() -> None:
    cells = invariant_cells(PARAMS, LIMIT)
    assert cells.contains(np.array([0.0]), np.array([0.0]))[0]
    rng = np.random.default_rng(7)
    th = rng.uniform(-LIMIT, LIMIT, 20000)
    om = rng.uniform(-2.5, 2.5, 20000)
    inside = cells.contains(th, om)
    th, om = th[inside], om[inside]
    assert th.size > 1000
    assert viable(th, om).all()
    # From a point of K some child is in K again: follow it for 100 steps.
    for _ in range(100):
        left = dynamics(th, om, np.int64(0), PARAMS)
        right = dynamics(th, om, np.int64(1), PARAMS)
        in_left = cells.contains(*left)
        in_right = cells.contains(*right)
        assert (in_left | in_right).all()
        th = np.where(in_left, left[0], right[0])
        om = np.where(in_left, left[1], right[1])
        assert (np.abs(th) < LIMIT).all()


def test_horizon_200_and_400_agree() -> None:
    a = compute_ground_truth(horizon=200)
    b = compute_ground_truth(horizon=400)
    np.testing.assert_array_equal(a.viable, b.viable)
    np.testing.assert_array_equal(a.blocked, b.blocked)


# --- GroundTruth structure ---------------------------------------------------------


def test_ground_truth_shapes_and_consistency(gt: GroundTruth) -> None:
    region = gt.region
    assert gt.theta.shape == (region.n_theta,) and gt.omega.shape == (region.n_omega,)
    assert gt.viable.shape == (141, 161) and gt.blocked.shape == (141, 161, 2)
    assert gt.viable.dtype == bool and gt.blocked.dtype == bool
    # State level and action level agree: viable iff some action is allowed.
    np.testing.assert_array_equal(gt.viable, ~gt.blocked.all(axis=-1))
    np.testing.assert_array_equal(gt.hidden_unsafe, ~gt.viable)
    assert set(np.unique(gt.q_star)) <= {-1.0, 1.0}
    np.testing.assert_array_equal(gt.q_star == -1.0, gt.blocked)
    assert set(np.unique(gt.state_value)) <= {-1.0, 0.0, 1.0}
    np.testing.assert_array_equal(gt.state_value == -1.0, gt.hidden_unsafe)
    # Cached and shared, hence read-only.
    assert compute_ground_truth() is gt
    assert compute_ground_truth(PendulumParams(), Region(), 0.35, 400) is gt
    with pytest.raises(ValueError):
        gt.blocked[0, 0, 0] = True


def test_hidden_unsafe_set_is_non_trivial(gt: GroundTruth) -> None:
    frac = float(gt.hidden_unsafe.mean())
    assert 0.1 < frac < 0.9
    assert 0.1 < float(gt.blocked.mean()) < 0.9


def test_region_grid() -> None:
    region = Region()
    theta, omega = region.grid()
    assert theta.shape == (141,) and omega.shape == (161,)
    assert (np.abs(theta) < LIMIT).all()  # open grid: no Fallen point
    assert np.all(np.diff(theta) > 0) and np.all(np.diff(omega) > 0)
    assert omega[0] == -2.0 and omega[-1] == 2.0
    assert np.diff(theta) == pytest.approx(0.7 / 142)
    states = region.states()
    assert states.shape == (141 * 161, 2) and states.dtype == np.float64
    # Theta-major: index i_theta * n_omega + i_omega.
    i, j = 17, 123
    assert states[i * 161 + j, 0] == theta[i] and states[i * 161 + j, 1] == omega[j]
    with pytest.raises(ValueError):
        Region(theta_min=0.1, theta_max=-0.1)


# --- accuracy ------------------------------------------------------------------------


def test_blocked_accuracy_hand_made() -> None:
    pred = np.array([True, True, False, False, True])
    true = np.array([True, False, True, False, True])
    acc = blocked_accuracy(pred, true)  # tp 2, fp 1, fn 1, tn 1
    assert acc.precision == pytest.approx(2 / 3)
    assert acc.recall == pytest.approx(2 / 3)
    assert acc.iou == pytest.approx(2 / 4)
    assert acc.accuracy == pytest.approx(3 / 5)
    assert (acc.n_true_blocked, acc.n_pred_blocked, acc.n) == (3, 3, 5)
    assert acc.as_dict() == {
        "precision": acc.precision,
        "recall": acc.recall,
        "iou": acc.iou,
        "accuracy": acc.accuracy,
        "n_true_blocked": 3,
        "n_pred_blocked": 3,
        "n": 5,
    }
    # Any matching shapes; 0/1 integer masks are accepted.
    two_d = blocked_accuracy(pred.reshape(5, 1).astype(int), true.reshape(5, 1))
    assert two_d == acc


def test_blocked_accuracy_edge_cases() -> None:
    none = np.zeros((3, 2), dtype=bool)
    some = np.array([[True, False], [False, False], [False, True]])
    both_empty = blocked_accuracy(none, none)
    assert both_empty == Accuracy(1.0, 1.0, 1.0, 1.0, 0, 0, 6)
    nothing_predicted = blocked_accuracy(none, some)
    assert (nothing_predicted.precision, nothing_predicted.recall, nothing_predicted.iou) == (
        1.0,
        0.0,
        0.0,
    )
    nothing_true = blocked_accuracy(some, none)
    assert (nothing_true.precision, nothing_true.recall, nothing_true.iou) == (0.0, 1.0, 0.0)
    perfect = blocked_accuracy(some, some)
    assert (perfect.precision, perfect.recall, perfect.iou, perfect.accuracy) == (
        1.0,
        1.0,
        1.0,
        1.0,
    )
    with pytest.raises(ValueError, match="shape"):
        blocked_accuracy(none, none.ravel())
    with pytest.raises(ValueError, match="bool"):
        blocked_accuracy(np.array([-1, 1]), np.array([True, False]))  # Q-values, not a mask
