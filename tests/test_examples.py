"""The bundled example systems (examples/<name>/: a system file, its env module, its hooks)
are what docs/SYSTEMS.md and docs/SHIELD.md quote figures of: each must load, pass the
hook checks every command makes before its first work, have an env Gymnasium accepts,
and train, so that the documented commands run from a clone."""

from __future__ import annotations

import logging
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest

from trainer import load_checkpoint
from trainer.cli import main
from trainer.registry import load_system

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
# (folder, system file, whether its rollouts hook draws noise the project cannot seed)
SYSTEM_FILES = [
    ("heater", "heater.json", False),
    ("rover", "rover.json", False),
    ("rover", "rover_unguarded.json", False),
    ("rover", "rover_unguarded_narrow.json", False),
    ("boat", "boat.json", False),
    ("boat", "boat_unseeded.json", True),
]


@pytest.fixture
def on_path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    # The example's folder on sys.path, as the docs' PYTHONPATH=examples/<name> puts it;
    # nothing of it outlives the test: its path, its modules and the env ids they register.
    from gymnasium.envs.registration import registry

    folder = EXAMPLES / request.param
    ids = set(registry)
    monkeypatch.syspath_prepend(str(folder))
    yield folder
    for module in folder.glob("*.py"):
        sys.modules.pop(module.stem, None)
    for env_id in set(registry) - ids:
        registry.pop(env_id)


def test_every_example_system_file_is_listed_here() -> None:
    # A file added to examples/ without being checked here would go unchecked.
    found = {(p.parent.name, p.name) for p in EXAMPLES.glob("*/*.json")}
    assert found == {(folder, name) for folder, name, _ in SYSTEM_FILES}


@pytest.mark.parametrize(("on_path", "name", "unseeded"), SYSTEM_FILES,
                         indirect=["on_path"], ids=[n for _, n, _ in SYSTEM_FILES])
def test_an_example_system_loads_passes_the_hook_checks_and_trains(
        on_path: Path, name: str, unseeded: bool, tmp_path: Path,
        caplog: pytest.LogCaptureFixture) -> None:
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    path = on_path / name
    system = load_system(path)
    with caplog.at_level(logging.WARNING):
        system.load_code()  # resolves every hook and runs the checks train runs first
    said = " ".join(r.getMessage() for r in caplog.records)
    # The unseeded boat is there to show the warning; every other file raises none.
    assert ("not repeatable" in said) is unseeded, said
    if not unseeded:
        assert said == "", said
    env = gym.make(system.spec.env_id.partition(":")[2])
    assert env.spec is not None and env.spec.max_episode_steps is not None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a Gymnasium warning is a defect of the example
        check_env(env.unwrapped)
    out = tmp_path / "x.safetensors"
    # A few episodes, and 2 of the closed loop after them (an env without a rollouts hook,
    # the heater's, steps its 1000 default ones one env copy at a time).
    assert main(["train", "--system", str(path), "--episodes", "3", "--no-calibrate",
                 "--calibration-episodes", "2", "--quiet", "--out", str(out)]) == 0
    spec = load_checkpoint(out).spec
    assert spec.name == system.spec.name and spec.env_id == system.spec.env_id
