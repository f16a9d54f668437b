"""GET /v1/model and POST /v1/model/reload (on failure the current model keeps serving)."""

from __future__ import annotations

import asyncio
import re
from pathlib import PurePosixPath, PureWindowsPath
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from service import ENV_PREFIX
from service.checkpoint_files import (
    BUNDLED,
    CheckpointUnreadable,
    display_name,
    read_bounded,
    resolve,
)
from service.learner import LearnedFromForgotten
from service.log_schema import Layout
from service.model_store import Snapshot
from service.openapi import request_body
from service.routes.common import (
    BODY_ERRORS,
    READ_ERRORS,
    WRITE_ERRORS,
    json_body,
    service,
    wait_for,
)
from service.schemas import ErrorBody, LocationInfo, ModelInfo, ReloadRequest
from service.security import require_read, require_write
from service.settings import Settings
from service.state import Service
from service.validation import BadInput, field_error
from trainer.checkpoint import Checkpoint, CheckpointError

router = APIRouter(prefix="/v1/model", tags=["model"])


_TOKEN = re.compile(r"'[^']*'|\"[^\"]*\"|\S+")
"""A word of a text, or a quoted run (the command a checkpoint records is `shlex.join`ed:
a path with a space in it is one quoted word)."""
_DRIVE = re.compile(r"[A-Za-z]:[\\/]")
_URL = re.compile(r"[A-Za-z][\w+.-]*://")
_PREFIX = re.compile(r"[(\[{<]+|[\w.-]*=|[A-Za-z][\w+.-]*:(?=/)")
"""What may stand before a path in a word: brackets, `--out=`, `start:`."""
_DEEP = re.compile(r"(?<![\w.~])/[^/\s]+/")
"""A path of two or more steps from the root inside a word (not 1/2, not a/b)."""
ROUTES = ("/v1/", "/health/", "/metrics", "/docs", "/openapi.json", "/redoc")
"""This service's own paths, which a record may name ("service: POST /v1/checkpoints")."""


def _absolute(text: str) -> bool:
    """A POSIX path from the root, a Windows one with its drive or share, or a file URL:
    not one of this service's routes (unless it climbs out of it with '..')."""
    if text.startswith("/"):
        return len(text) > 1 and (".." in text or not (text.startswith(ROUTES)
                                                       or text in ROUTES))
    return bool(_DRIVE.match(text)) or text.startswith(("\\\\", "file://"))


def _file_name(path: str) -> str:
    path = path.removeprefix("file://")
    return (PureWindowsPath(path) if "\\" in path else PurePosixPath(path)).name


def _word(word: str) -> str:
    """One word of a text with an absolute path in it reduced to the file's name."""
    quote = word[0] if len(word) > 1 and word[0] in "'\"" and word[-1] == word[0] else ""
    inner = word[1:-1] if quote else word
    if _URL.match(inner) and not inner.startswith("file://"):
        return word
    prefix = ""
    while not _absolute(inner) and (m := _PREFIX.match(inner)) and m.end() < len(inner):
        prefix, inner = prefix + m.group(0), inner[m.end():]
    if not _absolute(inner) and (m := _DEEP.search(inner)):  # after any other character
        prefix, inner = prefix + inner[:m.start()], inner[m.start():]
    if not _absolute(inner):
        return word
    return f"{quote}{prefix}{_file_name(inner)}{quote}"


