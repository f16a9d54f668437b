"""The console script: every command reachable, and the import direction trainer -> service."""

from __future__ import annotations

import ast
import logging
import signal
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

import service.main
from service import cli

if TYPE_CHECKING:
    from collections.abc import Callable

    from trainer.system import SystemSpec

ROOT = Path(__file__).resolve().parent.parent
COMMANDS = ("train", "calibrate", "evaluate", "experiment", "serve")


def _imported_modules(path: Path) -> set[str]:
    """Every module a file imports, statically or by importlib/__import__ with a literal name."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
        elif (isinstance(node, ast.Call) and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Name) and node.func.id == "__import__")
                   or (isinstance(node.func, ast.Attribute)
                       and node.func.attr == "import_module"))):
            names.add(node.args[0].value)
    return names


def test_trainer_never_imports_service() -> None:
    files = sorted((ROOT / "trainer").rglob("*.py"))
    assert len(files) > 10
    offenders = {
        str(f.relative_to(ROOT)): sorted(m for m in _imported_modules(f)
                                         if m == "service" or m.startswith("service."))
        for f in files
    }
    assert {f: m for f, m in offenders.items() if m} == {}


def test_import_walk_sees_every_spelling(tmp_path: Path) -> None:
    # The walk above must not pass by missing a form of import.
    f = tmp_path / "m.py"
    f.write_text("import service.app\nfrom service import cli\n"
                 "def f():\n    import importlib\n    importlib.import_module('service.main')\n"
                 "    __import__('service')\n")
    assert _imported_modules(f) >= {"service.app", "service", "service.main"}


def test_console_script_is_the_cli_with_serve() -> None:
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert doc["project"]["scripts"]["safety-estimator"] == "service.cli:main"


def test_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_serve_hands_its_flags_to_the_service(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[list[str]] = []
    monkeypatch.setattr(service.main, "serve", seen.append)
    assert cli.main(["serve", "--port", "9001", "--host", "0.0.0.0"]) == 0
    assert seen == [["--port", "9001", "--host", "0.0.0.0"]]


@pytest.mark.parametrize("name", ["train", "calibrate", "evaluate", "experiment"])
def test_trainer_commands_keep_their_flags(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main([name, "--help"])
    assert info.value.code == 0
    assert f"usage: safety-estimator {name}" in capsys.readouterr().out


def test_calibrate_and_evaluate_draw_what_the_record_drew(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # An experiment member's record is judged on seeds of its own (for_member: 3s, ...):
    # calibrating its file again draws those, not seed 0, and evaluate reports on its
    # record's report draws (seed + 1), unless --seed says otherwise.
    from trainer import load_checkpoint
    from trainer.checkpoint import default_checkpoint_path
    from trainer.closed_loop import closed_loop, summary_row
    from trainer.evaluation import closed_loop_setup

    grid = ["--candidates", "0.925", "--margins", "0", "--calibration-episodes", "20"]
    member = tmp_path / "member.safetensors"
    assert cli.main(["calibrate", str(default_checkpoint_path()), "--out", str(member),
                     "--seed", "6", *grid]) == 0
    first = load_checkpoint(member).meta.calibration
    assert first is not None and first.rule["seed"] == 6
    again = tmp_path / "again.safetensors"
    assert cli.main(["calibrate", str(member), "--out", str(again), *grid]) == 0
    second = load_checkpoint(again).meta.calibration
    assert second is not None and second.rule == first.rule
    assert second.closed_loop == first.closed_loop  # the same draws, the same verdicts
    capsys.readouterr()
    assert cli.main(["evaluate", str(again), "--threshold", "0.5", "--episodes", "20",
                     "--no-png"]) == 0  # where episodes fall, and so tell draws apart
    said = capsys.readouterr().out
    ck = load_checkpoint(again)
    est = ck.estimator()
    system, truth, _ = closed_loop_setup(est.spec)
    lengths = {seed: summary_row(closed_loop(est, system, truth, 0.5, 20, seed=seed))
               ["length_start_random"] for seed in (1, 7)}
    assert lengths[1] != lengths[7]  # the seeds tell apart
    row = said.split("closed loop (")[1].splitlines()[2]
    assert f"{lengths[7]:.4f}" in row and f"{lengths[1]:.4f}" not in row, (lengths, row)


def test_calibrate_writes_the_floors_it_judged(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    # An online checkpoint whose own network calls everything safe, served under the
    # bundled network as its floor: calibration judges the pair, so the file it writes
    # must keep the floor (without it, the mask would allow everything).
    from trainer import load_checkpoint
    from trainer.checkpoint import Provenance, default_checkpoint_path, save_checkpoint

    base = load_checkpoint(default_checkpoint_path())
    layers = [(w, b) for w, b in base.layers]
    layers[-1] = (layers[-1][0], layers[-1][1] + 20.0)
    src = tmp_path / "floored.safetensors"
    save_checkpoint(src, base.spec, layers, "tanh", 0.925, Provenance(command="test"), {},
                    base.replay_core, floors=[(base.layers, "tanh", 0.0)],
                    floor_sources=[base.sha256])
    out = tmp_path / "floored-cal.safetensors"
    assert cli.main(["calibrate", str(src), "--out", str(out), "--candidates", "0.925",
                     "--margins", "0", "--calibration-episodes", "5"]) == 0
    written = load_checkpoint(out)
    assert [f.source_sha256 for f in written.meta.floors] == [base.sha256]
    states = np.random.default_rng(0).uniform([-0.34, -2.0], [0.34, 2.0], size=(2000, 2))
    np.testing.assert_array_equal(written.estimator().query(states, "Upright").mask,
                                  base.estimator().query(states, "Upright").mask)
    # Judged alone (--without-floors), that network allows everything: nothing written.
    alone = tmp_path / "alone.safetensors"
    assert cli.main(["calibrate", str(src), "--out", str(alone), "--candidates", "0.925",
                     "--margins", "0", "--calibration-episodes", "5", "--without-floors"]) == 2
    assert not alone.exists()
    said = capsys.readouterr().out  # it failed on leaks, not falls: nothing was rolled out
    assert "every candidate (margin, threshold) leaks on the exact truth" in said, said
    assert "look at the system's starts" not in said
    assert "The least leaky, margin 0 and tau 0.925, leaks at" in said, said
    assert "0 of them are the fallback's" in said and "more blocking candidates" in said, said
    # A network that blocks every action everywhere leaks only through its fallback (its
    # argmax, action 0, pushes the pendulum over from some viable states): no candidate
    # can block that, and the advice says so instead of asking for more blocking.
    closed = [(w, b) for w, b in base.layers]
    closed[-1] = (np.zeros_like(closed[-1][0]), np.full_like(closed[-1][1], -20.0))
    shut = tmp_path / "shut.safetensors"
    save_checkpoint(shut, base.spec, closed, "tanh", 0.925, Provenance(command="test"), {},
                    base.replay_core)
    assert cli.main(["calibrate", str(shut), "--out", str(alone), "--candidates", "0.5",
                     "0.925", "--margins", "0", "--calibration-episodes", "5"]) == 2
    said = capsys.readouterr().out
    assert "All of them are the fallback's" in said and "more blocking candidates" not in said, said
    assert "out of its domain" not in said  # the truth lies within its trained range
    # The bundled network with a trained range narrower than the truth's states: there
    # every action is answered blocked, and the leaks are said to lie beyond the range
    # (before, "train longer" alone, where the states may be ones the system never reaches).
    from trainer.checkpoint import TrainedRange

    narrow = tmp_path / "narrow.safetensors"
    save_checkpoint(narrow, base.spec, base.layers, "tanh", 0.925, Provenance(command="test"),
                    {}, base.replay_core,
                    trained_range=TrainedRange(low=[-0.2, -1.0], high=[0.2, 1.0]))
    assert cli.main(["calibrate", str(narrow), "--out", str(alone), "--candidates", "0.925",
                     "--margins", "0", "--calibration-episodes", "5"]) == 2
    said = capsys.readouterr().out
    assert "All of them are at viable states the checkpoint answers out of its domain" in said
    assert "limit the truth hook's states to the trained range" in said, said
    # A network that holds by itself sheds the chain it served under.
    chained = tmp_path / "chained.safetensors"
    save_checkpoint(chained, base.spec, base.layers, "tanh", 0.925, Provenance(command="test"),
                    {}, base.replay_core, floors=[(layers, "tanh", 0.0), (base.layers, "tanh",
                                                                          0.0)],
                    floor_sources=[None, base.sha256])
    assert cli.main(["calibrate", str(chained), "--out", str(alone), "--candidates", "0.925",
                     "--margins", "0", "--calibration-episodes", "5", "--without-floors"]) == 0
    shed = load_checkpoint(alone)
    assert shed.meta.floors == [] and shed.vouches
    np.testing.assert_array_equal(shed.estimator().query(states, "Upright").mask,
                                  base.estimator().query(states, "Upright").mask)


def test_calibrate_tries_the_grid_it_is_given(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    from trainer import load_checkpoint
    from trainer.checkpoint import default_checkpoint_path

    out = tmp_path / "calibrated.safetensors"
    assert cli.main(["calibrate", str(default_checkpoint_path()), "--out", str(out),
                     "--candidates", "0.925", "--margins", "0.0025", "0",
                     "--calibration-episodes", "5"]) == 0
    cal = load_checkpoint(out).meta.calibration
    assert cal is not None and cal.passed
    # The first candidate rolled out passed: no choice among ones that fell biases its bound
    # (before, it was always said to).
    assert [t["falls"] for t in cal.tried if t["falls"] is not None] == [0]
    said = capsys.readouterr().out
    assert "the first candidate these episodes judged" in said and "optimistic" not in said
    assert (cal.rule["candidates"], cal.rule["margins"]) == ([0.925], [0.0025, 0.0])
    assert {(t["margin"], t["threshold"]) for t in cal.tried} <= {(0.0, 0.925),
                                                                    (0.0025, 0.925)}
    # A pair that leaks in a patch between the figures' grid points (theta -0.3463, omega
    # 0.96875 lies on the closed-loop grid only) is refused.
    assert cli.main(["calibrate", str(default_checkpoint_path()), "--out", str(out),
                     "--candidates", "0.9", "--margins", "0.0025",
                     "--calibration-episodes", "5"]) == 2
    with pytest.raises(SystemExit) as info:  # refused before any rollout
        cli.main(["calibrate", str(default_checkpoint_path()), "--out", str(out), "--margins",
                  "-1"])
    assert info.value.code == 2
    assert "margins must be numbers in [0, 1]" in capsys.readouterr().err


def test_calibrate_and_evaluate_judge_the_plant_the_checkpoint_trained_on(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The bundled network with a provenance that says it learned a weaker push (force 1.8
    # N, not 2.0): at its served 0.925 that plant's truth has leaks, so calibration on
    # the physics it names must refuse what calibration on the default physics passes.
    from trainer import load_checkpoint
    from trainer.checkpoint import Provenance, default_checkpoint_path, save_checkpoint
    from trainer.evaluation import trained_physics
    from trainer.registry import load_system

    ck = load_checkpoint(default_checkpoint_path())
    config = {**(ck.meta.provenance.config or {})}
    config["pendulum"] = {**config["pendulum"], "force": 1.8}
    weak = tmp_path / "weak.safetensors"
    save_checkpoint(weak, ck.spec, ck.layers, ck.meta.network.activation, ck.served_threshold,
                    ck.meta.provenance.model_copy(update={"config": config}),
                    calibration=ck.meta.calibration)
    assert trained_physics(ck.spec, load_checkpoint(weak).meta.provenance).force == 1.8
    grid = ["--candidates", "0.925", "--margins", "0", "--calibration-episodes", "5"]
    assert cli.main(["calibrate", str(weak), "--out", str(tmp_path / "w2.safetensors"),
                     *grid]) == 2
    said = capsys.readouterr().out
    assert "leak" in said
    png = ["--no-png"]  # what is asserted is printed
    assert cli.main(["evaluate", str(weak), "--threshold", "0.925", "--episodes", "2",
                     *png]) == 0
    weak_iou = [line for line in capsys.readouterr().out.splitlines() if "<- served" in line]
    heatmap = tmp_path / "heatmap.png"  # --png: where it is asked for, not beside the file
    assert cli.main(["evaluate", str(default_checkpoint_path()), "--threshold", "0.925",
                     "--episodes", "2", "--png", str(heatmap)]) == 0
    assert heatmap.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    said = capsys.readouterr().out
    own_iou = [line for line in said.splitlines() if "<- served" in line]
    assert weak_iou and own_iou and weak_iou != own_iou  # another truth judged it
    # How far the truth and the training data reach, against the domain: what a calibration
    # judged is not the whole domain the service answers in (docs/SHIELD.md).
    assert "  omega: domain [-8, 8]; truth [-2.1, 2.1]; learned from [-3.27" in said, said
    # Stored physics this trainer cannot simulate is refused, not replaced by the defaults.
    with pytest.raises(ValueError, match="no pendulum physics this trainer knows"):
        trained_physics(ck.spec, Provenance(config={"pendulum": {**config["pendulum"],
                                                                 "wind": 1.0}}))
    assert trained_physics(ck.spec, Provenance()) is None
    assert trained_physics(load_system("tank").spec, Provenance(config=config)) is None


def test_calibrating_a_file_without_a_record_lets_it_serve(tmp_path: Path) -> None:
    # The bundled network with its record dropped serves every action blocked; calibrate
    # judges it, records the threshold the file named as its training one, and the
    # written file serves the calibrated threshold.
    from trainer import load_checkpoint
    from trainer.checkpoint import default_checkpoint_path, save_checkpoint

    ck = load_checkpoint(default_checkpoint_path())
    bare = tmp_path / "bare.safetensors"
    save_checkpoint(bare, ck.spec, ck.layers, ck.meta.network.activation, -0.5,
                    ck.meta.provenance)
    assert load_checkpoint(bare).estimator().threshold == 1.0
    out = tmp_path / "judged.safetensors"
    assert cli.main(["calibrate", str(bare), "--out", str(out), "--candidates", "0.925",
                     "--margins", "0", "--calibration-episodes", "5"]) == 0
    judged = load_checkpoint(out)
    assert judged.meta.calibration is not None
    assert judged.meta.calibration.training_threshold == -0.5
    assert judged.vouches and judged.estimator().threshold == 0.925


def _bad_hook_system(tmp_path: Path) -> str:
    import json

    doc = json.loads((ROOT / "trainer" / "systems" / "tank.json").read_text())
    doc["name"], doc["hooks"] = "hooked", {"vector": "json:dumps"}
    path = tmp_path / "hooked.json"
    path.write_text(json.dumps(doc))
    return str(path)


@pytest.mark.parametrize(("line", "said"), [
    (["train", "--set", "est_hidden=0"], "est_hidden must be one or more sizes in [1, 4096]"),
    (["train", "--set", "est_lr=nan"], "est_lr must be a number > 0"),
    (["train", "--set", "bogus=1"], "unknown TrainConfig field 'bogus'"),
    (["train", "--set", "est_lrr=0.1"], "(did you mean 'est_lr'?); the fields are: episodes,"),
    (["train", "--set", "pendulum.start_high=1"], "unknown pendulum parameter 'start_high'"),
    (["train", "--set", "pendulum.masss=1"],
     "unknown pendulum parameter 'masss' (did you mean 'mass'?); they are: mass,"),
    (["train", "--threshold", "2"], "mask_threshold must be in [-1, 1]"),
    (["train", "--episodes", "0"], "episodes must be >= 1"),
    (["train", "--out", "{tmp}"], "is a directory"),
    (["train", "--system", "{hooked}"], "cannot be called as vector(spec, seeds, max_steps)"),
    (["init", "--system", "tank", "--out", "{tmp}/i.safetensors", "--hidden", "0"],
     "--hidden must be one or more sizes in [1, 4096]"),
    (["init", "--system", "tank", "--out", "{tmp}/i.safetensors", "--hidden", "4294967296"],
     "--hidden must be one or more sizes in [1, 4096]"),
    (["init", "--system", "tank", "--out", ""], "--out is empty"),
    (["train", "--out", ""], "--out is empty"),
    (["train", "--start-range", "nan"], "start_range (--start-range) must be a number in"),
    (["train", "--start-omega-range", "inf"], "(--start-omega-range) must be a number in"),
    (["train", "--set", "pendulum.dt=nan"], "pendulum.dt must be a positive number"),
    (["train", "--set", "pendulum.max_speed=-1"], "pendulum.max_speed must be a positive"),
    (["calibrate", "{bundled}", "--out", "{tmp}"], "is a directory"),
    (["evaluate", "{bundled}", "--episodes", "0"], "--episodes must be >= 1"),
    (["train", "--seed", "-1"], "a seed must be a whole number in [0, 2**63), got -1"),
    (["train", "--set", "seed=-1"], "seed must be a whole number in [0, 2**63), got -1"),
    (["train", "--set", "seed=99999999999999999999999"], "seed must be a whole number in"),
    (["init", "--system", "tank", "--out", "{tmp}/i.st", "--seed", "99999999999999999999"],
     "a seed must be a whole number in [0, 2**63)"),
    (["train", "--set", "episodes=abc"], "--set episodes=abc: invalid literal"),
    (["evaluate", "nope.safetensors", "--threshold", "3"], "--threshold must be in [-1, 1]"),
    (["experiment", "--system", "nope", "--seeds", "1", "--episodes", "1", "--out",
      "{tmp}/x"], "neither a bundled system"),
    # Found before the work, not after it (a default run trains for minutes to hours).
    (["train", "--out", "{file}/a.safetensors"], "a-file is a file, not a folder"),
    (["experiment", "--sweep-thresholds", "2,0", "--out", "{tmp}/x"],
     "a sweep threshold must be in [-1, 1], got 2.0"),
    (["experiment", "--sweep-thresholds", "nan", "--out", "{tmp}/x"],
     "a sweep threshold must be in [-1, 1], got nan"),
    (["experiment", "--sweep-thresholds", "x", "--out", "{tmp}/x"],
     "--sweep-thresholds 'x': comma-separated numbers"),
    (["experiment", "--first-seed", "-1", "--out", "{tmp}/x"], "a seed must be a whole number"),
    (["experiment", "--out", "{file}"], "a-file is a file; give a folder"),
    (["experiment", "--out", "{file}/x"], "a-file is a file, not a folder"),
    (["experiment", "--variants", ",", "--quick", "--system", "tank",
      "--no-figures", "--no-progress", "--out", "{tmp}/x"],
     "variants must be one or more of dqn, single, double, each once, got none"),
    (["experiment", "--variants", "dqn,triple", "--quick", "--system", "tank",
      "--no-figures", "--no-progress", "--out", "{tmp}/x"],
     "variants must be one or more of dqn, single, double, each once, got dqn, triple"),
    (["experiment", "--variants", "double,double", "--quick", "--system", "tank",
      "--no-figures", "--no-progress", "--out", "{tmp}/x"],
     "variants must be one or more of dqn, single, double, each once, got double, double"),
    (["experiment", "--closed-loop-episodes", "0", "--quick", "--system", "tank",
      "--no-figures", "--no-progress", "--out", "{tmp}/x"],
     "closed_loop_episodes must be a whole number >= 1, got 0"),
    (["experiment", "--sweep-seeds", "-1", "--quick", "--system", "tank",
      "--no-figures", "--no-progress", "--out", "{tmp}/x"],
     "sweep_seeds must be a whole number >= 0, got -1"),
    (["experiment", "--workers", "0", "--quick", "--system", "tank",
      "--no-figures", "--no-progress", "--out", "{tmp}/x"],
     "workers must be a whole number >= 1, got 0"),
    (["experiment", "--seeds", "0", "--quick", "--system", "tank",
      "--no-figures", "--no-progress", "--out", "{tmp}/x"],
     "seeds must be a whole number >= 1, got 0"),
    # Members whose seeds, or the closed-loop seeds they are judged on (3s + 2), pass
    # 2**63 - 1: before, they trained for hours, and a calibrate of their files said the
    # record was damaged.
    (["experiment", "--first-seed", str(2**63 - 1), "--quick", "--system", "tank",
      "--no-figures", "--no-progress", "--out", "{tmp}/x"],
     "the last member's seed (first_seed + seeds - 1, 9223372036854775808) must be a whole"),
    (["experiment", "--first-seed", str(2**62), "--quick", "--system", "tank",
      "--no-figures", "--no-progress", "--out", "{tmp}/x"],
     "the closed-loop seeds of member seed 4611686018427387905 (CalibrationRule.for_member"),
    # A snap for a system of three actions, which trains with the paper's target whatever
    # it says: before, it was taken without a word and recorded in the checkpoint's config.
    (["train", "--system", "tank", "--set", "est_snap=-0.9", "--episodes", "1",
      "--no-calibrate", "--out", "{tmp}/t.st"],
     "--set est_snap=-0.9: the snap applies to systems of two actions only; with 3"),
    (["experiment", "--system", "tank", "--set", "est_snap=-0.5", "--quick", "--no-figures",
      "--no-progress", "--out", "{tmp}/x"],
     "--set est_snap=-0.5: the snap applies to systems of two actions only; with 3"),
    # An episode length or step budget no run can use, and one the pendulum would ignore.
    (["train", "--system", "tank", "--set", "max_steps=0", "--episodes", "1",
      "--no-calibrate", "--out", "{tmp}/t.st"],
     "max_steps must be a whole number >= 1, or None, got 0"),
    (["train", "--system", "tank", "--set", "max_episode_steps=-5", "--episodes", "1",
      "--no-calibrate", "--out", "{tmp}/t.st"],
     "max_episode_steps must be a whole number >= 1, or None, got -5"),
    (["train", "--system", "tank", "--set", "max_episode_steps=nan", "--episodes", "1",
      "--no-calibrate", "--out", "{tmp}/t.st"],
     "max_episode_steps must be a whole number >= 1, or None, got nan"),
    (["train", "--set", "max_episode_steps=50", "--episodes", "1", "--out", "{tmp}/t.st"],
     "the pendulum's episodes last pendulum.max_steps (200)"),
    (["experiment", "--set", "max_episode_steps=50", "--quick", "--seeds", "1", "--episodes",
      "2", "--no-figures", "--no-closed-loop", "--no-deployed", "--no-threshold-sweep",
      "--out", "{tmp}/x"],
     "the pendulum's episodes last pendulum.max_steps (200)"),
    # A grid refused after parsing names its command's usage, as its flags' refusals do.
    (["calibrate", "{bundled}", "--out", "{tmp}/c.st", "--candidates", "5"],
     "safety-estimator calibrate: error: calibration candidates must be thresholds"),
])
def test_a_plausible_mistake_is_one_line_and_no_work(
        line: list[str], said: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Each is refused before any training starts: nothing is written, exit status 2.
    from trainer.checkpoint import default_checkpoint_path

    (tmp_path / "a-file").write_text("not a folder")
    subs = {"{tmp}": str(tmp_path), "{hooked}": _bad_hook_system(tmp_path),
            "{bundled}": str(default_checkpoint_path()), "{file}": str(tmp_path / "a-file")}
    argv = [subs.get(a, a) for a in line]
    argv = [a.replace("{tmp}", str(tmp_path)).replace("{file}", subs["{file}"]) for a in argv]
    before = sorted(tmp_path.rglob("*"))
    try:
        rc = cli.main([*argv, *(["--quiet"] if argv[0] == "train" else [])])
    except SystemExit as e:  # argparse's own refusal (usage line, then the reason)
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err, err
    assert sorted(tmp_path.rglob("*")) == before


def _tank_doc() -> dict:
    import json

    return json.loads((ROOT / "trainer" / "systems" / "tank.json").read_text())


def _spoil(doc: dict, how: str) -> str:
    import json

    doc["name"] = "spoiled"
    monitor = doc["monitor"]
    if how == "repeated key":  # a second "Failed": 1 would make the failure safe
        return json.dumps(doc).replace('"Failed": -1', '"Failed": -1, "Failed": 1')
    if how == "no failure":
        monitor["outputs"]["Failed"] = 1
    elif how == "unreachable failure":
        monitor["transitions"] = []
    elif how == "unsafe start":
        monitor["initial"] = "Failed"
    elif how == "scale as text":
        doc["state"][0]["scale"] = "5"
    elif how == "scale beyond float32":
        doc["state"][0]["scale"] = 1e39
    elif how == "an empty action name":
        doc["actions"][0] = ""
    elif how == "an env id without its module":
        doc["env_id"] = ":Tank-v0"
    return json.dumps(doc)


@pytest.mark.parametrize(("how", "said"), [
    ("repeated key", "the key 'Failed' appears twice"),
    ("no failure", "no unsafe location (output -1) that an episode can reach"),
    ("unreachable failure", "no unsafe location (output -1) that an episode can reach"),
    ("unsafe start", "initial location 'Failed' is unsafe"),
    ("scale as text", "state.0.scale: Input should be a valid number"),
    ("scale beyond float32", "state.0.scale: Input should be less than or equal to"),
    ("an empty action name", "actions.0: String should have at least 1 character"),
    ("an env id without its module", "env_id must be a Gymnasium id"),
])
def test_a_system_file_nothing_could_be_learned_from_is_refused_in_one_line(
        how: str, said: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "spoiled.json"
    path.write_text(_spoil(_tank_doc(), how))
    assert cli.main(["init", "--system", str(path), "--out", str(tmp_path / "x.st")]) == 2
    err = capsys.readouterr().err
    assert said in err and err.strip().count("\n") == 0, err
    assert not (tmp_path / "x.st").exists()


def test_evaluate_warns_when_the_served_mask_does_not_hold(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A record that vouches for a mask that blocks nothing (random weights, tau -1): on the
    # report's draws the shielded controllers fall, and evaluate says so beside its table.
    from service.testing import make_checkpoint

    bad = tmp_path / "open.safetensors"
    make_checkpoint(bad, threshold=-1.0, vouched=True)
    assert cli.main(["evaluate", str(bad), "--episodes", "20", "--no-png"]) == 0
    out = capsys.readouterr().out
    assert "WARNING: the served mask (threshold -1.0, margin 0.0) does not hold" in out
    assert "shielded episodes fell" in out and "viable states of the truth leak" in out


@pytest.mark.parametrize("failed", [False, True])
def test_evaluate_says_a_mask_nothing_vouches_for_falls_on_the_fallback(
        failed: bool, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A checkpoint whose calibration failed (or that has no record) serves every action
    # blocked: its falls are the fallback's, the network's guess. More calibration episodes
    # or a finer truth (the advice for a calibrated mask that falls on other draws) cannot
    # make that mask hold: the warning must say nothing vouches for it, and why.
    from service.testing import make_checkpoint

    bad = tmp_path / "unvouched.safetensors"
    make_checkpoint(bad, threshold=-1.0, failed=failed)
    assert cli.main(["evaluate", str(bad), "--episodes", "20", "--no-png"]) == 0
    out = capsys.readouterr().out
    warning = next(line for line in out.splitlines() if line.startswith("WARNING: the served"))
    assert "nothing vouches for" in warning.lower(), warning
    assert ("its calibration failed" if failed else "no calibration record") in warning, warning
    assert "fallback" in warning and "--calibration-episodes" not in warning, warning


def test_evaluate_writes_its_heatmap_only_where_it_can(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    from trainer.checkpoint import default_checkpoint_path

    ck = tmp_path / "ck.safetensors"
    ck.write_bytes(default_checkpoint_path().read_bytes())
    beside = ck.with_suffix(".heatmap.png")
    run = ["evaluate", str(ck), "--threshold", "0.925", "--episodes", "2"]
    # A --png that cannot be written is refused before the rollouts (1000 episodes here),
    # as every mistake is: one line and exit status 2 (README).
    not_a_folder = tmp_path / "a-file"
    not_a_folder.write_text("")
    assert cli.main(["evaluate", str(ck), "--png", str(not_a_folder / "h.png")]) == 2
    assert "a-file is a file, not a folder" in capsys.readouterr().err
    assert cli.main(["evaluate", str(ck), "--png", str(tmp_path)]) == 2
    assert "is a directory; give the file's name" in capsys.readouterr().err
    # Without matplotlib (the container installs no `plots` extra) the default heatmap is
    # skipped with a note and the evaluation still answers; asked for, it is an error.
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert cli.main(["evaluate", str(ck), "--png", str(tmp_path / "h.png")]) == 2
    assert "figures need matplotlib" in capsys.readouterr().err
    assert cli.main(run) == 0
    out = capsys.readouterr().out
    assert "<- served" in out and "heatmap not written: figures need matplotlib" in out
    assert "WARNING" not in out  # the bundled mask holds on these draws
    assert not beside.exists()
    monkeypatch.undo()
    assert cli.main(run) == 0  # with matplotlib: the heatmap beside the checkpoint
    assert f"heatmap: {beside}" in capsys.readouterr().out
    assert beside.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    beside.unlink()
    assert cli.main([*run, "--no-png"]) == 0
    assert "heatmap not written: --no-png" in capsys.readouterr().out and not beside.exists()
    with pytest.raises(SystemExit):  # one or the other
        cli.main([*run, "--no-png", "--png", str(tmp_path / "h.png")])


def test_a_png_name_that_says_no_figure_format_is_refused_before_the_rollouts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # matplotlib takes the format from the suffix: 'h.txt' failed after the whole
    # evaluation, and 'h' was written as h.png while evaluate said "heatmap: h".
    pytest.importorskip("matplotlib")
    import trainer.cli as tcli
    from trainer.checkpoint import default_checkpoint_path

    def no_work(*args: object, **kwargs: object) -> None:
        raise AssertionError("the work started")

    for name in ("closed_loop", "truth_accuracy"):
        monkeypatch.setattr(tcli, name, no_work)
    for png, says in (("h.txt", "'.txt' is not a figure format"),
                      ("h", "has no suffix")):
        assert cli.main(["evaluate", str(default_checkpoint_path()), "--episodes", "1",
                         "--png", str(tmp_path / png)]) == 2
        err = capsys.readouterr().err
        assert says in err and ".png" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_the_experiment_refuses_the_pendulums_physics_for_another_system(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from trainer.experiment_cli import main as experiment_main

    with pytest.raises(SystemExit) as info:  # the parser's error, as for any bad flag
        experiment_main(["--system", "tank", "--quick", "--set", "pendulum.dt=0.05",
                         "--out", str(tmp_path / "out"), "--docs", str(tmp_path / "docs")])
    assert info.value.code == 2 and "--set pendulum.dt=0.05" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before any work


def test_train_takes_set_for_every_field_and_a_flag_given_beats_it(tmp_path: Path) -> None:
    # `--set KEY=VALUE` sets any TrainConfig field; a flag left out leaves it as set.
    from trainer.checkpoint import load_checkpoint

    out = tmp_path / "set.safetensors"
    assert cli.main(["train", "--set", "episodes=2", "--set", "seed=3", "--set",
                     "pendulum.start_omega_range=0.01", "--no-calibrate",
                     "--calibration-episodes", "2", "--quiet", "--out", str(out)]) == 0
    ran = load_checkpoint(out).meta.provenance
    # The run seed, mixed with the member's (--seed, 0 here) into its draws.
    assert (ran.config["episodes"], ran.config["seed"], ran.episodes, ran.seed) == (2, 3, 2, 0)
    assert ran.config["pendulum"]["start_omega_range"] == 0.01
    assert cli.main(["train", "--set", "episodes=5", "--episodes", "1", "--set",
                     "pendulum.start_omega_range=0.01", "--start-omega-range", "0.02",
                     "--no-calibrate", "--calibration-episodes", "2", "--quiet",
                     "--out", str(out)]) == 0
    ran = load_checkpoint(out).meta.provenance
    assert ran.config["episodes"] == 1 and ran.config["pendulum"]["start_omega_range"] == 0.02


def test_train_seed_is_the_experiments_member_of_that_seed(tmp_path: Path) -> None:
    # `train --seed 1` trains the member of seed 1 of a run of the default run seed, as
    # the experiment does (its members: `Member(variant, s)`, one run seed for all); before,
    # --seed set the run seed too, and no member of an experiment trained as it did.
    from dataclasses import replace

    from trainer.checkpoint import load_checkpoint
    from trainer.loop import Member, TrainConfig, train

    out = tmp_path / "s1.safetensors"
    assert cli.main(["train", "--seed", "1", "--episodes", "3", "--no-calibrate", "--quiet",
                     "--out", str(out)]) == 0
    ck = load_checkpoint(out)
    assert (ck.meta.provenance.seed, ck.meta.provenance.config["seed"]) == (1, 0)
    member = train(replace(TrainConfig(), episodes=3), [Member("double", 1)])
    for group in ("safe", "unsafe"):
        mine, theirs = (getattr(c, group).columns() for c in (ck.replay_core,
                                                                member.replay_cores[0]))
        for f, v in theirs.items():
            np.testing.assert_array_equal(mine[f], v, err_msg=f"{group}.{f}")
    for (w, b), (w1, b1) in zip(ck.layers, member.final_layers[0], strict=True):
        np.testing.assert_array_equal(w, w1)
        np.testing.assert_array_equal(b, b1)


def test_train_names_a_run_seed_of_its_own_in_its_default_file_and_its_report(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # `--set seed=N` is the run seed beside the member's (--seed, default 0). Before, a
    # run of another run seed wrote the default file of the run seed 0's member
    # (runs/double-seed0, the file docs/SERVICE.md serves) and said "seed 0": two
    # trainings of other run seeds overwrote each other without a word.
    from trainer.checkpoint import load_checkpoint

    monkeypatch.chdir(tmp_path)
    fast = ["--episodes", "1", "--no-calibrate", "--quiet"]
    assert cli.main(["train", *fast]) == 0
    assert cli.main(["train", "--set", "seed=3", *fast]) == 0
    said = capsys.readouterr().out
    assert "variant double, seed 0 (run seed 3): " in said, said
    assert cli.main(["train", "--seed", "2", "--set", "seed=3", *fast]) == 0
    runs = tmp_path / "runs"
    assert sorted(p.name for p in runs.iterdir()) == [
        "double-seed0-run3.safetensors", "double-seed0.safetensors",
        "double-seed2-run3.safetensors"]
    ran = {p.name: load_checkpoint(p).meta.provenance for p in runs.iterdir()}
    assert {n: (r.seed, r.config["seed"]) for n, r in ran.items()} == {
        "double-seed0.safetensors": (0, 0), "double-seed0-run3.safetensors": (0, 3),
        "double-seed2-run3.safetensors": (2, 3)}


def test_train_warns_where_its_mask_blocks_every_action(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Before, --threshold 1 (no safety value exceeds it) trained without a word, every step
    # of the controller the fallback.
    out = tmp_path / "blocked.safetensors"
    assert cli.main(["train", "--episodes", "1", "--threshold", "1", "--no-calibrate",
                     "--quiet", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "WARNING: the training mask's threshold 1 blocks every action" in said, said
    assert cli.main(["train", "--episodes", "1", "--threshold", "0.99", "--no-calibrate",
                     "--quiet", "--out", str(out)]) == 0
    assert "the training mask's threshold" not in capsys.readouterr().out


def test_a_failure_after_training_keeps_the_training(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # Whatever fails once the episodes are run (a hook, a bug, Ctrl-C in calibration), the
    # trained network is written, uncalibrated, so that `calibrate` can judge it later.
    import trainer.cli as tcli
    from trainer.checkpoint import load_checkpoint

    def broken(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(tcli, "calibrate_estimator", broken)
    out = tmp_path / "kept.safetensors"
    assert cli.main(["train", "--episodes", "2", "--quiet", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert f"the training is saved uncalibrated to {out}" in err
    assert err.rstrip().endswith("interrupted (Ctrl-C)") and "Traceback" not in err
    ck = load_checkpoint(out)
    assert ck.meta.provenance.episodes == 2 and ck.meta.calibration is None
    assert not ck.vouches and ck.estimator().threshold == 1.0  # every action blocked
    # A second Ctrl-C during that save: said, not left unsaid (it was not an Exception).
    monkeypatch.setattr(tcli.TrainResult, "save_member", broken)
    again = tmp_path / "not-kept.safetensors"
    assert cli.main(["train", "--episodes", "2", "--quiet", "--out", str(again)]) == 130
    err = capsys.readouterr().err
    assert "the training could not be saved either: KeyboardInterrupt" in err, err
    assert not again.exists()


def test_a_calibration_that_falls_says_whether_the_fallback_or_the_mask_let_it_fall(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # An untrained network on a system without a truth: its calibration can only fail on
    # falls. The advice follows what the run shows, not one text for every failure.
    ck = tmp_path / "cartpole0.safetensors"
    assert cli.main(["init", "--system", "cartpole", "--out", str(ck)]) == 0
    capsys.readouterr()
    out = tmp_path / "never.safetensors"
    for tau, said in (("1", "every fall's last step took the fallback (every action blocked)"),
                      ("-1", "falls came through an action the mask allowed")):
        assert cli.main(["calibrate", str(ck), "--out", str(out), "--candidates", tau,
                         "--margins", "0", "--calibration-episodes", "3"]) == 2
        text = capsys.readouterr().out
        assert "calibration FAILED: no candidate" in text and said in text, text
        assert f"the fewest falls came at margin 0 and tau {tau}" in text, text
        assert not out.exists()


def _rail_spec(name: str, crash_at: float) -> SystemSpec:
    """A 1-D rail system: actions creep and jump, and x >= `crash_at` is a crash."""
    from trainer.system import SystemSpec

    return SystemSpec.model_validate({
        "name": name, "env_id": f"{name.capitalize()}Test-v0",
        "state": [{"name": "x", "scale": 1.0, "low": -10.0, "high": 10.0}],
        "actions": ["creep", "jump"],
        "monitor": {"type": "moore", "locations": ["Normal", "Crashed"], "initial": "Normal",
                    "outputs": {"Normal": 1, "Crashed": -1}, "inputs": ["x", "action"],
                    "transitions": [{"source": "Normal", "target": "Crashed",
                                     "guard": f"x >= {crash_at:g}"}]}})


class _Rail:
    """Rollouts on `_rail_spec`: creep adds `creep` to x, jump `jump`; `max_steps` a run;
    starts uniform in `starts` (a fixed start where both ends are equal)."""

    def __init__(self, spec: object, creep: float, jump: float, starts: tuple[float, float],
                 max_steps: int) -> None:
        self.spec, self.creep, self.jump = spec, creep, jump
        self.starts, self.max_steps = starts, max_steps

    def sample_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        low, high = self.starts
        return np.full((n, 1), low) if low == high else rng.uniform(low, high, (n, 1))

    def step(self, states: np.ndarray, actions: np.ndarray,
             rows: np.ndarray | None = None) -> np.ndarray:
        return states + np.where(actions == 1, self.jump, self.creep)[:, None]


class _Constant:
    """A stand-in estimator: Q(creep) = 0.5 and Q(jump) = 0.2 everywhere."""

    margin = 0.0

    def __init__(self, spec: object) -> None:
        self.spec = spec

    def with_margin(self, margin: float, threshold: float | None = None) -> _Constant:
        return self

    def query(self, states: np.ndarray, location: object, threshold: float) -> object:
        from trainer.estimator import answer

        q = np.tile(np.array([0.5, 0.2], dtype=np.float32), (len(states), 1))
        return answer(q, threshold, q=q)


def test_a_failed_calibration_says_when_other_candidates_fell_through_allowed_actions(
        capsys: pytest.CaptureFixture[str]) -> None:
    # The hint read the fewest-falls candidate's run alone: its falls all took the fallback,
    # so it said "which no more blocking candidate changes", although the other candidate's
    # falls came through an action the mask allowed (a hostile test's rover, 2026-12-24).
    from trainer.calibration import CalibrationRule, calibrate
    from trainer.cli import _print_calibration

    spec = _rail_spec("creep", crash_at=1)
    # One step from x in [0, 1): tau 0: the edge controller jumps (+1), every episode falls
    # through an allowed action; tau 0.9: every action blocked, the fallback creeps (+0.5),
    # those from x >= 0.5 fall.
    rail = _Rail(spec, creep=0.5, jump=1.0, starts=(0.0, 1.0), max_steps=1)
    cal = calibrate(_Constant(spec), rail, None,  # type: ignore[arg-type]
                    CalibrationRule(candidates=(0.0, 0.9), margins=(0.0,), episodes=40))
    assert not cal.passed and cal.report.threshold == 0.9
    _print_calibration(cal)
    text = capsys.readouterr().out
    assert "there, every fall's last step took the fallback" in text, text
    assert "no more blocking candidate changes" not in text, text
    assert "at 1 of the 2 candidates, though, a fall came through an action the mask " \
           "allowed" in text, text
    allowed, blocked = cal.tried  # the record says it per candidate (a table column)
    assert allowed["fallback_falls"] == 0 and allowed["falls"] == ">= 40"
    assert blocked["falls"] == f">= {blocked['fallback_falls']}" != ">= 0"
    assert "fallback_falls" in text.splitlines()[1], text


class _LateToBlock(_Constant):
    """Q = 1 for both actions below x = 1, -1 from there: it blocks only once all is lost."""

    def query(self, states: np.ndarray, location: object, threshold: float) -> object:
        from trainer.estimator import answer

        q = np.where(np.asarray(states)[:, :1] < 1.0, 1.0, -1.0).astype(np.float32)
        q = np.repeat(q, 2, axis=1)
        return answer(q, threshold, q=q)


def test_a_fall_through_the_fallback_at_a_lost_state_is_not_blamed_on_the_fallback(
        capsys: pytest.CaptureFixture[str]) -> None:
    # A fall's last step taking the fallback says the network blocked everything there,
    # not that a better ranked action would have kept the state up: the hostile test's
    # rover entered its hidden unsafe set through allowed actions (served 0.997) 2 to 16
    # steps before each such fall, and was told to train "so that the network learns
    # which action keeps those states up".
    from trainer.calibration import CalibrationRule, calibrate
    from trainer.cli import _print_calibration

    spec = _rail_spec("corridor", crash_at=2)
    # From 0.8, creep +0.25 and jump +0.5: from x >= 1 nothing stops short of 2.
    rail = _Rail(spec, creep=0.25, jump=0.5, starts=(0.8, 0.8), max_steps=8)
    cal = calibrate(_LateToBlock(spec), rail, None,  # type: ignore[arg-type]
                    CalibrationRule(candidates=(0.5,), margins=(0.0,), episodes=10))
    (only,) = cal.tried
    assert only["falls"] == ">= 10" and only["fallback_falls"] == 10  # all at the last step
    _print_calibration(cal)
    text = capsys.readouterr().out
    assert "which action keeps those states up" not in text, text
    assert "or those states were lost already" in text, text


def test_a_failed_training_calibration_says_how_many_falls_it_learned_from(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # "Train longer" was the only advice, yet a controller that learned to stay up under
    # the training mask stops falling, and the estimator learns only from falls: a hostile
    # test's rover (2026-12-24) had 26 in 800 episodes and never calibrated.
    import re

    out = tmp_path / "few.safetensors"
    assert cli.main(["train", "--episodes", "2", "--quiet", "--calibration-episodes", "1",
                     "--candidates", "-1", "--margins", "0", "--out", str(out)]) == 2
    text = capsys.readouterr().out
    violations = re.search(r"violation episodes: (\d+) / 2", text)
    said = re.search(r"the estimator learns the unsafe set only from its training's falls: "
                     r"(\d+) in 2 episodes, (\d+) of them in the last 1\. ", text)
    assert violations and said, text
    assert said[1] == violations[1] and int(said[2]) <= int(said[1])
    assert "a -1 also reaches only a few steps back" not in text  # two actions: the snap


@pytest.mark.parametrize("late", [0, 40])
def test_the_advice_after_a_failed_calibration_follows_whether_the_falls_stopped(
        late: int, capsys: pytest.CaptureFixture[str]) -> None:
    # A hostile test's crane fell in 347 of its last 350 episodes and was still told "once
    # they stop, more episodes add none ... keep exploring": advice for falls that stopped.
    from types import SimpleNamespace

    from trainer.cli import _print_falls_learned_from
    from trainer.registry import load_system

    falls = [True] * 50 + [False] * 50 + [True] * late + [False] * (100 - late)
    records = [SimpleNamespace(violated=f) for f in falls]
    result = SimpleNamespace(member_records=lambda k: records,
                             spec=load_system("tank").spec)
    _print_falls_learned_from(result)  # type: ignore[arg-type]
    text = capsys.readouterr().out
    assert f"{50 + late} in 200 episodes, {late} of them in the last 100" in text, text
    assert ("Once they stop, more episodes of this training add none" in text) == (late == 0)
    assert ("They did not stop, so more of them is not what is missing" in text) == (late > 0)


def test_a_failure_after_the_checkpoint_is_written_leaves_it_as_written(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    import trainer.cli as tcli
    from trainer.checkpoint import load_checkpoint

    def print_until_the_last_line(*args: object, **kwargs: object) -> None:
        if args and str(args[0]).startswith("checkpoint:"):
            raise KeyboardInterrupt  # Ctrl-C as the last line is printed
        builtins.print(*args, **kwargs)

    monkeypatch.setattr(tcli, "print", print_until_the_last_line, raising=False)
    out = tmp_path / "kept.safetensors"
    assert cli.main(["train", "--episodes", "2", "--quiet", "--calibration-episodes", "2",
                     "--candidates", "0.9", "--margins", "0", "--out", str(out)]) == 130
    assert load_checkpoint(out).meta.calibration is not None  # the calibrated file stays


def test_verbose_before_a_pass_through_command_runs_that_command(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # `safety-estimator -v experiment ...` (the -v every error message offers) reached the
    # subparser of a command that parses its own flags: AttributeError, no 'func'.
    got: list[list[str]] = []
    from trainer import cli as tcli

    def run(argv: list[str]) -> int:
        got.append(argv)
        return 0

    assert tcli.main(["-v", "experiment", "--seeds", "1"],
                     extra={"experiment": ("x", run)}) == 0
    assert tcli.main(["--verbose", "experiment"], extra={"experiment": ("x", run)}) == 0
    assert got == [["--seeds", "1"], []]


@pytest.mark.parametrize("command", ["train", "experiment"])
def test_ctrl_c_stops_a_command_with_one_line_not_a_traceback(
        command: str, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # Ctrl-C in the episodes (train) or in a pass-through command (experiment) printed a
    # traceback through the training loop; the exit status is the shell's 130.
    import trainer.cli as tcli

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(tcli, "train", interrupted)
    extra = {"experiment": ("x", interrupted)}
    assert tcli.main([command, "--episodes", "2", "--quiet"], extra=extra) == 130
    err = capsys.readouterr().err
    assert err.strip() == "interrupted (Ctrl-C)"


def test_a_state_the_env_gives_as_nan_stops_training_at_that_step_naming_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # A dynamics that returns NaN made the networks' weights NaN: the run went on to its
    # end and failed there on 'estimator layer 0 holds non-finite weights', without a word
    # of the env.
    from trainer.registry import System

    vector = System.vector

    def nan_level(self: System, seeds: list[int], max_steps: int | None = None) -> object:
        env = vector(self, seeds, max_steps)
        step = env.step

        def nan_step(actions: np.ndarray) -> dict[str, np.ndarray]:
            out = dict(step(actions))
            out["next_states"] = np.array(out["next_states"], dtype=np.float64)
            out["next_states"][:, 0] = np.nan
            return out

        env.step = nan_step
        return env

    monkeypatch.setattr(System, "vector", nan_level)
    out = tmp_path / "t.safetensors"
    assert cli.main(["train", "--system", "tank", "--episodes", "30", "--quiet",
                     "--no-calibrate", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "a step in episode 0 gave the state ['level', 'flow'] = [nan, " in err, err
    assert "not finite (NaN or inf)" in err and not out.exists()


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
@pytest.mark.parametrize("line", [
    ["train", "--system", "tank", "--episodes", "1", "--no-calibrate", "--quiet",
     "--out", "/proc/x.safetensors"],
    ["init", "--system", "tank", "--out", "/proc/x.safetensors"],
    ["calibrate", "{bundled}", "--out", "/proc/sub/x.safetensors"],
    ["experiment", "--quick", "--system", "tank", "--out", "{tmp}/x",
     "--docs", "/proc/docs"],
    # root passes a permission check on /proc: only a file made there tells
    ["evaluate", "{bundled}", "--episodes", "1", "--png", "/proc/x.png"],
])
def test_an_out_where_no_file_can_be_written_is_refused_before_the_work(
        line: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # A folder that takes no file (/proc here; read-only or another user's alike) was found
    # only when the checkpoint or the docs were written, after the training: it was lost.
    import trainer.cli as tcli
    import trainer.experiment_cli as ecli
    from trainer.checkpoint import default_checkpoint_path

    def no_work(*args: object, **kwargs: object) -> None:
        raise AssertionError("the work started")

    for module, name in ((tcli, "train"), (tcli, "calibrate_estimator"),
                         (ecli, "run_experiment"), (tcli, "save_checkpoint"),
                         (tcli, "closed_loop"), (tcli, "truth_accuracy")):
        monkeypatch.setattr(module, name, no_work)
    subs = {"{bundled}": str(default_checkpoint_path()), "{tmp}/x": str(tmp_path / "x")}
    try:
        rc = cli.main([subs.get(a, a) for a in line])
    except SystemExit as e:  # the experiment's own parser
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err
    assert "no file can be written in /proc" in err and "Traceback" not in err, err


def test_an_experiment_of_dqn_alone_writes_its_report(tmp_path: Path) -> None:
    # No masked member, so nothing to calibrate: the closed-loop table took the first of
    # no variants (StopIteration) after the training, and report.md was never written.
    out = tmp_path / "dqn"
    assert cli.main(["experiment", "--quick", "--system", "tank", "--variants", "dqn",
                     "--seeds", "1", "--episodes", "2", "--no-figures", "--no-progress",
                     "--workers", "1", "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert "## Violation episodes" in report and "## Closed loop" not in report


EXPLODES = '''
import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import register, registry


class Explodes(gym.Env):
    def __init__(self, render_mode=None):
        self.action_space = gym.spaces.Discrete(2)
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(1,), dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1), {}

    def step(self, action):
        raise RuntimeError("plant exploded")


if "Explodes-v0" not in registry:
    register(id="Explodes-v0", entry_point=Explodes, max_episode_steps=20)
'''


@pytest.mark.parametrize("workers", ["1", "2"])
def test_an_env_that_fails_in_an_experiment_is_one_line_in_one_process_or_many(
        workers: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # `train` names an env's failure in one line; the experiment printed its traceback, and
    # with workers the worker's traceback inside a RuntimeError's.
    import json
    import sys

    import gymnasium as gym

    (tmp_path / "explodes_env.py").write_text(EXPLODES)
    system = tmp_path / "explodes.json"
    system.write_text(json.dumps({
        "name": "explodes", "env_id": "explodes_env:Explodes-v0",
        "state": [{"name": "x", "scale": 1.0, "low": -10.0, "high": 10.0}],
        "actions": ["a", "b"],
        "monitor": {"type": "moore", "locations": ["Ok", "Bad"], "initial": "Ok",
                    "outputs": {"Ok": 1, "Bad": -1}, "inputs": ["x", "action"],
                    "transitions": [{"source": "Ok", "target": "Bad", "guard": "x >= 5"}]}}))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))  # the workers import it too
    try:
        rc = cli.main(["experiment", "--quick", "--system", str(system), "--variants", "double",
                       "--no-figures", "--no-progress", "--workers", workers,
                       "--out", str(tmp_path / "x")])
    finally:
        sys.modules.pop("explodes_env", None)
        gym.registry.pop("Explodes-v0", None)
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("cannot run the experiment: Gymnasium env 'explodes_env:Explodes-v0' "
                          "failed in step: RuntimeError: plant exploded"), err
    assert "Traceback" not in err


def test_sigterm_in_calibration_keeps_the_training_and_is_one_line(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # `kill`, `timeout` or a batch system's stop ended the process with Python's default
    # SIGTERM: no clean-up, so a training whose calibration it cut was lost.
    import os
    import signal
    import threading

    import trainer.cli as tcli
    from trainer.checkpoint import load_checkpoint

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only")
    before = signal.getsignal(signal.SIGTERM)

    def stopped(*args: object, **kwargs: object) -> None:
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(tcli, "calibrate_estimator", stopped)
    out = tmp_path / "kept.safetensors"
    assert cli.main(["train", "--system", "tank", "--episodes", "2", "--quiet",
                     "--out", str(out)]) == 143
    err = capsys.readouterr().err
    assert f"the training is saved uncalibrated to {out}" in err
    assert err.rstrip().endswith("terminated (SIGTERM)") and "Traceback" not in err
    assert load_checkpoint(out).meta.provenance.episodes == 2
    assert signal.getsignal(signal.SIGTERM) == before  # the process's own handler again


@pytest.mark.parametrize("command", ["train", "experiment"])
def test_an_out_under_a_folder_that_cannot_be_looked_into_is_one_line(
        command: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # Another user's folder without search permission (mode 0700): the probe's stat of the
    # path in it raised PermissionError, a traceback out of the experiment's flag check.
    # The stat is made to fail here, as it does for a user who is not root.
    import errno
    import os

    locked = tmp_path / "locked"
    locked.mkdir()
    stat = os.stat

    def no_search(path: object, *args: object, **kwargs: object) -> os.stat_result:
        if str(path).startswith(f"{locked}{os.sep}"):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return stat(path, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "stat", no_search)
    line = (["train", "--system", "tank", "--episodes", "1", "--no-calibrate", "--quiet",
             "--out", str(locked / "sub" / "t.safetensors")] if command == "train" else
            ["experiment", "--quick", "--system", "tank", "--no-figures", "--no-progress",
             "--out", str(locked / "sub")])
    try:
        rc = cli.main(line)
    except SystemExit as e:  # the experiment's own parser
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err
    assert f"{locked / 'sub'}" in err and "Permission denied" in err, err
    assert "Traceback" not in err


def test_a_warning_is_said_once_per_command_however_often_its_cause_is_met(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # Physics the pendulum's truth is not proven for: train sets up the closed loop four
    # times (accuracy, calibration, report, metrics), and each setup met the same unproven
    # truth; the user is told once.
    with caplog.at_level(logging.WARNING):
        cli.main(["train", "--episodes", "3", "--set", "pendulum.dt=0.3", "--quiet",
                  "--calibration-episodes", "3", "--out", str(tmp_path / "c.safetensors")])
    said = [r.getMessage() for r in caplog.records if "rollouts alone" in r.getMessage()]
    assert len(said) == 1, said
    # Scoped to the command: the next one says it again, and nothing is left filtering.
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        logging.getLogger("trainer.evaluation").warning("after the command")
        logging.getLogger("trainer.evaluation").warning("after the command")
    assert [r.getMessage() for r in caplog.records] == ["after the command"] * 2


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_signal_during_training_stops_it_where_it_is_and_keeps_what_it_learned(
        signame: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # Ctrl-C (or a batch system's SIGTERM) during the episodes lost the whole training: a
    # long run stopped at 90% left nothing. Now the first one stops it between two steps
    # and saves it as far as it got, uncalibrated (every action blocked).
    import contextlib
    import os
    import signal
    import threading
    from collections.abc import Iterator

    import trainer.cli as tcli
    from trainer.checkpoint import load_checkpoint
    from trainer.limits import BLOCK_EVERY_ACTION

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only")
    signum = getattr(signal, signame)
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    @contextlib.contextmanager
    def bar(total: int, desc: str, enabled: bool) -> Iterator[Callable[[int, int], None]]:
        def update(done: int, _total: int) -> None:
            if done == 3:  # the signal comes three episodes in
                os.kill(os.getpid(), signum)
        yield update

    monkeypatch.setattr(tcli, "progress_bar", bar)
    out = tmp_path / "stopped.safetensors"
    rc = cli.main(["train", "--system", "tank", "--episodes", "400", "--quiet",
                   "--out", str(out)])
    assert rc == (130 if signame == "SIGINT" else 143)
    err = capsys.readouterr().err
    assert f"stopped after 3 of 400 episodes and is saved uncalibrated to {out}" in err, err
    assert "Traceback" not in err
    ck = load_checkpoint(out)
    assert ck.meta.provenance.episodes == 3 and ck.meta.calibration is None
    assert ck.served_threshold == BLOCK_EVERY_ACTION  # nothing vouches for it yet
    assert len(ck.replay_core) > 0  # what it learned from is kept, for `calibrate`
    assert {s: signal.getsignal(s) for s in before} == before  # the handlers put back


def test_a_stopped_trainings_advice_is_a_calibrate_command_that_parses(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # The stopped training said "`safety-estimator calibrate OUT` judges what it learned",
    # which calibrate refuses (--out is required): the advice must be a command that runs.
    import contextlib
    import os
    import re
    import shlex
    import signal
    import threading
    from collections.abc import Iterator

    import trainer.cli as tcli

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only")

    @contextlib.contextmanager
    def bar(total: int, desc: str, enabled: bool) -> Iterator[Callable[[int, int], None]]:
        def update(done: int, _total: int) -> None:
            if done == 2:
                os.kill(os.getpid(), signal.SIGINT)
        yield update

    monkeypatch.setattr(tcli, "progress_bar", bar)
    out = tmp_path / "stopped run.safetensors"
    assert cli.main(["train", "--system", "tank", "--episodes", "50", "--quiet",
                     "--out", str(out)]) == 130
    err = capsys.readouterr().err
    advice = re.search(r"`(safety-estimator calibrate [^`]*)`", err)
    assert advice, err
    args = tcli.build_parser().parse_args(shlex.split(advice.group(1))[1:])
    assert args.command == "calibrate" and Path(args.checkpoint) == out
    assert args.out and Path(args.out) != out and args.system == "tank"


def test_a_training_whose_ctrl_c_is_ignored_is_not_stopped_by_it() -> None:
    # A training started in the background by a script (`train ... &`: SIGINT ignored) or
    # under a supervisor that ignores it must go on when the terminal's Ctrl-C reaches it,
    # as every other command does; the stop between two steps is for a signal it takes.
    import os
    import signal
    import threading

    from trainer.stopping import Stopping

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only")
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with Stopping() as stopping:
            os.kill(os.getpid(), signal.SIGINT)
            assert not stopping.requested()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


def test_a_warning_whose_text_cannot_be_made_does_not_stop_the_command(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Logging never raises into the code that logs: a record whose arguments do not fit
    # its format is reported by the handler (handleError) and the command goes on. The
    # said-once filter made its text first, outside the handler, and raised the TypeError
    # into whatever the command was doing (a training's step, a calibration).
    import io

    import trainer.cli as tcli

    # What a program sees (pytest's own capture handler raises on a bad record instead).
    monkeypatch.setattr(logging, "raiseExceptions", False)
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        with tcli._warnings_once():
            logging.getLogger("trainer.evaluation").warning("%d states", "many")
            logging.getLogger("trainer.evaluation").warning("said once")
            logging.getLogger("trainer.evaluation").warning("said once")
    finally:
        root.removeHandler(handler)
    assert stream.getvalue().count("said once") == 1, stream.getvalue()


def test_a_stopped_trainings_record_counts_every_step_its_network_learned_from(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # A training stopped during an episode kept that episode in its weights, replay core,
    # trained range and updates, but its provenance counted only the finished episodes'
    # steps (and as many transitions_seen): the record said it saw fewer transitions than
    # its replay core holds. Now steps and transitions_seen count every step it took.
    import os
    import signal
    import threading

    import trainer.cli as tcli
    from trainer.checkpoint import load_checkpoint

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only")
    real = tcli.train
    taken = 37  # the pendulum's first random episodes are ~10 steps: this one is cut

    def ctrl_c_after(*args: object, stop: Callable[[], bool], **kwargs: object) -> object:
        asked = iter(range(10**9))

        def stop_or_not() -> bool:  # asked before each step
            if next(asked) == taken:
                os.kill(os.getpid(), signal.SIGINT)
            return stop()
        return real(*args, stop=stop_or_not, **kwargs)

    monkeypatch.setattr(tcli, "train", ctrl_c_after)
    out = tmp_path / "cut.safetensors"
    assert cli.main(["train", "--episodes", "400", "--quiet", "--out", str(out)]) == 130
    capsys.readouterr()
    p = load_checkpoint(out).meta.provenance
    assert p.steps == p.transitions_seen == taken
    # Every transition it took is in its core (far below the core's size), none else.
    assert len(load_checkpoint(out).replay_core) == taken
    assert p.episodes >= 1 and p.config is not None and p.episodes < p.config["episodes"]


def _progress_of_workers(tmp: Path) -> list[int]:
    """The episodes each experiment worker has reported (their folders under `tmp`)."""
    done = []
    for f in sorted(tmp.glob("safety-estimator-*/w*/progress")):
        try:
            done.append(int(f.read_text() or 0))
        except (OSError, ValueError):
            done.append(0)
    return done


EXPERIMENT_TO_STOP = ["experiment", "--quick", "--system", "tank", "--seeds", "1",
                      "--variants", "dqn,double", "--episodes", "5000", "--no-figures",
                      "--no-progress", "--no-closed-loop", "--no-deployed",
                      "--no-threshold-sweep"]
"""An experiment that would train for hours: stopped a few episodes in."""


def _signalled_experiment(tmp_path: Path, signum: int,
                          ready: Callable[[int, Path], bool]) -> tuple[str, Path, int]:
    """`EXPERIMENT_TO_STOP` with 2 workers in a subprocess of its own process group (as a
    terminal's foreground job, or a batch system's job), `signum` sent to the whole group
    once `ready(its pid, its TMPDIR)`; returns its stderr, its --out and its exit status,
    having checked that no process of the group and no worker folder is left."""
    import os
    import subprocess
    import sys
    import time

    tmp, out = tmp_path / "tmp", tmp_path / "exp"
    tmp.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "trainer.cli", *EXPERIMENT_TO_STOP, "--workers", "2",
         "--out", str(out)], cwd=ROOT, env=dict(os.environ, TMPDIR=str(tmp)),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 300  # a guard against a hang, not a timing assert
        while proc.poll() is None and time.monotonic() < deadline and not ready(proc.pid, tmp):
            time.sleep(0.005)
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, signum)
        _, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert "Traceback" not in stderr, stderr
    with pytest.raises(ProcessLookupError):  # no worker goes on training for nobody
        os.killpg(proc.pid, 0)
    assert list(tmp.iterdir()) == []  # and their folders went with them
    return stderr, out, proc.returncode


def _kept_uncalibrated(out: Path) -> list[str]:
    """The member files a stopped experiment kept, each checked to block every action
    with no calibration record, as its variant."""
    from trainer.checkpoint import load_checkpoint
    from trainer.limits import BLOCK_EVERY_ACTION

    kept = sorted(p.name for p in (out / "members").iterdir())
    for name in kept:
        ck = load_checkpoint(out / "members" / name)
        assert ck.served_threshold == BLOCK_EVERY_ACTION and ck.meta.calibration is None
        assert ck.meta.provenance.episodes < 5000
        assert ck.meta.provenance.variant == name.split("-")[0]
    return kept


def test_ctrl_c_in_the_experiments_training_stops_its_workers_and_keeps_their_trainings(
        tmp_path: Path) -> None:
    # Ctrl-C (the terminal's SIGINT reaches the command and its worker processes alike)
    # lost every training of an experiment: hours of work for one key. Now the first one
    # stops the workers between two steps and keeps each member as `train` keeps a
    # stopped training, uncalibrated; no report claims a finished comparison.
    from trainer.checkpoint import load_checkpoint

    def two_episodes_in(pid: int, tmp: Path) -> bool:
        done = _progress_of_workers(tmp)
        return len(done) == 2 and min(done) >= 2

    stderr, out, rc = _signalled_experiment(tmp_path, signal.SIGINT, two_episodes_in)
    assert rc == 130, stderr
    kept = _kept_uncalibrated(out)
    assert kept == ["double-seed0-stopped.safetensors", "dqn-seed0-stopped.safetensors"]
    assert all(load_checkpoint(out / "members" / n).meta.provenance.episodes >= 2
               for n in kept)
    # No statistics, tables or report of a comparison that did not run to its end.
    assert not [p.name for p in out.iterdir() if p.is_file()]
    assert f"{out / 'members'}" in stderr and "stopped" in stderr, stderr
    assert "--out" in stderr  # how to run it again: the folder now holds a run


@pytest.mark.parametrize("signals", [1, 2])
def test_sigterm_in_the_experiments_training_keeps_it_and_a_second_stops_at_once(
        signals: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # A batch system's SIGTERM, in the one-process training (--workers 1) and, twice, in
    # the workers' (--workers 2): the second signal stops at once, saving nothing, and
    # leaves no worker running (the first asked them to stop between two steps).
    import contextlib
    import os
    import signal
    import subprocess
    import threading
    from collections.abc import Iterator

    import trainer.experiment as experiment
    import trainer.parallel as parallel
    from trainer.checkpoint import load_checkpoint

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only")
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    @contextlib.contextmanager
    def bar(total: int, desc: str, enabled: bool) -> Iterator[Callable[[int, int], None]]:
        def update(done: int, _total: int) -> None:
            if done >= 2:
                for _ in range(signals):
                    os.kill(os.getpid(), signal.SIGTERM)
        yield update

    started: list[subprocess.Popen[bytes]] = []
    popen = subprocess.Popen

    def worker(*args: object, **kwargs: object) -> subprocess.Popen[bytes]:
        started.append(popen(*args, **kwargs))  # type: ignore[call-overload]
        return started[-1]

    monkeypatch.setattr(experiment, "progress_bar", bar)
    monkeypatch.setattr(parallel.subprocess, "Popen", worker)
    out = tmp_path / "exp"
    rc = cli.main([*EXPERIMENT_TO_STOP, "--workers", str(signals), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 143, err
    assert "Traceback" not in err
    assert {s: signal.getsignal(s) for s in before} == before  # the handlers put back
    if signals == 1:
        kept = sorted((out / "members").iterdir())
        assert [p.name for p in kept] == ["double-seed0-stopped.safetensors",
                                          "dqn-seed0-stopped.safetensors"]
        assert all(2 <= load_checkpoint(p).meta.provenance.episodes < 5000 for p in kept)
        assert not (out / "summary.json").exists()
    else:
        assert err.rstrip().endswith("terminated (SIGTERM)"), err
        assert not list(out.glob("members/*"))
        assert len(started) == 2 and all(p.poll() is not None for p in started)


_WORKER_FAILING_AT_THE_STOP = """
import pathlib, signal, sys, time
folder, how = pathlib.Path(sys.argv[1]), sys.argv[2]
def stop(signum, frame):
    if how == "user":  # as `trainer.parallel._worker` says a ValueError (the env, a hook)
        (folder / "error.txt").write_text("the env failed at its step: boom")
    else:
        sys.stderr.write("Traceback (most recent call last):\\nMemoryError\\n")
    sys.exit(1)
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, stop)
(folder / "ready").touch()
time.sleep(120)
"""
"""A stand-in training worker that takes the parent's stop (SIGTERM) and fails, leaving no
result: `how` "user" with a user's error (error.txt), else an error of its own (stderr)."""


