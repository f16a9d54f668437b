"""Helpers shared by the routes: the service object, errors and their docs, the learner."""

from __future__ import annotations

import asyncio
import concurrent.futures
from collections.abc import Callable
from email.message import Message
from typing import Any, Literal, TypeVar, overload

from fastapi import HTTPException, Request
from pydantic import BaseModel, ValidationError
from starlette.datastructures import Headers, State
from starlette.responses import Response

from service import problems
from service.headers import single_header
from service.schemas import ErrorBody, ValidationErrorBody
from service.state import Service
from service.validation import (
    BadInput,
    bad,
    from_pydantic,
    loads_any,
    parsed_strings,
    refuse_repeated_keys,
)

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)

LEARNER_TIMEOUT_S = 60.0

BODY_ERRORS: dict[int | str, dict[str, Any]] = {
    408: {"model": ErrorBody, "description": "the body did not arrive within the time limit"},
    413: {"model": ErrorBody, "description": "the body is over the size limit"},
    400: {"model": ErrorBody, "description": "the Authorization or the Content-Type header "
                                             "came twice"},
    415: {"model": ErrorBody, "description": "the body is not application/json, or its "
                                             "charset is not UTF-8"},
    422: {"model": ValidationErrorBody, "description": "bad input; `errors[].loc` names the "
                                                       "field"},
}
READ_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "the Authorization header came twice"},
    401: {"model": ErrorBody, "description": "a read token is set and none was sent, or one "
                                             "that is no token of the service "
                                             "(`invalid_token`; only when reads need a "
                                             "token)"},
    503: {"model": ErrorBody, "description": "the service is starting or stopping"},
}
MASK_ERRORS: dict[int | str, dict[str, Any]] = {
    **READ_ERRORS,
    503: {"model": ErrorBody, "description": "the service is starting or stopping, or cannot "
                                             "vouch for an answer now (the transition log "
                                             "takes no writes, or the learner failed: the "
                                             "detail says which); no mask is given"},
}
WRITE_ERRORS: dict[int | str, dict[str, Any]] = {
    **READ_ERRORS,
    401: {"model": ErrorBody, "description": "no bearer token, or one that is no token of "
                                             "the service (`invalid_token`)"},
    403: {"model": ErrorBody, "description": "the read token, which may not write "
                                             "(`insufficient_scope`), or no write token is "
                                             "configured: writes are off"},
}


def running(state: State) -> Service:
    """The app's service, or 503 while it starts or stops."""
    svc: Service | None = state.svc
    if svc is None:
        raise HTTPException(503, "the service is starting or stopping")
    return svc


def vouching(svc: Service) -> Service:
    """`svc`, or 503 with the reason where it cannot vouch for an answer now
    (`Service.cannot_vouch`): what the mask queries of every route go through."""
    why = svc.cannot_vouch()
    if why is not None:
        raise HTTPException(503, f"mask queries are refused while the service cannot vouch "
                                 f"for an answer: {why}")
    return svc


def service(request: Request) -> Service:
    return running(request.app.state)


def bad_input_response(exc: BadInput) -> Response:
    """The answer to input that fails validation, for every route (the app's handler)."""
    return problems.response(exc.status_code, exc.errors, refused_rows=exc.refused_rows)


UTF8 = frozenset({"utf-8", "utf8"})


