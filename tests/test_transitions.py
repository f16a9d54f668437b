"""The transition record (trainer.transitions): one set of columns for every holder."""

from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

import numpy as np
import orjson
import pytest

from service.client import transition
from service.log_reader import Rows
from service.log_schema import Layout
from service.schemas import TransitionIn
from service.testing import (
    overflowing_layers,
    pendulum_transitions,
    random_layers,
    wire_transitions,
)
from service.transition_log import TransitionLog
from service.validation import BadInput, TransitionBatch, Validator
from trainer.checkpoint import Provenance, ReplayCore, load_checkpoint, save_checkpoint
from trainer.system import pendulum_spec
from trainer.transitions import (
    COLUMNS,
    KEYS,
    NAMES,
    Transitions,
    routes_to_unsafe,
    wire_record,
)

SPEC = pendulum_spec()


def test_every_holder_spells_the_record_the_same() -> None:
    assert NAMES == ("states", "locations", "actions", "next_states", "next_locations")
    assert KEYS == ("state", "location", "action", "next_state", "next_location")
    # The wire schema, the client's builder and the record agree, in order.
    assert tuple(TransitionIn.__annotations__) == KEYS
    assert transition is wire_record  # the client builds the record's own wire form
    assert tuple(wire_record([0.0, 0.0], "Upright", 0, [0.0, 0.0], "Upright")) == KEYS
    # Every dataclass that carries transitions is the record plus its own extras.
    for cls, extra in ((TransitionBatch, ("batch_id", "checked_by")), (Rows, ("seqs",))):
        assert tuple(cls.__dataclass_fields__)[: len(NAMES)] == NAMES
        assert tuple(cls.__dataclass_fields__)[len(NAMES):] == extra


def test_the_log_table_has_the_record_columns(tmp_path: Path) -> None:
    log = TransitionLog(tmp_path, Layout.of(SPEC))
    log.open()
    try:
        log.append_sync(TransitionBatch.from_columns(pendulum_transitions(5).columns()))
        rows = log.reader().after(0, 100)
    finally:
        log.close()
    conn = sqlite3.connect(tmp_path / "transitions.sqlite3")
    cols = [r[1] for r in conn.execute("PRAGMA table_info(transitions)")]
    conn.close()
    assert cols == ["seq", "batch_id", *KEYS, "received_at"]
    want = pendulum_transitions(5)
    for c in COLUMNS:  # read back exactly (the log keeps states as float64)
        np.testing.assert_array_equal(getattr(rows, c.name), getattr(want, c.name))
    assert rows.seqs.tolist() == [1, 2, 3, 4, 5]


def test_wire_validation_and_checkpoint_round_trip_the_record(tmp_path: Path) -> None:
    t = pendulum_transitions(64, seed=3)
    body = orjson.dumps({"transitions": wire_transitions(t), "batch_id": "b-1"})
    checked = Validator(SPEC, 1000, 1000).transitions_json(body, None)
    assert checked.batch_id == "b-1"
    for name, a in t.columns().items():
        np.testing.assert_array_equal(checked.columns()[name], a)
    unsafe = t.to_unsafe(SPEC.monitor)
    assert unsafe.any() and not unsafe.all()
    core = ReplayCore(safe=t.take(~unsafe), unsafe=t.take(unsafe))
    path = tmp_path / "ck.safetensors"
    save_checkpoint(path, SPEC, random_layers(SPEC), "tanh", 0.0, Provenance(), {}, core)
    back = load_checkpoint(path).replay_core
    assert back is not None
    for group in ("safe", "unsafe"):
        for name, a in getattr(core, group).columns().items():
            np.testing.assert_array_equal(getattr(back, group).columns()[name], a)
    routed = back.merged().to_unsafe(SPEC.monitor)  # safe first, then unsafe
    np.testing.assert_array_equal(routed, np.arange(len(t)) >= (~unsafe).sum())


def test_routing_is_g_of_the_next_location() -> None:
    g = np.array([1.0, -1.0, 1.0])
    np.testing.assert_array_equal(routes_to_unsafe(g), [False, True, False])
    t = Transitions(np.zeros((2, 2)), np.zeros(2, np.int64), np.zeros(2, np.int64),
                    np.zeros((2, 2)), np.array([SPEC.monitor.index("Upright"),
                                                SPEC.monitor.index("Fallen")]))
    np.testing.assert_array_equal(t.g_next(SPEC.monitor), [1.0, -1.0])
    np.testing.assert_array_equal(t.to_unsafe(SPEC.monitor), [False, True])


