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
import re
import sys
import textwrap
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from trainer.calibration import CalibrationRule, calibrate
from trainer.closed_loop import closed_loop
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


    class Calm(Gusty):
        """No gusts: a noise option that is off, its step taking an rng all the same."""

        def step(self, states, actions, rows=None, rng=None):
            return states + 0.1 * (2.0 * np.asarray(actions)[:, None] - 1.0)


    class OwnNoiseInPlace(OwnNoise):
        """Gusts of its own, written into one buffer that every step returns."""

        def step(self, states, actions, rows=None):
            fresh = super().step(states, actions, rows)
            if getattr(self, "out", None) is None or self.out.shape != fresh.shape:
                self.out = np.empty_like(fresh)
            self.out[...] = fresh
            return self.out


    def calm(spec):
        return Calm(spec, own_noise=False)


    def own_noise_in_place(spec):
        return OwnNoiseInPlace(spec, own_noise=True)


    def another_rails_truth(spec):
        """The truth of a rail whose edge is at 1.5: "on" permitted up to x = 1.4."""
        from trainer.exact_truth import ExactTruth

        x = np.round(np.arange(-1.0, 1.0, 0.01), 10)
        return ExactTruth(states=x[:, None], viable=np.ones(len(x), dtype=bool),
                          blocked=np.stack([np.zeros(len(x), dtype=bool), x + 0.1 >= 1.5],
                                           axis=1), location="Up")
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


def _importable(name: str, text: str, root: Path, monkeypatch: pytest.MonkeyPatch
                ) -> Iterator[Path]:
    """A fixture's module `name` (source `text`) importable from `root` for one test, and
    forgotten after it (the next test's module of that name is its own)."""
    (root / f"{name}.py").write_text(text)
    monkeypatch.syspath_prepend(str(root))
    yield root
    sys.modules.pop(name, None)


@pytest.fixture
def hooks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    yield from _importable("gusty_sim", SIM_MODULE, tmp_path, monkeypatch)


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

    def falls(seed: int) -> dict[str, tuple[int, float]]:
        rep = closed_loop(est, system.rollouts(), None, 0.0, episodes=300, seed=seed)
        return {name: (r.falls, r.mean_length) for name, r in rep.rollouts["start"].items()}

    first = falls(0)
    # The gusts decide which of the random walker's episodes fall (the edge seeker steers
    # back from the edge and seldom falls at all).
    assert 0 < first["random"][0] < 300, first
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
    # served margin). A candidate now passes again on the hold-out draws before it is served:
    # that catches a rate the hold-out's episodes can see, here tau 0.65's, not every one
    # (the boat's margin 0.005 still passes both at 1000 episodes, docs/SYSTEMS.md).
    from trainer.cli import _print_calibration

    system = load_system(_system(hooks, "seeded"))
    system.load_code()
    sim, est = system.rollouts(), Ramp(system.spec)
    rule = CalibrationRule(candidates=(0.6, 0.65, 0.75, 0.8), margins=(0.0,), episodes=35)
    cal = calibrate(est, sim, None, rule)
    rows = {t["threshold"]: t for t in cal.tried}
    assert (cal.threshold, cal.margin) == (0.75, 0.0), cal.tried
    # Three seeds: the one that picks, the hold-out that confirms, the report's.
    assert len({rule.seed, rule.holdout_seed, rule.report_seed}) == 3
    assert list(rows) == [0.6, 0.65, 0.75]  # in the same order, stopping at the served one
    assert str(rows[0.6]["falls"]).startswith(">= ") and "holdout_falls" not in rows[0.6]
    spared = rows[0.65]
    assert spared["falls"] == 0 and str(spared["holdout_falls"]).startswith(">= "), spared
    assert rows[0.75]["falls"] == 0 and rows[0.75]["holdout_falls"] == 0
    # The premise, from the closed loop itself: the calibration's draws spare 0.65, the
    # hold-out's do not, and neither spares 0.6.
    def falls(tau: float, seed: int) -> int:
        return closed_loop(est, sim, None, tau, rule.episodes, seed=seed,
                           stop_on_fall=True).falls

    assert falls(0.65, rule.seed) == 0 and falls(0.6, rule.seed) > 0
    assert falls(0.65, rule.holdout_seed) > 0
    assert cal.to_json()["rule"]["holdout_seed"] == rule.holdout_seed
    _print_calibration(cal)
    text = capsys.readouterr().out
    assert "holdout_falls" in text.splitlines()[1], text  # a column of the table
    assert "1 candidate that these episodes spared was not served: it fell on the hold-out " \
           f"draws (seed {rule.holdout_seed}" in text, text
    assert "served threshold 0.75, margin 0.0" in text, text