def media_type(headers: Headers, accepts: Callable[[str], bool], accepted: str) -> str:
    """The request body's media type, lower case and without parameters, if `accepts` it;
    a request without a Content-Type is read as JSON.

    Another type is 415, naming it and `accepted`. Every body the service reads is JSON
    or JSON lines, which are UTF-8 (RFC 8259): a `charset` other than UTF-8 is 415 too,
    since decoding such a body as UTF-8 would read other characters than were sent. A
    second Content-Type is 400 (`single_header`). So is a body sent with a content coding
    (gzip, ...; RFC 9110 15.5.16), which is read as it is by no route: taken as JSON, its
    bytes would be another body than a proxy that decodes it reads.
    """
    coding = single_header(headers, "content-encoding")
    if coding is not None and coding.strip().lower() not in ("", "identity"):
        raise HTTPException(415, f"Content-Encoding {coding.strip()!r}: the body must be "
                                 "sent without a content coding (identity)",
                            headers={"Accept-Encoding": "identity"})
    value = single_header(headers, "content-type")
    if value is None:
        return "application/json"
    kind, has_params, _ = value.partition(";")
    kind = kind.strip().lower()
    if not accepts(kind):
        raise unsupported_media(kind, accepted)
    if has_params:  # the parameters as RFC 9110 quotes them (a quoted ";" is no separator)
        parsed = Message()
        parsed["content-type"] = value
        for key, charset in parsed.get_params()[1:]:
            if key.lower() == "charset" and charset.lower() not in UTF8:
                raise HTTPException(415, f"Content-Type {value.strip()!r}: the body must be "
                                         f"UTF-8 (charset {charset!r} is not accepted)")
    return kind


def is_json(kind: str) -> bool:
    """application/json or a +json type (`kind` as `media_type` gives it)."""
    return kind == "application/json" or (kind.startswith("application/")
                                          and kind.endswith("+json"))


def unsupported_media(kind: str, accepted: str) -> HTTPException:
    """The 415 for a body of another type: it names the type sent and those accepted."""
    return HTTPException(415, f"Content-Type {kind!r} is not accepted: send {accepted}")


def require_json(headers: Headers) -> None:
    """415 for a body that says it is something else (text/plain, a form): never guess."""
    media_type(headers, is_json, "application/json")


@overload
async def json_body(request: Request, model: type[M], required: Literal[True] = True) -> M: ...
@overload
async def json_body(request: Request, model: type[M], required: Literal[False]) -> M | None: ...


async def json_body(request: Request, model: type[M], required: bool = True) -> M | None:
    """The request's JSON body as `model`, read by the route itself, so after its
    dependencies: a write without the token is a 401 whatever its body, never a 422 or a
    408 about a body it had no right to send (FastAPI reads a declared body parameter
    before the dependencies run; every route with a JSON document body reads it here).
    Where the body is optional, none (empty, blank or `null`) is None."""
    raw = await request.body()
    if not raw.strip():
        if required:
            raise bad(("body",), "a JSON body is required", "missing")
        return None
    require_json(request.headers)
    parsed = loads_any(raw)
    if parsed is None and not required:
        return None
    refuse_repeated_keys(raw, parsed_strings(parsed))
    try:  # the text, not `parsed`: JSON mode is the schema /docs shows (strict fields differ)
        return model.model_validate_json(raw)
    except ValidationError as e:
        raise from_pydantic(e) from None


async def wait_for(fut: concurrent.futures.Future[T], what: str,
                   withdrawn: Callable[[], str], going_on: str) -> T:
    """Await a learner command without blocking the loop; 503 if it does not answer in
    `LEARNER_TIMEOUT_S`, saying what became of it.

    A command the learner has not taken yet is withdrawn (it never runs: `withdrawn()`,
    asked then, says what the client keeps); one it is carrying out cannot be, and its
    effect comes when it is done (`going_on` says what that is).
    """
    # asyncio.wait, not wait_for: a command that itself failed with a TimeoutError must
    # not read as this wait's; and it cancels nothing when it times out (whether the
    # command can still be withdrawn is decided below, once).
    answer = asyncio.wrap_future(fut)
    done, _ = await asyncio.wait({answer}, timeout=LEARNER_TIMEOUT_S)
    if done:
        return answer.result()
    if fut.cancel():
        raise HTTPException(503, f"{withdrawn()}: the learner did not take the {what} "
                                 f"within {LEARNER_TIMEOUT_S:g} s")
    if fut.done():  # finished as the wait ran out
        return fut.result()
    raise HTTPException(503, f"the learner did not finish the {what} within "
                             f"{LEARNER_TIMEOUT_S:g} s; it goes on: {going_on}")
