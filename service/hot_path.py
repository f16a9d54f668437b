"""The two mask routes answered ahead of the framework's stack, with the stack as fallback.

`POST /v1/mask` and `POST /v1/masks` are what a control loop calls at every
step. Below this middleware, Starlette's and FastAPI's layers (exception
middleware, exit stacks, the router's nested matching, Request and Response
objects, our metrics and body-limit wrappers around `send`) cost about 70 us
per request in the app, measured in-process: several times the batch-1
forward pass. So this outermost middleware answers a mask query itself when
the request is plain: the service is up, reads are open or the read token is
right, the body has a declared length under the limit, and the input
validates. It calls the same functions as the routes (`service.queries`), so
the answer is byte for byte the route's answer, and records the same
metrics (route template, method, status, latency; states answered).

Anything else goes down the ordinary stack untouched, with the body already
read handed back through `receive`: a missing token, a bad body, a body over
the limit, a service still starting. Every error therefore comes from the
one place that produces it for all routes. Setting `MASK_FAST_PATH=false`
turns this layer off (tests compare both ways).
"""

from __future__ import annotations

import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.queries import ANSWERS
from service.validation import BadInput

_HEADERS = [(b"content-type", b"application/json")]


class HotPathMiddleware:
    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        answer = ANSWERS.get(scope["path"]) if scope["type"] == "http" else None
        if answer is None or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        state = scope["app"].state
        svc = state.svc
        headers = dict(scope["headers"])  # the last value of a repeated header wins
        declared = headers.get(b"content-length")
        if (svc is None or declared is None or not declared.isdigit()
                or int(declared) > self.max_bytes):
            await self.app(scope, receive, send)  # 503 / chunked / 413: the stack decides
            return
        if not state.auth.reads_open:
            authorization = headers.get(b"authorization")
            if state.auth.problem_read(authorization.decode("latin-1") if authorization
                                       else None) is not None:
                await self.app(scope, receive, send)  # 401 with its header, from the stack
                return
        body, complete = await _read(receive, self.max_bytes)
        if complete:
            try:
                content, states = answer(svc, body)
            except BadInput:
                content = None  # the stack validates again and names the field
            if content is not None:
                await send({"type": "http.response.start", "status": 200,
                            "headers": [*_HEADERS,
                                        (b"content-length", str(len(content)).encode())]})
                await send({"type": "http.response.body", "body": content})
                state.metrics.mask_states.inc(states)
                state.metrics.observe_request(scope["path"], "POST", 200,
                                              time.perf_counter() - start)
                return
        await self.app(scope, _replay(body, complete, receive), send)


async def _read(receive: Receive, limit: int) -> tuple[bytes, bool]:
    """The body, and whether it is all there (False: over `limit`, or the client left)."""
    chunks: list[bytes] = []
    size = 0
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return b"".join(chunks), False
        chunk = message.get("body", b"")
        chunks.append(chunk)
        size += len(chunk)
        if size > limit:
            return b"".join(chunks), False
        if not message.get("more_body", False):
            return b"".join(chunks), True


def _replay(body: bytes, complete: bool, receive: Receive) -> Receive:
    """A `receive` that first gives back what was read, then reads on."""
    given = False

    async def replay() -> Message:
        nonlocal given
        if not given:
            given = True
            return {"type": "http.request", "body": body, "more_body": not complete}
        return await receive()

    return replay
