"""GET /v1/model and POST /v1/model/reload (on failure the current model keeps serving)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Depends, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from service.model_store import Snapshot
from service.routes.common import READ_ERRORS, WRITE_ERRORS, service, wait_for
from service.schemas import ErrorBody, LocationInfo, ModelInfo, ReloadRequest
from service.security import require_read, require_write
from service.state import Service
from service.transition_log import Layout
from trainer.checkpoint import CheckpointError, load_checkpoint

router = APIRouter(prefix="/v1/model", tags=["model"])


def model_info(snap: Snapshot) -> ModelInfo:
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
        margin=snap.estimator.margin,
        calibration=None if snap.meta.calibration is None
        else snap.meta.calibration.model_dump(mode="json"),
        network=snap.meta.network.model_dump(mode="json"),
        base_checkpoint=str(snap.base_path) if snap.base_path else None,
        base_sha256=snap.base_sha256,
        updates=snap.updates,
        transitions_seen=snap.transitions_seen,
        published_at=snap.published_at,
        provenance=snap.meta.provenance.model_dump(mode="json"),
        metrics=snap.meta.metrics,
        spec=spec.to_json(),
    )


@router.get("", response_model=ModelInfo, dependencies=[Depends(require_read)],
            responses=READ_ERRORS)
async def get_model(request: Request) -> ModelInfo:
    """The model answering queries: system spec, version, threshold, provenance, metrics."""
    return model_info(service(request).snapshot())


def resolve_checkpoint(svc: Service, path: str | None) -> Path:
    """None: the start-up checkpoint; relative: inside the data dir's checkpoints/."""
    if path is None:
        return svc.started_with
    p = Path(path)
    return p if p.is_absolute() else svc.settings.checkpoints_dir / p


@router.post(
    "/reload",
    response_model=ModelInfo,
    dependencies=[Depends(require_write)],
    responses={**WRITE_ERRORS,
               409: {"model": ErrorBody, "description": "checkpoint of another system layout"},
               503: {"model": ErrorBody, "description": "the learner could not take it"}},
)
async def reload_model(request: Request, body: ReloadRequest | None = None) -> ModelInfo:
    """Load another checkpoint; the learner restarts from it (buffers: its core + the log)."""
    svc = service(request)
    path = resolve_checkpoint(svc, body.path if body else None)
    keep = f"still serving model version {svc.store.version}"
    try:
        checkpoint = await run_in_threadpool(load_checkpoint, path)
    except CheckpointError as e:
        raise HTTPException(422, f"checkpoint not loaded, {keep}: {e}") from None
    theirs = Layout.of(checkpoint.spec)
    if not theirs.compatible(svc.log.layout):
        raise HTTPException(409, f"checkpoint not loaded, {keep}: it is for system "
                                 f"{theirs.describe()}, the transition log holds "
                                 f"{svc.log.layout.describe()}")
    try:
        snap = await wait_for(svc.learner.rebase(checkpoint), "reload")
    except HTTPException:
        raise
    except Exception as e:
        raise HTTPException(503, f"checkpoint not loaded, {keep}: {e}") from None
    return model_info(snap)
