"""`OPTIONS` and 405 name every method of a path, not only the first route's.

Starlette answers a method mismatch from the first route whose path matches,
so `GET /v1/learner` and `POST /v1/learner` (two routes) gave an Allow of
`GET` alone. This collects the methods of every route of the path (and of
the mask app, which is no route of the router).
"""

from __future__ import annotations

from typing import Any

from starlette.routing import Match
from starlette.types import ASGIApp, Receive, Scope, Send

PROBED = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def allowed_methods(scope: Scope) -> list[str]:
    """Every method some route answers at scope's path (OPTIONS included), sorted."""
    from service.routes.mask import ENDPOINTS

    path = scope["path"]
    methods: set[str] = set()
    if path in ENDPOINTS:
        methods.add("POST")
    app: Any = scope.get("app")
    routes = getattr(getattr(app, "router", None), "routes", ())
    for method in PROBED:
        probe = {**scope, "type": "http", "method": method}
        if any(route.matches(probe)[0] == Match.FULL for route in routes):
            methods.add(method)
    probe = {**scope, "type": "websocket"}
    if any(route.matches(probe)[0] == Match.FULL for route in routes):
        methods.add("GET")  # the WebSocket handshake
    if methods:
        methods.add("OPTIONS")
    return sorted(methods)


def allow_header(scope: Scope) -> str:
    return ", ".join(allowed_methods(scope))


class AllowMiddleware:
    """Answers `OPTIONS <path>` with 204 and the path's Allow header (404 for no route)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "OPTIONS":
            await self.app(scope, receive, send)
            return
        methods = allowed_methods(scope)
        if not methods:
            await self.app(scope, receive, send)  # the router's 404
            return
        await send({"type": "http.response.start", "status": 204,
                    "headers": [(b"allow", ", ".join(methods).encode())]})
        await send({"type": "http.response.body", "body": b""})
