"""A system the project has never seen: a system file and a Gymnasium env as `module:id`.

The env is written here, into a throwaway module; nothing in trainer/ knows it.
It trains with `safety-estimator train --system FILE`, evaluates in closed loop
(no exact truth: rollouts in the env), its checkpoint shields a random
controller at its own served threshold, and the service serves it.
"""

from __future__ import annotations

import contextlib
import io
import json
import socket
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from service.client import SafetyClient
from service.testing import ServerProcess
from trainer import load_checkpoint
from trainer.cli import main
from trainer.closed_loop import random_controller, shielded_rollouts
from trainer.registry import bundled_path, load_system

ENV_MODULE = textwrap.dedent('''
    """A cart on a rail (double integrator): accelerate left, coast, accelerate right."""
    import gymnasium as gym
    import numpy as np
    from gymnasium.envs.registration import register, registry


    class Rail(gym.Env):
        metadata = {"render_modes": []}

        def __init__(self, render_mode=None):
            self.render_mode = render_mode
            self.action_space = gym.spaces.Discrete(3)
            self.observation_space = gym.spaces.Box(-3.0, 3.0, shape=(2,), dtype=np.float32)
            self.s = np.zeros(2)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.s = self.np_random.uniform(-0.3, 0.3, size=2)
            return self.s.astype(np.float32), {}

        def step(self, action):
            x, v = self.s
            v = v + 0.1 * 2.0 * (int(action) - 1)
            x = x + 0.1 * v
            self.s = np.array([x, v])
            done = bool(abs(x) >= 1.0)
            return self.s.astype(np.float32), 0.0 if done else 1.0, done, False, {}


    if "ByoRail-v0" not in registry:
        register(id="ByoRail-v0", entry_point=Rail, max_episode_steps=100)
        # The same rail cut to 2 steps: from its starts no episode can reach the end.
        register(id="ByoRailShort-v0", entry_point=Rail, max_episode_steps=2)
''')

SYSTEM = {
    "name": "byo_rail",
    "env_id": "byo_rail_env:ByoRail-v0",
    "state": [{"name": "x", "scale": 1.0, "low": -3.0, "high": 3.0},
              {"name": "v", "scale": 1.0, "low": -3.0, "high": 3.0}],
    "actions": ["left", "coast", "right"],
    "monitor": {
        "type": "moore", "locations": ["OnRail", "Crashed"], "initial": "OnRail",
        "outputs": {"OnRail": 1, "Crashed": -1}, "inputs": ["x", "v", "action"],
        "transitions": [{"source": "OnRail", "target": "Crashed", "guard": "abs(x) >= 1.0"}],
    },
}


def _forget_rail_env() -> None:
    """Undo what importing the env module did: the module and its Gymnasium id."""
    from gymnasium.envs.registration import registry

    sys.modules.pop("byo_rail_env", None)
    registry.pop("ByoRail-v0", None)
    registry.pop("ByoRailShort-v0", None)


@pytest.fixture(scope="module")
def system_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("byo")
    (root / "byo_rail_env.py").write_text(ENV_MODULE)
    sys.path.insert(0, str(root))
    path = root / "rail.json"
    path.write_text(json.dumps(SYSTEM))
    yield path
    sys.path.remove(str(root))
    _forget_rail_env()


@pytest.fixture(scope="module")
def checkpoint(system_file: Path) -> Path:
    out = system_file.parent / "rail.safetensors"
    with contextlib.redirect_stdout(io.StringIO()) as said:
        rc = main(["train", "--system", str(system_file), "--episodes", "20", "--seed", "0",
                   "--quiet", "--calibration-episodes", "60", "--out", str(out)])
    assert rc == 0  # the calibration passed: some threshold and margin hold
    # With no truth it says what the pass rests on: the starts' episodes alone.
    assert "no exact truth: only episodes from the system's starts" in said.getvalue()
    return out


