"""Query parameters a POST route does not take are refused (422 naming each), as unknown
fields of its JSON body are.

Ignored, a parameter that looks meant changes what is done without a word: a batch id
misspelt in the query (`?BATCH_ID=`, `?batchId=`) stored the batch without one, so the
client's retry stored it twice, and `POST /v1/mask?threshold=0.99` answered at the
served threshold, which may block less than the client asked for. GET routes are left
alone: a probe's or a scraper's parameters (Prometheus' `params`) change nothing.

The route's token is judged first, as the route itself would judge it (`authorize`, with
the access the route requires): a caller the route would refuse gets that 401 or 403, not
a 422 about a request it had no right to make (which told a caller without a token what
the route validates, and a controller "fix the request" where the fix was its token).
"""

from __future__ import annotations

from typing import Any
from urllib.parse import parse_qsl

from fastapi import HTTPException
from fastapi.routing import APIRoute
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

from service import problems
from service.problems import quoted
from service.routes import ROUTERS
from service.routes.common import bad_input_response
from service.routes.mask import ENDPOINTS
from service.security import Access, authorize, required_access
from service.validation import BadInput, errors_from


def taken_parameters(app: Any) -> dict[str, frozenset[str]]:
    """Each POST path's query parameters by name, as the app's OpenAPI document lists them
    (the document is what a client is told it may send; the mask routes' entries are in
    it too)."""
    paths = app.openapi().get("paths", {})
    return {path: frozenset(p["name"] for p in ops["post"].get("parameters", ())
                            if p.get("in") == "query")
            for path, ops in paths.items() if "post" in ops}


def post_access() -> dict[str, Access]:
    """Each POST path's access as its route requires it: the router's by their auth
    dependency (`required_access`), the mask routes' by their `Endpoint.access`. A POST
    route that names neither is judged as a write (`access_of`)."""
    access: dict[str, Access] = {path: e.access for path, e in ENDPOINTS.items()}
    for router in ROUTERS:
        for route in router.routes:
            if isinstance(route, APIRoute) and "POST" in route.methods:
                needed = required_access(route.dependencies)
                if needed is not None:
                    access[route.path] = needed
    return access


def access_of(access: dict[str, Access], path: str) -> Access:
    """The access a POST to `path` is judged by before its parameters: where its route's
    is not known (one that authorises in its own way), the strictest, so that no caller
    it might refuse learns about its parameters: fail closed."""
    return access.get(path, "write")


def unknown_parameters(query_string: bytes, taken: frozenset[str]) -> BadInput | None:
    """The refusal of the parameters not in `taken`, None where there is none."""
    names = dict.fromkeys(name for name, _ in parse_qsl(query_string.decode("latin-1"),
                                                         keep_blank_values=True))
    unknown = [name for name in names if name not in taken]
    if not unknown:
        return None
    takes = (f"it takes {', '.join(repr(n) for n in sorted(taken))}" if taken
             else "it takes none: send the fields in the JSON body")
    # As a body's unknown fields: at most MAX_ERRORS (`errors_from`), each name quoted cut
    # short in its message, so that the answer does not grow with the query line.
    return BadInput(errors_from(
        {"loc": ("query", name), "msg": f"unknown query parameter {quoted(name)}; {takes}",
         "type": "extra_forbidden"} for name in unknown))


class QueryParamsMiddleware:
    """Answers a POST whose query names a parameter its route does not take: the route's
    auth refusal where the token does not pass, else 422."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.taken: dict[str, frozenset[str]] | None = None  # the routes, once all are in
        self.access: dict[str, Access] | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST" and scope["query_string"]:
            if self.taken is None or self.access is None:
                self.taken, self.access = taken_parameters(scope.get("app")), post_access()
            taken = self.taken.get(scope["path"])
            refused = None if taken is None else unknown_parameters(scope["query_string"],
                                                                    taken)
            if refused is not None:
                try:  # the token first, as the route judges it: never a 422 before a 401
                    authorize(scope["app"].state.auth, access_of(self.access, scope["path"]),
                              Headers(scope=scope))
                except HTTPException as e:
                    await problems.http_problem(scope, e)(scope, receive, send)
                    return
                await bad_input_response(refused)(scope, receive, send)
                return
        await self.app(scope, receive, send)
