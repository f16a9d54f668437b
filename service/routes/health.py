"""Liveness and readiness probes (never behind a token: orchestrators call them bare)."""

from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.schemas import Health

router = APIRouter(tags=["health"])
PROBE_TIMEOUT_S = 2.0


# HEAD too (one route per method, so each has its own operation id): some orchestrators
# and load balancers probe with it.
@router.head("/health/live", response_model=Health, response_model_exclude_none=True)
@router.get("/health/live", response_model=Health, response_model_exclude_none=True)
async def live() -> Health:
    """The process answers HTTP."""
    return Health(status="live")


@router.head("/health/ready", response_model=Health, response_model_exclude_none=True,
             responses={503: {"model": Health}})
@router.get("/health/ready", response_model=Health, response_model_exclude_none=True,
            responses={503: {"model": Health}})
async def ready(request: Request) -> Health | JSONResponse:
    """A model is loaded, the transition log takes writes and the learner has not failed
    (`Service.cannot_vouch`, which refuses mask queries too)."""
    svc = request.app.state.svc
    if svc is None or svc.store.current is None:
        return JSONResponse({"status": "not ready", "reason": "no model loaded yet"}, 503)
    if svc.log.healthy and svc.log.write_error is not None:
        # Look again with a write as large as the largest that failed (`TransitionLog.probe`):
        # a disk that has room again makes the service ready.
        with contextlib.suppress(Exception):
            await asyncio.wait_for(asyncio.wrap_future(svc.log.probe()), PROBE_TIMEOUT_S)
    why = svc.cannot_vouch()  # what also refuses mask queries
    if why is not None:
        return JSONResponse({"status": "not ready", "model_version": svc.store.version,
                             "reason": why}, 503)
    return Health(status="ready", model_version=svc.store.version)
