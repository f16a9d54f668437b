"""POST /v1/checkpoints: write the learner's current weights as a new checkpoint file."""

from __future__ import annotations

import datetime as dt
import errno
import secrets
from pathlib import Path

from fastapi import APIRouter, Depends, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from service import __version__
from service.checkpoint_files import display_name, named_path
from service.learner import LearnerNotRunning
from service.openapi import request_body
from service.routes.common import BODY_ERRORS, WRITE_ERRORS, json_body, service, wait_for
from service.schemas import CheckpointRequest, CheckpointWritten, ErrorBody
from service.security import require_write
from trainer.checkpoint import CheckpointError, Provenance, save_checkpoint

router = APIRouter(prefix="/v1", tags=["checkpoints"])


def _exists(name: str) -> HTTPException:
    return HTTPException(409, f"checkpoint {name!r} exists; pick another name or set overwrite")


def _writable(path: Path, overwrite: bool) -> None:
    """409 unless a checkpoint may be written at `path` (checked again as it is written)."""
    if path.is_dir() or (path.is_symlink() and not path.exists()):
        raise HTTPException(409, f"checkpoint name {path.name!r} is taken by something that "
                                 "is not a checkpoint file; pick another name")
    if path.exists() and not overwrite:
        raise _exists(path.name)


@router.post(
    "/checkpoints",
    response_model=CheckpointWritten,
    status_code=201,
    dependencies=[Depends(require_write)],
    responses={**WRITE_ERRORS, **BODY_ERRORS,
               409: {"model": ErrorBody, "description": "the file exists, the name is "
                                                        "taken by something else, or the "
                                                        "learner's weights make no "
                                                        "checkpoint (the detail says why)"},
               503: {"model": ErrorBody, "description": "the learner is not running "
                                                        "(nothing to export), or the data "
                                                        "dir refused the write (permissions, "
                                                        "I/O): the files before stay "
                                                        "intact"},
               507: {"model": ErrorBody, "description": "no space left: nothing was written, "
                                                        "the files before stay intact"}},
    openapi_extra=request_body("CheckpointRequest", required=False),
)
async def write_checkpoint(request: Request) -> CheckpointWritten:
    """Atomic write into the data dir's checkpoints/, with provenance (base, updates, seen).

    The file holds the learner's weights at this moment and a replay core of its
    buffers; updates not yet published are published first, so `model_version`
    is the version that serves exactly these weights.
    """
    body = await json_body(request, CheckpointRequest, required=False) or CheckpointRequest()
    svc = service(request)
    if body.name:  # a name that cannot be written is refused before the learner's export
        _writable(named_path(body.name, svc.settings), body.overwrite)
    try:
        export = await wait_for(svc.learner.export(), "export for a checkpoint",
                                withdrawn=lambda: "checkpoint not written",
                                going_on="its weights are not written; write again")
    except LearnerNotRunning as e:  # failed or stopped: its weights are not vouched for
        # What mends a failure is the one rule's (`service.learner.way_out`): a restart
        # or a reload allocates the same buffers again after an allocation failure.
        what_now = (svc.learner.way_out if svc.learner.state == "failed"
                    else "the service is stopping")
        raise HTTPException(503, f"checkpoint not written: {e}; {what_now}") from None
    version = export.model_version
    # A generated name is the time, the version and a random tag: two writes in the same
    # second (of the same version) must not find each other's file and get a 409.
    path = named_path(body.name or (
        f"online-{dt.datetime.now(dt.UTC).strftime('%Y%m%dT%H%M%SZ')}-v{version}-"
        f"{secrets.token_hex(3)}"), svc.settings)
    name = path.name
    _writable(path, body.overwrite)  # again: a file may have come meanwhile
    base = export.base
    provenance = Provenance(
        command="service: POST /v1/checkpoints",
        variant=base.meta.provenance.variant,
        seed=base.meta.provenance.seed,
        episodes=base.meta.provenance.episodes,
        config=base.meta.provenance.config,  # the plant it trained on judges it
        updates=export.updates,
        base_checkpoint=display_name(base.path, svc.settings),
        base_sha256=base.sha256,
        transitions_seen=export.transitions_seen,
        last_seq=export.last_seq,
        log_id=export.log_id,
        replay_core_complete=export.core_complete,
        forgets_applied=export.forgets_applied,
        service_version=__version__,
        model_version=version,
    )
    try:
        written = await run_in_threadpool(
            save_checkpoint, path, base.spec, export.layers, export.activation,
            base.served_threshold, provenance, {}, export.replay_core,
            calibration=export.calibration,
            mask_margin=base.meta.mask_margin, floors=export.floors,
            floor_sources=export.floor_sources, overwrite=body.overwrite,
            # The base's: what its versions serve (online learning does not widen it).
            trained_range=base.meta.trained_range, where=f"checkpoints/{name}")
    except FileExistsError:  # another write of this name got there first
        raise _exists(name) from None
    except CheckpointError as e:  # checked before the disk is touched: nothing written
        raise HTTPException(409, f"checkpoint not written: {e}; earlier files are intact"
                            ) from None
    except OSError as e:
        # save_checkpoint writes a temporary file and renames it: on failure it is removed
        # and whatever was at `path` before is untouched.
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise HTTPException(507, f"checkpoint {name!r} not written: no space left on the "
                                     "data dir's device; earlier files are intact") from None
        # The data dir refuses it (permissions, I/O): the deployment's, not a bug's.
        raise HTTPException(503, f"checkpoint {name!r} not written ({e.strerror}); earlier "
                                 "files are intact") from None
    # Relative to the data dir as the API names it, even where checkpoints/ is a link.
    return CheckpointWritten(name=name, path=f"checkpoints/{name}", sha256=written.sha256,
                             updates=export.updates,
                             transitions_seen=export.transitions_seen,
                             last_seq=export.last_seq, model_version=version)
