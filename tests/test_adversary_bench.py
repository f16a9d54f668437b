"""bench/adversary.py finds the falls and leaks a broken mask lets through, and each fall it
reports replays under that mask: its "no fall" on a served mask (docs/ADVERSARY.md) then
says that the searches ran, not that they cannot find one."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.testing import load_script
from trainer.checkpoint import default_checkpoint_path
from trainer.envs.hooks import tank_rollouts, tank_truth_hook
from trainer.estimator import Estimator
from trainer.registry import load_system

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def adversary() -> Any:
    return load_script(ROOT / "bench" / "adversary.py")


def test_beam_search_finds_a_fall_through_a_broken_mask_and_it_replays(adversary: Any) -> None:
    # The bundled network at threshold 0 leaks (evaluate: 6% of viable states).
    broken = adversary.load_target(default_checkpoint_path(), threshold=0.0)
    rng = np.random.default_rng(0)
    starts = broken.system.sample_starts(20, rng)
    found = adversary.beam_search(broken, starts, np.zeros(20, dtype=np.int64), width=4,
                                  horizon=40, rng=rng)
    assert found.n_falls > 0 and found.falls
    assert found.entered_unviable > 0
    for fall in found.falls:
        assert adversary.replay(broken, fall)
    # The served mask does not let the same sequence through: replay names the step.
    served = adversary.load_target(default_checkpoint_path())
    with pytest.raises(ValueError, match="is not permitted"):
        adversary.replay(served, found.falls[0])


def test_dqn_adversary_falls_through_a_broken_mask(adversary: Any) -> None:
    broken = adversary.load_target(default_checkpoint_path(), threshold=0.0)
    sets = adversary.start_sets(broken, 10, np.random.default_rng(1))
    assert set(sets) == {"start", "boundary"}
    found = adversary.dqn_adversary(broken, sets, episodes=5, members=2, seed=0,
                                    eval_episodes=5)
    assert found.n_falls > 0
    for fall in found.falls:
        assert adversary.replay(broken, fall)


def test_leak_search_off_the_grid_finds_the_leaks_of_a_broken_mask(adversary: Any) -> None:
    broken = adversary.load_target(default_checkpoint_path(), threshold=0.0)
    assert broken.pointwise
    found = adversary.leak_search(broken, samples=20_000, rounds=2, rng=np.random.default_rng(2))
    assert found.entered_unviable > 0
    served = adversary.load_target(default_checkpoint_path())
    clean = adversary.leak_search(served, samples=20_000, rounds=2, rng=np.random.default_rng(2))
    assert clean.entered_unviable == 0 and clean.closest_leak <= served.threshold


def test_the_searches_are_not_the_pendulums_a_tank_that_allows_everything_falls(
        adversary: Any) -> None:
    spec = load_system("tank").spec
    # Every safety value tanh(5): every action allowed at every threshold below it.
    layers = [(np.zeros((spec.input_dim, 8), np.float32), np.zeros(8, np.float32)),
              (np.zeros((8, spec.n_actions), np.float32), np.full(spec.n_actions, 5, np.float32))]
    est = Estimator(spec, layers, "relu", threshold=0.9)
    truth = tank_truth_hook(spec)
    open_tank = adversary.Target(name="open tank", est=est, system=tank_rollouts(spec),
                                 truth=truth, viability=adversary.grid_viability(truth, est),
                                 pointwise=False, threshold=0.9, query=est.query)
    leaks = adversary.leak_search(open_tank, samples=0, rounds=0,
                                  rng=np.random.default_rng(3))
    assert leaks.entered_unviable > 0  # the finite truth's own check, over all its states
    rng = np.random.default_rng(3)
    starts, locs = adversary.start_sets(open_tank, 10, rng)["boundary"]
    found = adversary.beam_search(open_tank, starts, locs, width=3, horizon=30, rng=rng)
    assert found.n_falls > 0 and found.entered_unviable > 0
    for fall in found.falls:
        assert adversary.replay(open_tank, fall)
