"""Tests of the checkpoint format (trainer/checkpoint.py): round trip, refusals, atomic writes."""

from __future__ import annotations

import ast
import json
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import safetensors.numpy
from safetensors import safe_open

import trainer.checkpoint as ckpt_module
from service.testing import overflowing_layers
from trainer import Estimator, load_estimator
from trainer.checkpoint import (
    FORMAT_VERSION,
    META_KEY,
    CheckpointError,
    Provenance,
    ReplayCore,
    _digest,
    load_checkpoint,
    save_checkpoint,
    trained_range_of,
)
from trainer.system import pendulum_spec
from trainer.transitions import Transitions

SPEC = pendulum_spec()
STATES = np.array([[0.0, 0.0], [0.3, 1.5], [-0.3, -1.5], [0.1, -0.4]])


def make_layers(seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    sizes = [SPEC.input_dim, 8, 6, SPEC.n_actions]
    return [
        (rng.normal(size=(a, b)).astype(np.float32), rng.normal(size=b).astype(np.float32))
        for a, b in zip(sizes[:-1], sizes[1:], strict=True)
    ]


def test_floors_round_trip_and_serve_the_same_values(tmp_path: Path) -> None:
    """A checkpoint of online weights under two floors (outermost first) serves, after
    loading, exactly what the in-memory chain serves; each floor names its source."""
    inner = Estimator(SPEC, make_layers(3), "tanh", 0.2, margin=0.01)
    outer = inner.tightened(make_layers(2))
    online = outer.tightened(make_layers(1))
    assert [f[2] for f in online.floors()] == [0.01, 0.01]
    path = tmp_path / "floored.safetensors"
    save_checkpoint(path, SPEC, online.layers, "tanh", online.threshold, Provenance(),
                    mask_margin=online.margin, floors=online.floors(),
                    floor_sources=["a" * 64, "b" * 64])
    ck = load_checkpoint(path)
    assert [f.source_sha256 for f in ck.meta.floors] == ["a" * 64, "b" * 64]
    est = ck.estimator()
    assert len(est.floors()) == 2
    for loc in ("Upright", "Fallen"):
        got, want = est.values(STATES, loc), online.values(STATES, loc)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        mine = Estimator(SPEC, make_layers(1), "tanh", 0.2, 0.01).safety_values(STATES, loc)
        assert (got[0] <= mine).all()
    # A floor's tensors are covered by the checksum like every other.
    with safe_open(str(path), "np") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no iter)
    tensors["floor1.0.weight"] = tensors["floor1.0.weight"] + np.float32(1e-3)
    safetensors.numpy.save_file(tensors, str(path), metadata=meta)
    with pytest.raises(CheckpointError, match="checksum"):
        load_checkpoint(path)


def make_core(n_safe: int = 5, n_unsafe: int = 3) -> ReplayCore:
    rng = np.random.default_rng(1)

    def group(n: int, nxt: int) -> Transitions:
        return Transitions(
            states=rng.uniform(-0.3, 0.3, size=(n, 2)).astype(np.float32),
            locations=np.zeros(n, dtype=np.int64),
            actions=rng.integers(0, 2, size=n),
            next_states=rng.uniform(-0.4, 0.4, size=(n, 2)).astype(np.float32),
            next_locations=np.full(n, nxt, dtype=np.int64),
        )

    return ReplayCore(safe=group(n_safe, 0), unsafe=group(n_unsafe, 1))


def passed_record(threshold: float) -> dict[str, Any]:
    """A calibration record that passed at `threshold` (a stand-in: these weights were not
    judged), so that the file serves its threshold (`Checkpoint.vouches`)."""
    return {"served_threshold": threshold, "served_margin": 0.0, "passed": True,
            "rule": {"rule": "a stand-in record of tests/test_checkpoint.py"}, "tried": [],
            "closed_loop": {}}


