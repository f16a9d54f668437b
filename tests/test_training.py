"""Tests of Algorithm 1 end to end (trainer/loop.py, trainer/parallel.py).

The learning test is a short run (120 episodes of exploration, about a
thousand steps) whose estimator is compared with the exact ground truth of
trainer/groundtruth.py. Measured over member seeds 0-9 with this
configuration the run reached IoU 0.95-0.98 with precision 0.98-1.00; the
thresholds below leave a margin and are far above the trivial predictors
("block nothing": IoU 0; "block everything": IoU = fraction blocked, 0.72).
"""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

from trainer.envs.pendulum import PendulumParams
from trainer.estimator import Estimator
from trainer.groundtruth import Region, blocked_accuracy, compute_ground_truth
from trainer.loop import Member, TrainConfig, TrainResult, epsilon_at, train
from trainer.parallel import train_parallel

LEARN_CFG = replace(
    TrainConfig(),
    episodes=120,
    eps_start=1.0,  # explore throughout: the estimator needs coverage, not a good controller
    eps_end=1.0,
    learning_starts=100,
    est_lr=2e-3,
    # Wider starts than the default 0.15 cover the region the ground truth is scored on.
    pendulum=PendulumParams(start_range=0.5),
)
TINY_CFG = replace(TrainConfig(), episodes=30, learning_starts=50, exploration_episodes=20)


@pytest.fixture(scope="module")
def learned() -> TrainResult:
    return train(LEARN_CFG, [Member("double", 0)], snapshot_episodes=(0,))


def predicted_blocked(result: TrainResult, layers: list, threshold: float) -> np.ndarray:
    gt = compute_ground_truth()
    est = Estimator(result.spec, layers, LEARN_CFG.est_activation, threshold)
    return (est.mask(Region().states(), "Upright") == 0).reshape(gt.blocked.shape)


def test_short_run_learns_the_hidden_unsafe_set(learned: TrainResult) -> None:
    gt = compute_ground_truth()
    tau = LEARN_CFG.mask_threshold
    acc = blocked_accuracy(predicted_blocked(learned, learned.final_layers[0], tau), gt.blocked)
    trivial = blocked_accuracy(np.ones_like(gt.blocked), gt.blocked)
    assert trivial.iou == pytest.approx(0.722, abs=0.005)
    assert acc.iou > 0.9 and acc.iou > trivial.iou + 0.05, acc
    assert acc.precision > 0.95, acc
    assert acc.recall > 0.9, acc
    # The untrained estimator (episode-0 snapshot) blocks next to nothing correctly.
    init = blocked_accuracy(predicted_blocked(learned, learned.snapshots[(0, 0)], tau), gt.blocked)
    assert init.iou < 0.3


def test_records_are_consistent(learned: TrainResult) -> None:
    cfg = LEARN_CFG
    records = learned.member_records(0)
    assert [r.episode for r in records] == list(range(cfg.episodes))
    previous = 0
    for r in records:
        assert (r.member, r.variant, r.seed) == (0, "double", 0)
        assert 0 <= r.reward <= 200 and 1 <= r.steps <= 200
        if r.violated:
            assert r.reward == r.steps - 1  # 1 per upright step, 0 on the fall
        else:
            assert r.steps == 200 and r.reward == 200  # truncated, never fell
        # One batched iteration per environment step of the member.
        assert r.global_step - previous == r.steps
        previous = r.global_step
        assert r.epsilon == pytest.approx(float(epsilon_at(np.array(r.episode), cfg)))
    assert learned.steps == records[-1].global_step
    assert learned.updates == cfg.est_updates * (learned.steps - cfg.est_learning_starts + 1)
    assert sum(r.violated for r in records) > 0
    for (w0, b0), (w1, b1) in zip(learned.final_layers[0], learned.snapshots[(0, cfg.episodes)],
                                  strict=True):
        np.testing.assert_array_equal(w0, w1)
        np.testing.assert_array_equal(b0, b1)
    core = learned.replay_cores[0]
    assert len(core.unsafe) > 0 and np.all(core.unsafe.next_locations == 1)
    assert np.all(core.safe.next_locations == 0)


def test_epsilon_schedule() -> None:
    cfg = replace(TrainConfig(), eps_start=1.0, eps_end=0.1, exploration_episodes=10)
    np.testing.assert_allclose(epsilon_at(np.array([0, 5, 10, 50]), cfg), [1.0, 0.55, 0.1, 0.1])
    # No exploration: eps_end from the first episode (before, episode 0 took eps_start, so
    # "exploration over from episode 1" was off by one).
    cfg = replace(cfg, exploration_episodes=0)
    np.testing.assert_allclose(epsilon_at(np.array([0, 1, 7]), cfg), [0.1, 0.1, 0.1])