def test_digest_is_the_content_hash_in_record_order() -> None:
    t = pendulum_transitions(7)
    h = hashlib.sha256()
    for name in NAMES:
        h.update(np.ascontiguousarray(getattr(t, name)).tobytes())
    assert t.digest() == h.hexdigest()  # logs written before the record keep their ids' digests
    assert TransitionBatch.from_columns(t.columns(), batch_id="x").digest() == t.digest()
    assert t.take(np.arange(6)).digest() != t.digest()


@pytest.mark.parametrize(("change", "named"), [
    (lambda c: c.update(states=c["states"][:, :1]), "states has shape"),
    (lambda c: c.update(next_states=np.where(c["next_states"] > 0, np.nan, 0.0)),
     "next_states holds non-finite"),
    (lambda c: c.update(actions=c["actions"] + 5), "actions out of range"),
    (lambda c: c.update(locations=c["locations"].astype(np.float64)), "locations has dtype"),
    (lambda c: c.update(next_locations=c["next_locations"][:-1]), "next_locations has shape"),
])
def test_problems_name_the_column(change, named: str) -> None:
    cols = pendulum_transitions(10).columns()
    assert Transitions.from_columns(cols).problems(SPEC) == []
    change(cols)
    problems = Transitions.from_columns(cols).problems(SPEC)
    assert any(named in p for p in problems), problems


def test_concat_take_and_stored_keep_the_columns() -> None:
    a, b = pendulum_transitions(3, seed=1), pendulum_transitions(4, seed=2)
    both = Transitions.concat([a, b])
    assert len(both) == 7
    np.testing.assert_array_equal(both.take(np.arange(3, 7)).states, b.states)
    wide = Transitions(**{**a.columns(), "states": a.states.astype(np.float64)})
    assert wide.stored().states.dtype == np.float32
    assert Transitions.empty(2).problems(SPEC) == []