def _no_paths(value: Any) -> Any:
    """A checkpoint's record as stored, less any absolute path: a value that is one, or a
    word of a text such as the command that wrote it (each keeps its file name); keys too."""
    if isinstance(value, dict):
        return {_no_paths(k): _no_paths(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_no_paths(v) for v in value]
    if isinstance(value, str):
        if _absolute(value):  # the whole value, spaces and all
            return _file_name(value)
        return _TOKEN.sub(lambda m: _word(m.group(0)), value)
    return value


def model_info(snap: Snapshot, settings: Settings) -> ModelInfo:
    spec = snap.meta.system
    monitor = spec.monitor
    return ModelInfo(
        version=snap.version,
        system=spec.name,
        state_names=spec.state_names,
        actions=list(spec.actions),
        locations=[LocationInfo(name=n, output=monitor.output(i))
                   for i, n in enumerate(monitor.locations)],
        threshold=snap.threshold,
        vouched=snap.vouched,
        margin=snap.estimator.margin,
        calibration=None if snap.meta.calibration is None
        else snap.meta.calibration.model_dump(mode="json"),
        network=snap.meta.network.model_dump(mode="json"),
        base_checkpoint=display_name(snap.base_path, settings),
        base_sha256=snap.base_sha256,
        updates=snap.updates,
        floor=None if snap.estimator.floor is None else "base",
        floors=len(snap.estimator.floors()),
        transitions_seen=snap.transitions_seen,
        trained_range=None if (trained := snap.estimator.domain.trained) is None
        else {"low": trained[0].tolist(), "high": trained[1].tolist()},
        published_at=snap.published_at,
        provenance=_no_paths(snap.meta.provenance.model_dump(mode="json")),
        metrics=_no_paths(snap.meta.metrics),
        spec=spec.to_json(),
    )


@router.get("", response_model=ModelInfo, dependencies=[Depends(require_read)],
            responses=READ_ERRORS)
async def get_model(request: Request) -> ModelInfo:
    """The model answering queries: system spec, version, threshold, provenance, metrics."""
    svc = service(request)
    return model_info(svc.snapshot(), svc.settings)


async def read_checkpoint(svc: Service, name: str | None) -> Checkpoint:
    """The named checkpoint (None: the start-up one), read bounded in size and time:
    CheckpointError where the name is at fault, CheckpointUnreadable where the server is
    (`service.checkpoint_files.read_error`, or no answer within RELOAD_TIMEOUT_S)."""
    settings = svc.settings
    path = svc.started_with if name is None else resolve(name, settings)
    # A file asked for by name is named so in errors (a link there may point anywhere).
    where = (display_name(path, settings) if name in (None, BUNDLED)
             else f"checkpoints/{path.name}") or "checkpoint"
    try:
        return await asyncio.wait_for(
            run_in_threadpool(read_bounded, path, where, settings.max_checkpoint_bytes,
                              name is None),
            settings.reload_timeout_s)
    except TimeoutError:
        # Not the request's fault (a slow or hung disk): the server's, as a read error of
        # its own is (a 503, "again later"), not the 422 of a name that holds no checkpoint.
        raise CheckpointUnreadable(f"{where}: not read within {settings.reload_timeout_s:g} s "
                                   f"({ENV_PREFIX}RELOAD_TIMEOUT_S); send the reload again"
                                   ) from None


@router.post(
    "/reload",
    response_model=ModelInfo,
    dependencies=[Depends(require_write)],
    responses={**WRITE_ERRORS, **BODY_ERRORS,
               409: {"model": ErrorBody, "description": "checkpoint of another system layout, "
                                                        "or one that learned from rows "
                                                        "forgotten since"},
               503: {"model": ErrorBody, "description": "the learner could not take it, "
                                                        "the file was not read within "
                                                        "RELOAD_TIMEOUT_S, or the server "
                                                        "could not read it (a disk error, "
                                                        "its permissions)"}},
    openapi_extra=request_body("ReloadRequest", required=False),
)
async def reload_model(request: Request) -> ModelInfo:
    """Load another checkpoint; the learner restarts from it (buffers: its core + the log)."""
    body = await json_body(request, ReloadRequest, required=False)
    svc = service(request)
    def keep() -> str:  # the version serving when the answer is given
        return f"still serving model version {svc.store.version}"

    try:
        checkpoint = await read_checkpoint(svc, body.name if body else None)
    except CheckpointError as e:
        raise BadInput([field_error(("body", "name"), f"checkpoint not loaded, {keep()}: {e}")]
                       ) from None
    except CheckpointUnreadable as e:  # the server's disk, permissions or time: not the name's
        raise HTTPException(503, f"checkpoint not loaded, {keep()}: {e}") from None
    theirs = Layout.of(checkpoint.spec)
    if not theirs.compatible(svc.log.layout):
        raise HTTPException(409, f"checkpoint not loaded, {keep()}: it is for system "
                                 f"{theirs.describe()}, the transition log holds "
                                 f"{svc.log.layout.describe()}")
    try:
        snap = await wait_for(svc.learner.rebase(checkpoint), "reload",
                              withdrawn=lambda: f"checkpoint not loaded, {keep()}",
                              going_on="the checkpoint serves if it loads (GET /v1/model "
                                       "names the base then; GET /v1/learner reports a "
                                       "failure)")
    except HTTPException:
        raise
    except LearnedFromForgotten as e:
        raise HTTPException(409, f"checkpoint not loaded, {keep()}: {e}; {e.WAY_OUT}"
                            ) from None
    except Exception as e:
        raise HTTPException(503, f"checkpoint not loaded, {keep()}: {e}") from None
    return model_info(snap, svc.settings)
