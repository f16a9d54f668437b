"""POST /v1/mask and POST /v1/masks: a small ASGI app, the only implementation of both.

A control loop calls these at every step, and at batch 1 FastAPI's own
request handling (route matching through the included routers, the
exception and exit-stack layers, Request and Response objects) costs more
than the model's forward pass. So `create_app` mounts this app for the two
paths in front of the router, inside the middleware every route has: the
request metrics (`service.metrics`, labelled by the path) and the body
limit (`service.body_limit`). It checks the read token with the same
`authorize` as the routers' dependencies and renders errors with the same
handlers as the app, and `service.openapi` documents it from `ENDPOINTS`.
No request to these paths reaches the router.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from fastapi import HTTPException
from pydantic import BaseModel
from starlette.datastructures import Headers
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Receive, Scope, Send

from service import problems
from service.openapi import ref, request_body
from service.queries import answer_mask, answer_masks
from service.routes.common import (
    BODY_ERRORS,
    MASK_ERRORS,
    bad_input_response,
    require_json,
    running,
    vouching,
)
from service.schemas import MaskResult, MasksResult
from service.security import Access, authorize
from service.state import Service
from service.validation import BadInput

_HEADERS = [(b"content-type", b"application/json")]


@dataclass(frozen=True)
class Endpoint:
    """One mask route: what answers it and what its OpenAPI entry says."""

    path: str
    """The route's path; also the `route` label of its request metrics."""
    answer: Callable[[Service, bytes], Awaitable[tuple[bytes, int, int]]]
    query: str
    """Name of the request schema (`service.openapi.REQUEST_SCHEMAS`)."""
    result: type[BaseModel]
    name: str
    description: str
    access: Access = "read"
    """The token it needs (`service.security.authorize`): a mask query reads."""

    def openapi(self) -> dict[str, Any]:
        """The path item of this route; `service.openapi` makes it say, as for every route,
        whether it needs a token (and so a 401) and that errors are problem+json."""
        def content(model: type[BaseModel]) -> dict[str, Any]:
            return {"application/json": {"schema": ref(model.__name__)}}

        return {"post": {
            "tags": ["mask"], "summary": self.name.capitalize(), "description": self.description,
            "operationId": f"{self.name}_v1_{self.name}_post",
            **request_body(self.query),
            "responses": {"200": {"description": "Successful Response",
                                  "content": content(self.result)},
                          **{str(status): {"description": doc["description"],
                                           "content": content(doc["model"])}
                             for status, doc in sorted({**MASK_ERRORS, **BODY_ERRORS}.items())}},
        }}


ENDPOINTS: dict[str, Endpoint] = {e.path: e for e in (
    Endpoint("/v1/mask", answer_mask, "MaskQuery", MaskResult, "mask",
             "Mask, safety values, fallback and state value for one (state, location)."),
    Endpoint("/v1/masks", answer_masks, "MasksQuery", MasksResult, "masks",
             "The same for up to `max_batch` states (setting SAFETY_ESTIMATOR_MAX_BATCH).\n\n"
             "The answer is column-wise: `mask[i]`, `safety[i]`, ... belong to `states[i]`."),
)}


class MaskRoutes:
    """ASGI middleware that answers the `ENDPOINTS` paths and hands everything else on."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        endpoint = ENDPOINTS.get(scope["path"]) if scope["type"] == "http" else None
        if endpoint is None:
            await self.app(scope, receive, send)
            return
        scope["route"] = endpoint  # what the request metrics label by
        try:
            content = await _answer(endpoint, scope, receive)
        except ClientDisconnect:
            return  # nobody to answer
        except BadInput as e:
            await bad_input_response(e)(scope, receive, send)
            return
        except HTTPException as e:  # 401, 405, 408, 413 (a streamed body), 415, 503
            await problems.http_problem(scope, e)(scope, receive, send)
            return
        await send({"type": "http.response.start", "status": 200,
                    "headers": [*_HEADERS, (b"content-length", str(len(content)).encode())]})
        await send({"type": "http.response.body", "body": content})


async def _answer(endpoint: Endpoint, scope: Scope, receive: Receive) -> bytes:
    if scope["method"] != "POST":
        raise HTTPException(405)
    state = scope["app"].state
    svc = running(state)
    headers = Headers(scope=scope)
    authorize(state.auth, endpoint.access, headers)
    require_json(headers)
    body = await _body(receive)
    vouching(svc)  # after the body, which may take long to arrive: as of the answer
    content, states, outside = await endpoint.answer(svc, body)
    state.metrics.answered(states, outside)
    return content


async def _body(receive: Receive) -> bytes:
    chunks: list[bytes] = []
    while True:
        message = await receive()
        if message["type"] != "http.request":
            raise ClientDisconnect()
        if not message.get("more_body", False):
            if not chunks:
                return message.get("body", b"")
            chunks.append(message.get("body", b""))
            return b"".join(chunks)
        chunks.append(message.get("body", b""))

