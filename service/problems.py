"""The one error shape of every route: RFC 9457 `application/problem+json`.

    {"type": "about:blank", "title": "Unprocessable Content", "status": 422,
     "detail": "body.state: expected 2 values (theta, omega), got 3",
     "errors": [{"loc": ["body", "state"], "msg": "...", "type": "value_error"}]}

`detail` is always a string (a client generated from the OpenAPI can rely on
it); a 422 adds `errors`, FastAPI's list with the field path in `loc`. The
WebSocket's error replies carry the same members (`status`, `title`,
`detail`, `errors`) beside `type: "error"` and the message id.
"""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

import orjson
from starlette.responses import Response

MEDIA_TYPE = "application/problem+json"
CLIENT_CLOSED = 499
"""Status recorded (never sent: nobody listens) for a request whose client hung up."""


def title(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Client Closed Request" if status == CLIENT_CLOSED else "Error"


def summary(errors: list[dict[str, Any]]) -> str:
    """One line naming each field: the `detail` of a 422."""
    return "; ".join(f"{'.'.join(map(str, e.get('loc', ())))}: {e.get('msg', '')}"
                     for e in errors[:5]) + ("; ..." if len(errors) > 5 else "")


def document(status: int, detail: Any, errors: list[dict[str, Any]] | None = None
             ) -> dict[str, Any]:
    """The problem members for a status; `detail` that is a list becomes `errors`."""
    if isinstance(detail, list):
        errors, detail = detail, summary(detail)
    if status == 422 and errors is None:  # a 422 always names its field: the body at least
        errors = [{"loc": ["body"], "msg": str(detail), "type": "value_error"}]
    doc: dict[str, Any] = {"type": "about:blank", "title": title(status), "status": status,
                           "detail": str(detail) if detail is not None else title(status)}
    if errors is not None:
        doc["errors"] = errors
    return doc


def response(status: int, detail: Any, errors: list[dict[str, Any]] | None = None,
             headers: dict[str, str] | None = None) -> Response:
    return Response(orjson.dumps(document(status, detail, errors)), status_code=status,
                    media_type=MEDIA_TYPE, headers=headers)


def raw_start(status: int, detail: Any, extra: list[tuple[bytes, bytes]] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The two ASGI messages of a problem response, for pure ASGI middleware."""
    body = orjson.dumps(document(status, detail))
    return ({"type": "http.response.start", "status": status,
             "headers": [(b"content-type", MEDIA_TYPE.encode()),
                         (b"content-length", str(len(body)).encode()), *(extra or [])]},
            {"type": "http.response.body", "body": body})