def save(path: Path, threshold: float = -0.7, core: ReplayCore | None = None) -> None:
    save_checkpoint(
        path, SPEC, make_layers(), "tanh", threshold,
        Provenance(command="pytest", variant="double", seed=3, episodes=10, steps=123),
        metrics={"iou": 0.875, "nested": {"recall": 0.9}},
        replay_core=core if core is not None else make_core(),
        calibration=passed_record(threshold),
    )


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    path = tmp_path / "model.safetensors"
    save(path)
    return path


def split(data: bytes) -> tuple[dict[str, Any], bytes]:
    (n,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def join(header: dict[str, Any], body: bytes) -> bytes:
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)  # keep the data section aligned, as safetensors writes it
    return struct.pack("<Q", len(text)) + text + body


def rewrite_meta(path: Path, change: Any, redigest: bool = False) -> None:
    """Edit the metadata document in place, rewriting the header length properly."""
    header, body = split(path.read_bytes())
    doc = json.loads(header["__metadata__"][META_KEY])
    change(doc)
    if redigest:  # a consistent forgery: the checksum matches the edited document
        doc["sha256"] = _digest(doc, safetensors.numpy.load(path.read_bytes()))
    header["__metadata__"][META_KEY] = json.dumps(doc, sort_keys=True)
    path.write_bytes(join(header, body))


def refused(path: Path, *messages: str) -> str:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    text = str(info.value)
    for m in messages:
        assert m in text, text
    return text


# ------------------------------------------------------------------ round trip


def test_a_calibration_record_holds_only_what_older_readers_know_unless_it_says_more(
        tmp_path: Path) -> None:
    # Readers forbid keys they do not know: `unshielded` (no truth: the episodes with
    # nothing blocked) is written only where calibration ran them, never as null.
    from service.testing import make_checkpoint

    path = make_checkpoint(tmp_path / "c.safetensors", vouched=True).path
    with safe_open(str(path), "np") as f:
        record = json.loads(f.metadata()[META_KEY])["calibration"]
    assert set(record) == {"served_threshold", "served_margin", "training_threshold",
                           "passed", "rule", "tried", "closed_loop"}


def test_round_trip(saved: Path) -> None:
    ck = load_checkpoint(saved)
    for (w0, b0), (w1, b1) in zip(make_layers(), ck.layers, strict=True):
        np.testing.assert_array_equal(w0, w1)
        np.testing.assert_array_equal(b0, b1)
    assert ck.spec == SPEC
    assert ck.spec.monitor == SPEC.monitor
    assert ck.meta.mask_threshold == -0.7
    assert ck.meta.format_version == FORMAT_VERSION
    assert ck.meta.network.hidden == [8, 6] and ck.meta.network.activation == "tanh"
    prov = ck.meta.provenance
    assert (prov.command, prov.variant, prov.seed, prov.episodes, prov.steps) == (
        "pytest", "double", 3, 10, 123)
    assert ck.meta.metrics == {"iou": 0.875, "nested": {"recall": 0.9}}
    assert ck.path == saved and len(ck.sha256) == 64
    core, want = ck.replay_core, make_core()
    assert core is not None and len(core) == 8
    for group in ("safe", "unsafe"):
        for f, v in getattr(want, group).columns().items():
            np.testing.assert_array_equal(getattr(core, group).columns()[f], v)
    # The estimator from the file answers exactly as one built from the arrays.
    direct = Estimator(SPEC, make_layers(), "tanh", -0.7)
    est = ck.estimator()
    assert est.threshold == -0.7
    for loc in ("Upright", "Fallen"):
        np.testing.assert_array_equal(est.safety_values(STATES, loc),
                                      direct.safety_values(STATES, loc))


