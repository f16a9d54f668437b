"""Query parameters a POST route does not take are refused (422 naming each), as unknown
fields of its JSON body are.

Ignored, a parameter that looks meant changes what is done without a word: a batch id
misspelt in the query (`?BATCH_ID=`, `?batchId=`) stored the batch without one, so the
client's retry stored it twice, and `POST /v1/mask?threshold=0.99` answered at the
served threshold, which may block less than the client asked for. GET routes are left
alone: a probe's or a scraper's parameters (Prometheus' `params`) change nothing.
"""

from __future__ import annotations

from typing import Any
from urllib.parse import parse_qsl

from starlette.types import ASGIApp, Receive, Scope, Send

from service.problems import quoted
from service.routes.common import bad_input_response
from service.validation import BadInput, errors_from


def taken_parameters(app: Any) -> dict[str, frozenset[str]]:
    """Each POST path's query parameters by name, as the app's OpenAPI document lists them
    (the document is what a client is told it may send; the mask routes' entries are in
    it too)."""
    paths = app.openapi().get("paths", {})
    return {path: frozenset(p["name"] for p in ops["post"].get("parameters", ())
                            if p.get("in") == "query")
            for path, ops in paths.items() if "post" in ops}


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
    """Answers a POST whose query names a parameter its route does not take with 422."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.taken: dict[str, frozenset[str]] | None = None  # the routes, once all are in

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST" and scope["query_string"]:
            if self.taken is None:
                self.taken = taken_parameters(scope.get("app"))
            taken = self.taken.get(scope["path"])
            refused = None if taken is None else unknown_parameters(scope["query_string"],
                                                                    taken)
            if refused is not None:
                await bad_input_response(refused)(scope, receive, send)
                return
        await self.app(scope, receive, send)
