"""The one on-disk format: a `.safetensors` file with a validated JSON header.

Tensors:
  estimator.{i}.weight (in, out), estimator.{i}.bias (out,)  the bounded-Q network
  controller.{i}.weight, controller.{i}.bias                  optional trained controller
  floor{j}.{i}.weight, floor{j}.{i}.bias                      optional floors, outermost first
  replay.safe.{field}, replay.unsafe.{field}                  optional replay core
    (fields: states, locations, actions, next_states, next_locations; G(l')
    is not stored, it follows from next_locations and the monitor)

Header metadata, key ``safety_estimator``: one JSON document validated by
`CheckpointMeta` (format and version, system spec, network shapes, mask
threshold and margin, calibration record, floors, trained range, provenance,
metrics, the table of tensors) plus a SHA-256 over the
document and every tensor's bytes, so that truncation, corruption, edits
and mismatched shapes are refused with a message that names which (the hash
is not a signature: it catches damage and careless edits, not a forger who
recomputes it). No pickle:
safetensors holds raw arrays only, and the JSON is parsed by pydantic.

Reading a file without this package (safetensors, json and numpy are enough;
`tests/test_checkpoint.py::test_a_third_party_reader_follows_the_documented_format`
does it):

* the hash: sha256 over the header document without its ``sha256`` key, as
  ``json.dumps(doc, sort_keys=True, separators=(",", ":"))`` in UTF-8, then, for each
  tensor in sorted name order, ``f"{name}|{a.dtype.str}|{a.shape}"`` (numpy's dtype
  string such as ``<f4``, Python's tuple repr such as ``(4, 32)``) followed by its
  C-order bytes; compare with ``sha256``;
* the served threshold is NOT ``mask_threshold`` alone: it is served only where
  something vouches for the mask, i.e. ``calibration.passed`` is true, or there is no
  ``calibration`` record and ``floors`` is not empty (`Checkpoint.vouches`); any other
  file serves threshold 1, every action blocked (an `init`, a failed calibration, a
  hand-written file). A reader that serves ``mask_threshold`` regardless fails open;
* the network: input = each state dimension divided by ``system.state[i].scale``
  (float32), then a one-hot of the location's index in ``system.monitor.locations``;
  each layer ``x @ estimator.{i}.weight + estimator.{i}.bias``, ``network.activation``
  between layers and tanh at the output; an action is allowed iff its value > the
  served threshold (eq. 15);
* the served value also takes, per action, the minimum over the margin's
  neighbourhood (``mask_margin`` > 0: the state and +-margin along each scaled
  dimension, `trainer.estimator.neighbourhood`) and over each floor's network; a state
  outside the system's bounds, beyond ``trained_range``, or at an unsafe location is
  answered blocked (`trainer.system.Domain.outside`).

Writes are atomic (`write_whole`, which the experiment's reports use too): a temporary
file in the same folder, fsync, os.replace (or a hard link where an existing file must not
be replaced).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import hashlib
import json
import os
import re
import struct
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_serializer
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from trainer.estimator import Estimator
from trainer.limits import BLOCK_EVERY_ACTION, MAX_MARGIN, THRESHOLD_RANGE
from trainer.nets import controller_q
from trainer.system import Domain, RepeatedKeyError, SystemSpec, unique_keys
from trainer.transitions import NAMES, Transitions

FORMAT = "safety-estimator-checkpoint"
FORMAT_VERSION = 1
META_KEY = "safety_estimator"
TRAINER_VERSION = "0.1.0"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message says why."""


class NetworkShape(BaseModel):
    model_config = ConfigDict(extra="forbid")

    input_dim: int = Field(gt=0)
    hidden: list[int]
    output_dim: int = Field(gt=0)
    activation: Literal["relu", "tanh"]
    output_activation: Literal["tanh", "linear"] = "tanh"


class Provenance(BaseModel):
    model_config = ConfigDict(extra="allow")

    trainer_version: str = TRAINER_VERSION
    created: str = Field(default_factory=lambda: dt.datetime.now(dt.UTC).isoformat())
    command: str | None = None
    variant: str | None = None
    seed: int | None = None
    episodes: int | None = None
    steps: int | None = None
    updates: int = 0
    base_checkpoint: str | None = None
    base_sha256: str | None = None
    transitions_seen: int = 0
    config: dict[str, Any] | None = None


class TensorInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    shape: list[int]
    dtype: str


class CalibrationRecord(BaseModel):
    """How the served threshold was chosen in closed loop (`trainer.calibration.calibrate`)."""

    model_config = ConfigDict(extra="forbid")

    served_threshold: float | None = Field(
        description="the calibrated tau (None: no candidate passed the rule)")
    served_margin: float | None = Field(
        default=None, description="the calibrated margin (None: no candidate passed)")
    training_threshold: float | None = Field(
        default=None, description="the tau that guided exploration during training")
    passed: bool
    rule: dict[str, Any]
    tried: list[dict[str, Any]]
    closed_loop: dict[str, Any] = Field(
        description="leak rate, over-blocking and shielded rollouts at the served threshold")
    unshielded: dict[str, Any] | None = Field(
        default=None, description="without a truth: the random controller's episodes with "
                                  "nothing blocked, from the same starts (no fall there: the "
                                  "episodes could not judge a mask, and none passed)")

    @model_serializer(mode="wrap")
    def _without_what_older_readers_refuse(self, handler: Any) -> dict[str, Any]:
        # Written only where it says something: an older release reads these records with
        # extra fields forbidden, and a file with `unshielded: null` would not load there.
        out = handler(self)
        if out.get("unshielded") is None:
            out.pop("unshielded", None)
        return out  # type: ignore[no-any-return]


class FloorRecord(BaseModel):
    """A network the served values never exceed (see `Estimator`'s `floor`)."""

    model_config = ConfigDict(extra="forbid")

    network: NetworkShape
    margin: float = Field(ge=0.0, le=MAX_MARGIN, description="the floor's own served margin")
    source_sha256: str | None = Field(
        default=None, description="the checkpoint the floor's network came from")


Floor = tuple[list[tuple[np.ndarray, np.ndarray]], str, float]
"""A floor network as (layers, hidden activation, margin)."""


class TrainedRange(BaseModel):
    """Per state dimension, the range of the states (s and s') the estimator learned from:
    outside it the checkpoint vouches for nothing (`Domain.within`)."""

    model_config = ConfigDict(extra="forbid")

    low: list[float]
    high: list[float]


def served_domain(spec: SystemSpec, trained: TrainedRange | None) -> Domain:
    """The states an estimator of `spec` that learned within `trained` vouches for: the
    system's domain within that range (None: the system's domain). ValueError for a
    range that does not fit the system."""
    return spec.domain if trained is None else spec.domain.within(trained.low, trained.high)