def test_a_checkpoint_nothing_vouches_for_blocks_every_action(tmp_path: Path) -> None:
    # Fail closed: a file with no calibration record (hand-written, untrained) or a failed
    # one serves every action blocked, whatever threshold it stores; a passed record, or
    # a floor from a vouched checkpoint, lets it serve its own.
    bare = save_checkpoint(tmp_path / "bare.safetensors", SPEC, make_layers(), "tanh", -0.7,
                           Provenance())
    assert not bare.vouches and bare.meta.mask_threshold == -0.7
    est = load_estimator(bare.path)
    assert est.threshold == 1.0
    res = est.query(STATES, "Upright")
    assert not res.mask.any() and res.all_blocked.all()
    assert est.query(STATES, "Upright", threshold=-0.7).mask.any()  # a caller's own choice
    failed = save_checkpoint(tmp_path / "failed.safetensors", SPEC, make_layers(), "tanh",
                             -0.7, Provenance(), calibration={**passed_record(-0.7),
                                                              "passed": False,
                                                              "served_threshold": None})
    assert not failed.vouches and failed.estimator().threshold == 1.0
    vouched = save_checkpoint(tmp_path / "ok.safetensors", SPEC, make_layers(), "tanh", -0.7,
                              Provenance(), calibration=passed_record(-0.7))
    assert vouched.vouches and vouched.estimator().threshold == -0.7
    floored = save_checkpoint(tmp_path / "floored.safetensors", SPEC, make_layers(), "tanh",
                              -0.7, Provenance(), floors=vouched.estimator().floors() or [
                                  (vouched.layers, "tanh", 0.0)])
    assert floored.vouches and floored.estimator().threshold == -0.7


def test_an_estimator_a_checkpoint_loaded_says_whether_its_answers_are_vouched_for(
        tmp_path: Path) -> None:
    # In process as over the service (`trainer.estimator.answer_vouched`): vouched at the
    # served threshold of a checkpoint whose calibration passed, never below it, never for
    # one nothing vouches for. An estimator no checkpoint loaded (training, calibration's
    # candidates, another margin) does not know, and says None.
    ok = save_checkpoint(tmp_path / "ok.safetensors", SPEC, make_layers(), "tanh", -0.7,
                         Provenance(), calibration=passed_record(-0.7))
    est = load_estimator(ok.path)
    assert est.vouches is True
    assert est.query(STATES, "Upright").vouched is True
    assert est.query(STATES, "Upright", threshold=-0.7).vouched is True
    assert est.query(STATES, "Upright", threshold=-0.75).vouched is False
    assert est.query(STATES, "Upright").mask.any()
    assert est.query(STATES, "Upright", threshold=1.0).vouched is False  # shuts those
    bare = load_estimator(save_checkpoint(tmp_path / "bare.safetensors", SPEC, make_layers(),
                                          "tanh", -0.7, Provenance()).path)
    assert bare.vouches is False
    assert {bare.query(STATES, "Upright", t).vouched for t in (None, -0.7, -1.0)} == {False}
    for unknown in (Estimator(SPEC, make_layers(), "tanh", -0.7), est.alone(),
                    est.with_margin(0.01), est.tightened(make_layers(1))):
        assert unknown.vouches is None and unknown.query(STATES, "Upright").vouched is None