def test_a_calibration_whose_every_spared_candidate_falls_on_hold_out_draws_fails(
        hooks: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Nothing that the hold-out draws refute is served, even where nothing else is left:
    # the calibration fails (every action blocked) and says which candidate fell where.
    from trainer.cli import _print_calibration

    system = load_system(_system(hooks, "seeded"))
    system.load_code()
    rule = CalibrationRule(candidates=(0.6, 0.65), margins=(0.0,), episodes=35)
    cal = calibrate(Ramp(system.spec), system.rollouts(), None, rule)
    assert not cal.passed and cal.served(0.0, 0.0)[0] == BLOCK_EVERY_ACTION, cal.tried
    assert [str(t.get("holdout_falls")) for t in cal.tried][1].startswith(">= ")
    _print_calibration(cal)
    text = capsys.readouterr().out
    assert "calibration FAILED" in text and "1 of the candidates fell only on the hold-out " \
           f"draws (seed {rule.holdout_seed}" in text, text


# --------------------------------------------------------------------------
# The exact truth of a stochastic simulator: it must hold for every draw
# --------------------------------------------------------------------------

BOAT_DOC = {
    "name": "gusty_boat",
    "state": [{"name": "x", "scale": 1.0, "low": -3.0, "high": 3.0},
              {"name": "v", "scale": 1.0, "low": -3.0, "high": 3.0}],
    "actions": ["back", "on"],
    "monitor": {"type": "moore", "locations": ["Afloat", "Over"], "initial": "Afloat",
                "outputs": {"Afloat": 1, "Over": -1}, "inputs": ["x", "v", "action"],
                "transitions": [{"source": "Afloat", "target": "Over", "guard": "x >= 1"}]},
}

BOAT_MODULE = textwrap.dedent('''
    """A boat above a waterfall at x = 1: the action pushes its speed by -+0.1 a step, and
    a gust uniform in [-g, g] adds to the speed. The position moves by the speed it had,
    so a gust never decides the very next step's fall, only later ones."""

    import numpy as np

    from trainer.exact_truth import ExactTruth

    DT = 0.1
    GUST = 0.04
    XS = np.round(np.arange(-1.0, 1.0, 0.01), 10)
    VS = np.round(np.arange(-1.0, 1.0001, 0.01), 10)


    class Boat:
        max_steps = 50
        starts_box = 0.3

        def __init__(self, spec, gust, own_noise=False):
            self.spec, self.gust = spec, gust
            self.own = np.random.default_rng() if own_noise else None

        def sample_starts(self, n, rng):
            return rng.uniform(-self.starts_box, self.starts_box, size=(n, 2)) * [1, 0]

        def step(self, states, actions, rows=None, rng=None):
            noise = self.own if self.own is not None else rng
            push = np.where(np.asarray(actions) == 1, 1.0, -1.0) * DT
            gust = noise.uniform(-self.gust, self.gust, size=len(states))
            return np.stack([states[:, 0] + DT * states[:, 1],
                             states[:, 1] + push + gust], axis=1)


    class OwnGusts(Boat):
        def step(self, states, actions, rows=None):
            return super().step(states, actions, rows)


    def clear(x, v, gust):
        """Braking with the worst gust (+gust, each step) never goes over: the exact
        viability against every gust in [-gust, gust] (the least position any control
        reaches is braking's, the most any gust pushes is +gust's)."""
        x, v = np.array(x, dtype=np.float64), np.array(v, dtype=np.float64)
        ok = x < 1
        for _ in range(200):
            x, v = x + DT * v, v - DT + gust
            ok &= x < 1
        return ok


    def truth_against(gust, robust=False):
        x, v = (a.reshape(-1) for a in np.meshgrid(XS, VS, indexing="ij"))
        viable = clear(x, v, gust)
        blocked = np.stack([~clear(x + DT * v, v + push + gust, gust)
                            for push in (-DT, DT)], axis=1)
        return ExactTruth(states=np.stack([x, v], axis=1), viable=viable, blocked=blocked,
                          location="Afloat", grid_shape=(len(XS), len(VS)),
                          **({"robust": True} if robust else {}))


    def nominal(spec):
        return truth_against(0.0)


    def robust(spec):
        return truth_against(GUST, robust=True)


    def nominal_declared_robust(spec):
        return truth_against(0.0, robust=True)


    def gusty(spec):
        return Boat(spec, GUST)


    def own_gusts(spec):
        return OwnGusts(spec, GUST, own_noise=True)


    def breeze(spec):
        return Boat(spec, 1e-9)


    def calm(spec):
        return Boat(spec, 0.0)
''')


@pytest.fixture
def boat(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    yield from _importable("gusty_boat", BOAT_MODULE, tmp_path, monkeypatch)


def _boat(root: Path, truth: str, rollouts: str) -> Path:
    path = root / f"{truth}_{rollouts}.json"
    path.write_text(json.dumps({**BOAT_DOC, "hooks": {"truth": f"gusty_boat:{truth}",
                                                       "rollouts": f"gusty_boat:{rollouts}"}}))
    return path


@pytest.mark.parametrize("rollouts", ["gusty", "own_gusts"])
def test_a_noise_free_truth_of_a_gusty_simulator_is_not_proven(
        boat: Path, rollouts: str, caplog: pytest.LogCaptureFixture) -> None:
    # The noise-free truth passes the one-step check (a gust never decides the next step's
    # fall), yet from its viable states at the edge a gust carries the boat where the truth
    # itself says nothing keeps it up. Before, it was kept as exact and proven, and its leak
    # rate judged masks against the wrong set; now it is dropped, as an unproven truth is
    # (the rollouts judge alone), saying why. Noise from the rollouts' rng or of its own.
    from trainer.evaluation import closed_loop_setup

    system = load_system(_boat(boat, "nominal", rollouts))
    with caplog.at_level(logging.WARNING):
        system.load_code()
    said = " ".join(r.getMessage() for r in caplog.records)
    assert system.truth() is None, said
    assert "gusty_boat:nominal" in said and "not robust to the simulator's noise" in said, said
    assert "judged by closed-loop rollouts alone" in said, said
    assert re.search(r"\d[\d,]* of [\d,]* permitted \(viable state, action\) pairs", said), said
    assert "the first: row" in said and "among states the truth calls not viable" in said
    _, truth, _ = closed_loop_setup(system.spec, None, system)
    assert truth is None


def test_a_truth_computed_against_every_gust_passes_and_may_say_so(
        boat: Path, caplog: pytest.LogCaptureFixture) -> None:
    import gusty_boat  # type: ignore[import-not-found]

    system = load_system(_boat(boat, "robust", "gusty"))
    with caplog.at_level(logging.WARNING):
        system.load_code()
    truth = system.truth()
    assert truth is not None and truth.robust, caplog.text
    assert caplog.text == ""
    from dataclasses import replace

    from trainer.exact_truth import check_truth

    assert check_truth(replace(truth, robust="yes"), system.spec) == (
        "robust must be True or False, got 'yes'")
    # The same truth, not declared robust, passes too, with a word that draws can refute a
    # truth, not prove it.
    from trainer.exact_truth import check_truth_noise

    spec = system.spec
    undeclared = gusty_boat.truth_against(gusty_boat.GUST)
    assert not undeclared.robust
    checked = check_truth_noise(undeclared, system.rollouts(), spec)
    assert checked.stochastic and checked.problem is None, checked
    assert checked.note is not None and "not declared robust" in checked.note, checked


def test_noise_too_small_to_matter_leaves_the_noise_free_truth_standing(
        boat: Path, caplog: pytest.LogCaptureFixture) -> None:
    system = load_system(_boat(boat, "nominal", "breeze"))
    with caplog.at_level(logging.WARNING):
        system.load_code()
    assert system.truth() is not None, caplog.text
    assert "not robust" not in caplog.text
    # A step that takes an rng and draws nothing from it is found deterministic: no word
    # about robustness.
    import gusty_boat  # type: ignore[import-not-found]

    from trainer.exact_truth import check_truth_noise

    calm = check_truth_noise(gusty_boat.nominal(system.spec), gusty_boat.calm(system.spec),
                             system.spec)
    assert (calm.stochastic, calm.problem, calm.note) == (False, None, None), calm


def test_a_truth_declared_robust_that_the_draws_refute_is_refused(boat: Path) -> None:
    system = load_system(_boat(boat, "nominal_declared_robust", "gusty"))
    with pytest.raises(ValueError, match=r"gusty_boat:nominal_declared_robust.*gusty_boat:gusty"
                       r".*declared robust"):
        system.load_code()


def test_a_deterministic_simulator_is_not_stepped_again_beyond_a_small_probe() -> None:
    # The bundled pendulum's check costs what it cost: its step is tried twice on a few
    # pairs (to see that it repeats), not once per draw on every pair.
    from trainer.envs.pendulum import PendulumRollouts
    from trainer.exact_truth import TRUTH_NOISE_PROBE, check_truth_noise, check_truth_steps

    stepped: list[int] = []

    class Counting(PendulumRollouts):
        def step(self, states: np.ndarray, actions: np.ndarray,
                 rows: np.ndarray | None = None) -> np.ndarray:
            stepped.append(len(states))
            return super().step(states, actions, rows)

    system = load_system("inverse_pendulum")
    truth = system.truth()
    assert truth is not None
    checked = check_truth_noise(truth, Counting(), system.spec)
    assert (checked.stochastic, checked.problem, checked.note) == (False, None, None)
    assert sum(stepped) <= 2 * TRUTH_NOISE_PROBE, stepped
    assert check_truth_steps(truth, Counting(), system.spec) == (None, None)


def test_a_one_step_fall_under_some_draw_refutes_a_noise_free_truth(hooks: Path) -> None:
    # The rail: a gust of up to 0.3 on a push of 0.1. From x >= 0.8 some gust throws it
    # over the edge at the next step whatever it does; the noise-free truth calls it viable.
    from trainer.exact_truth import ExactTruth, check_truth_noise

    system = load_system(_system(hooks, "seeded"))
    spec = system.spec
    x = np.round(np.arange(-1.0, 1.0, 0.01), 10)
    truth = ExactTruth(states=x[:, None], viable=np.ones(len(x), dtype=bool),
                       blocked=np.stack([np.zeros(len(x), dtype=bool), x + 0.1 >= 1], axis=1),
                       location="Up")
    problem = check_truth_noise(truth, system.rollouts(), spec, draws=16).problem
    assert problem is not None and "which falls" in problem, problem
    assert re.search(r"and (\d+) of its 200 viable states under every permitted action",
                     problem), problem


def test_a_deterministic_simulator_whose_step_takes_an_rng_still_refuses_a_wrong_truth(
        hooks: Path) -> None:
    # A step that takes an rng and draws nothing from it (a noise option that is off) is
    # deterministic: a truth whose permitted step falls is another system's, and refused
    # naming both hooks, as for a step that takes no rng. Before, its one-step fall was
    # read as a draw of noise: the truth was dropped with a warning that called the
    # simulator stochastic, and training went on without it.
    from trainer.exact_truth import check_truth_noise

    path = hooks / "calm_wrong.json"
    path.write_text(json.dumps({**SPEC_DOC, "hooks": {
        "truth": "gusty_sim:another_rails_truth", "rollouts": "gusty_sim:calm"}}))
    system = load_system(path)
    with pytest.raises(ValueError, match=r"gusty_sim:another_rails_truth.*gusty_sim:calm.*"
                       r"next step the simulator and the monitor call a fall"):
        system.load_code()
    import gusty_sim  # type: ignore[import-not-found]

    spec = system.spec
    checked = check_truth_noise(gusty_sim.another_rails_truth(spec), gusty_sim.calm(spec), spec)
    assert (checked.stochastic, checked.problem, checked.note) == (False, None, None), checked


def test_a_simulator_that_returns_one_buffer_for_every_step_is_found_stochastic(
        hooks: Path) -> None:
    # Its gusts are its own and it returns the same array object from every step (written
    # in place): comparing what one step returned with what the next returned compared the
    # buffer with itself, so it passed as repeatable and deterministic, and a truth that a
    # gust refutes was kept as proven without a word.
    import gusty_sim  # type: ignore[import-not-found]

    from trainer.exact_truth import ExactTruth, check_truth_noise
    from trainer.rollout_system import unrepeatable

    spec = load_system(_system(hooks, "own_noise_in_place")).spec
    x = np.round(np.arange(-1.0, 1.0, 0.01), 10)
    truth = ExactTruth(states=x[:, None], viable=np.ones(len(x), dtype=bool),
                       blocked=np.stack([np.zeros(len(x), dtype=bool), x + 0.1 >= 1], axis=1),
                       location="Up")
    sim = gusty_sim.own_noise_in_place(spec)
    checked = check_truth_noise(truth, sim, spec)
    assert checked.stochastic and checked.problem is not None, checked
    assert "which falls" in checked.problem, checked.problem
    said = unrepeatable(sim, spec)
    assert said is not None and "steps are not repeatable" in said, said


TRACK_DOC = {
    "name": "puck_on_a_track",
    "state": [{"name": "x", "scale": 1.0, "low": -3.0, "high": 3.0},
              {"name": "y", "scale": 1.0, "low": -3.0, "high": 3.0}],
    "actions": ["left", "hold", "right"],
    "monitor": {"type": "moore", "locations": ["On", "Off"], "initial": "On",
                "outputs": {"On": 1, "Off": -1}, "inputs": ["x", "y", "action"],
                "transitions": [{"source": "On", "target": "Off",
                                 "guard": "abs(y - x / 3) >= 0.5"}]},
}
TRACK_PUSH = np.array([-0.02, 0.0, 0.02])


class Track:
    """A puck on the track y = x / 3, sliding 0.1 along it each step with a gust uniform in
    [-0.01, 0.01] along it too. Its offset from the track doubles each step and the action
    pushes it by TRACK_PUSH: o' = 2 o + u. The gust never moves the offset, so the viable
    set is |o| <= 0.02 for every draw of it."""

    max_steps = 20

    def __init__(self, spec: SystemSpec) -> None:
        self.spec = spec

    def sample_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        x = rng.uniform(-0.5, 0.5, size=n)
        return np.stack([x, x / 3], axis=1)

    def step(self, states: np.ndarray, actions: np.ndarray, rows: np.ndarray | None = None,
             rng: np.random.Generator | None = None) -> np.ndarray:
        assert rng is not None
        offset = states[:, 1] - states[:, 0] / 3
        x = states[:, 0] + 0.1 + rng.uniform(-0.01, 0.01, size=len(states))
        return np.stack([x, x / 3 + 2 * offset + TRACK_PUSH[np.asarray(actions)]], axis=1)


def test_a_correct_truth_too_coarse_for_its_viable_set_is_not_called_not_robust() -> None:
    # The exact, robust truth of the track on a grid of 0.1, coarser than its viable band
    # (0.04 wide): a gust-free step already takes a viable state to a viable successor in a
    # cell whose every corner is off the band. The lattice rule cannot tell that from
    # noise, so the truth is not proven; before, the message said flatly that it "is not
    # robust to the simulator's noise" (and the docs that the grid's resolution refutes no
    # correct truth), sending its author after noise that changes nothing.
    from trainer.exact_truth import ExactTruth, check_truth_noise, truth_in_domain

    spec = SystemSpec.model_validate(TRACK_DOC)
    axis = np.round(np.arange(-1.0, 1.0001, 0.1), 10)
    x, y = (a.reshape(-1) for a in np.meshgrid(axis, axis, indexing="ij"))
    offset = y - x / 3
    viable = np.abs(offset) <= 0.02 + 1e-9
    blocked = ~viable[:, None] | (np.abs(2 * offset[:, None] + TRACK_PUSH) > 0.02 + 1e-9)
    truth, _ = truth_in_domain(ExactTruth(states=np.stack([x, y], axis=1), viable=viable,
                                          blocked=blocked, location="On", robust=True), spec)
    problem = check_truth_noise(truth, Track(spec), spec).problem
    assert problem is not None, problem  # the check cannot vouch for it
    assert "or its grid is too coarse to show its viable set there" in problem, problem
    assert "refine it there" in problem and "which falls" not in problem, problem


def _boat_that(module: Any, after: Callable[[np.ndarray, np.ndarray, np.random.Generator],
                                           None]) -> type:
    """The gusty boat's simulator, with `after(successors, actions, rng)` run after each of
    its steps (to write on what it returns or on what it was handed)."""

    class Boat(module.Boat):  # type: ignore[misc, name-defined]
        def step(self, states: np.ndarray, actions: np.ndarray, rows: np.ndarray | None = None,
                 rng: np.random.Generator | None = None) -> np.ndarray:
            out = super().step(states, actions, rows, rng)
            after(out, actions, rng)
            return out

    return Boat


def test_a_step_that_writes_on_the_actions_it_is_handed_changes_nothing_judged(
        boat: Path) -> None:
    # A simulator may use the actions array it is handed as scratch (numpy code often
    # does). The truth check steps the same pairs with one draw after another: the later
    # draws stepped what the first had written there, not the pairs' actions.
    import gusty_boat  # type: ignore[import-not-found]

    from trainer.exact_truth import check_truth_noise

    def scribble(out: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> None:
        actions[:] = 1 - actions  # scratch

    scribbles = _boat_that(gusty_boat, scribble)
    spec = load_system(_boat(boat, "nominal", "gusty")).spec
    truth = gusty_boat.nominal(spec)
    clean = check_truth_noise(truth, gusty_boat.gusty(spec), spec)
    assert clean.problem is not None
    assert check_truth_noise(truth, scribbles(spec, gusty_boat.GUST), spec) == clean


def test_successors_that_some_draw_makes_not_finite_are_counted_not_passed_over(
        boat: Path) -> None:
    # A simulator that blows up on some draws (NaN successors) was judged on its finite
    # ones alone, and a truth declared robust passed without a word about the rest.
    import gusty_boat  # type: ignore[import-not-found]

    from trainer.exact_truth import check_truth_noise

    def blow_up(out: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> None:
        out[rng.uniform(size=len(out)) < 0.01] = np.nan

    blows_up = _boat_that(gusty_boat, blow_up)
    spec = load_system(_boat(boat, "robust", "gusty")).spec
    truth = gusty_boat.robust(spec)
    assert check_truth_noise(truth, gusty_boat.gusty(spec), spec).note is None  # it holds
    checked = check_truth_noise(truth, blows_up(spec, gusty_boat.GUST), spec)
    assert checked.problem is None and checked.note is not None, checked
    assert re.search(r"[\d,]+ of the pairs were stepped to states that are not finite",
                     checked.note), checked.note


def test_a_simulator_that_differs_only_in_its_last_bits_is_deterministic(boat: Path) -> None:
    # Threaded sums or a GPU's atomics make a deterministic simulator differ between two
    # calls in the last bits. Compared bit for bit, it was called stochastic: a warning
    # that its noise is not seeded at every load, its truth stepped 16 more times, and a
    # truth that holds called "not declared robust".
    import gusty_boat  # type: ignore[import-not-found]

    from trainer.exact_truth import check_truth_noise
    from trainer.rollout_system import unrepeatable

    spec = load_system(_boat(boat, "nominal", "gusty")).spec
    jitter = gusty_boat.Boat(spec, 1e-13, own_noise=True)
    assert unrepeatable(jitter, spec) is None
    assert check_truth_noise(gusty_boat.nominal(spec), jitter, spec).stochastic is False
    gusts = gusty_boat.Boat(spec, gusty_boat.GUST, own_noise=True)  # noise that is noise
    assert unrepeatable(gusts, spec) is not None
    assert check_truth_noise(gusty_boat.nominal(spec), gusts, spec).stochastic is True
