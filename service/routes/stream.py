"""WS /v1/stream: mask queries and transitions over one connection, for a control loop.

Client -> server, one JSON object per message, with an optional `id` that
the reply echoes (a string, a number within +-(2**53 - 1), or null):

    {"type": "mask", "id": 1, "state": [...], "location": "Upright"}
    {"type": "masks", "id": 2, "states": [[...], ...], "location": "Upright"}
    {"type": "transitions", "id": 3, "batch_id": "...", "transitions": [...]}

Server -> client: {"type": "mask" | "masks", "id", ...the HTTP fields},
{"type": "ack", "id", ...TransitionAck} once committed, or
{"type": "error", "id", "status": 4xx, "detail": ...}; an error never
closes the connection. Queries are answered in order at once; transition
batches are committed concurrently (up to MAX_INFLIGHT per connection), so
a query is not stuck behind an fsync, and acks may overtake each other. With
MAX_INFLIGHT batches waiting the connection reads nothing more until one is
committed (backpressure): later messages, queries too, wait.

Auth: the `Authorization: Bearer` header of the handshake. A read token,
if set, is needed to connect (a handshake refused as an HTTP route refuses: 401, 403, with
their `WWW-Authenticate`); transitions also need the write token, and a stream without it
gets the HTTP routes' refusal as each batch's error reply (403 `insufficient_scope` for the
read token), its RFC 6750 code in `bearer_error`, judged as soon as the message reads as
transitions: before its content (a key said twice, a bad field) is, as over HTTP.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from typing import Any

import orjson
from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect
from starlette.types import Receive, Scope, Send

from service import problems
from service.allow import allow_header
from service.body_limit import limit_message
from service.queries import dumps, mask_answer, masks_answer, out_of_domain_count
from service.routes.common import running, vouching
from service.routes.transitions import store_json
from service.schemas import EXACT_INTEGER, TransitionAck
from service.security import authorize
from service.validation import (
    TOO_DEEP,
    BadInput,
    invalid_json,
    loads_any,
    parsed_strings,
    refuse_repeated_keys,
    string_tokens,
    strings_reading,
)

router = APIRouter(tags=["stream"])
log = logging.getLogger(__name__)

MAX_INFLIGHT = 16
"""Transition batches of one connection waiting for their commit at once."""

KINDS = frozenset({"mask", "masks", "transitions"})

MAX_ID_NUMBER = EXACT_INTEGER
"""The largest magnitude of an id that is a number. Every integer up to it is exact in a
float64 (JavaScript's Number.MAX_SAFE_INTEGER), so every client reads back the id it sent;
beyond it two ids can come back equal (orjson reads an integer over 64 bits as a float:
2**64 and 2**64 + 1 would both be echoed as 1.8446744073709552e+19), and an integer over
64 bits cannot be written at all."""


def _parse(data: bytes) -> tuple[dict[str, Any], bool]:
    """The message as a dict, and whether it needed the lenient parser (NaN, Infinity)."""
    try:
        obj, lenient = orjson.loads(data), False
    except orjson.JSONDecodeError:  # NaN / Infinity: parse anyway so the validator names it
        obj, lenient = loads_any(data, ("message",)), True
    if not isinstance(obj, dict):
        raise BadInput([{"loc": ["message"], "msg": "a message must be a JSON object",
                         "type": "dict_type"}])
    return obj, lenient


def _message_id(obj: dict[str, Any]) -> Any:
    """The message's `id`, echoed by the reply: a string, a number of magnitude at most
    MAX_ID_NUMBER (2**53 - 1), or null.

    Anything else (an object, a list, a boolean, a larger number, which some client
    would read back as another id, a string with a lone surrogate, which no UTF-8 reply
    can carry) is refused with 422 and the reply's id is null.
    """
    mid = obj.pop("id", None)
    if mid is None:
        return mid
    if type(mid) is int or type(mid) is float:  # not bool, a subclass of int
        if abs(mid) <= MAX_ID_NUMBER:  # False for NaN and infinity too
            return mid
        raise BadInput([{"loc": ["message", "id"], "type": "value_error",
                         "msg": f"an id that is a number must lie within "
                                f"+-{MAX_ID_NUMBER} (2**53 - 1), so that every JSON client "
                                "reads it back exactly; send a larger id as a string"}])
    if type(mid) is str:
        try:
            mid.encode()
        except UnicodeEncodeError:
            raise BadInput([{"loc": ["message", "id"], "type": "string_unicode",
                             "msg": "id is not valid Unicode (a lone surrogate)"}]) from None
        return mid
    raise BadInput([{"loc": ["message", "id"], "type": "value_error",
                     "msg": f"id must be a string, a number within +-{MAX_ID_NUMBER} or null"}])


def _problem(status: int, detail: Any, refused_rows: list[int] | None = None,
             bearer_error: str | None = None) -> dict[str, Any]:
    # The problem members of the HTTP errors (status, title, detail, errors, refused_rows,
    # bearer_error) beside the message type; the problem's own `type` (about:blank) says
    # nothing here.
    doc = problems.document(status, detail, refused_rows=refused_rows,
                            bearer_error=bearer_error)
    del doc["type"]
    return doc


INTERNAL_REPLY = dumps({"type": "error", "id": None,
                        **_problem(500, problems.INTERNAL_ERROR)}).decode()
"""The reply to a message that failed for a bug, serialised once: it cannot fail."""


def _error_reply(mid: Any, status: int, detail: Any, refused_rows: list[int] | None = None,
                 bearer_error: str | None = None) -> str:
    """An error reply as text; INTERNAL_REPLY if this one cannot be written.

    An error reply is sent from the handler of the message's error: were it to raise, it
    would escape that handler and drop the session without a close frame.
    """
    try:
        return dumps({"type": "error", "id": mid,
                      **_problem(status, detail, refused_rows, bearer_error)}).decode()
    except Exception:  # a bug (something orjson cannot write): log it, answer the 500
        log.exception("stream error reply could not be serialised")
        return INTERNAL_REPLY


def _refusal_reply(mid: Any, e: HTTPException) -> str:
    """The error reply of a message an HTTP route would answer with `e` (an auth refusal's
    RFC 6750 code with it)."""
    return _error_reply(mid, e.status_code, e.detail, bearer_error=problems.bearer_error(e))


def _payload_bytes(obj: dict[str, Any], lenient: bool) -> bytes:
    """The message less type and id, as bytes for the validator (NaN kept if present)."""
    try:
        return json.dumps(obj, allow_nan=True).encode() if lenient else orjson.dumps(obj)
    except (orjson.JSONEncodeError, RecursionError):  # deeper than either writes
        raise invalid_json(TOO_DEEP, ("message",)) from None


def _outer_strings(obj: dict[str, Any]) -> int:
    """The strings of a message's `type` and `id` members: each key and the strings its
    value holds (a list or an object, which is refused by name, may hold some)."""
    return sum(1 + parsed_strings(obj[key]) for key in ("type", "id") if key in obj)


def _kind_open(data: bytes) -> bool:
    """Whether the message says its own `type` more than once, so that which kind it is is
    open (a reader may keep either: `{"type": "mask", "type": "transitions"}`). Such a
    message is no kind's: it is refused for its repeated key (422), as a request to no
    route is answered 404 before any token is asked for, not judged by one kind's token.
    Read again only where two strings of the text read "type" at all (rare)."""
    if strings_reading(data, "type") < 2:
        return False
    said: list[int] = []

    def pairs(items: list[tuple[str, Any]]) -> dict[str, Any]:
        said.append(sum(key == "type" for key, _ in items))  # the message's own: last
        return dict(items)

    try:
        json.loads(data, object_pairs_hook=pairs)
    except (ValueError, RecursionError):  # read by orjson, not by json: left to the checks
        return True
    return bool(said) and said[-1] > 1


async def refuse_handshake(ws: WebSocket, e: HTTPException) -> None:
    """Refuse the handshake with the answer an HTTP route gives for `e` (its status, its
    problem document, its headers: a 401's WWW-Authenticate), so that a client reads why
    and acts on the status (a 503 is "not now": a batch goes again under its id).

    A close before accept would reach the client as a bare HTTP 403, whatever the reason
    (a service stopping read as a token refused); that close, with the reason a client
    cannot see, is left only for a server without the denial-response extension (1013,
    "try again later", for a 503; 1008, policy, for the others)."""
    if "websocket.http.response" in ws.scope.get("extensions", {}):
        await ws.send_denial_response(problems.http_problem(ws.scope, e))
    else:
        await ws.close(code=1013 if e.status_code == 503 else 1008, reason=str(e.detail))


STREAM_PATH = "/v1/stream"


async def no_stream_here(scope: Scope, receive: Receive, send: Send) -> None:
    """The router's answer to a handshake at a path that has no WebSocket: a 404 naming the
    path and the stream's, as an HTTP route's 404 names the path.

    Starlette closes such a handshake before accepting it, which a client reads as a bare
    HTTP 403 with an empty body: a wrong URL (`/v1/stream/`, `/stream`, an HTTP route)
    taken for a token refused."""
    ws = WebSocket(scope, receive, send)
    path = problems.quoted(scope.get("path", ""), 200)
    takes = allow_header(scope)
    detail = (f"{path} is no WebSocket (it takes {takes})" if takes
              else f"no WebSocket at {path}") + f": the stream is WS {STREAM_PATH}"
    await refuse_handshake(ws, HTTPException(404, detail))


@router.websocket(STREAM_PATH)
async def stream(ws: WebSocket) -> None:
    auth = ws.app.state.auth
    metrics = ws.app.state.metrics
    try:  # the mask routes' checks, in their order: the same answers
        svc = running(ws.app.state)
        authorize(auth, "read", ws.headers)
    except HTTPException as e:
        await refuse_handshake(ws, e)
        return
    limit = svc.settings.max_body_bytes
    await ws.accept()
    send_lock = asyncio.Lock()
    slots = asyncio.Semaphore(MAX_INFLIGHT)
    tasks: set[asyncio.Task[None]] = set()
    storing: set[asyncio.Future[TransitionAck]] = set()

    def _settled(stored: asyncio.Future[TransitionAck]) -> None:
        storing.discard(stored)
        if not stored.cancelled():
            stored.exception()  # retrieved: one nobody awaits any more was answered or moot

    async def send_text(text: str) -> None:
        async with send_lock:
            await ws.send_text(text)

    async def send(doc: dict[str, Any]) -> None:
        await send_text(dumps(doc).decode())

    async def error(mid: Any, status: int, detail: Any,
                    refused_rows: list[int] | None = None) -> None:
        await send_text(_error_reply(mid, status, detail, refused_rows))

    async def ingest(mid: Any, stored: asyncio.Future[TransitionAck]) -> None:
        try:
            try:
                ack = await asyncio.shield(stored)
            except BadInput as e:
                reply = _error_reply(mid, e.status_code, e.errors, e.refused_rows)
            except HTTPException as e:
                reply = _refusal_reply(mid, e)
            except Exception as e:  # every batch is answered: a client waits for its id
                log.exception("a streamed batch failed")
                reply = _error_reply(mid, 503, f"the batch may not be stored ({type(e).__name__}"
                                               f": {e}): send it again under its batch_id, "
                                               f"which stores it once")
            else:
                reply = dumps({"type": "ack", "id": mid, **ack.model_dump()}).decode()
            # The client may have left before its answer: a committed batch stays committed.
            with contextlib.suppress(WebSocketDisconnect, RuntimeError):
                await send_text(reply)
        finally:
            slots.release()

    try:
        while True:
            # Other connections' turn: a message already received is handed over without
            # a pause, so a client that pipelines large `masks` queries would otherwise
            # keep the event loop to itself (docs/DESIGN_NOTES.md, "Fair turns").
            await asyncio.sleep(0)
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            data = message.get("bytes") or (message.get("text") or "").encode()
            mid: Any = None
            try:
                if len(data) > limit:
                    await error(None, 413, limit_message(limit, "message"))
                    continue
                obj, lenient = _parse(data)
                outer = _outer_strings(obj)
                mid = _message_id(obj)
                typed = "type" in obj
                kind = obj.pop("type", None)
                if type(kind) is not str:  # a list or an object is no kind (nor hashable)
                    kind = repr(kind)[:40]
                metrics.ws_messages.labels(kind if kind in KINDS else "other").inc()
                if kind == "transitions" and not _kind_open(data):
                    # The write token before anything of the content (its keys, its depth,
                    # its fields), as the HTTP route judges it: a caller who may not write
                    # learns nothing of what a batch is checked for. Judged afresh at each
                    # message: one refusal raised again keeps every earlier raise in its
                    # traceback, memory without bound on one connection.
                    authorize(auth, "write", ws.headers)
                payload_bytes = _payload_bytes(obj, lenient)  # no key twice: a dict's
                try:
                    refuse_repeated_keys(data, outer + string_tokens(payload_bytes),
                                         ("message",))
                except BadInput:
                    # Which id is meant is open where two strings read "id" (a value
                    # among them, perhaps: then none is echoed either).
                    if strings_reading(data, "id") > 1:
                        mid = None
                    raise
                if kind in ("mask", "masks"):
                    vouching(svc)
                if kind == "mask":
                    payload = await mask_answer(svc, payload_bytes)
                    await send({"type": "mask", "id": mid, **payload})
                    metrics.answered(1, out_of_domain_count(payload))
                elif kind == "masks":
                    payload = masks_answer(svc, payload_bytes)
                    await send({"type": "masks", "id": mid, **payload})
                    metrics.answered(payload["count"], out_of_domain_count(payload))
                elif kind == "transitions":  # its token judged above
                    await slots.acquire()
                    # Stored from here on even if the session ends first (the client
                    # hangs up): check and commit as if inline; only the reply is dropped.
                    # Held in `storing` until done (the loop keeps weak references).
                    stored = asyncio.ensure_future(store_json(svc, payload_bytes, None, metrics))
                    storing.add(stored)
                    stored.add_done_callback(_settled)
                    task = asyncio.create_task(ingest(mid, stored))
                    tasks.add(task)
                    task.add_done_callback(tasks.discard)
                else:
                    await error(mid, 422, [{"loc": ["message", "type"], "type": "value_error",
                                            "msg": "type must be 'mask', 'masks' or "
                                                   "'transitions', " + (
                                                       f"got {problems.quoted(kind)}" if typed
                                                       else "and the message has none")}])
            except BadInput as e:
                await error(mid, e.status_code, e.errors, e.refused_rows)
            except HTTPException as e:  # 503: stopping, or no answer it can vouch for; auth
                await send_text(_refusal_reply(mid, e))
            except (WebSocketDisconnect, asyncio.CancelledError):
                raise
            except Exception:  # a bug must not drop the session: answer, log, go on
                log.exception("stream message failed")
                await send_text(INTERNAL_REPLY)
    except WebSocketDisconnect:
        pass
    finally:
        # Batches received are still checked and committed (`store_json`, shielded); only
        # their replies are dropped.
        for task in tasks:
            task.cancel()