def assert_same_result(a: TrainResult, b: TrainResult) -> None:
    assert [asdict(r) for r in a.records] == [asdict(r) for r in b.records]
    for la, lb in zip(a.final_layers, b.final_layers, strict=True):
        for (w0, b0), (w1, b1) in zip(la, lb, strict=True):
            np.testing.assert_array_equal(w0, w1)
            np.testing.assert_array_equal(b0, b1)
    for ca, cb in zip(a.replay_cores, b.replay_cores, strict=True):
        for group in ("safe", "unsafe"):
            for f, v in getattr(ca, group).columns().items():
                np.testing.assert_array_equal(v, getattr(cb, group).columns()[f])


MEMBERS = [Member("dqn", 0), Member("single", 1), Member("double", 2)]


def test_same_config_and_members_reproduce_exactly() -> None:
    a = train(TINY_CFG, MEMBERS)
    b = train(TINY_CFG, MEMBERS)
    assert a.updates > 0  # the networks were trained, so their weights matter
    assert_same_result(a, b)
    # The generator seed does matter (minibatches and exploration).
    c = train(replace(TINY_CFG, seed=1), MEMBERS)
    assert [asdict(r) for r in a.records] != [asdict(r) for r in c.records]


def test_a_member_runs_the_same_alone_and_in_any_batch() -> None:
    """trainer.rng: a member's draws come from its own generator, so its run does not
    depend on which members share the batch (seed 7 of an experiment = train --seed 7)."""
    cfg = replace(TINY_CFG, est_retention="reservoir", est_buffer=200)  # reservoir draws too
    alone = train(cfg, [Member("double", 7)])
    batched = train(cfg, [Member("dqn", 1), Member("double", 7), Member("single", 0),
                          Member("double", 3)])
    assert alone.updates > 0
    mine = [{**asdict(r), "member": 0} for r in batched.member_records(1)]
    assert [asdict(r) for r in alone.records] == mine
    for (w0, b0), (w1, b1) in zip(alone.final_layers[0], batched.final_layers[1], strict=True):
        np.testing.assert_array_equal(w0, w1)
        np.testing.assert_array_equal(b0, b1)
    for group in ("safe", "unsafe"):
        for f, v in getattr(alone.replay_cores[0], group).columns().items():
            np.testing.assert_array_equal(v, getattr(batched.replay_cores[1], group).columns()[f])


def test_a_members_draws_do_not_depend_on_how_many_share_them() -> None:
    # MemberRandom draws fewer values ahead per member when many share a batch
    # (BLOCK_VALUES): a member's stream is still its own generator's, in order.
    import torch

    from trainer.rng import MemberRandom

    few, many = MemberRandom(0, [7, 3]), MemberRandom(0, [*range(8, 2008), 7])
    assert (few.ahead, many.ahead) == (MemberRandom.BLOCK, MemberRandom.MIN_AHEAD)
    for shape in [(1,), (3, 5), (64,), (1,), (1500,), (2, 2)] * 4:  # refills, one too big
        np.testing.assert_array_equal(few.rand(*shape)[0].numpy(),
                                      many.rand(*shape)[-1].numpy())
    np.testing.assert_array_equal(few.rand_of(torch.tensor([0])).numpy(),
                                  many.rand_of(torch.tensor([2000])).numpy())


def test_unknown_variant_is_refused() -> None:
    with pytest.raises(ValueError, match="variant must be one of"):
        train(TINY_CFG, [Member("triple", 0)])  # type: ignore[arg-type]


def test_max_steps_stops_early() -> None:
    result = train(replace(TINY_CFG, max_steps=40), MEMBERS)
    assert result.steps == 40
    assert all(r.global_step <= 40 for r in result.records)
    assert len(result.final_layers) == 3


def test_train_parallel_is_the_serial_run_whatever_the_workers() -> None:
    """Members dealt over worker processes train as they do in one: a member's draws are
    its own (`trainer.rng`), so an experiment's figures do not depend on the cores of the
    machine it ran on. (Before, worker w ran with the run seed + w, and a member's run
    changed with the number of workers and the member list.)"""
    cfg = replace(TrainConfig(), episodes=5, learning_starts=20)
    par = train_parallel(cfg, MEMBERS, workers=2)
    assert par.members == MEMBERS and par.config == cfg
    serial = train(cfg, MEMBERS)
    for k, m in enumerate(MEMBERS):
        recs = par.member_records(k)
        assert [r.episode for r in recs] == list(range(cfg.episodes))
        assert all((r.variant, r.seed) == (m.variant, m.seed) for r in recs)
        assert [asdict(r) for r in recs] == [asdict(r) for r in serial.member_records(k)], m
        for (wa, ba), (wb, bb) in zip(serial.final_layers[k], par.final_layers[k],
                                      strict=True):
            np.testing.assert_array_equal(wa, wb)
            np.testing.assert_array_equal(ba, bb)
        np.testing.assert_array_equal(serial.trained_ranges[k], par.trained_ranges[k])


