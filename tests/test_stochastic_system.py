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

from trainer.closed_loop import CalibrationRule, calibrate, closed_loop
from trainer.estimator import MaskResult, answer
from trainer.limits import BLOCK_EVERY_ACTION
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


    class OwnStarts(Gusty):
        """No gusts (a step that repeats), but starts drawn from a generator of its own."""

        def sample_starts(self, n, rng):
            return np.random.default_rng().uniform(-0.5, 0.5, size=(n, 1))

        def step(self, states, actions, rows=None):
            return states + 0.1 * (2.0 * np.asarray(actions)[:, None] - 1.0)


    def seeded(spec):
        return Gusty(spec, own_noise=False)


    def own_starts(spec):
        return OwnStarts(spec, own_noise=False)


    def unseeded(spec):
        return OwnNoise(spec, own_noise=True)
''')


class Open:
    """A stand-in estimator that permits every action (the rollouts are what is judged)."""

    def __init__(self, spec: SystemSpec) -> None:
        self.spec, self.threshold, self.margin = spec, 0.0, 0.0

    def query(self, states: np.ndarray, locations: object, threshold: float) -> MaskResult:
        return answer(np.ones((len(states), self.spec.n_actions), dtype=np.float32), threshold)


class Ramp:
    """A stand-in estimator: "back" is always worth 1; "on", which moves toward the fall at
    x >= 1, is worth 1 - x - margin, so a higher tau allows it only further from the fall
    (at x < 1 - tau - margin), and the edge-seeking controller takes it wherever allowed."""

    def __init__(self, spec: SystemSpec, margin: float = 0.0) -> None:
        self.spec, self.threshold, self.margin = spec, 0.0, margin

    def with_margin(self, margin: float, threshold: float | None = None) -> Ramp:
        return Ramp(self.spec, margin)

    def query(self, states: np.ndarray, locations: object, threshold: float) -> MaskResult:
        x = np.asarray(states, dtype=np.float64)[:, 0]
        q = np.stack([np.ones_like(x), 1.0 - x - self.margin], axis=1).astype(np.float32)
        return answer(q, threshold, q=q)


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


def test_a_simulator_whose_starts_are_not_seeded_is_named_for_them_not_its_steps(
        hooks: Path, caplog: pytest.LogCaptureFixture) -> None:
    # Its step repeats; its sample_starts ignores the rng it is handed. The warning must
    # say so: before, it said the step "draws noise of its own" and to give the step an
    # rng, which would change nothing.
    with caplog.at_level(logging.WARNING):
        load_system(_system(hooks, "own_starts")).load_code()
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "gusty_sim:own_starts" in said and "sample_starts" in said, said
    assert "its step takes no rng" not in said, said


def test_calibration_serves_only_a_candidate_that_passes_again_on_hold_out_draws(
        hooks: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The first of many candidates that the calibration's draws spare is chosen by them, so
    # its fall rate is higher than they say: before, tau 0.65 was served here, and it falls
    # on other draws (a hostile test's boat: 19 falls in 20,000 fresh episodes at the
    # served margin). A candidate now passes again on the hold-out draws before it is served.
    from trainer.cli import _print_calibration

    system = load_system(_system(hooks, "seeded"))
    system.load_code()
    sim, est = system.rollouts(), Ramp(system.spec)
    rule = CalibrationRule(candidates=(0.6, 0.65, 0.7, 0.75), margins=(0.0,), episodes=40)
    cal = calibrate(est, sim, None, rule)
    rows = {t["threshold"]: t for t in cal.tried}
    assert (cal.threshold, cal.margin) == (0.7, 0.0), cal.tried
    # Three seeds: the one that picks, the hold-out that confirms, the report's.
    assert len({rule.seed, rule.holdout_seed, rule.report_seed}) == 3
    assert list(rows) == [0.6, 0.65, 0.7]  # in the same order, stopping at the served one
    assert str(rows[0.6]["falls"]).startswith(">= ") and "holdout_falls" not in rows[0.6]
    spared = rows[0.65]
    assert spared["falls"] == 0 and str(spared["holdout_falls"]).startswith(">= "), spared
    assert rows[0.7]["falls"] == 0 and rows[0.7]["holdout_falls"] == 0
    # The premise, from the closed loop itself: the calibration's draws spare 0.65, the
    # hold-out's do not, and neither spares 0.6.
    def falls(tau: float, seed: int) -> int:
        return closed_loop(est, sim, None, tau, rule.episodes, seed=seed,
                           stop_on_fall=True).falls

    assert (falls(0.65, rule.seed), falls(0.6, rule.seed)) == (0, 1)
    assert falls(0.65, rule.holdout_seed) > 0
    assert cal.to_json()["rule"]["holdout_seed"] == rule.holdout_seed
    _print_calibration(cal)
    text = capsys.readouterr().out
    assert "holdout_falls" in text.splitlines()[1], text  # a column of the table
    assert "1 candidate that these episodes spared was not served: it fell on the hold-out " \
           f"draws (seed {rule.holdout_seed}" in text, text
    assert "served threshold 0.7, margin 0.0" in text, text


def test_a_calibration_whose_every_spared_candidate_falls_on_hold_out_draws_fails(
        hooks: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Nothing that the hold-out draws refute is served, even where nothing else is left:
    # the calibration fails (every action blocked) and says which candidate fell where.
    from trainer.cli import _print_calibration

    system = load_system(_system(hooks, "seeded"))
    system.load_code()
    rule = CalibrationRule(candidates=(0.6, 0.65), margins=(0.0,), episodes=40)
    cal = calibrate(Ramp(system.spec), system.rollouts(), None, rule)
    assert not cal.passed and cal.served(0.0, 0.0)[0] == BLOCK_EVERY_ACTION, cal.tried
    assert [str(t.get("holdout_falls")) for t in cal.tried][1].startswith(">= ")
    _print_calibration(cal)
    text = capsys.readouterr().out
    assert "calibration FAILED" in text and "1 of the candidates fell only on the hold-out " \
           f"draws (seed {rule.holdout_seed}" in text, text
