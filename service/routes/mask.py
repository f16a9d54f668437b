"""Mask queries: the hot path. Raw body -> checked arrays -> numpy forward -> orjson.

No pydantic models are built and no lock is taken: the snapshot read at the
start answers the whole request. Plain requests are answered even earlier,
by `service.hot_path` with the same `service.queries` functions; these
routes answer the rest (and everything when `MASK_FAST_PATH=false`). The
routes are `DirectRoute`s (no FastAPI request handler: see its docstring), so
the read-token check is a plain call rather than a dependency; the OpenAPI
document still shows the bearer scheme.
"""

from __future__ import annotations

from collections.abc import Callable

from fastapi import APIRouter, Request, Response

from service.openapi import request_body
from service.queries import answer_mask, answer_masks
from service.routes.common import READ_ERRORS, DirectRoute, service
from service.schemas import MaskResult, MasksResult
from service.security import check_read
from service.state import Service

router = APIRouter(prefix="/v1", tags=["mask"], route_class=DirectRoute)

_SECURITY = {"security": [{"HTTPBearer": []}, {}]}


@router.post("/mask", response_model=MaskResult, responses=READ_ERRORS,
             openapi_extra={**request_body("MaskQuery"), **_SECURITY})
async def mask(request: Request) -> Response:
    """Mask, safety values, fallback and state value for one (state, location)."""
    return await _answer(request, answer_mask)


@router.post("/masks", response_model=MasksResult, responses=READ_ERRORS,
             openapi_extra={**request_body("MasksQuery"), **_SECURITY})
async def masks(request: Request) -> Response:
    """The same for up to `max_batch` states (setting SAFETY_ESTIMATOR_MAX_BATCH).

    The answer is column-wise: `mask[i]`, `safety[i]`, ... belong to `states[i]`.
    """
    return await _answer(request, answer_masks)


async def _answer(request: Request, answer: Callable[[Service, bytes], tuple[bytes, int]]
                  ) -> Response:
    check_read(request)
    content, states = answer(service(request), await request.body())
    request.app.state.metrics.mask_states.inc(states)
    return Response(content, media_type="application/json")
