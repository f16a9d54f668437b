"""Fail closed beyond the training data: a checkpoint vouches only within the range of the
states its estimator learned from (`Domain.within`, `CheckpointMeta.trained_range`)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.testing import (
    WRITE_TOKEN,
    make_checkpoint,
    pendulum_wire,
    random_layers,
    wait_until,
)
from trainer.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, trained_range_of
from trainer.loop import Member, TrainConfig, train
from trainer.system import pendulum_spec

AUTH = {"Authorization": f"Bearer {WRITE_TOKEN}"}
CFG = replace(TrainConfig(), episodes=12, learning_starts=40)


def test_within_narrows_the_bounds_and_names_the_range_it_refuses_by() -> None:
    spec = pendulum_spec()
    declared = spec.domain
    domain = declared.within([-0.5, -2.0], [0.5, 3.0])
    states = np.array([[0.0, 0.0], [0.0, 2.5], [0.0, -2.5], [0.0, 9.0], [0.0, 3.0]])
    assert declared.outside(states, 0).tolist() == [False, False, False, True, False]
    out = domain.outside(states, 0)
    assert out is not None and out.tolist() == [False, False, True, True, False]
    why = domain.reasons(states, 0, out)
    assert why[2] == ("state_not_trained_on: omega = -2.5 is outside the states the estimator "
                      "learned from, omega in [-2.0, 3.0] (the system's domain is [-8.0, 8.0])")
    assert why[3].startswith("state_out_of_bounds: omega = 9.0 is outside the domain [-8.0, 8.0]")
    # A range of float32 states reads in few digits (was -2.0000002384185791), never ones
    # under which a refused state would read as inside it.
    f32 = declared.within([-0.5, float(np.float32(-2.0000002))], [0.5, 3.0])
    assert "omega in [-2.0000002, 3.0]" in f32.reasons(states, 0, f32.outside(states, 0))[2]
    edge = declared.within([-0.5, float(np.float32(0.3))], [0.5, float(np.float32(2.000002))])
    near = np.array([[0.0, 0.3], [0.0, 2.000002]])  # just outside, each side
    said = edge.reasons(near, 0, edge.outside(near, 0))
    assert said[0] is not None and "omega in [0.300000012, 2.0000019]" in said[0]
    assert said[1] is not None and "omega in [0.300000012, 2.0000019]" in said[1]
    # Other verdicts, so another fingerprint; the system's own domain is untouched.
    assert domain.fingerprint != declared.fingerprint and declared.trained is None
    assert spec.domain is declared
    for low, high in (([0.0], [1.0]), ([0.0, 1.0], [1.0, 0.0]), ([0.0, np.nan], [1.0, 1.0])):
        with pytest.raises(ValueError, match="finite low <= high"):
            declared.within(low, high)
    # A domain goes only with the system it is of.
    from trainer.estimator import Estimator
    from trainer.registry import load_system

    tank = load_system("tank").spec
    with pytest.raises(ValueError, match="the domain is of states"):
        Estimator(pendulum_spec(), random_layers(pendulum_spec(), (8,)), "tanh",
                  domain=tank.domain)


def test_training_records_the_range_of_what_each_member_learned_from() -> None:
    result = train(CFG, [Member("double", 0), Member("single", 1)])
    assert result.trained_ranges.shape == (2, 2, 2)
    for k in range(2):
        low, high = result.trained_ranges[k]
        core = result.replay_cores[k].merged()
        both = np.concatenate([core.states, core.next_states])
        # The core is a sample of what the member learned from: inside the range.
        assert (both.min(axis=0) >= low).all() and (both.max(axis=0) <= high).all()
        assert (low < high).all()
        est = result.estimator(k, 0.0)
        assert est.domain.trained is not None
        np.testing.assert_array_equal(est.domain.trained[0], low)
        beyond = np.array([[0.0, high[1] + 0.01], [0.0, 0.0]])
        res = est.query(beyond, "Upright")
        assert res.out_of_domain is not None and res.out_of_domain.tolist() == [True, False]
        assert res.all_blocked[0] and res.reasons[0].startswith("state_not_trained_on")
    # A member's range is its own: the same alone as beside others.
    alone = train(CFG, [Member("single", 1)])
    np.testing.assert_array_equal(alone.trained_ranges[0], result.trained_ranges[1])


def test_the_range_skips_what_no_state_is_and_stays_within_the_system() -> None:
    from trainer.loop import _as_trained, _widened

    spec = pendulum_spec()
    seen = np.stack([np.full((1, 2), np.inf), np.full((1, 2), -np.inf)], axis=1)
    seen = _widened(seen, np.array([[np.nan, 0.2]]), np.array([[0.1, 0.4]]))
    np.testing.assert_array_equal(seen[0], [[0.1, 0.2], [0.1, 0.4]])  # the NaN skipped
    seen = _widened(seen, np.array([[0.0, np.inf]]), np.array([[0.0, 0.0]]))
    low, high = _as_trained(seen, spec)[0]
    assert high[1] == 8.0 and np.isfinite(low).all()  # within the system's bounds
    assert low[0] < 0.0 and np.float32(low[0]) < np.float32(0.0)  # a float32 step below
    assert trained_range_of(low, high) is not None
    nothing = _as_trained(np.stack([np.full((1, 2), np.inf), np.full((1, 2), -np.inf)],
                                   axis=1), spec)[0]
    assert trained_range_of(*nothing) is None


@pytest.fixture(scope="module")
def uncalibrated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`train --no-calibrate`: one short run whose checkpoint the tests below read."""
    from trainer import cli

    out = tmp_path_factory.mktemp("train") / "t.safetensors"
    assert cli.main(["train", "--episodes", "12", "--no-calibrate", "--quiet",
                     "--calibration-episodes", "2", "--out", str(out)]) == 0
    return out