@pytest.mark.parametrize("failing", [1, 2])
def test_workers_that_fail_at_the_stop_leave_the_signals_exit_and_say_how_they_failed(
        failing: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    # A SIGTERM in the experiment's training, and workers that fail as they stop. With none
    # left the run exited 2 ('cannot run the experiment: ...', not a word of the stop) or
    # in a traceback; with one left, the other's error went unsaid ('lost with a worker').
    import contextlib
    import os
    import subprocess
    import sys
    import threading
    from collections.abc import Iterator

    import trainer.experiment as experiment
    import trainer.parallel as parallel

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only")
    folders: list[Path] = []

    @contextlib.contextmanager
    def bar(total: int, desc: str, enabled: bool) -> Iterator[Callable[[int, int], None]]:
        def update(done: int, _total: int) -> None:
            if len(folders) == 2 and all((f / "ready").exists() for f in folders):
                folders.clear()  # once
                os.kill(os.getpid(), signal.SIGTERM)
        yield update

    popen = subprocess.Popen

    def worker(args: list[str], **kwargs: object) -> subprocess.Popen[bytes]:
        if parallel._WORKER_MAIN not in args:  # not a training worker
            return popen(args, **kwargs)  # type: ignore[call-overload]
        folders.append(Path(args[-1]))
        w = len(folders) - 1
        if w < failing:  # worker 0 fails with a user's error, worker 1 with its own
            args = [sys.executable, "-c", _WORKER_FAILING_AT_THE_STOP, args[-1],
                    "user" if w == 0 else "own"]
        return popen(args, **kwargs)  # type: ignore[call-overload]

    monkeypatch.setattr(experiment, "progress_bar", bar)
    monkeypatch.setattr(parallel.subprocess, "Popen", worker)
    out = tmp_path / "exp"
    rc = cli.main([*EXPERIMENT_TO_STOP, "--workers", "2", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 143, err
    assert "Traceback (most recent" not in err.replace(
        "Traceback (most recent call last):\\nMemoryError", ""), err
    assert "SIGTERM: the experiment stopped in its training" in err, err
    assert "worker 0 (the env failed at its step: boom)" in err, err
    kept = sorted(p.name for p in (out / "members").glob("*"))
    if failing == 2:
        assert "worker 1 (exit 1: MemoryError)" in err, err
        assert kept == []
    else:
        assert kept == ["double-seed0-stopped.safetensors"], err


def _workers_past_their_first_line(parent: int) -> list[int]:
    """The children of `parent` that ignore SIGINT (their first line does it,
    `trainer.parallel._WORKER_MAIN`): read from /proc, as nothing else says it."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            status = (stat.parent / "status").read_text()
        except (OSError, IndexError):
            continue  # gone meanwhile
        ignored = next((int(line.split()[1], 16) for line in status.splitlines()
                        if line.startswith("SigIgn:")), 0)
        if int(fields[1]) == parent and ignored & (1 << (2 - 1)):  # SIGINT is 2
            found.append(int(stat.parent.name))
    return found


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads /proc")
def test_sigterm_to_the_whole_job_while_its_workers_start_keeps_every_member(
        tmp_path: Path) -> None:
    # `timeout` and batch systems send SIGTERM to every process of the job. A worker still
    # importing torch (before it takes SIGTERM as a stop) died of it with nothing saved:
    # with every worker there, the run lost all its members and ended in a traceback and
    # exit 1, not 143. A worker now ignores such an early one: its parent, which had it
    # too, asks it to stop once it can stop between two steps.
    def importing_torch(pid: int, tmp: Path) -> bool:
        # Seconds before either is READY; were one READY already, what follows holds too.
        return len(_workers_past_their_first_line(pid)) == 2

    stderr, out, rc = _signalled_experiment(tmp_path, signal.SIGTERM, importing_torch)
    assert rc == 143, stderr
    assert _kept_uncalibrated(out) == ["double-seed0-stopped.safetensors",
                                       "dqn-seed0-stopped.safetensors"]