def test_a_floor_that_blocks_an_action_keeps_a_masked_controller_off_it() -> None:
    """Members start from weights that allow everything (Q = tanh 5 for both actions) and
    learn online, served under a floor that blocks action 0 everywhere (Q = tanh -5):
    whatever the online network learns, the controller never takes action 0."""
    cfg = replace(TrainConfig(episodes=3, learning_starts=16, est_learning_starts=1,
                              est_updates=1), est_hidden=(4,), all_blocked="fallback")
    zeros = [(np.zeros((4, 4), np.float32), np.zeros(4, np.float32))]
    allow = [*zeros, (np.zeros((4, 2), np.float32), np.array([5.0, 5.0], np.float32))]
    block0 = [*zeros, (np.zeros((4, 2), np.float32), np.array([-5.0, 5.0], np.float32))]
    members = [Member("double", s, threshold=0.0) for s in (0, 1)]
    res = train(cfg, members, est_init=[allow, allow], floor_init=[block0, block0])
    for core in res.replay_cores:
        taken = np.concatenate([core.safe.actions, core.unsafe.actions])
        assert taken.size > 0 and (taken == 1).all()
    free = train(cfg, members, est_init=[allow, allow])  # without the floor, both are taken
    taken = np.concatenate([free.replay_cores[0].safe.actions,
                            free.replay_cores[0].unsafe.actions])
    assert set(np.unique(taken)) == {0, 1}


def test_a_deployed_members_domain_blocks_every_action_beyond_it() -> None:
    """A deployed checkpoint's mask answers on its domain, as the service does: its weights
    allow both actions everywhere (Q = tanh 4, tanh 5), but beyond its trained range
    (omega in [-0.3, 0.3] here) every action is blocked and the fallback (action 1, the
    larger Q at the stand-in) is the only one taken."""
    cfg = replace(TrainConfig(episodes=12, learning_starts=16), est_hidden=(4,),
                  all_blocked="fallback")
    zeros = [(np.zeros((4, 4), np.float32), np.zeros(4, np.float32))]
    allow = [*zeros, (np.zeros((4, 2), np.float32), np.array([4.0, 5.0], np.float32))]
    from trainer.system import pendulum_spec

    members = [Member("double", s, threshold=0.0, frozen=True) for s in (0, 1)]
    narrow = pendulum_spec().domain.within([-1.0, -0.3], [1.0, 0.3])
    fenced = train(cfg, members, est_init=[allow, allow], domains=[narrow, narrow])
    free = train(cfg, members, est_init=[allow, allow])
    for res, beyond_takes in ((fenced, {1}), (free, {0, 1})):
        core = res.replay_cores[0]
        states = np.concatenate([core.safe.states, core.unsafe.states])
        taken = np.concatenate([core.safe.actions, core.unsafe.actions])
        beyond, inside = np.abs(states[:, 1]) > 0.31, np.abs(states[:, 1]) < 0.29
        assert beyond.sum() > 20 and inside.sum() > 20, (beyond.sum(), inside.sum())
        assert set(np.unique(taken[beyond])) == beyond_takes
        assert set(np.unique(taken[inside])) == {0, 1}
    with pytest.raises(ValueError, match="one per member"):
        train(cfg, members, domains=[narrow])
    with pytest.raises(ValueError, match="all_blocked='fallback'"):  # as the service answers
        train(replace(cfg, all_blocked="controller"), members, domains=[narrow, narrow])