def test_an_uncalibrated_training_blocks_every_action(uncalibrated: Path) -> None:
    # Nothing vouches for the mask of `train --no-calibrate`: it is written blocked, as
    # `init` is, until `calibrate` finds a safe threshold.
    ck = load_checkpoint(uncalibrated)
    assert ck.meta.calibration is None and ck.estimator().threshold == 1.0
    assert ck.estimator().query([[0.0, 0.0]], "Upright").all_blocked[0]


def test_a_trained_checkpoint_serves_within_its_range_and_calibrate_keeps_it(
        uncalibrated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from trainer import cli

    out = uncalibrated
    ck = load_checkpoint(out)
    r = ck.meta.trained_range
    assert r is not None and len(r.low) == len(r.high) == 2
    est = ck.estimator()
    beyond = [[0.0, r.high[1] + 0.5]]
    res = est.query(beyond, "Upright", threshold=-1.0)  # even a threshold that allows all
    assert res.out_of_domain is not None and res.out_of_domain[0] and res.mask.sum() == 0
    # calibrate judges and writes the same network on the same range.
    judged = tmp_path / "c.safetensors"
    cli.main(["calibrate", str(out), "--out", str(judged), "--candidates", "0.9",
              "--margins", "0", "--calibration-episodes", "2", "--allow-unsafe"])
    assert load_checkpoint(judged).meta.trained_range == r
    # evaluate shows the range beside the truth and the system's domain.
    capsys.readouterr()
    assert cli.main(["evaluate", str(out), "--episodes", "2", "--no-png"]) == 0
    said = capsys.readouterr().out
    assert "learned from (its trained range, beyond which queries are out of domain)" in said
    assert f"  omega: domain [-8, 8]; truth [-2.1, 2.1]; learned from [{r.low[1]:.6g}, " in said


def test_a_file_trained_before_ranges_takes_its_replay_cores_span(
        uncalibrated: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # `calibrate --range-from-core`: a checkpoint written before trained ranges were recorded
    # (the same network without its range here) is judged and written on its core's span,
    # which is never wider than the range its training recorded.
    from trainer import cli
    from trainer.loop import core_range

    ck = load_checkpoint(uncalibrated)
    old = tmp_path / "old.safetensors"
    save_checkpoint(old, ck.spec, ck.layers, ck.meta.network.activation, -0.5,
                    ck.meta.provenance, replay_core=ck.replay_core)
    assert load_checkpoint(old).meta.trained_range is None
    out = tmp_path / "ranged.safetensors"
    cli.main(["calibrate", str(old), "--out", str(out), "--range-from-core", "--candidates",
              "0.9", "--margins", "0", "--calibration-episodes", "2", "--allow-unsafe"])
    assert "trained range from the replay core" in capsys.readouterr().out
    got = load_checkpoint(out).meta.trained_range
    assert ck.replay_core is not None and got == core_range(ck.replay_core, ck.spec)
    recorded = ck.meta.trained_range
    assert got is not None and recorded is not None
    assert all(r <= g for r, g in zip(recorded.low, got.low, strict=True))
    assert all(g <= r for r, g in zip(recorded.high, got.high, strict=True))
    beyond = [[0.0, got.high[1] + 0.01]]
    res = load_checkpoint(out).estimator().query(beyond, "Upright", threshold=-1.0)
    assert res.out_of_domain is not None and res.out_of_domain[0]
    # A file with a range keeps it; one without a core has none to take.
    bare = tmp_path / "bare.safetensors"
    save_checkpoint(bare, ck.spec, ck.layers, ck.meta.network.activation, -0.5,
                    ck.meta.provenance)
    online = tmp_path / "online.safetensors"  # as a service's learner writes one
    save_checkpoint(online, ck.spec, ck.layers, ck.meta.network.activation, -0.5,
                    ck.meta.provenance.model_copy(update={"log_id": "abc"}),
                    replay_core=ck.replay_core)
    for path, why in ((uncalibrated, "has a trained range already"),
                      (bare, "no replay core"), (online, "its online learner")):
        assert cli.main(["calibrate", str(path), "--out", str(tmp_path / "x.safetensors"),
                         "--range-from-core", "--calibration-episodes", "2"]) == 2
        assert why in capsys.readouterr().err
    assert not (tmp_path / "x.safetensors").exists()


def test_a_trained_range_that_does_not_fit_the_system_is_refused(tmp_path: Path) -> None:
    ck = make_checkpoint(tmp_path / "a.safetensors")
    path = tmp_path / "b.safetensors"
    with pytest.raises(CheckpointError, match="trained_range"):
        save_checkpoint(path, ck.spec, ck.layers, "tanh", -0.8, ck.meta.provenance,
                        trained_range=trained_range_of(np.zeros(3), np.ones(3)))
    assert not path.exists()
    assert trained_range_of(np.full(2, np.inf), np.full(2, -np.inf)) is None  # saw nothing
    # A file without a range is written as before the field: older readers read it.
    from safetensors import safe_open

    from trainer.checkpoint import META_KEY

    with safe_open(str(tmp_path / "a.safetensors"), "np") as f:
        assert "trained_range" not in json.loads(f.metadata()[META_KEY])


def test_the_service_refuses_queries_beyond_the_range_and_keeps_taking_transitions(
        tmp_path: Path) -> None:
    src = make_checkpoint(tmp_path / "src.safetensors", vouched=True)
    ranged = tmp_path / "ranged.safetensors"
    save_checkpoint(ranged, src.spec, src.layers, "tanh", -0.8, src.meta.provenance, {},
                    src.replay_core, calibration=src.meta.calibration,
                    trained_range=trained_range_of(np.array([-0.6, -2.0]), np.array([0.6, 2.0])))
    app = create_app(Settings(checkpoint=ranged, data_dir=tmp_path / "data",
                              write_token=WRITE_TOKEN, publish_every=5, gc_freeze=False))
    with TestClient(app) as client:
        model = client.get("/v1/model").json()
        assert model["trained_range"] == {"low": [-0.6, -2.0], "high": [0.6, 2.0]}
        r = client.post("/v1/masks", json={"states": [[0.0, 1.0], [0.0, 3.0]],
                                           "location": "Upright", "threshold": -1.0}).json()
        assert r["out_of_domain"] == [False, True] and r["mask"][1] == [0, 0]
        assert r["reason"][1].startswith("state_not_trained_on: omega = 3.0")
        one = client.post("/v1/mask", json={"state": [0.0, 3.0], "location": "Upright"}).json()
        assert one["out_of_domain"] and one["all_blocked"]
        # Transitions there are data of the system: taken, and learned from.
        rows = pendulum_wire(20)
        rows[0] = {**rows[0], "state": [0.0, 3.0]}
        ack = client.post("/v1/transitions", json=rows, headers=AUTH)
        assert ack.status_code == 200, ack.text
        learner = client.app.state.svc.learner
        last = ack.json()["last_seq"]
        wait_until(lambda: client.get("/v1/learner").json()["learner_seq"] >= last, 60)
        assert learner.wait_idle(60)
        status = client.get("/v1/learner").json()
        assert status["quarantined"] == 0 and status["model_version"] > model["version"]
        # The online versions keep the base's range, and so does the file written of one.
        after = client.post("/v1/masks", json={"states": [[0.0, 3.0]], "location": "Upright",
                                               "threshold": -1.0}).json()
        assert after["out_of_domain"] == [True] and after["model_version"] > model["version"]
        w = client.post("/v1/checkpoints", json={"name": "online"}, headers=AUTH)
        assert w.status_code == 201, w.text
    written = load_checkpoint(tmp_path / "data" / "checkpoints" / "online.safetensors")
    assert written.meta.trained_range == load_checkpoint(ranged).meta.trained_range
    assert json.loads(json.dumps(written.meta.trained_range.model_dump())) == {
        "low": [-0.6, -2.0], "high": [0.6, 2.0]}


def test_a_copy_of_a_spec_with_other_bounds_judges_by_its_own() -> None:
    # pydantic copies the instance's dict: a domain derived (and cached) before the copy
    # must not be the copy's, or a spec narrowed by model_copy would judge by the old one.
    spec = pendulum_spec()
    assert spec.domain.outside(np.array([[0.0, 1.9]]), 0) is None  # derived, cached
    narrow = spec.model_copy(update={"state": [
        spec.state[0], spec.state[1].model_copy(update={"low": -1.5, "high": 1.5})]})
    out = narrow.domain.outside(np.array([[0.0, 1.9]]), 0)
    assert out is not None and out.tolist() == [True]
    assert narrow.monitor is not spec.monitor and spec.domain.outside(
        np.array([[0.0, 1.9]]), 0) is None


def test_accuracy_on_the_grid_judges_the_answer_beyond_the_range_as_served() -> None:
    # The heatmap's IoU and evaluate's table are one number: states beyond the trained
    # range are answered all blocked, and counted so.
    from trainer import load_estimator
    from trainer.estimator import Estimator
    from trainer.evaluation import evaluate, exact_truth, truth_accuracy
    from trainer.groundtruth import blocked_accuracy, compute_ground_truth

    est = load_estimator()
    gt = compute_ground_truth()
    narrow = Estimator(est.spec, est.layers, est.activation, est.threshold, est.margin,
                       est.floor, est.spec.domain.within([-0.1, -1.0], [0.1, 1.0]))
    ev = evaluate(narrow, gt)
    assert ev.accuracy == truth_accuracy(narrow, exact_truth(gt), narrow.threshold)
    res = narrow.query(gt.region.states(), "Upright")
    assert res.out_of_domain is not None and res.out_of_domain.mean() > 0.5
    blocked = ~res.mask.astype(bool).reshape(gt.blocked.shape)
    assert ev.accuracy == blocked_accuracy(blocked, gt.blocked)
    assert ev.accuracy.precision < evaluate(est, gt).accuracy.precision  # all blocked there
