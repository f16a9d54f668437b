"""A system whose simulator draws random process noise (a gust each step).

The rollouts that calibrate and evaluate a mask are seeded (`CalibrationRule.seed`, the
report's `report_seed`), and a stochastic simulator's noise must be seeded by them too:
else the same command on the same checkpoint serves another threshold each time, and the
"other draws" of a report are not what its seed says. A simulator whose `step` takes
`rng` is handed one; one that draws noise of its own is named at load time.
"""

from __future__ import annotations

import json
import logging
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from trainer.closed_loop import closed_loop
from trainer.estimator import MaskResult, answer
from trainer.registry import load_system
from trainer.system import SystemSpec

SPEC_DOC = {
    "name": "gusty_rail",
    "state": [{"name": "x", "scale": 1.0, "low": -3.0, "high": 3.0}],
    "actions": ["back", "on"],
    "monitor": {"type": "moore", "locations": ["Up", "Down"], "initial": "Up",
                "outputs": {"Up": 1, "Down": -1}, "inputs": ["x", "action"],
                "transitions": [{"source": "Up", "target": "Down", "guard": "x >= 1"}]},
}

SIM_MODULE = textwrap.dedent('''
    import numpy as np


    class Gusty:
        """x moves by +-0.1 (the action) and a gust uniform in [-0.3, 0.3]."""

        max_steps = 20

        def __init__(self, spec, own_noise):
            self.spec = spec
            self.own = np.random.default_rng() if own_noise else None

        def sample_starts(self, n, rng):
            return rng.uniform(-0.5, 0.5, size=(n, 1))

        def step(self, states, actions, rows=None, rng=None):
            noise = self.own if self.own is not None else rng
            gust = noise.uniform(-0.3, 0.3, size=(len(states), 1))
            return states + 0.1 * (2.0 * np.asarray(actions)[:, None] - 1.0) + gust


    class OwnNoise(Gusty):
        """The same gusts drawn from a generator of its own: no rng taken."""

        def step(self, states, actions, rows=None):
            return super().step(states, actions, rows)


    def seeded(spec):
        return Gusty(spec, own_noise=False)


    def unseeded(spec):
        return OwnNoise(spec, own_noise=True)
''')


class Open:
    """A stand-in estimator that permits every action (the rollouts are what is judged)."""

    def __init__(self, spec: SystemSpec) -> None:
        self.spec, self.threshold, self.margin = spec, 0.0, 0.0

    def query(self, states: np.ndarray, locations: object, threshold: float) -> MaskResult:
        return answer(np.ones((len(states), self.spec.n_actions), dtype=np.float32), threshold)


@pytest.fixture
def hooks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    (tmp_path / "gusty_sim.py").write_text(SIM_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    sys.modules.pop("gusty_sim", None)


def _system(root: Path, hook: str) -> Path:
    path = root / f"{hook}.json"
    path.write_text(json.dumps({**SPEC_DOC, "hooks": {"rollouts": f"gusty_sim:{hook}"}}))
    return path


def test_a_simulator_that_takes_rng_draws_its_noise_from_the_rollout_seed(hooks: Path) -> None:
    # Before, `step` was never handed an rng: this simulator could not draw its gusts at
    # all (TypeError), and one with a generator of its own gave other falls every run.
    system = load_system(_system(hooks, "seeded"))
    system.load_code()
    est = Open(system.spec)

    def falls(seed: int) -> list[tuple[int, float]]:
        rep = closed_loop(est, system.rollouts(), None, 0.0, episodes=300, seed=seed)
        return [(r.falls, r.mean_length) for r in rep.rollouts["start"].values()]

    first = falls(0)
    assert 0 < first[0][0] < 300, first  # the gusts decide which episodes fall
    assert falls(0) == first  # the same seed: the same gusts, the same figures
    assert falls(1) != first  # the report's seed: other gusts


def test_a_simulator_with_noise_of_its_own_is_named_when_loaded(
        hooks: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        system = load_system(_system(hooks, "unseeded"))
        system.load_code()
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "gusty_sim:unseeded" in said and "not repeatable" in said, said
    assert "rng" in said  # what to do: take the rng the rollouts hand it
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        load_system(_system(hooks, "seeded")).load_code()
    assert "not repeatable" not in caplog.text
