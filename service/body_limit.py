"""Refuse request bodies over the limit before they are read whole (pure ASGI middleware).

The one body-limit policy of the service: it wraps every HTTP route, the
mask app included (the WebSocket has its own message limit of the same size).

A declared `Content-Length` over the limit is answered with 413 without
keeping a byte of the body: up to `DRAIN_FACTOR` times the limit it is read and
dropped first (within the body's time limit), so that a client that reads its
answer only once its body is sent (httpx, most HTTP libraries) gets the 413
instead of a connection reset; a longer declaration, and a request that asked
to be told first (`Expect: 100-continue`), are answered at once. A
body without a length (chunked transfer, a streamed NDJSON upload) is counted
as it is received, and the
first chunk that crosses the limit raises `BodyTooLarge`, an HTTPException,
so that FastAPI answers 413 from wherever the body was being read. The
message names the limit and the setting.

A body must also arrive whole within BODY_TIMEOUT_S of the request's start,
or the request is answered 408 and its connection closed (uvicorn itself
waits for a body for ever, so a client that stops mid-body would hold its
connection and the route's task).
"""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import problems
from service.settings import ENV_PREFIX


def limit_message(limit: int, what: str = "request body") -> str:
    return (f"{what} exceeds the limit of {limit} bytes "
            f"(setting {ENV_PREFIX}MAX_BODY_BYTES)")


DRAIN_FACTOR = 4
"""A body declared over the limit but within this many times it is read and dropped before
its 413 (nginx's lingering close does the same): the bandwidth of a few limits, no memory."""

CLOSE = {"Connection": "close"}
"""On a 408 and a 413: the rest of the body is unread, so the connection cannot carry
another request (FastAPI's handler and the mask app send the exception's headers)."""


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(413, limit_message(limit), headers=dict(CLOSE))


def declared_length(scope: Scope) -> int | None:
    """The body length the request declares: its first Content-Length, if plain digits.

    Anything else (no header, a sign, spaces) is no declaration: the body is
    then counted as it arrives, so an odd header cannot get past the limit.
    """
    for key, value in scope["headers"]:
        if key == b"content-length":
            return int(value) if value.isdigit() else None
    return None


def _expects_continue(scope: Scope) -> bool:
    return any(key == b"expect" and value.strip().lower() == b"100-continue"
               for key, value in scope["headers"])


class BodyTimeout(HTTPException):
    def __init__(self, seconds: float) -> None:
        super().__init__(408, f"the request body did not arrive within {seconds:g} s "
                              f"(setting {ENV_PREFIX}BODY_TIMEOUT_S)", headers=dict(CLOSE))


class BodyLimitMiddleware:
    """The size limit and the time limit of every request body."""

    def __init__(self, app: ASGIApp, max_bytes: int, timeout_s: float = 60.0) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s

    async def _drain(self, receive: Receive) -> None:
        """Read a refused body to its end and drop it, within the body's time limit (a
        client that stops sending is answered then, and its connection closed)."""
        try:
            async with asyncio.timeout(self.timeout_s):
                while True:
                    message = await receive()
                    if message["type"] != "http.request" or not message.get("more_body"):
                        return
        except TimeoutError:
            return

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_bytes
        length = declared_length(scope)
        if length is not None and length > limit:
            # A client that asked to be told first (`Expect: 100-continue`) sends nothing
            # until told: reading would invite the body. It gets the 413 at once.
            if length <= DRAIN_FACTOR * limit and not _expects_continue(scope):
                await self._drain(receive)
            await problems.http_problem(scope, BodyTooLarge(limit))(scope, receive, send)
            return
        received = 0
        started = False
        complete = False
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        # One timer per request, armed by the first receive (a route that never reads the
        # body pays nothing): when it fires, every task awaiting a receive is cancelled
        # and the cancellation is turned into BodyTimeout there. This is asyncio.timeout's
        # rule without its context object and timer per receive, which every request
        # paid (docs/DESIGN_NOTES.md).
        timer: asyncio.TimerHandle | None = None
        waiting: dict[asyncio.Task[Any], int] = {}  # reader -> its cancel requests before
        late = False

        def expire() -> None:
            nonlocal late
            late = True
            for task in waiting:
                task.cancel()

        async def limited_receive() -> Message:
            nonlocal received, complete, timer
            if complete:  # after the body only a disconnect can come: no deadline for it
                return await receive()
            if late:  # past the deadline: only what has already arrived is taken
                try:
                    async with asyncio.timeout_at(deadline):
                        message = await receive()
                except TimeoutError:
                    raise BodyTimeout(self.timeout_s) from None
            else:
                if timer is None:
                    timer = loop.call_at(deadline, expire)
                task = asyncio.current_task()
                assert task is not None
                waiting[task] = task.cancelling()
                try:
                    message = await receive()
                except asyncio.CancelledError:
                    # Ours only if no one else asked too (then their cancellation goes on).
                    if late and task.uncancel() <= waiting[task]:
                        raise BodyTimeout(self.timeout_s) from None
                    raise
                else:
                    if late:  # receive() kept its message through our cancel: undo the cancel
                        task.uncancel()
                finally:
                    del waiting[task]
            complete = message["type"] != "http.request" or not message.get("more_body", False)
            if complete and timer is not None:
                timer.cancel()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except (BodyTooLarge, BodyTimeout) as e:  # raised where no handler answered it
            if started:
                raise
            await problems.http_problem(scope, e)(scope, receive, send)
        finally:
            if timer is not None:
                timer.cancel()
