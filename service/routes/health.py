"""Liveness and readiness probes (never behind a token: orchestrators call them bare)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.schemas import Health

router = APIRouter(tags=["health"])


@router.get("/health/live", response_model=Health, response_model_exclude_none=True)
async def live() -> Health:
    """The process answers HTTP."""
    return Health(status="live")


@router.get("/health/ready", response_model=Health, response_model_exclude_none=True,
            responses={503: {"model": Health}})
async def ready(request: Request) -> Health | JSONResponse:
    """A model is loaded and the transition log can take writes."""
    svc = request.app.state.svc
    if svc is None or svc.store.current is None:
        return JSONResponse({"status": "not ready", "reason": "no model loaded yet"}, 503)
    if not svc.log.healthy:
        return JSONResponse({"status": "not ready", "model_version": svc.store.version,
                             "reason": "the transition log writer is not running"}, 503)
    return Health(status="ready", model_version=svc.store.version)