def test_it_trains_and_its_checkpoint_carries_the_system(checkpoint: Path) -> None:
    ck = load_checkpoint(checkpoint)
    assert ck.spec.name == "byo_rail" and ck.spec.n_actions == 3
    p = ck.meta.provenance
    assert (p.variant, p.seed, p.episodes, p.env_id) == ("double", 0, 20,
                                                         "byo_rail_env:ByoRail-v0")
    assert p.steps == p.transitions_seen > 0 and ck.meta.controller is not None
    assert ck.meta.calibration is not None and ck.meta.calibration.passed
    assert ck.meta.metrics["closed_loop"]["falls"] == 0
    assert "groundtruth" not in ck.meta.metrics  # no exact truth for this system


def test_it_shields_a_random_controller_at_its_own_threshold(
        system_file: Path, checkpoint: Path) -> None:
    est = load_checkpoint(checkpoint).estimator()
    system = load_system(system_file)
    sim = system.rollouts()
    starts = sim.sample_starts(100, np.random.default_rng(7))
    stats = shielded_rollouts(est, sim, random_controller, starts, est.threshold,
                              np.random.default_rng(8))
    assert stats.falls == 0 and stats.mean_length == sim.max_steps
    # Without the shield a random controller crashes: the mask is doing the work.
    unshielded = shielded_rollouts(est, sim, random_controller, sim.sample_starts(
        100, np.random.default_rng(7)), -1.0, np.random.default_rng(8))
    assert unshielded.falls > 50


