"""Mask queries: the hot path. Raw body -> checked arrays -> numpy forward -> orjson.

No pydantic models are built and no lock is taken: the snapshot read at the
start answers the whole request. The routes are `DirectRoute`s (no FastAPI
request handler: see its docstring), so the read-token check is a plain call
rather than a dependency; the OpenAPI document still shows the bearer scheme.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from service.openapi import request_body
from service.queries import dumps, mask_payload, masks_payload
from service.routes.common import READ_ERRORS, DirectRoute, service
from service.schemas import MaskResult, MasksResult
from service.security import check_read

router = APIRouter(prefix="/v1", tags=["mask"], route_class=DirectRoute)

_SECURITY = {"security": [{"HTTPBearer": []}, {}]}


@router.post("/mask", response_model=MaskResult, responses=READ_ERRORS,
             openapi_extra={**request_body("MaskQuery"), **_SECURITY})
async def mask(request: Request) -> Response:
    """Mask, safety values, fallback and state value for one (state, location)."""
    check_read(request)
    svc = service(request)
    query = svc.validator.mask(await request.body())
    payload = mask_payload(svc.snapshot(), query)
    request.app.state.metrics.mask_states.inc()
    return Response(dumps(payload), media_type="application/json")


@router.post("/masks", response_model=MasksResult, responses=READ_ERRORS,
             openapi_extra={**request_body("MasksQuery"), **_SECURITY})
async def masks(request: Request) -> Response:
    """The same for up to `max_batch` states (setting SAFETY_ESTIMATOR_MAX_BATCH).

    The answer is column-wise: `mask[i]`, `safety[i]`, ... belong to `states[i]`.
    """
    check_read(request)
    svc = service(request)
    query = svc.validator.masks(await request.body())
    payload = masks_payload(svc.snapshot(), query)
    request.app.state.metrics.mask_states.inc(payload["count"])
    return Response(dumps(payload), media_type="application/json")
