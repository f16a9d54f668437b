"""A chained monitor, end to end: Normal -> Warning -> Failed, with no direct Normal -> Failed.

The trainer steps the monitor on the state reached, l' = delta(l, s', a), so a
jump from temp 3 to temp 9 lands at Warning with temp 9, though Warning's own
guard fires there (the monitor goes on to Failed at the next step unless the
temperature drops). Such a state is where the system really is: the service
must answer it and take its transitions, while temp 9 at Normal, which no step
of the monitor can produce, stays out of domain.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from trainer.cli import main as trainer_main

TOKEN = "chained-secret"
SYSTEM = {
    "name": "chained_heater",
    "state": [{"name": "temp", "scale": 5.0, "low": -20.0, "high": 20.0}],
    "actions": ["cool", "heat"],
    "monitor": {
        "type": "moore", "locations": ["Normal", "Warning", "Failed"], "initial": "Normal",
        "outputs": {"Normal": 1, "Warning": 1, "Failed": -1}, "inputs": ["temp", "action"],
        "transitions": [{"source": "Normal", "target": "Warning", "guard": "temp >= 4"},
                        {"source": "Warning", "target": "Failed", "guard": "temp >= 8"},
                        {"source": "Warning", "target": "Normal", "guard": "temp < 2"}],
    },
}


@pytest.fixture
def client(tmp_path: Path) -> TestClient:
    system = tmp_path / "chained.json"
    system.write_text(json.dumps(SYSTEM))
    ck = tmp_path / "chained.safetensors"
    assert trainer_main(["init", "--system", str(system), "--out", str(ck)]) == 0
    app = create_app(Settings(data_dir=tmp_path / "data", checkpoint=ck, write_token=TOKEN,
                              gc_freeze=False))
    with TestClient(app) as c:
        yield c


def _outside(client: TestClient, temp: float, location: str) -> bool:
    r = client.post("/v1/mask", json={"state": [temp], "location": location})
    assert r.status_code == 200, r.text
    return bool(r.json()["out_of_domain"])


def test_a_state_a_jump_lands_in_is_answered_and_one_no_step_makes_is_not(
        client: TestClient) -> None:
    assert not _outside(client, 9.0, "Warning")  # Normal -> Warning at temp 9
    assert _outside(client, 9.0, "Normal")  # Normal's guard leaves, nothing leads back
    assert not _outside(client, 1.0, "Normal")  # Warning -> Normal when it cools
    assert not _outside(client, 3.0, "Warning")
    r = client.post("/v1/mask", json={"state": [9.0], "location": "Normal"})
    assert r.json()["reason"].startswith("monitor_leaves_location") \
        and "'Normal'" in r.json()["reason"]


def test_the_jump_into_warning_is_ingested_and_an_impossible_one_is_refused(
        client: TestClient) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    jump = {"state": [3.0], "location": "Normal", "action": "heat",
            "next_state": [9.0], "next_location": "Warning"}
    r = client.post("/v1/transitions", json={"transitions": [jump]}, headers=auth)
    assert r.status_code == 200, r.text
    impossible = {**jump, "next_location": "Normal"}  # no step ends at Normal with temp 9
    r = client.post("/v1/transitions", json={"transitions": [jump, impossible]}, headers=auth)
    assert r.status_code == 422, r.text
    [error] = r.json()["errors"]  # only the impossible one is named, once
    assert error["loc"] == ["body", "transitions", 1, "next_state"]
    assert error["msg"].startswith("monitor_leaves_location")


def test_a_fall_labelled_safe_is_refused(client: TestClient) -> None:
    # Temp 9 at Warning is a state of the domain (a jump from Normal lands there), but from
    # Warning the monitor steps to Failed at temp 9: labelled Warning, the fall would be
    # routed to the safe buffer and teach the estimator that heating there is safe.
    auth = {"Authorization": f"Bearer {TOKEN}"}
    fall = {"state": [3.0], "location": "Warning", "action": "heat",
            "next_state": [9.0], "next_location": "Failed"}
    r = client.post("/v1/transitions", json={"transitions": [fall]}, headers=auth)
    assert r.status_code == 200, r.text
    r = client.post("/v1/transitions", json={"transitions": [{**fall, "next_location": "Warning"}]},
                    headers=auth)
    assert r.status_code == 422, r.text
    [error] = r.json()["errors"]
    assert error["loc"] == ["body", "transitions", 0, "next_location"]
    assert error["type"] == "monitor_disagrees" and "'Failed'" in error["msg"] \
        and "'heat'" in error["msg"]


def test_the_heater_example_is_a_system_the_trainer_can_roll_out() -> None:
    # examples/heater: the chained monitor of this file with a Gymnasium env the project does
    # not know (docs/SYSTEMS.md). Its file loads, its env fits the spec, and shielded
    # rollouts of an untrained, all-allowing estimator fall (momentum past temp 8).
    import sys

    import numpy as np

    from service.testing import random_layers
    from trainer.closed_loop import random_controller, shielded_rollouts
    from trainer.estimator import Estimator
    from trainer.registry import load_system

    folder = Path(__file__).parent.parent / "examples" / "heater"
    sys.path.insert(0, str(folder))
    try:
        system = load_system(folder / "heater.json")
        assert system.spec.monitor.locations == ("Normal", "Warning", "Failed")
        est = Estimator(system.spec, random_layers(system.spec, (8,), 0), "tanh", -1.0)
        sim = system.rollouts()
        stats = shielded_rollouts(est, sim, random_controller,
                                  sim.sample_starts(30, np.random.default_rng(0)), -1.0,
                                  np.random.default_rng(1))
        assert stats.falls > 5
    finally:  # nothing of the example outlives the test: its path, module and env id
        from gymnasium.envs.registration import registry

        sys.path.remove(str(folder))
        sys.modules.pop("heater_env", None)
        registry.pop("Heater-v0", None)