def test_evaluate_without_a_truth_runs_the_closed_loop(
        checkpoint: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", str(checkpoint), "--episodes", "50"]) == 0
    out = capsys.readouterr().out
    assert "no exact truth" in out and "falls_start_random" in out
    # Without a truth, only the training data's reach is shown beside the domain.
    assert "  x: domain [-3, 3]; learned from [" in out and "truth [" not in out, out


def test_it_serves(checkpoint: Path, tmp_path: Path) -> None:
    est = load_checkpoint(checkpoint).estimator()
    server = ServerProcess(checkpoint, tmp_path / "data", preloaded=True)
    with server.start() as entered, SafetyClient(server.url) as client:
        # Started, then entered: one process (a second could not bind the port while the
        # first answered its readiness probe, and the first would outlive the test).
        assert entered is server
        with pytest.raises(RuntimeError, match="already running"):
            server.start()
        model = client.model()
        assert model["system"] == "byo_rail" and model["actions"] == ["left", "coast", "right"]
        states = np.random.default_rng(0).uniform(-0.9, 0.9, size=(64, 2))
        doc = client.masks(states, "OnRail")
        np.testing.assert_array_equal(doc["mask"], est.query(states, "OnRail").mask)
    assert not server.running
    with pytest.raises(OSError):  # nothing is left listening on the port
        socket.create_connection(("127.0.0.1", server.port), timeout=2).close()


def test_episodes_that_cannot_fall_vouch_for_no_mask(
        system_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Before, an untrained network calibrated on episodes too short to fall passed at the
    # least blocking candidate and served every action allowed (every shielded episode of
    # the real system then fell): with no truth, the episodes are all the evidence.
    short = tmp_path / "short.json"
    short.write_text(json.dumps(dict(SYSTEM, env_id="byo_rail_env:ByoRailShort-v0")))

    def calibrate_untrained(system: Path) -> tuple[int, str, Path]:
        untrained, out = tmp_path / f"{system.stem}.safetensors", tmp_path / "cal.safetensors"
        assert main(["init", "--system", str(system), "--out", str(untrained)]) == 0
        capsys.readouterr()
        rc = main(["calibrate", str(untrained), "--system", str(system),
                   "--calibration-episodes", "50", "--candidates", "-0.5", "0.5", "--margins",
                   "0", "--out", str(out)])
        return rc, capsys.readouterr().out, out

    rc, said, out = calibrate_untrained(short)
    assert rc == 2 and not out.exists(), said
    assert "nothing judged the mask" in said and "none of 50 random episodes" in said
    assert "mean length 2.0 steps" in said and "max_steps" in said
    # On the real rail, unshielded episodes fall: the candidates are judged by them.
    rc, said, out = calibrate_untrained(system_file)
    assert rc == 2 and "nothing judged" not in said and "falls" in said, said
    assert "fell on its first step" not in said
    # A guard that holds everywhere: every episode falls at once, whatever the mask.
    doc = json.loads(json.dumps(SYSTEM))
    doc["monitor"]["transitions"][0]["guard"] = "abs(x) >= 0"
    always = tmp_path / "always.json"
    always.write_text(json.dumps(doc))
    rc, said, out = calibrate_untrained(always)
    assert rc == 2 and "every one of 50 random episodes fell on its first step" in said, said


def test_evaluate_refuses_a_file_that_is_not_a_checkpoint(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"not a checkpoint")
    assert main(["evaluate", str(bad)]) == 2
    assert "cannot evaluate" in capsys.readouterr().err


def test_a_system_files_hooks_judge_its_checkpoint(tmp_path: Path) -> None:
    # The bundled tank's file under another name: nothing in trainer/ knows "my_tank", so
    # only the file's own hooks (exact truth, rollouts) can judge it. Calibration must
    # then require zero leaks on that truth, and evaluate uses it when given the file.
    doc = json.loads((Path(__file__).parent.parent / "trainer" / "systems" / "tank.json")
                     .read_text())
    doc["name"] = "my_tank"
    assert doc["hooks"]["truth"]
    path = tmp_path / "my_tank.json"
    path.write_text(json.dumps(doc))
    out = tmp_path / "my_tank.safetensors"
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        main(["train", "--system", str(path), "--episodes", "6", "--quiet",
              "--calibration-episodes", "10", "--candidates", "0.5", "--margins", "0",
              "--out", str(out)])
    assert "accuracy vs the exact truth" in text.getvalue()
    ck = load_checkpoint(out)
    assert "groundtruth" in ck.meta.metrics and ck.meta.calibration is not None
    assert ck.meta.calibration.tried[0]["leak_rate"] is not None  # judged on the truth

    def evaluate(*extra: str) -> tuple[int, str]:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
            rc = main(["evaluate", str(out), "--episodes", "3", "--threshold", "0.5", *extra])
        return rc, buf.getvalue()

    rc, said = evaluate("--system", str(path))
    assert rc == 0 and "states of the exact truth" in said
    rc, said = evaluate()
    assert rc == 0 and "no exact truth" in said and "--system FILE" in said
    # The same system with other bounds: judged as the checkpoint's, and said so.
    narrow = json.loads(path.read_text())
    narrow["state"][0]["high"] = narrow["state"][0]["high"] / 2
    (tmp_path / "narrow.json").write_text(json.dumps(narrow))
    rc, said = evaluate("--system", str(tmp_path / "narrow.json"))
    assert rc == 0 and "gives other bounds than the checkpoint" in said, said
    assert "the checkpoint's domain is the one served and judged" in said
    rc, said = evaluate("--system", "tank")  # another system: its hooks cannot judge this one
    assert rc == 2 and "not the checkpoint's" in said
    # Another version of the same system is named by what differs.
    other = json.loads(path.read_text())
    guard = other["monitor"]["transitions"][0]["guard"]
    other["monitor"]["transitions"][0]["guard"] = f"({guard}) or ({guard})"
    (tmp_path / "other.json").write_text(json.dumps(other))
    rc, said = evaluate("--system", str(tmp_path / "other.json"))
    assert rc == 2 and "(they differ in: monitor)" in said, said


def test_a_module_not_on_the_path_is_named_before_training(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The env's module and a hook's module are not importable from here: train refuses at
    # once (no episode run, no progress bar), naming the module and PYTHONPATH.
    path = tmp_path / "lost.json"
    path.write_text(json.dumps({**SYSTEM, "env_id": "lost_rail_env:LostRail-v0"}))
    assert main(["train", "--system", str(path), "--episodes", "5", "--out",
                 str(tmp_path / "x.safetensors")]) == 2
    err = capsys.readouterr().err
    assert "'lost_rail_env' cannot be imported" in err and "PYTHONPATH" in err
    assert err.strip().count("\n") == 0  # the error alone: no progress bar went first
    path.write_text(json.dumps({**SYSTEM, "hooks": {"truth": "lost_truths:truth"}}))
    assert main(["train", "--system", str(path), "--episodes", "5", "--out",
                 str(tmp_path / "x.safetensors")]) == 2
    err = capsys.readouterr().err
    assert "hook truth 'lost_truths:truth'" in err and "PYTHONPATH" in err
    assert not (tmp_path / "x.safetensors").exists()


@pytest.mark.parametrize("hooks", [["truth"], ["truth", "rollouts", "vector"]])
def test_an_env_that_does_not_fit_the_system_file_is_said_before_its_hooks_are_judged(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], hooks: list[str]) -> None:
    # A system file that says 4 actions for the tank's 3-action env, its hooks written for
    # the env: the root cause is the env against the file, said as without the hooks.
    # Before, the truth hook was judged first and refused for its (N, 3) blocked array.
    doc = json.loads(bundled_path("tank").read_text())
    doc["actions"] = [*doc["actions"], "spill"]
    doc["hooks"] = {k: v for k, v in doc["hooks"].items() if k in hooks}
    path = tmp_path / "tank4.json"
    path.write_text(json.dumps(doc))
    assert main(["train", "--system", str(path), "--episodes", "2", "--no-calibrate",
                 "--out", str(tmp_path / "x.safetensors")]) == 2
    err = capsys.readouterr().err
    assert "safety_estimator/Tank-v0: has 3 actions, the system 4" in err, err
    assert "hook truth" not in err and not (tmp_path / "x.safetensors").exists()


@pytest.mark.parametrize("flags", [["--start-range", "0.2"], ["--start-omega-range", "1"],
                                   ["--set", "pendulum.dt=0.05"]])
def test_the_pendulums_flags_are_refused_for_another_system(
        system_file: Path, tmp_path: Path, flags: list[str],
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--system", str(system_file), "--episodes", "5", "--quiet",
                 "--out", str(tmp_path / "x.safetensors"), *flags]) == 2
    err = capsys.readouterr().err
    assert flags[0] in err and "system byo_rail has its own env" in err
    assert not (tmp_path / "x.safetensors").exists()


HOOKS_MODULE = textwrap.dedent('''
    import numpy as np
    from trainer.exact_truth import ExactTruth

    def no_truth(spec):
        return None

    def empty_truth(spec):
        return ExactTruth(states=np.empty((0, 2)), viable=np.empty(0, bool),
                          blocked=np.empty((0, 3), bool), location="OnRail")

    def nothing_viable(spec):
        return ExactTruth(states=np.zeros((4, 2)), viable=np.zeros(4, bool),
                          blocked=np.ones((4, 3), bool), location="OnRail")

    def at_the_crash(spec):
        return ExactTruth(states=np.zeros((4, 2)), viable=np.ones(4, bool),
                          blocked=np.zeros((4, 3), bool), location="Crashed")

    def failing(spec):
        raise RuntimeError("boom")

    def stuck(spec):  # viable, yet nothing keeps it so
        return ExactTruth(states=np.zeros((4, 2)), viable=np.ones(4, bool),
                          blocked=np.ones((4, 3), bool), location="OnRail")

    def loose(spec):  # not viable, yet an action is fine
        return ExactTruth(states=np.zeros((4, 2)), viable=np.array([True, True, True, False]),
                          blocked=np.zeros((4, 3), bool), location="OnRail")

    def beyond(spec):  # x = 5 is beyond the rail's bounds [-3, 3]
        return ExactTruth(states=np.array([[0.0, 0.0], [5.0, 0.0]]), viable=np.ones(2, bool),
                          blocked=np.zeros((2, 3), bool), location="OnRail")

    def where_the_monitor_is_not(spec):  # at x = 2 the monitor has left OnRail
        return ExactTruth(states=np.array([[0.0, 0.0], [2.0, 0.0]]), viable=np.ones(2, bool),
                          blocked=np.zeros((2, 3), bool), location="OnRail")

    def gym_sim(spec):  # keeps its episodes' states: each try must start afresh
        from trainer.envs.gym_vector import GymRollouts
        return GymRollouts(spec.env_id, spec, 50)

    def all_beyond(spec):
        return ExactTruth(states=np.array([[5.0, 0.0], [-5.0, 0.0]]), viable=np.ones(2, bool),
                          blocked=np.zeros((2, 3), bool), location="OnRail")

    def no_rollouts(spec):
        return 42

    class Sim:
        def __init__(self, spec, starts=None, step=None, max_steps=50):
            self.spec, self.max_steps = spec, max_steps
            self._starts, self._step = starts, step

        def sample_starts(self, n, rng):
            return self._starts(n) if self._starts else np.zeros((n, 2))

        def step(self, states, actions, rows=None):
            return self._step(states) if self._step else states + 0.01

    def starts_as_a_list(spec):
        return Sim(spec, starts=lambda n: [[0.0, 0.0]] * n)

    def nan_starts(spec):
        return Sim(spec, starts=lambda n: np.full((n, 2), np.nan))

    def step_of_another_shape(spec):
        return Sim(spec, step=lambda s: s[:, :1])

    def step_that_fails(spec):
        return Sim(spec, step=lambda s: 1 / 0)

    def no_steps(spec):
        return Sim(spec, max_steps=0)
''')


@pytest.mark.parametrize(("hook", "said"), [
    ("truth:no_truth", "returned NoneType, not ExactTruth"),
    ("truth:empty_truth", "states must be (N >= 1, 2)"),
    ("truth:nothing_viable", "no state is viable"),
    ("truth:at_the_crash", "location 'Crashed' is unsafe"),
    ("truth:failing", "failed: RuntimeError: boom"),
    ("truth:stuck", "4 viable states have every action blocked (the first: row 0"),
    ("truth:loose", "1 states that are not viable have an action not blocked"),
    ("truth:all_beyond", "no viable state lies within the system's domain at its location "
                         "(row 0, state_out_of_bounds: x = 5.0"),
    ("rollouts:no_rollouts", "returned int, not an object with spec, max_steps"),
    ("rollouts:starts_as_a_list", "sample_starts(3, rng) returned list, not a numpy array"),
    ("rollouts:nan_starts", "sample_starts(3, rng) returned values that are not finite"),
    ("rollouts:step_of_another_shape", "step(starts, action 0) returned shape (3, 1), not"),
    ("rollouts:step_that_fails", "failed when tried on 3 starts: ZeroDivisionError"),
    ("rollouts:no_steps", "max_steps must be an integer >= 1, got 0"),
])
def test_what_a_hook_returns_is_checked_and_named(
        tmp_path: Path, hook: str, said: str, capsys: pytest.CaptureFixture[str]) -> None:
    # A truth that is none, or checks nothing, would let calibration pass on rollouts alone.
    # And train calls the hooks before its first episode: a wrong return is refused then,
    # not after a training run that is then thrown away.
    (tmp_path / "byo_bad_hooks.py").write_text(HOOKS_MODULE)
    (tmp_path / "byo_rail_env.py").write_text(ENV_MODULE)
    had_env = "byo_rail_env" in sys.modules
    what, _, fn = hook.partition(":")
    path = tmp_path / "hooked.json"
    path.write_text(json.dumps({**SYSTEM, "hooks": {what: f"byo_bad_hooks:{fn}"}}))
    sys.path.insert(0, str(tmp_path))
    try:
        with pytest.raises(ValueError, match="byo_bad_hooks") as info:
            load_system(path).load_code()  # what every command does before its work
        assert said in str(info.value)
        out = tmp_path / "x.safetensors"
        assert main(["train", "--system", str(path), "--episodes", "5", "--no-calibrate",
                     "--out", str(out)]) == 2
        printed = capsys.readouterr()
        assert said in printed.err and printed.err.strip().count("\n") == 0, printed.err
        assert "episodes" not in printed.out and not out.exists()  # nothing was trained
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("byo_bad_hooks", None)
        if not had_env:
            _forget_rail_env()


def test_a_simulator_that_keeps_its_episodes_passes_the_hook_check(tmp_path: Path) -> None:
    (tmp_path / "byo_bad_hooks.py").write_text(HOOKS_MODULE)
    (tmp_path / "byo_rail_env.py").write_text(ENV_MODULE)
    had_env = "byo_rail_env" in sys.modules
    path = tmp_path / "hooked.json"
    path.write_text(json.dumps({**SYSTEM, "hooks": {"rollouts": "byo_bad_hooks:gym_sim"}}))
    sys.path.insert(0, str(tmp_path))
    try:
        load_system(path).load_code()  # each action tried on starts drawn afresh
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("byo_bad_hooks", None)
        if not had_env:
            _forget_rail_env()


@pytest.mark.parametrize(("hook", "said"), [
    ("beyond", "state_out_of_bounds: x = 5.0"),
    ("where_the_monitor_is_not", "monitor_leaves_location"),
])
def test_a_truths_pairs_outside_the_domain_are_left_out_and_said(
        tmp_path: Path, hook: str, said: str, caplog: pytest.LogCaptureFixture) -> None:
    # Every action is answered blocked there, whatever the network says: such pairs would
    # judge the domain, not the mask (a grid repeated at every safe location has them).
    (tmp_path / "byo_bad_hooks.py").write_text(HOOKS_MODULE)
    path = tmp_path / "hooked.json"
    path.write_text(json.dumps({**{k: v for k, v in SYSTEM.items() if k != "env_id"},
                                "hooks": {"truth": f"byo_bad_hooks:{hook}"}}))
    sys.path.insert(0, str(tmp_path))
    try:
        with caplog.at_level("WARNING", logger="trainer.registry"):
            truth = load_system(path).truth()
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("byo_bad_hooks", None)
    assert truth.states.tolist() == [[0.0, 0.0]]  # the pair inside, alone
    assert "1 of the truth's 2 (state, location) pairs lie outside the system's domain" in \
        caplog.text and f"(the first: row 1, {said}" in caplog.text, caplog.text


def test_a_checkpoint_does_not_make_evaluate_import_its_env_module(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The env id's module would run as it is imported: a file from elsewhere must not
    # make this process run code, so its system file (and the module's path) is needed.
    (tmp_path / "byo_probe_env.py").write_text(
        f"open({str(tmp_path / 'imported')!r}, 'w').close()\n")
    path = tmp_path / "probe.json"
    path.write_text(json.dumps({**SYSTEM, "env_id": "byo_probe_env:Probe-v0"}))
    ck = tmp_path / "probe.safetensors"
    assert main(["init", "--system", str(path), "--out", str(ck)]) == 0
    sys.path.insert(0, str(tmp_path))
    try:
        assert main(["evaluate", str(ck), "--episodes", "2", "--no-png"]) == 2
        assert "does not make this process import" in capsys.readouterr().err
        assert not (tmp_path / "imported").exists()
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("byo_probe_env", None)


def test_a_system_that_only_takes_the_pendulums_name_trains_as_itself(
        tmp_path: Path) -> None:
    # Not the bundled pendulum (its monitor, actions and physics): the file as written.
    doc = json.loads((Path(__file__).resolve().parent.parent / "trainer" / "systems"
                      / "tank.json").read_text())
    doc["name"] = "inverse_pendulum"
    path = tmp_path / "not_the_pendulum.json"
    path.write_text(json.dumps(doc))
    out = tmp_path / "x.safetensors"
    assert main(["train", "--system", str(path), "--episodes", "2", "--no-calibrate",
                 "--calibration-episodes", "2", "--quiet", "--out", str(out)]) == 0
    spec = load_checkpoint(out).spec
    assert spec.name == "inverse_pendulum" and spec.actions == ["close", "hold", "open"]
    assert spec.env_id == "safety_estimator/Tank-v0"


def test_train_says_when_the_env_leaves_the_declared_domain(
        system_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The rail's speed changes by 0.2 a step: a domain of |v| <= 0.25 is left at once,
    # and the service would refuse the states the estimator learned from.
    narrow = json.loads(system_file.read_text())
    narrow["state"][1].update(low=-0.25, high=0.25)
    path = tmp_path / "narrow.json"
    path.write_text(json.dumps(narrow))
    for system, said in ((system_file, False), (path, True)):
        assert main(["train", "--system", str(system), "--episodes", "2", "--no-calibrate",
                     "--calibration-episodes", "2", "--quiet",
                     "--out", str(tmp_path / "x.safetensors")]) == 0
        out = capsys.readouterr().out
        assert ("lie outside system byo_rail's domain" in out) is said, out
    assert "outside system byo_rail's domain (v in [" in out
    assert "domain [-0.25, 0.25]" in out and "x in" not in out


def test_train_says_when_episodes_start_where_the_monitor_cannot_be(
        system_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    # A third location entered at v > 0.1: a start with v > 0.1 at OnRail (where every
    # episode starts) is a state the monitor cannot be at there, so the service answers it
    # out of domain. Before, nothing said so, and each such episode began on the fallback.
    doc = json.loads(json.dumps(SYSTEM))
    doc["monitor"]["locations"] = ["OnRail", "Fast", "Crashed"]
    doc["monitor"]["outputs"]["Fast"] = 1
    doc["monitor"]["transitions"] = [
        {"source": "OnRail", "target": "Crashed", "guard": "abs(x) >= 1.0"},
        {"source": "OnRail", "target": "Fast", "guard": "v > 0.1"},
        {"source": "Fast", "target": "Crashed", "guard": "abs(x) >= 1.0"},
        {"source": "Fast", "target": "OnRail", "guard": "v <= 0.1"}]
    path = tmp_path / "fast.json"
    path.write_text(json.dumps(doc))
    main(["train", "--system", str(path), "--episodes", "6", "--quiet", "--no-calibrate",
          "--calibration-episodes", "10",
          "--out", str(tmp_path / "fast.safetensors")])
    out = capsys.readouterr().out
    assert "transitions in the final buffers are ones the service refuses" in out, out
    assert "at the initial location 'OnRail'" in out and "Start the env's episodes" in out
    # The system as it was says nothing of the kind. Without --out its file is named for
    # it (before, runs/double-seed0, the pendulum's, which docs/SERVICE.md serves).
    monkeypatch.chdir(tmp_path)
    main(["train", "--system", str(system_file), "--episodes", "5", "--quiet",
          "--no-calibrate", "--calibration-episodes", "10"])
    assert "the service refuses" not in capsys.readouterr().out
    assert [p.name for p in (tmp_path / "runs").iterdir()] == [
        "byo_rail-double-seed0.safetensors"]


def test_train_says_when_no_episode_reached_an_unsafe_location(
        system_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A guard that cannot hold within the env's states (|x| >= 100 on a rail whose episodes
    # end at |x| = 1): no -1 signal, so the estimator learns no hidden unsafe state.
    never = json.loads(system_file.read_text())
    never["monitor"]["transitions"][0]["guard"] = "abs(x) >= 100"
    path = tmp_path / "never.json"
    path.write_text(json.dumps(never))
    # Every variant: the single buffer (dqn's too) keeps its falls among the safe rows.
    runs = [(system_file, "double", False), (system_file, "single", False),
            (system_file, "dqn", False), (path, "single", True)]
    for system, variant, said in runs:
        assert main(["train", "--system", str(system), "--episodes", "3", "--no-calibrate",
                     "--calibration-episodes", "2", "--variant", variant, "--quiet",
                     "--out", str(tmp_path / "x.safetensors")]) == 0
        out = capsys.readouterr().out
        assert ("violation episodes: 0 / 3" in out) is said, out
        assert ("no episode of this run reached an unsafe location (Crashed)"
                in out) is said, (variant, out)


def test_a_truth_the_simulator_refutes_is_refused_before_training(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A user narrows the pendulum's monitor (a fall at |theta| >= 0.15) and keeps the
    # bundled hooks, whose truth is the kernel of the 0.35 strip: it permits actions that
    # fall at the next step under the new monitor. Calibration would judge leaks against
    # that set; the command refuses, naming both hooks, before an episode runs.
    doc = json.loads(bundled_path("inverse_pendulum").read_text())
    doc["name"] = "narrow_pendulum"
    doc["monitor"]["transitions"][0]["guard"] = "abs(theta) >= 0.15"
    path = tmp_path / "narrow_pendulum.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="against hook rollouts") as info:
        load_system(path).load_code()
    assert "trainer.envs.hooks:pendulum_truth" in str(info.value)
    assert "call a fall" in str(info.value)
    out = tmp_path / "x.safetensors"
    assert main(["train", "--system", str(path), "--episodes", "5", "--out", str(out)]) == 2
    printed = capsys.readouterr()
    assert "call a fall" in printed.err and "episodes" not in printed.out
    assert not out.exists()
    load_system("inverse_pendulum").load_code()  # the bundled file's hooks agree


def test_a_truth_without_a_simulator_to_judge_it_is_said_to_be_unchecked(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # Without a rollouts hook nothing can step the truth's states (the env cannot be put
    # into them): the truth is taken as given, and the user is told so.
    doc = json.loads(bundled_path("tank").read_text())
    del doc["hooks"]["rollouts"]
    path = tmp_path / "tank_truth_only.json"
    path.write_text(json.dumps(doc))
    with caplog.at_level("WARNING", logger="trainer.registry"):
        load_system(path).load_code()
    assert "is not checked against the system's dynamics" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="trainer.registry"):
        load_system("tank").load_code()
    assert caplog.text == ""


def test_a_truth_that_blocks_nothing_is_questioned_where_its_accuracy_is_printed(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Everything viable, nothing blocked, and no simulator to refute it: IoU 0 and
    # precision 0 whatever the network learns, which the line says rather than reading as
    # a result.
    (tmp_path / "tank_all_viable.py").write_text(textwrap.dedent('''
        import numpy as np
        from trainer.envs.hooks import tank_truth_hook

        def truth(spec):
            t = tank_truth_hook(spec)
            return type(t)(states=t.states, viable=np.ones_like(t.viable),
                           blocked=np.zeros_like(t.blocked), location=t.location)
    '''))
    doc = json.loads(bundled_path("tank").read_text())
    doc["hooks"] = {"truth": "tank_all_viable:truth"}
    path = tmp_path / "tank_all_viable.json"
    path.write_text(json.dumps(doc))
    sys.path.insert(0, str(tmp_path))
    try:
        # The line asserted is printed before the closed-loop report that follows the
        # training; that report's size (--calibration-episodes, default 1000 per
        # controller and start set) changes nothing of it, so it is kept small.
        assert main(["train", "--system", str(path), "--episodes", "3", "--no-calibrate",
                     "--calibration-episodes", "2", "--quiet",
                     "--out", str(tmp_path / "x.safetensors")]) == 0
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("tank_all_viable", None)
    out = capsys.readouterr().out
    assert "the truth blocks nothing here" in out and "IoU 0.000" in out, out