def trained_range_of(low: np.ndarray, high: np.ndarray) -> TrainedRange | None:
    """The record of a (low, high) pair of per-dimension arrays; None where nothing was
    learned from (a dimension never seen: low above high, as an empty running min/max)."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if not (low <= high).all():
        return None
    return TrainedRange(low=low.tolist(), high=high.tolist())


class CheckpointMeta(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format: Literal["safety-estimator-checkpoint"]
    format_version: int
    system: SystemSpec
    network: NetworkShape
    mask_threshold: float = Field(
        ge=THRESHOLD_RANGE[0], le=THRESHOLD_RANGE[1],
        description="the served threshold: what load_estimator() and the service apply by "
                    "default; the calibrated one where `calibration` passed")
    mask_margin: float = Field(
        default=0.0, ge=0.0, le=MAX_MARGIN,
        description="the served margin (scaled state units): the served safety value is the "
                    "minimum of Q over the state and its neighbours at this distance")
    calibration: CalibrationRecord | None = None
    controller: NetworkShape | None = Field(
        default=None, description="the controller trained beside the estimator (input: "
                                  "state / scale; linear output Q(s, a)), if stored")
    floors: list[FloorRecord] = Field(
        default_factory=list,
        description="networks the served values never exceed, outermost first (an online "
                    "version published tighten-only keeps its calibrated base here)")
    trained_range: TrainedRange | None = Field(
        default=None,
        description="the range of the states the estimator learned from: queries beyond it "
                    "are out of domain (null: the system's domain, as for `init` and files "
                    "written before the range was recorded)")
    provenance: Provenance
    metrics: dict[str, Any] = Field(default_factory=dict)
    tensors: dict[str, TensorInfo]
    sha256: str = ""


@dataclass
class ReplayCore:
    """A bounded sample of U_s and U_v: keeps online learning from forgetting the unsafe set."""

    safe: Transitions
    unsafe: Transitions

    def merged(self) -> Transitions:
        """All transitions, safe then unsafe (G(l') and the routing follow from l')."""
        return Transitions.concat([self.safe, self.unsafe])

    def __len__(self) -> int:
        return len(self.safe) + len(self.unsafe)


@dataclass
class Checkpoint:
    meta: CheckpointMeta
    layers: list[tuple[np.ndarray, np.ndarray]]
    replay_core: ReplayCore | None
    sha256: str
    path: Path | None = None
    controller_layers: list[tuple[np.ndarray, np.ndarray]] | None = None
    floor_layers: list[list[tuple[np.ndarray, np.ndarray]]] = field(default_factory=list)
    """The layers of each of `meta.floors`."""

    @property
    def spec(self) -> SystemSpec:
        return self.meta.system

    def controller_q(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """The stored controller as states (n, n_state) -> Q (n, n_actions), or None."""
        if self.controller_layers is None or self.meta.controller is None:
            return None
        return controller_q(self.controller_layers, self.spec.scales(),
                            self.meta.controller.activation)

    @property
    def served_threshold(self) -> float:
        """The threshold this checkpoint serves: its own where something vouches for its
        mask in closed loop (a calibration record that passed, or floors from such a
        checkpoint: `vouches`), else every action blocked (`BLOCK_EVERY_ACTION`) whatever
        it stores. Fail closed: a failed calibration (files written before that rule stored
        the training threshold), and a file with no record (hand-written, `init`, online
        weights written without a floor), promise nothing until `calibrate` judges them.
        A query may still ask for another threshold; that is the caller's choice."""
        return self.meta.mask_threshold if self.vouches else BLOCK_EVERY_ACTION

    @property
    def vouches(self) -> bool:
        """Whether something vouches for the served mask in closed loop: the calibration
        passed, or the network serves under floors that came from such a checkpoint (the
        service's tighten-only online versions)."""
        cal = self.meta.calibration
        return bool(self.meta.floors) if cal is None else cal.passed

    @property
    def learned_online(self) -> bool:
        """Whether a service's online learner wrote it (its provenance names the transition
        log the learner read, `log_id`): its replay core then holds transitions that came
        in online, which neither training nor a calibration ever judged."""
        return "log_id" in (self.meta.provenance.model_extra or {})

    @property
    def domain(self) -> Domain:
        """The states it vouches for: the system's domain within the trained range."""
        return served_domain(self.spec, self.meta.trained_range)

    def estimator(self) -> Estimator:
        """The served estimator: floors, margin, `served_threshold`, `domain`, and whether
        something vouches for its mask (`vouches`), so that its answers say `vouched` as the
        service's do."""
        floor = None
        for rec, layers in reversed(list(zip(self.meta.floors, self.floor_layers, strict=True))):
            floor = Estimator(self.spec, layers, rec.network.activation, 0.0, rec.margin, floor)
        return Estimator(self.spec, self.layers, self.meta.network.activation,
                         self.served_threshold, self.meta.mask_margin, floor, self.domain,
                         self.vouches)


def _digest(meta_doc: dict[str, Any], tensors: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    doc = {k: v for k, v in meta_doc.items() if k != "sha256"}
    h.update(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode())
    for name in sorted(tensors):
        arr = np.ascontiguousarray(tensors[name])
        h.update(f"{name}|{arr.dtype.str}|{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def _tensor_table(tensors: dict[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    return {n: {"shape": list(a.shape), "dtype": str(a.dtype)} for n, a in tensors.items()}


def save_checkpoint(
    path: str | os.PathLike[str],
    spec: SystemSpec,
    layers: list[tuple[np.ndarray, np.ndarray]],
    activation: str,
    mask_threshold: float,
    provenance: Provenance,
    metrics: dict[str, Any] | None = None,
    replay_core: ReplayCore | None = None,
    calibration: CalibrationRecord | dict[str, Any] | None = None,
    controller: tuple[list[tuple[np.ndarray, np.ndarray]], str] | None = None,
    mask_margin: float = 0.0,
    floors: Sequence[Floor] = (),
    floor_sources: Sequence[str | None] = (),
    overwrite: bool = True,
    trained_range: TrainedRange | None = None,
    where: str | None = None,
) -> Checkpoint:
    """Write a checkpoint atomically and return it as it would load.

    `overwrite` False: FileExistsError if `path` exists, also when another writer makes
    it meanwhile (the file appears whole, by a hard link, or not at all).

    `controller`: (layers, hidden activation) of a controller Q-network to store beside
    the estimator, so that closed-loop evaluation can roll out the trained controller.
    `floors`: networks the served values never exceed, outermost first
    (`Estimator.floors()`), with the sha256 of the checkpoint each came from.
    `trained_range`: see `CheckpointMeta.trained_range` (`trained_range_of`).
    `where`: how a CheckpointError names the file (default: `path`; a service names it
    relative to its data dir).
    """
    tensors: dict[str, np.ndarray] = {}
    for prefix, group in (("estimator", layers), ("controller", controller[0] if controller
                                                   else [])):
        for i, (w, b) in enumerate(group):
            tensors[f"{prefix}.{i}.weight"] = np.ascontiguousarray(w, dtype=np.float32)
            tensors[f"{prefix}.{i}.bias"] = np.ascontiguousarray(b, dtype=np.float32)
    for j, (floor_layers, _, _) in enumerate(floors):
        for i, (w, b) in enumerate(floor_layers):
            tensors[f"floor{j}.{i}.weight"] = np.ascontiguousarray(w, dtype=np.float32)
            tensors[f"floor{j}.{i}.bias"] = np.ascontiguousarray(b, dtype=np.float32)
    if replay_core is not None:
        for group, items in (("safe", replay_core.safe), ("unsafe", replay_core.unsafe)):
            for f, a in items.stored().columns().items():
                tensors[f"replay.{group}.{f}"] = a
    network = _shape_of(layers, activation)
    sources = list(floor_sources) + [None] * (len(floors) - len(floor_sources))
    floor_records = [FloorRecord(network=_shape_of(fl, act), margin=m, source_sha256=src)
                     for (fl, act, m), src in zip(floors, sources, strict=True)]
    ctrl_shape = None if controller is None else _shape_of(*controller, output="linear")
    meta = CheckpointMeta(
        format=FORMAT, format_version=FORMAT_VERSION, system=spec, network=network,
        mask_threshold=mask_threshold, mask_margin=mask_margin, provenance=provenance,
        metrics=metrics or {},
        calibration=None if calibration is None else CalibrationRecord.model_validate(
            calibration if isinstance(calibration, dict) else calibration.model_dump()),
        controller=ctrl_shape, floors=floor_records, trained_range=trained_range,
        tensors={n: TensorInfo(**t) for n, t in _tensor_table(tensors).items()},
    )
    doc = meta.model_dump(mode="json", by_alias=True)
    if doc["trained_range"] is None:  # left out: readers from before the field read the file
        del doc["trained_range"]
    doc["sha256"] = _digest(doc, tensors)
    payload = st_save(tensors, metadata={META_KEY: json.dumps(doc, sort_keys=True)})
    target = Path(path)
    # Validate before touching the disk: a bad checkpoint must never replace a good one.
    checkpoint = _parse(payload, target, where)
    write_whole(target, payload, overwrite)
    return checkpoint


def write_whole(target: Path, payload: bytes, overwrite: bool = True) -> None:
    """Write `payload` to `target` whole or not at all: a temporary file in the same folder
    (`_UNFINISHED`), fsync, then a rename (`overwrite`) or a link that refuses a name
    already taken (FileExistsError), and an fsync of the folder. A reader (or a process
    killed meanwhile) never sees a part of it under `target`'s name."""
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        # A file holds the folder's name. Said as the FileExistsError it is, it read as
        # `target` taken: the service answered "checkpoint exists" (409) for a name
        # nothing had, with overwrite too.
        raise NotADirectoryError(errno.ENOTDIR, f"{target.parent.name}/ is a file, not a "
                                 "folder", str(target.parent)) from None
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=_UNFINISHED_SUFFIX,
                               dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp makes 0600 files; a checkpoint is meant to be read by other users
        # (e.g. the service's non-root user in the container).
        os.chmod(tmp, 0o644)
        if overwrite:
            os.replace(tmp, target)
        else:
            _link_new(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    Path(tmp).unlink(missing_ok=True)  # the link's other name (replace left none)
    dir_fd = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # make the rename itself durable
    finally:
        os.close(dir_fd)


_UNFINISHED_SUFFIX = ".tmp"
_UNFINISHED = re.compile(r"\..+\.[a-z0-9_]{8}" + re.escape(_UNFINISHED_SUFFIX))
"""The name of `save_checkpoint`'s file before its rename: mkstemp's, ".<target name>.",
eight random characters, then the suffix."""


def remove_unfinished_writes(folder: Path, idle_s: float = 600.0) -> list[str]:
    """Remove the files of checkpoint writes that never finished in `folder` (the process
    was killed between writing and renaming; no checkpoint name ever points at one) and
    that nothing wrote for `idle_s` (one being written now by another process stays), and
    return their names."""
    removed = []
    before = time.time() - idle_s
    with contextlib.suppress(FileNotFoundError):
        for entry in os.scandir(folder):
            if _UNFINISHED.fullmatch(entry.name) and entry.is_file(follow_symlinks=False) \
                    and entry.stat(follow_symlinks=False).st_mtime < before:
                Path(entry.path).unlink(missing_ok=True)
                removed.append(entry.name)
    return sorted(removed)


def _link_new(tmp: str, target: Path) -> None:
    """`tmp` becomes `target` only where nothing is there: a link is made or refused in
    one step, so two writers of one name cannot both succeed. A file system without hard
    links gets the check and a rename (two steps)."""
    try:
        os.link(tmp, target)
    except FileExistsError:
        raise
    except OSError as e:
        if e.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV,
                           errno.EMLINK):
            raise
        if target.exists() or target.is_symlink():
            raise FileExistsError(errno.EEXIST, "file exists", str(target)) from None
        os.replace(tmp, target)


def _read_header(data: bytes, where: str) -> dict[str, Any]:
    if len(data) < 8:
        raise CheckpointError(f"{where}: file is truncated ({len(data)} bytes, no header)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        # The declared size is not quoted: for a file that is no checkpoint, those are its
        # first 8 bytes, and an error must never echo a file's content.
        raise CheckpointError(
            f"{where}: file is truncated or not a safetensors file "
            f"(its header size exceeds the {len(data)} bytes present)"
        )
    return _json_object(data[8 : 8 + n], f"{where}: safetensors header")


def _json_object(text: bytes | str, what: str) -> dict[str, Any]:
    """A JSON object of the file (`what` names it in a refusal: where and which part), with
    no key twice in any of its objects; CheckpointError saying what is wrong otherwise."""
    try:
        doc = json.loads(text, object_pairs_hook=unique_keys)
    except UnicodeDecodeError:
        raise CheckpointError(f"{what} is not UTF-8 JSON") from None
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{what} is not valid JSON (at {e.pos})") from None
    except RecursionError:
        raise CheckpointError(f"{what} nests too deeply") from None
    except RepeatedKeyError:  # not named: the loader never quotes the file's content
        raise CheckpointError(f"{what} has a key twice in one object (which one counts "
                              "would be a guess)") from None
    except ValueError:  # json's other ValueError: int() past sys.get_int_max_str_digits()
        raise CheckpointError(f"{what} has a number with more digits than Python reads "
                              f"(at most {sys.get_int_max_str_digits()})") from None
    if not isinstance(doc, dict):
        raise CheckpointError(f"{what} is not a JSON object")
    return doc


def checkpoint_from_bytes(data: bytes, path: Path | None, where: str) -> Checkpoint:
    """Parse a checkpoint read elsewhere; errors name it `where` (e.g. a name, not a path)."""
    return _parse(data, path, where)


def _parse(data: bytes, path: Path | None, where: str | None = None) -> Checkpoint:
    where = where or (str(path) if path else "checkpoint")
    header = _read_header(data, where)
    metadata = header.get("__metadata__") or {}
    meta_text = metadata.get(META_KEY) if isinstance(metadata, dict) else None
    if meta_text is None:
        raise CheckpointError(
            f"{where}: no '{META_KEY}' metadata: not a safety-estimator checkpoint"
        )
    if not isinstance(meta_text, str):  # safetensors metadata maps strings to strings
        raise CheckpointError(f"{where}: the '{META_KEY}' metadata is not a string")
    doc = _json_object(meta_text, f"{where}: metadata")
    if doc.get("format") != FORMAT:
        # Quoted (shortened): the file already declared itself a safety-estimator document.
        raise CheckpointError(f"{where}: format is {str(doc.get('format'))[:40]!r}, "
                              f"expected {FORMAT!r}")
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        # Said with what to do: versions only go up, so a higher one is a newer release's.
        newer = type(version) is int and version > FORMAT_VERSION
        raise CheckpointError(
            f"{where}: format_version {str(version)[:20]!r} is not supported (this trainer "
            f"reads version {FORMAT_VERSION}): "
            + ("a newer release wrote it; load it with that release or a newer one, or use "
               "a checkpoint this release wrote" if newer else
               "no release wrote this version; use another checkpoint")
        )
    try:
        meta = CheckpointMeta.model_validate(doc)
    except ValidationError as e:
        # Field paths and messages only: the offending values are the file's content.
        problems = "; ".join(f"{'.'.join(map(str, err['loc']))}: {err['msg']}"
                             for err in e.errors(include_url=False, include_input=False)[:5])
        raise CheckpointError(f"{where}: invalid metadata: {problems}") from None
    try:
        tensors = st_load(data)
    except Exception as e:  # safetensors raises its own error types for corrupt data
        raise CheckpointError(f"{where}: tensor data is truncated or corrupt ({e})") from e

    table = _tensor_table(tensors)
    declared = {n: t.model_dump() for n, t in meta.tensors.items()}
    if table != declared:
        missing = sorted(set(declared) - set(table))
        extra = sorted(set(table) - set(declared))
        differ = sorted(n for n in set(table) & set(declared) if table[n] != declared[n])
        raise CheckpointError(
            f"{where}: tensors disagree with the metadata "
            f"(missing {missing}, unexpected {extra}, shape/dtype differs {differ})"
        )
    digest = _digest(doc, tensors)
    if digest != meta.sha256:
        raise CheckpointError(f"{where}: checksum mismatch: the file was modified after writing")

    layers = _read_layers(tensors, "estimator", meta.network, where)
    sizes = [meta.network.input_dim, *meta.network.hidden, meta.network.output_dim]
    if meta.network.output_activation != "tanh":
        raise CheckpointError(f"{where}: the estimator's output must be tanh (bounded Q)")
    controller_layers = None
    if meta.controller is not None:
        controller_layers = _read_layers(tensors, "controller", meta.controller, where)
        c = meta.controller
        if c.input_dim != meta.system.n_state or c.output_dim != meta.system.n_actions:
            raise CheckpointError(
                f"{where}: controller {c.input_dim} -> {c.output_dim} does not fit the system "
                f"({meta.system.n_state} state dims, {meta.system.n_actions} actions)")
    spec = meta.system
    try:
        served_domain(spec, meta.trained_range)
    except ValueError as e:
        raise CheckpointError(f"{where}: trained_range: {e}") from None
    if sizes[0] != spec.input_dim or sizes[-1] != spec.n_actions:
        raise CheckpointError(
            f"{where}: network {sizes[0]} -> {sizes[-1]} does not fit the system "
            f"({spec.input_dim} inputs, {spec.n_actions} actions)"
        )
    floor_layers = []
    for j, rec in enumerate(meta.floors):
        if rec.network.output_activation != "tanh" or (
                rec.network.input_dim, rec.network.output_dim) != (spec.input_dim,
                                                                   spec.n_actions):
            raise CheckpointError(f"{where}: floor {j} is not a bounded estimator of the system")
        floor_layers.append(_read_layers(tensors, f"floor{j}", rec.network, where))
    core = None
    if any(n.startswith("replay.") for n in tensors):
        groups = {}
        for group in ("safe", "unsafe"):
            try:
                groups[group] = Transitions.from_columns(
                    {f: tensors[f"replay.{group}.{f}"] for f in NAMES})
            except KeyError as e:
                raise CheckpointError(f"{where}: replay core lacks tensor {e}") from e
        core = ReplayCore(**groups)
        _check_core(core, spec, where)
    ck = Checkpoint(meta=meta, layers=layers, replay_core=core, sha256=digest, path=path,
                    controller_layers=controller_layers, floor_layers=floor_layers)
    # Finite weights may still overflow on the way through: such a network would serve
    # NaN (blocked) everywhere and learn from nothing. Tried across the domain and on the
    # states it learned from, s and s' (a bootstrap reads Q at s').
    states = locations = None
    if core is not None:
        rows = core.merged()
        states = np.concatenate([rows.states, rows.next_states])
        locations = np.concatenate([rows.locations, rows.next_locations])
    with np.errstate(over="ignore", invalid="ignore"):  # the error below says it
        problem = ck.estimator().nonfinite_answer(states, locations)
    if problem:
        raise CheckpointError(f"{where}: {problem}")
    return ck


def _shape_of(layers: Sequence[tuple[np.ndarray, np.ndarray]], activation: str,
              output: str = "tanh") -> NetworkShape:
    """The declared shape of stored layers (a bounded estimator unless `output` says so)."""
    return NetworkShape(
        input_dim=int(layers[0][0].shape[0]),
        hidden=[int(w.shape[1]) for w, _ in layers[:-1]],
        output_dim=int(layers[-1][0].shape[1]),
        activation=activation,  # type: ignore[arg-type]
        output_activation=output,  # type: ignore[arg-type]
    )


def _read_layers(tensors: dict[str, np.ndarray], prefix: str, shape: NetworkShape,
                 where: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The layers of one stored network, checked against its declared shape."""
    sizes = [shape.input_dim, *shape.hidden, shape.output_dim]
    layers = []
    for i in range(len(shape.hidden) + 1):
        w = tensors.get(f"{prefix}.{i}.weight")
        b = tensors.get(f"{prefix}.{i}.bias")
        if w is None or b is None:
            raise CheckpointError(f"{where}: {prefix} layer {i} is missing")
        if w.shape != (sizes[i], sizes[i + 1]) or b.shape != (sizes[i + 1],):
            raise CheckpointError(
                f"{where}: {prefix} layer {i} has shape {w.shape}/{b.shape}, network says "
                f"{(sizes[i], sizes[i + 1])}/{(sizes[i + 1],)}"
            )
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise CheckpointError(
                f"{where}: {prefix} layer {i} holds non-finite weights (NaN or inf)")
        layers.append((w, b))
    return layers


def _check_core(core: ReplayCore, spec: SystemSpec, where: str) -> None:
    for group, items in (("safe", core.safe), ("unsafe", core.unsafe)):
        problems = items.problems(spec)
        if problems:
            raise CheckpointError(f"{where}: replay.{group}: {'; '.join(problems)}")


def load_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Read and validate a checkpoint; raises CheckpointError naming what is wrong."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{p}: cannot read checkpoint ({e.strerror})") from e
    return _parse(data, p)


def load_estimator(path: str | os.PathLike[str] | None = None) -> Estimator:
    """The Python API: an `Estimator` (safety_values, mask, spec) from a checkpoint file.

    With no path, the bundled default checkpoint of the inverse pendulum.
    """
    return load_checkpoint(path or default_checkpoint_path()).estimator()


def default_checkpoint_path() -> Path:
    """The checkpoint shipped inside the package (see README: how it is made)."""
    return Path(str(resources.files("trainer") / "checkpoints" / "default.safetensors"))