def test_the_loops_served_values_equal_the_estimators() -> None:
    # The trainer masks K members at once in torch; a deployed estimator serves the same
    # rule in numpy (Estimator.forward_checked). Margins per member and a floor, as an
    # online version is served: both spellings give the same values.
    import torch

    from trainer.estimator import encode_inputs_torch, neighbourhood
    from trainer.loop import served_values
    from trainer.nets import MemberMLP
    from trainer.system import pendulum_spec

    spec = pendulum_spec()
    margins = [0.0, 0.01, 0.05]
    est = MemberMLP(3, spec.input_dim, (32, 32), spec.n_actions, "tanh", out_tanh=True,
                    seeds=[1, 2, 3])
    floor = MemberMLP(3, spec.input_dim, (32, 32), spec.n_actions, "tanh", out_tanh=True,
                      seeds=[4, 5, 6])
    around = torch.from_numpy(neighbourhood(spec.n_state, np.array(margins)))
    rng = np.random.default_rng(0)
    for _ in range(20):
        states = rng.uniform([-0.6, -3.0], [0.6, 3.0], size=(3, 2))
        locations = rng.integers(0, 2, size=3)
        x = encode_inputs_torch(torch.as_tensor(states, dtype=torch.float32),
                                torch.as_tensor(locations),
                                torch.as_tensor(spec.scales(), dtype=torch.float32), 2)
        with torch.no_grad():
            safety, q, under = served_values(est, floor, x, around)
        assert under is not None
        for k, margin in enumerate(margins):
            base = Estimator(spec, floor.member_arrays(k), "tanh", 0.0, margin)
            served = Estimator(spec, est.member_arrays(k), "tanh", 0.0, margin, base)
            want_safety, want_q = served.values(states[k:k + 1], int(locations[k]))
            np.testing.assert_allclose(safety[k].numpy(), want_safety[0], atol=2e-6)
            np.testing.assert_allclose(q[k].numpy(), want_q[0], atol=2e-6)
            floor_safety, floor_q = base.values(states[k:k + 1], int(locations[k]))
            np.testing.assert_allclose(under[0][k].numpy(), floor_safety[0], atol=2e-6)
            np.testing.assert_allclose(under[1][k].numpy(), floor_q[0], atol=2e-6)
    assert not torch.equal(safety, q)  # the margins and the floor did change the values


def test_training_runs_in_inference_mode() -> None:
    # Every gradient is written by hand: autograd's bookkeeping would only slow each step.
    import torch

    seen: list[bool] = []
    train(replace(TrainConfig(), episodes=2, learning_starts=10), [Member("double", 0)],
          progress=lambda *_: seen.append(torch.is_inference_mode_enabled()))
    assert seen and all(seen)
    assert not torch.is_inference_mode_enabled()  # and nothing of it leaks out


def test_a_failed_worker_stops_the_others_and_is_the_one_named() -> None:
    # Worker 1's member cannot train; worker 0's would run for hours. The run must end at
    # once with worker 1's error, and leave no worker training for nobody.
    cfg = replace(TrainConfig(), episodes=10**6, learning_starts=20)
    with pytest.raises(RuntimeError, match=r"training worker 1 failed \(exit 1\)") as info:
        train_parallel(cfg, [Member("double", 0), Member("triple", 1)],  # type: ignore[arg-type]
                       workers=2)
    assert "variant must be one of" in str(info.value)


def test_a_worker_whose_parent_is_gone_stops_by_itself(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    # A parent killed outright (SIGKILL; SIGTERM where nothing handles it) cannot stop its
    # workers: each one checks at every progress report that its parent is still the same.
    import json
    import os

    import trainer.parallel as parallel

    (tmp_path / "job.json").write_text(json.dumps({
        "config": replace(TrainConfig(), episodes=10**6, learning_starts=20).to_json(),
        "members": [{"variant": "double", "seed": 0}], "snapshot_episodes": []}))
    # At start, first report, then orphaned. Where pytest's own parent is init (pid 1: a
    # detached shell, some containers), its real pid never changes to 1 and the run of
    # 10**6 episodes went on until the test's timeout: a made-up pid stands in for it.
    alive = os.getppid() if os.getppid() != 1 else 2**22 + 1
    parents = iter([alive, alive, 1])
    monkeypatch.setattr(parallel.os, "getppid", lambda: next(parents, 1))
    with pytest.raises(SystemExit, match="the process that started this training worker is gone"):
        parallel._worker(tmp_path)
    assert (tmp_path / "progress").read_text() == "1"  # it reported once, then stopped


def test_an_interrupt_while_the_workers_start_stops_those_already_started(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Ctrl-C or SIGTERM (trainer.cli's Terminated) while the second worker was being started
    # left the first one training: only the wait loop stopped the workers.
    import subprocess
    import sys

    import trainer.parallel as parallel

    started: list[subprocess.Popen[bytes]] = []
    real = subprocess.Popen

    def popen(*args: object, **kwargs: object) -> subprocess.Popen[bytes]:
        if started:
            raise KeyboardInterrupt
        # A stand-in worker that would run for a minute unless stopped.
        started.append(real([sys.executable, "-c", "import time; time.sleep(60)"]))
        return started[0]

    monkeypatch.setattr(parallel.subprocess, "Popen", popen)
    try:
        with pytest.raises(KeyboardInterrupt):
            train_parallel(replace(TrainConfig(), episodes=10), [Member("double", 0),
                                                                 Member("double", 1)], workers=2)
        assert started and started[0].poll() is not None, "the first worker goes on"
    finally:
        for p in started:
            p.kill()
            p.wait()
