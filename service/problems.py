"""The one error shape of every route: RFC 9457 `application/problem+json`.

    {"type": "about:blank", "title": "Unprocessable Content", "status": 422,
     "detail": "body.state: expected 2 values (theta, omega), got 3",
     "errors": [{"loc": ["body", "state"], "msg": "...", "type": "value_error"}]}

`detail` is always a string (a client generated from the OpenAPI can rely on
it); a 422 adds `errors`, FastAPI's list with the field path in `loc` (at most
20), and a batch's 422 for some of its rows `refused_rows`, every one of them. The
WebSocket's error replies carry the same members (`status`, `title`,
`detail`, `errors`, `refused_rows`, `bearer_error`) beside `type: "error"` and the message
id. An auth refusal's `bearer_error` is its RFC 6750 error code (`service.security.Refused`),
also in its `WWW-Authenticate` header: a stream message's reply has no header to carry it.
"""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

import orjson
from starlette.exceptions import HTTPException
from starlette.responses import Response

from service.allow import allow_header

MEDIA_TYPE = "application/problem+json"
INTERNAL_ERROR = "internal error; the service log has the details"
"""The detail of every 500: what failed stays in the log, never in an answer."""
CLIENT_CLOSED = 499
"""Status recorded (never sent: nobody listens) for a request whose client hung up."""


def quoted(value: object, limit: int = 40) -> str:
    """A client's value as an error quotes it: its repr, cut to `limit` characters, so that
    an answer does not grow with what was sent."""
    if isinstance(value, str) and len(value) > limit:  # cut before its repr is built
        return f"{value[:limit]!r}... ({len(value)} characters)"
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}..."


def title(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Client Closed Request" if status == CLIENT_CLOSED else "Error"


def summary(errors: list[dict[str, Any]]) -> str:
    """One line naming each field: the `detail` of a 422."""
    return "; ".join(f"{'.'.join(map(str, e.get('loc', ())))}: {e.get('msg', '')}"
                     for e in errors[:5]) + ("; ..." if len(errors) > 5 else "")


def document(status: int, detail: Any, errors: list[dict[str, Any]] | None = None,
             refused_rows: list[int] | None = None, bearer_error: str | None = None
             ) -> dict[str, Any]:
    """The problem members for a status; `detail` that is a list becomes `errors`.

    `refused_rows`, an extension member (RFC 9457 3.2: a reader that does not know it
    ignores it): of a transition batch refused for what some of its rows hold, every
    such row by its place in `loc` (`service.validation.BadInput`), where `errors` names
    at most 20, so that a client leaves them all out at once."""
    if isinstance(detail, list):
        errors, detail = detail, summary(detail)
    if status == 422 and errors is None:  # a 422 always names its field: the body at least
        errors = [{"loc": ["body"], "msg": str(detail), "type": "value_error"}]
    doc: dict[str, Any] = {"type": "about:blank", "title": title(status), "status": status,
                           "detail": str(detail) if detail is not None else title(status)}
    if errors is not None:
        doc["errors"] = errors
    if refused_rows is not None:
        doc["refused_rows"] = refused_rows
    if bearer_error is not None:
        doc["bearer_error"] = bearer_error
    return doc


def bearer_error(exc: Exception) -> str | None:
    """The RFC 6750 error code of an auth refusal (`service.security.Refused`), else None."""
    code = getattr(exc, "bearer_error", None)
    return code if isinstance(code, str) else None


def body(status: int, detail: Any, errors: list[dict[str, Any]] | None = None,
         refused_rows: list[int] | None = None, bearer_error: str | None = None) -> bytes:
    """The problem document as the bytes every problem answer sends (`response`, and the
    answers written below the app: `service.main`'s parser and handshake refusals)."""
    return orjson.dumps(document(status, detail, errors, refused_rows, bearer_error))


def response(status: int, detail: Any, errors: list[dict[str, Any]] | None = None,
             headers: dict[str, str] | None = None, refused_rows: list[int] | None = None,
             bearer_error: str | None = None) -> Response:
    return Response(body(status, detail, errors, refused_rows, bearer_error),
                    status_code=status, media_type=MEDIA_TYPE, headers=headers)


def http_problem(scope: Any, exc: HTTPException) -> Response:
    """An HTTPException (the routes', the mask app's, FastAPI's, Starlette's 404/405) as
    problem+json, with the exception's headers (a 405 gets the path's Allow)."""
    headers, detail = dict(exc.headers or {}), exc.detail
    generic = detail == title(exc.status_code)  # Starlette's own: say what was asked
    path = quoted(scope.get("path", ""), 200)
    if exc.status_code == 405:
        headers["Allow"] = allow_header(scope)
        if generic:
            detail = (f"{str(scope.get('method'))[:20]} is not a method of {path}; it takes "
                      f"{headers['Allow']}")
    elif exc.status_code == 404 and generic:
        # A path some route takes and Starlette still answers 404: the WebSocket's, asked
        # without the upgrade (`allowed_methods` finds it); "no route" would be false there.
        takes = allow_header(scope)
        detail = (f"{path} is a WebSocket (it takes {takes}): open it with a GET that asks "
                  "Upgrade: websocket" if takes else
                  f"no route {path} (GET /openapi.json lists the routes)")
        bare = str(scope.get("path", "")).rstrip("/")
        if not takes and bare and allow_header({**scope, "path": bare}):
            detail += f": {quoted(bare, 200)} is one, without the trailing slash"
    return response(exc.status_code, detail, headers=headers or None,
                    bearer_error=bearer_error(exc))