def test_the_client_and_the_record_import_without_torch() -> None:
    # The client SDK runs next to controllers that have no torch: it imports the record
    # and the API's bounds from trainer/, whose API is imported lazily.
    import subprocess
    import sys

    code = ("import sys, service.client, service.aclient, trainer.transitions, trainer.limits; "
            "import gymnasium as gym; gym.spec('safety_estimator/InversePendulum-v0'); "
            "print(sorted(m for m in ('torch', 'trainer.estimator') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_the_packages_api_is_there_on_first_use() -> None:
    import trainer
    from trainer import checkpoint, estimator, wrappers

    assert trainer.load_estimator is checkpoint.load_estimator
    assert trainer.Estimator is estimator.Estimator
    assert trainer.SafetyMask is wrappers.SafetyMask
    assert set(trainer.__all__) <= set(dir(trainer))
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        trainer.nothing  # noqa: B018


def test_the_online_screen_keeps_falls_and_refuses_what_follows_them() -> None:
    # The learner trains on falls (into Fallen); a row after one (within Fallen: the
    # episode has ended) and a state outside the domain's bounds are screened out, as the
    # ingest refuses them (a log from before that check may hold them).
    from trainer.checkpoint import default_checkpoint_path
    from trainer.online import OUT_OF_DOMAIN, OnlineEstimator

    oe = OnlineEstimator(load_checkpoint(default_checkpoint_path()))
    up, fallen = SPEC.monitor.index("Upright"), SPEC.monitor.index("Fallen")
    t = Transitions(states=np.array([[0.3, 1.0], [0.4, 1.0], [0.1, 0.0]]),
                    locations=np.array([up, fallen, up]), actions=np.array([0, 1, 0]),
                    next_states=np.array([[0.4, 1.0], [0.5, 1.0], [0.1, 99.0]]),
                    next_locations=np.array([fallen, fallen, up]))
    keep, refusals = oe.screen(t)
    assert keep.tolist() == [True, False, False]
    assert [(r.rows.tolist(), r.reason, r.scope) for r in refusals] == [
        ([False, True, True], OUT_OF_DOMAIN, oe.spec.domain.fingerprint)]
    # Rows that another domain's check passed (ingest under the model before a reload)
    # are checked again; only this model's own check is taken as made.
    other = type(SPEC).model_validate(SPEC.to_json()).domain
    assert other is not oe.spec.domain
    assert oe.screen(t, checked_by=other)[0].tolist() == [True, False, False]
    assert oe.screen(t, checked_by=oe.spec.domain)[0].all()


def test_outside_transitions_is_what_the_ingest_refuses() -> None:
    # Row by row against the service's own check, on a spec without bounds (from before
    # domains), where only finiteness, float32 range and the guards refuse a state.
    doc = SPEC.to_json()
    for dim in doc["state"]:
        dim.pop("low", None), dim.pop("high", None)
    spec = type(SPEC).model_validate(doc)
    v = Validator(spec, max_batch=16, max_transitions=16)
    up, fallen = spec.monitor.index("Upright"), spec.monitor.index("Fallen")
    # The last row is labelled a fall the monitor does not see: in domain, but mislabelled.
    rows = [([0.1, 0.0], up, [0.2, 0.0], up), ([0.1, 0.0], up, [0.5, 0.0], fallen),
            ([1e39, 0.0], up, [0.2, 0.0], up), ([0.1, 0.0], up, [0.5, 0.0], up),
            ([0.1, 0.0], up, [0.2, 0.0], fallen)]
    bad = spec.domain.outside_transitions(
        np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.zeros(len(rows)),
        np.array([r[2] for r in rows]), np.array([r[3] for r in rows]))
    assert bad is not None and bad.tolist() == [False, False, True, True, True]
    names = spec.monitor.locations
    for row, refused in zip(rows, bad.tolist(), strict=True):
        item = wire_record(row[0], names[row[1]], 0, row[2], names[row[3]])
        if refused:
            with pytest.raises(BadInput):
                v.transitions_json(orjson.dumps([item]), None)
        else:
            assert len(v.transitions_json(orjson.dumps([item]), None)) == 1


def test_rows_a_network_cannot_learn_from_are_kept_for_other_networks(tmp_path: Path) -> None:
    # Finite weights whose loss overflows on rows in the domain: the network is at fault,
    # not the rows. They are quarantined for that network only (before, for every model):
    # a learner from another checkpoint reads them back, and so does one from the same
    # checkpoint once the network that refused them was its online weights.
    import torch

    from service.feed import Feed
    from trainer.online import LOSS_NOT_FINITE, OnlineEstimator

    layers = random_layers(SPEC)
    ck = save_checkpoint(tmp_path / "relu.safetensors", SPEC, layers, "relu", -0.7,
                         Provenance())
    oe = OnlineEstimator(ck)
    rows = pendulum_transitions(50, spread=0.3)
    keep, refusals = oe.screen(rows)
    assert keep.all() and refusals == []
    with torch.inference_mode():  # as the learner holds its network
        oe.net.load_member_arrays(0, overflowing_layers(SPEC, layers))
    assert oe.finite()  # the weights are finite: only their sums overflow
    with np.errstate(over="ignore", invalid="ignore"):
        keep, refusals = oe.screen(rows)
    assert not keep.any() and [(r.rows.all(), r.reason, r.scope) for r in refusals] == [
        (True, LOSS_NOT_FINITE, f"network of checkpoint {ck.sha256}")]
    oe.updates = 7  # as after online updates: another network, named so
    assert oe.screen(rows)[1][0].scope == f"network of checkpoint {ck.sha256} after 7 " \
        "online updates"
    oe.updates = 0
    log = TransitionLog(tmp_path / "data", Layout.of(SPEC))
    log.open()
    try:
        c = log.append_sync(TransitionBatch(**rows.columns()))
        restored: list[OnlineEstimator] = []
        feed = Feed(log, restored.append)
        reader = log.reader()
        with np.errstate(over="ignore", invalid="ignore"):
            feed.add(oe, reader, rows, np.arange(c.first_seq, c.last_seq + 1))
        assert restored == [] and reader.quarantined() == 50
        assert oe.buffer_sizes == (0, 0)  # nothing taken in
        domain = SPEC.domain.fingerprint
        assert len(reader.after(0, 100, scopes=(domain, oe.model_scope))) == 0
        other = OnlineEstimator(save_checkpoint(tmp_path / "other.safetensors", SPEC,
                                                random_layers(SPEC, seed=1), "relu", -0.7,
                                                Provenance()))
        assert len(reader.after(0, 100, scopes=(domain, other.model_scope))) == 50
        assert len(reader.after(0, 100, scopes=(domain, f"{oe.model_scope} after 3 online "
                                                       "updates"))) == 50
        reader.close()
    finally:
        log.close()


def test_a_replay_core_is_screened_as_the_log_is(tmp_path: Path,
                                                 caplog: pytest.LogCaptureFixture) -> None:
    # A core written before a rule came (here: a step that starts at Fallen, which ingest
    # now refuses) seeds the learner's buffers without the rows the rule refuses.
    from trainer.online import OnlineEstimator

    rows = pendulum_transitions(40, seed=3)
    fallen = SPEC.monitor.index("Fallen")
    after = Transitions(states=np.array([[0.5, 1.0]]), locations=np.array([fallen]),
                        actions=np.array([0]), next_states=np.array([[0.6, 1.0]]),
                        next_locations=np.array([fallen])).stored()
    unsafe = rows.to_unsafe(SPEC.monitor)
    core = ReplayCore(safe=rows.take(~unsafe),
                      unsafe=Transitions.concat([rows.take(unsafe), after]))
    ck = save_checkpoint(tmp_path / "old-core.safetensors", SPEC, random_layers(SPEC), "tanh",
                         -0.7, Provenance(), replay_core=core)
    with caplog.at_level("WARNING", logger="trainer.online"):
        oe = OnlineEstimator(ck)
    assert oe.buffer_sizes == (int((~unsafe).sum()), int(unsafe.sum()))  # `after` left out
    assert any("1 of the checkpoint's 41 replay-core transitions are left out" in r.message
               for r in caplog.records)


def test_online_learning_goes_on_with_the_rule_the_checkpoint_was_trained_with(
        tmp_path: Path) -> None:
    from dataclasses import asdict, replace

    from trainer.estimator import DEFAULT_RULE, PAPER_RULE
    from trainer.loop import TrainConfig
    from trainer.online import OnlineConfig, OnlineEstimator

    def saved(name: str, config: dict | None) -> OnlineEstimator:
        ck = save_checkpoint(tmp_path / f"{name}.safetensors", SPEC, random_layers(SPEC),
                             "tanh", -0.8, Provenance(config=config))
        return OnlineEstimator(ck)

    paper = asdict(replace(TrainConfig(), est_snap=None, est_loss="mse",
                           est_retention="fifo", est_unsafe_weight=2.0))
    oe = saved("paper", paper)
    assert oe.rule == replace(PAPER_RULE, unsafe_weight=2.0) and oe.reservoir is False
    assert not bool(oe.replay.safe.reservoir.any())
    # Nothing recorded (init, hand-written): the trainer's defaults.
    oe = saved("none", None)
    assert oe.rule == DEFAULT_RULE and oe.reservoir is True
    assert bool(oe.replay.safe.reservoir.all())
    # A record of another trainer's rule is refused, naming the field.
    with pytest.raises(ValueError, match="est_loss must be one of"):
        saved("hinge", {**paper, "est_loss": "hinge"})
    with pytest.raises(ValueError, match="est_snap"):
        saved("snap", {**paper, "est_snap": "high"})
    # An explicit online rule wins over the record, and a bad record is not read then.
    ck = load_checkpoint(tmp_path / "paper.safetensors")
    oe = OnlineEstimator(ck, OnlineConfig(rule=DEFAULT_RULE, reservoir=True))
    assert oe.rule == DEFAULT_RULE and oe.reservoir is True
    bad = save_checkpoint(tmp_path / "bad.safetensors", SPEC, random_layers(SPEC), "tanh",
                          -0.8, Provenance(config={"est_loss": "hinge"}))
    assert OnlineEstimator(bad, OnlineConfig(rule=PAPER_RULE, reservoir=False)).rule == PAPER_RULE
    # A file trained before the rule was recorded (the bundled default: the paper's rule
    # trained it) records none of its fields: it goes on with the defaults, as documented.
    from trainer.checkpoint import default_checkpoint_path
    from trainer.online import RULE_FIELDS, trained_rule

    bundled = load_checkpoint(default_checkpoint_path())
    assert bundled.meta.provenance.config and not set(RULE_FIELDS) & set(
        bundled.meta.provenance.config)
    assert trained_rule(bundled) == (DEFAULT_RULE, True)
