"""Helpers shared by the routers: the service object, error docs, waiting on the learner."""

from __future__ import annotations

import asyncio
import concurrent.futures
import inspect
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from fastapi import HTTPException, Request, Response
from fastapi.routing import APIRoute

from service.schemas import ErrorBody, ValidationErrorBody
from service.state import Service

T = TypeVar("T")

LEARNER_TIMEOUT_S = 60.0

READ_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "a read token is set and was not sent"},
    413: {"model": ErrorBody, "description": "the body is over the size limit"},
    422: {"model": ValidationErrorBody, "description": "bad input; `loc` names the field"},
}
WRITE_ERRORS: dict[int | str, dict[str, Any]] = {
    **READ_ERRORS,
    401: {"model": ErrorBody, "description": "missing or wrong bearer token"},
    403: {"model": ErrorBody, "description": "no write token is configured: writes are off"},
}


def service(request: Request) -> Service:
    svc: Service | None = request.app.state.svc
    if svc is None:
        raise HTTPException(503, "the service is starting or stopping")
    return svc


async def wait_for(fut: concurrent.futures.Future[T], what: str) -> T:
    """Await a learner command without blocking the loop; 503 if it does not answer."""
    try:
        return await asyncio.wait_for(asyncio.wrap_future(fut), LEARNER_TIMEOUT_S)
    except TimeoutError:
        raise HTTPException(
            503, f"the learner did not answer within {LEARNER_TIMEOUT_S:.0f} s ({what})"
        ) from None


class DirectRoute(APIRoute):
    """An APIRoute whose endpoint takes the Request and returns a Response itself.

    FastAPI's request handler (dependency solving, body parsing, response
    model validation) costs more per call than a batch-1 forward pass of the
    model; measured in-process, it is most of a mask query. Routes of this
    class skip it and keep everything else: routing, exception handlers,
    middleware, and their OpenAPI entry (response_model, openapi_extra).
    Dependencies or parameters other than `request` would be silently
    ignored, so the constructor refuses them.
    """

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        super().__init__(path, endpoint, **kwargs)
        if list(inspect.signature(endpoint).parameters) != ["request"] or self.dependencies:
            raise TypeError(f"DirectRoute {path}: the endpoint must take only `request` and "
                            "the route must have no dependencies (they would not run)")

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        endpoint = self.endpoint

        async def handler(request: Request) -> Response:
            return await endpoint(request)

        return handler
