"""GET /metrics in the Prometheus text format."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST

from service.routes.common import READ_ERRORS
from service.security import require_read

router = APIRouter(tags=["operations"])


@router.get("/metrics", response_class=Response, dependencies=[Depends(require_read)],
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}},
                             "description": "Prometheus exposition"},
                       400: READ_ERRORS[400], 401: READ_ERRORS[401]})
async def metrics(request: Request) -> Response:
    """Requests and latency by route, transitions, updates, model version, log and buffers."""
    return Response(request.app.state.metrics.exposition(), media_type=CONTENT_TYPE_LATEST)