def test_save_returns_what_load_returns(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "dir" / "m.safetensors"  # parent folders are created
    saved = save_checkpoint(path, SPEC, make_layers(), "tanh", -0.8, Provenance())
    loaded = load_checkpoint(path)
    assert saved.sha256 == loaded.sha256 and saved.meta == loaded.meta
    assert loaded.replay_core is None


def test_a_write_that_must_not_overwrite_never_does_even_racing(tmp_path: Path) -> None:
    # Two writers of one name (two POST /v1/checkpoints without overwrite): one file, and
    # every other writer told it exists; nothing left behind but the file.
    from concurrent.futures import ThreadPoolExecutor

    path = tmp_path / "one.safetensors"

    def write(k: int) -> str | None:
        try:
            return save_checkpoint(path, SPEC, make_layers(seed=k), "tanh", -0.8,
                                   Provenance(), overwrite=False).sha256
        except FileExistsError:
            return None

    for _ in range(5):
        path.unlink(missing_ok=True)
        with ThreadPoolExecutor(4) as pool:
            won = [sha for sha in pool.map(write, range(4)) if sha is not None]
        assert len(won) == 1 and load_checkpoint(path).sha256 == won[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.safetensors"]
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        save_checkpoint(path, SPEC, make_layers(seed=9), "tanh", -0.8, Provenance(),
                        overwrite=False)
    assert path.read_bytes() == before
    save_checkpoint(path, SPEC, make_layers(seed=9), "tanh", -0.8, Provenance())  # replaces
    assert path.read_bytes() != before


def test_load_estimator_api(saved: Path) -> None:
    est = load_estimator(saved)
    values = est.safety_values(STATES, "Upright")
    assert values.shape == (4, 2) and np.all(np.abs(values) <= 1.0)
    mask = est.mask(STATES, "Upright")
    assert mask.shape == (4, 2) and set(np.unique(mask)) <= {0, 1}
    np.testing.assert_array_equal(mask, (values > -0.7).astype(np.int8))
    assert est.spec == SPEC and est.spec.actions == ["push_left", "push_right"]
    assert load_estimator(str(saved)).threshold == -0.7  # str paths too


def test_bundled_default_checkpoint_loads() -> None:
    est = load_estimator()
    assert est.spec.state_names == ["theta", "omega"]
    assert est.safety_values(STATES, "Upright").shape == (4, 2)


# ------------------------------------------------------------------ refusals


@pytest.mark.parametrize("keep", [5, 100, -40, -1])
def test_truncated_file_is_refused(saved: Path, keep: int) -> None:
    data = saved.read_bytes()
    saved.write_bytes(data[:keep])
    refused(saved, "truncated", str(saved))


@pytest.mark.parametrize(("header", "message"), [
    (b"[" * 200_000, "nests too deeply"),
    (json.dumps({"__metadata__": "x"}).encode(), "no 'safety_estimator' metadata"),
    (json.dumps({"__metadata__": {"safety_estimator": 5}}).encode(), "is not a string"),
    (json.dumps({"__metadata__": {"safety_estimator": "[" * 100_000}}).encode(),
     "metadata nests too deeply"),
    # json keeps the last of a repeated key, a reader of the first sees other metadata
    (b'{"__metadata__": {"safety_estimator": "{}"}, "__metadata__": {}}',
     "safetensors header has a key twice in one object"),
    # Python's int() reads at most 4300 digits by default (a ValueError like a repeated
    # key's): such a number is what is wrong, not a key said twice
    (b'{"x": ' + b"1" * 5000 + b"}",
     "safetensors header has a number with more digits than Python reads"),
    (json.dumps({"__metadata__": {"safety_estimator": '{"a": ' + "1" * 5000 + "}"}}).encode(),
     "metadata has a number with more digits than Python reads"),
])
def test_a_malformed_header_is_refused_by_name(tmp_path: Path, header: bytes,
                                               message: str) -> None:
    # Files made to break the parser, not checkpoints damaged in transit: each must still
    # be a CheckpointError (the service's 422, the CLI's message), not a crash.
    path = tmp_path / "odd.safetensors"
    path.write_bytes(struct.pack("<Q", len(header)) + header)
    refused(path, message)


def test_a_key_twice_in_one_object_of_the_metadata_is_refused(saved: Path) -> None:
    # json keeps the last of a repeated key: a second "guard" in the monitor's transition
    # (a consistent forgery, its checksum that of the document as parsed) made the
    # checkpoint's monitor the one a reader of the file's first key does not see. A system
    # file is refused for it (docs/SYSTEMS.md); a checkpoint carries the same spec.
    header, body = split(saved.read_bytes())
    meta = header["__metadata__"][META_KEY]
    guard = json.dumps(SPEC.monitor.transitions[0].guard)
    assert guard in meta
    meta = meta.replace(f'"guard": {guard}', f'"guard": {guard}, "guard": "abs(theta) >= 3.0"')
    doc = json.loads(meta)
    meta = meta.replace(doc["sha256"], _digest(doc, safetensors.numpy.load(saved.read_bytes())))
    header["__metadata__"][META_KEY] = meta
    saved.write_bytes(join(header, body))
    text = refused(saved, str(saved), "metadata has a key twice in one object")
    assert "guard" not in text  # the loader never quotes the file's content


def test_flipped_tensor_byte_is_a_checksum_mismatch(saved: Path) -> None:
    data = bytearray(saved.read_bytes())
    (n,) = struct.unpack("<Q", data[:8])
    data[8 + n + 17] ^= 0x01  # one bit inside the data section
    saved.write_bytes(bytes(data))
    refused(saved, "checksum mismatch")


def test_tampered_metadata_value_is_a_checksum_mismatch(saved: Path) -> None:
    rewrite_meta(saved, lambda doc: doc.update(mask_threshold=-0.5))
    header, _ = split(saved.read_bytes())
    assert '"mask_threshold": -0.5' in header["__metadata__"][META_KEY]  # the edit is in place
    refused(saved, "checksum mismatch")


def test_tampered_provenance_is_a_checksum_mismatch(saved: Path) -> None:
    rewrite_meta(saved, lambda doc: doc["provenance"].update(seed=4))
    refused(saved, "checksum mismatch")


@pytest.mark.parametrize(("version", "says"), [
    (FORMAT_VERSION + 1, "a newer release wrote it; load it with that release or a newer one"),
    (0, "no release wrote this version"),
    ("1", "no release wrote this version"),  # a string is no version, even "1"
])
def test_other_format_version_is_refused_saying_what_to_do(saved: Path, version: object,
                                                           says: str) -> None:
    # Before, "format_version 2 is not supported (this trainer reads version 1)" said
    # nothing of what to do: the rollback of an upgrade meets it first.
    rewrite_meta(saved, lambda doc: doc.update(format_version=version))
    refused(saved, f"format_version {str(version)!r} is not supported", says)


def test_other_format_is_refused(saved: Path) -> None:
    rewrite_meta(saved, lambda doc: doc.update(format="something-else"))
    refused(saved, "'something-else'")


@pytest.mark.parametrize(
    "content",
    [b"", b"this is a text file, not a checkpoint\n", b"\x08\x00\x00\x00\x00\x00\x00\x00notjson!"],
)
def test_non_safetensors_file_is_refused(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "junk.safetensors"
    path.write_bytes(content)
    text = refused(path, str(path))
    assert "truncated" in text or "not valid JSON" in text or "safetensors" in text


def test_plain_safetensors_without_our_metadata_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "plain.safetensors"
    safetensors.numpy.save_file({"estimator.0.weight": np.zeros((4, 2), np.float32)}, path)
    refused(path, f"no '{META_KEY}' metadata")
    safetensors.numpy.save_file({"x": np.zeros(3, np.float32)}, path, metadata={"other": "1"})
    refused(path, "not a safety-estimator checkpoint")


def test_declared_tensor_shape_differing_from_the_data_is_refused(saved: Path) -> None:
    rewrite_meta(saved, lambda doc: doc["tensors"]["estimator.0.weight"].update(shape=[4, 9]))
    refused(saved, "tensors disagree with the metadata", "estimator.0.weight")


def test_network_shape_differing_from_the_tensors_is_refused(saved: Path) -> None:
    rewrite_meta(saved, lambda doc: doc["network"].update(hidden=[9, 6]), redigest=True)
    refused(saved, "layer 0 has shape (4, 8)/(8,)", "network says (4, 9)/(9,)")


def test_extra_declared_layer_is_refused(saved: Path) -> None:
    rewrite_meta(saved, lambda doc: doc["network"].update(hidden=[8, 6, 5]), redigest=True)
    refused(saved, "layer 2 has shape (6, 2)/(2,)", "network says (6, 5)/(5,)")


def test_network_that_does_not_fit_the_system_is_refused(saved: Path) -> None:
    rewrite_meta(saved, lambda doc: doc["system"]["actions"].append("wait"), redigest=True)
    refused(saved, "does not fit the system", "3 actions")


def test_invalid_metadata_is_refused(saved: Path) -> None:
    rewrite_meta(saved, lambda doc: doc.update(mask_threshold=3.0), redigest=True)
    refused(saved, "invalid metadata", "mask_threshold")


def test_nonexistent_path_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "nope.safetensors"
    refused(path, str(path), "cannot read checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_estimator(path)


# ------------------------------------------------------------------ atomic writes, no pickle


def test_atomic_write_leaves_no_temp_files(tmp_path: Path) -> None:
    path = tmp_path / "m.safetensors"
    save(path, threshold=-0.7)
    save(path, threshold=-0.6)  # replacing an existing file
    assert [p.name for p in tmp_path.iterdir()] == ["m.safetensors"]
    assert load_checkpoint(path).meta.mask_threshold == -0.6


def test_failed_write_keeps_the_old_file_and_removes_the_temp_file(
    saved: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    before = saved.read_bytes()

    def boom(src: str, dst: str) -> None:
        assert Path(src).exists() and Path(src).parent == saved.parent  # written next to it
        raise OSError("disk on fire")

    monkeypatch.setattr(ckpt_module.os, "replace", boom)
    with pytest.raises(OSError, match="disk on fire"):
        save(saved, threshold=0.5)
    monkeypatch.undo()
    assert saved.read_bytes() == before
    assert [p.name for p in saved.parent.iterdir()] == [saved.name]
    assert load_checkpoint(saved).meta.mask_threshold == -0.7


def test_failed_write_of_a_new_file_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def boom(fd: int) -> None:
        raise OSError("fsync failed")

    monkeypatch.setattr(ckpt_module.os, "fsync", boom)
    with pytest.raises(OSError, match="fsync failed"):
        save(tmp_path / "new.safetensors")
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []


def test_file_is_plain_safetensors_without_pickle(saved: Path) -> None:
    data = saved.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    assert 0 < n < len(data) and data[8:9] == b"{"
    with safe_open(str(saved), framework="numpy") as f:
        names = set(f.keys())
        assert META_KEY in (f.metadata() or {})
    assert {"estimator.0.weight", "estimator.2.bias", "replay.unsafe.states"} <= names
    # The module imports nothing that unpickles (its docstring says "No pickle", so
    # a plain substring search would not do): check the imports and calls themselves.
    tree = ast.parse(Path(ckpt_module.__file__).read_text())
    imported = {a.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                for a in node.names}
    imported |= {(node.module or "").split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom)}
    assert not imported & {"pickle", "cPickle", "dill", "joblib", "torch", "shelve", "marshal"}
    calls = {ast.unparse(node.func) for node in ast.walk(tree) if isinstance(node, ast.Call)}
    assert not {c for c in calls if c.endswith(("np.load", "torch.load", "loads")) and
                not c.startswith("json.")}


def test_a_network_whose_finite_weights_overflow_is_refused(saved: Path, tmp_path: Path
                                                           ) -> None:
    # It would serve NaN (blocked) everywhere and learn from no transition: refused when
    # written, and when a file that holds one is read.
    bad = tmp_path / "overflow.safetensors"
    with pytest.raises(CheckpointError, match=r"not finite at 10\d\d of 10\d\d states .*"
                                              r"float32 overflows"):
        save_checkpoint(bad, SPEC, overflowing_layers(SPEC, make_layers()), "relu", -0.7,
                        Provenance(), replay_core=make_core())
    assert not bad.exists()
    save_checkpoint(bad, SPEC, make_layers(), "relu", -0.7, Provenance(),
                    replay_core=make_core())  # the same network with its own weights loads
    header, _ = split(bad.read_bytes())
    doc = json.loads(header["__metadata__"][META_KEY])
    tensors = safetensors.numpy.load(bad.read_bytes())
    for i, (w, b) in enumerate(overflowing_layers(SPEC, make_layers())):
        tensors[f"estimator.{i}.weight"], tensors[f"estimator.{i}.bias"] = w, b
    doc["sha256"] = _digest(doc, tensors)  # a consistent file from another writer
    bad.write_bytes(safetensors.numpy.save(
        tensors, metadata={META_KEY: json.dumps(doc, sort_keys=True)}))
    refused(bad, str(bad), "the network's output is not finite at", "float32 overflows")
    # Only the domain the file serves is tried: bounds of +-1e38 that a relu network could
    # not answer finitely, narrowed to the range it learned from, are no reason to refuse.
    wide = SPEC.model_copy(update={"state": [d.model_copy(update={"low": -1e38, "high": 1e38})
                                             for d in SPEC.state]})
    with pytest.raises(CheckpointError, match="not finite"):
        save_checkpoint(bad, wide, [(w * 4, b) for w, b in make_layers()], "relu", -0.7,
                        Provenance())
    save_checkpoint(bad, wide, [(w * 4, b) for w, b in make_layers()], "relu", -0.7,
                    Provenance(), trained_range=trained_range_of(np.full(2, -1.0),
                                                                 np.full(2, 1.0)))


def test_invalid_save_is_refused_before_it_replaces_the_old_file(saved: Path) -> None:
    before = saved.read_bytes()
    layers = make_layers()
    w, b = layers[1]
    layers[1] = (w[:5], b)  # (5, 6) after a hidden layer of 8: the chain is broken
    with pytest.raises(CheckpointError, match="layer 1 has shape"):
        save_checkpoint(saved, SPEC, layers, "tanh", -0.7, Provenance())
    assert saved.read_bytes() == before


def _third_party_read(path: Path, states: np.ndarray, location: str) -> tuple[bool, float,
                                                                              np.ndarray]:
    """A reader with safetensors, json and numpy alone, following trainer.checkpoint's
    docstring ("Reading a file without this package"): (the hash holds, the threshold it
    may serve, Q at the states) for a file of margin 0, no floors, states in its domain."""
    import hashlib

    with safe_open(str(path), "numpy") as f:
        doc = json.loads(f.metadata()["safety_estimator"])
        tensors = {name: f.get_tensor(name) for name in f.keys()}  # noqa: SIM118
    h = hashlib.sha256(json.dumps({k: v for k, v in doc.items() if k != "sha256"},
                                  sort_keys=True, separators=(",", ":")).encode())
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}".encode() + a.tobytes())
    cal = doc.get("calibration")
    vouched = bool(doc.get("floors")) if cal is None else cal["passed"]
    served = doc["mask_threshold"] if vouched else 1.0
    system = doc["system"]
    scales = np.array([d["scale"] for d in system["state"]], np.float32)
    one_hot = np.eye(len(system["monitor"]["locations"]), dtype=np.float32)[
        system["monitor"]["locations"].index(location)]
    x = np.concatenate([np.float32(states) / scales,
                        np.broadcast_to(one_hot, (len(states), one_hot.size))], axis=1)
    n = len(doc["network"]["hidden"]) + 1
    for i in range(n):
        x = x @ tensors[f"estimator.{i}.weight"] + tensors[f"estimator.{i}.bias"]
        x = np.tanh(x) if i < n - 1 or doc["network"]["output_activation"] == "tanh" else x
    return h.hexdigest() == doc["sha256"], served, x


def test_a_third_party_reader_follows_the_documented_format(tmp_path: Path) -> None:
    # The format is documented so that a tool without this package can check a file and
    # serve what the service would: a reader that took mask_threshold as the served one
    # would allow actions of a file nothing vouches for (an `init`, a failed calibration).
    from trainer.checkpoint import default_checkpoint_path

    states = np.array([[0.25, 0.4], [0.0, 0.0], [-0.2, 1.1]])
    bundled = default_checkpoint_path()
    ok, served, q = _third_party_read(bundled, states, "Upright")
    est = load_estimator(bundled)
    assert ok and served == est.threshold == 0.925
    np.testing.assert_allclose(q, est.safety_values(states, "Upright"), atol=1e-5)
    ck = load_checkpoint(bundled)
    unvouched = tmp_path / "unvouched.safetensors"
    save_checkpoint(unvouched, ck.spec, ck.layers, ck.meta.network.activation, 0.925,
                    Provenance(command="test"))
    ok, served, _ = _third_party_read(unvouched, states, "Upright")
    assert ok and served == 1.0 == load_estimator(unvouched).threshold
    raw = bytearray(unvouched.read_bytes())
    raw[-1] ^= 1  # a flipped tensor byte
    unvouched.write_bytes(bytes(raw))
    assert not _third_party_read(unvouched, states, "Upright")[0]
