"""serve(argv): run the service with uvicorn; `safety-estimator serve` delegates here.

Only --checkpoint, --host and --port are flags; every other setting comes
from the environment (SAFETY_ESTIMATOR_*), which is also where these three
come from when the flags are left out.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import logging
import os
import socket
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from service import DEFAULT_HOST, DEFAULT_PORT, WS_FRAME_FACTOR
from service.settings import ENV_PREFIX, Settings, repeated_variables, unknown_variables

log = logging.getLogger(__name__)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="safety-estimator serve",
        description="Serve action masks and learn online (settings: "
                    f"{ENV_PREFIX}* environment variables, see docs/SERVICE.md).",
    )
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="checkpoint to serve (default: the bundled default checkpoint)")
    parser.add_argument("--host", default=None, help=f"interface to bind (default {DEFAULT_HOST})")
    parser.add_argument("--port", type=int, default=None, help=f"TCP port (default {DEFAULT_PORT})")
    return parser.parse_args(argv)


def build_settings(argv: list[str] | None) -> Settings:
    args = parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    unknown = unknown_variables(os.environ)
    if unknown:
        raise SystemExit(f"safety-estimator serve: unknown settings: {', '.join(unknown)}; "
                         "every setting is listed in docs/SERVICE.md (unset these, or spell "
                         "them as a setting)")
    repeated = repeated_variables(os.environ)
    if repeated:
        raise SystemExit(f"safety-estimator serve: settings given twice: {'; '.join(repeated)} "
                         "(names are read in any case, and which one counts would depend on "
                         "the environment's order: unset all but one)")
    try:
        return Settings(**overrides)
    except ValidationError as e:
        def where(loc: tuple[int | str, ...]) -> str:
            # A value given as a flag is named by its flag, one from the environment by
            # its variable.
            name = ".".join(map(str, loc))
            return f"--{name}" if name in overrides else f"{ENV_PREFIX}{name.upper()}"

        problems = "; ".join(f"{where(err['loc'])}: {err['msg']}" for err in e.errors())
        raise SystemExit(f"safety-estimator serve: invalid settings: {problems}") from None


def bounded_head_protocol(seconds: float, max_bytes: int) -> type:
    """uvicorn's httptools protocol with a time limit and a size limit on receiving a
    request's head (its request line and headers).

    uvicorn has neither on this path: a connection that sends half a header (or
    nothing) is held open for ever, and a hundred of them hold a hundred sockets;
    one that sends a URL or headers without end grows the server's memory until the
    time limit. The timer runs from the connection's start, and again from the first
    byte of each later request on a kept-alive connection, until the headers are
    complete; then the connection is closed. A head past `max_bytes` is answered 431
    and the connection closed, as a parser's refusal is. (Idle keep-alive connections
    have uvicorn's own keep-alive timeout; bodies have BODY_TIMEOUT_S and the body
    limit.)
    """
    from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

    class BoundedHeadProtocol(HttpToolsProtocol):
        _header_timer: asyncio.TimerHandle | None = None
        _head_bytes = 0  # received of the head now arriving (while the timer is armed)
        _head_too_large = False
        _refused = False  # answered below the app: lingering until the peer's end
        _linger: asyncio.TimerHandle | None = None

        def _arm(self) -> None:
            if self._header_timer is None:
                self._header_timer = self.loop.call_later(seconds, self._header_timeout)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _header_timeout(self) -> None:
            self._header_timer = None
            if not self.transport.is_closing():
                log.info("closing a connection that sent no complete headers in %g s", seconds)
                self.transport.close()

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm()

        def data_received(self, data: bytes) -> None:
            if self._refused:
                return  # answered and lingering: nothing more is read into the request
            if self.cycle is None or self.cycle.response_complete:
                self._arm()  # between requests: a new request's headers are coming
            super().data_received(data)
            if self._header_timer is None:  # the head is complete (or it was refused)
                self._head_bytes = 0
                return
            # A head still arriving: the parser holds what came of it (a header's value
            # until its end), so it is bounded by what was received.
            self._head_bytes += len(data)
            if self._head_bytes > max_bytes and not self.transport.is_closing():
                self._refuse_head()

        # A head that arrived whole in one read is bounded by what the parser kept of it
        # (uvicorn's `url` and `headers`), before the request reaches the app: raised here,
        # the parser's error is answered by `send_400_response`, which says 431.
        def on_headers_complete(self) -> None:
            self._disarm()
            parsed = len(self.url) + sum(len(n) + len(v) + 4 for n, v in self.headers)
            if parsed > max_bytes:  # 4: ": " and CRLF of each header
                self._head_too_large = True
                raise ValueError("request head too large")
            super().on_headers_complete()

        def _refuse_head(self) -> None:
            self._disarm()
            log.info("closing a connection whose request head passed %d bytes", max_bytes)
            self._send_problem(431, HEAD_TOO_LARGE.format(max_bytes=max_bytes))

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            if self._linger is not None:
                self._linger.cancel()
            super().connection_lost(exc)

        def send_400_response(self, msg: str) -> None:
            # uvicorn's answer to bytes its parser refuses, as the problem document every
            # other error is (its own is text/plain), and as it does, closing the
            # connection: what follows the bad bytes cannot be framed.
            if self._head_too_large:
                self._refuse_head()
            else:
                self._send_problem(400, UNPARSEABLE)

        def _send_problem(self, status: int, detail: str) -> None:
            """A problem answer written below the app, and the connection closed."""
            from service.problems import MEDIA_TYPE

            body = problem_bytes(status, detail)
            head = [STATUS_LINE[status]]
            for name, value in self.server_state.default_headers:
                head.extend([name, b": ", value, b"\r\n"])
            head.append(b"content-type: %s\r\ncontent-length: %d\r\nconnection: close\r\n\r\n"
                        % (MEDIA_TYPE.encode(), len(body)))
            self.transport.write(b"".join(head) + body)
            # A close with the peer's bytes unread would reset the connection, and the
            # reset can reach the peer before the answer does: the sending side is shut
            # (the peer reads the answer, then the end), what it still sends is dropped,
            # and the connection is closed when it closes its side or after LINGER_S.
            self._refused = True
            if self.transport.can_write_eof():
                self.transport.write_eof()
                self._linger = self.loop.call_later(LINGER_S, self.transport.close)
            else:  # pragma: no cover  (TCP transports can)
                self.transport.close()

        def eof_received(self) -> bool | None:
            if self._refused:
                self.transport.close()
                return None
            return super().eof_received()

    return BoundedHeadProtocol


LINGER_S = 2.0
"""Longest a refused connection is read (and what it sends dropped) after the answer."""


HEAD_TOO_LARGE = ("the request's line and headers passed {max_bytes} bytes "
                  "(SAFETY_ESTIMATOR_MAX_HEADER_BYTES): the connection is closed")
"""The detail of a request whose head the service will not read to its end."""

UNPARSEABLE = ("the request is not valid HTTP/1.1 (a malformed request line, header or chunk, "
               "or a Content-Length beside a Transfer-Encoding): the connection is closed")
"""The detail of a request the HTTP parser refuses, before any route sees it."""


def problem_bytes(status: int, detail: str) -> bytes:
    from service.problems import body

    return body(status, detail)


def _problem_reject(reject: Any) -> Any:
    """The websockets library's `ServerProtocol.reject` (status, text) -> Response, with the
    response's body a problem document whose detail is the text (`INTERNAL_ERROR` for a
    500, as every 500 says), its other headers (Allow, Upgrade) kept."""
    from service.problems import INTERNAL_ERROR, MEDIA_TYPE

    def as_problem(status: Any, text: str) -> Any:
        response = reject(status, text)
        detail = INTERNAL_ERROR if response.status_code == 500 else text.strip()
        response.body = problem_bytes(response.status_code,
                                      detail or response.reason_phrase)
        for name in ("Content-Type", "Content-Length"):
            del response.headers[name]
        response.headers["Content-Type"] = MEDIA_TYPE
        response.headers["Content-Length"] = str(len(response.body))
        return response

    return as_problem


PONG_BACKLOG_BYTES = 4 * 1024 * 1024
"""Most bytes a WebSocket may have waiting to be sent when a ping comes in (at least): data
replies wait for the socket to drain, but uvicorn writes every pong at once, so a peer that
pings and reads nothing would grow the server's memory without bound."""


def bounded_pong_protocol(backlog_bytes: int) -> type | str:
    """uvicorn's WebSocket protocol (the sans-I/O one it picks by default) that drops a
    connection whose unsent bytes pass `backlog_bytes` when it answers a ping; "auto" (the
    library's own choice) on an uvicorn without that protocol."""
    try:
        from uvicorn.protocols.websockets.websockets_sansio_impl import (
            WebSocketsSansIOProtocol,
        )
    except ImportError:  # pragma: no cover  (an older uvicorn)
        log.warning("this uvicorn has no sans-I/O WebSocket protocol: the stream's pongs are "
                    "not bounded (a peer that pings and never reads grows the memory)")
        return "auto"

    class BoundedPongProtocol(WebSocketsSansIOProtocol):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            # Every handshake refused below the app is answered by the websockets
            # library's `reject`, in its text/plain: one the protocol refuses (no key,
            # another version, not a GET: `accept`), one over its limits before any accept
            # (a line over 8192 bytes: 414; a header over it or more than 128: 431) and
            # uvicorn's own (a 500). The same refusal, as the problem document every
            # other error is; replaced on this connection's protocol object alone.
            self.conn.reject = _problem_reject(self.conn.reject)  # type: ignore[method-assign]

        # Whatever the release passes it (some pass the ping frame, some nothing).
        def handle_ping(self, *args: Any, **kwargs: Any) -> None:
            if self.transport.is_closing():
                return  # dropped below: nothing more is written
            super().handle_ping(*args, **kwargs)
            if self.transport.get_write_buffer_size() > backlog_bytes:
                log.warning("dropping a WebSocket whose peer sends pings and reads none of "
                            "the pongs (over %d bytes unsent)", backlog_bytes)
                self.transport.abort()

    return BoundedPongProtocol


def address_taken(host: str, port: int) -> str | None:
    """Why the service could not listen on (host, port), tried before anything starts (None
    where it can). uvicorn binds only after the app's start-up: the transition log opened,
    "Application startup complete" logged, and then the bind failed.

    Tried as asyncio's `create_server` binds (what uvicorn calls): every address the host
    resolves to, SO_REUSEADDR, and IPV6_V6ONLY on IPv6 sockets. An error the probe cannot
    foresee still stops uvicorn at its bind."""
    # Port 0 (any free port) is tried too: the host it is bound on may be on no interface
    # or resolve to nothing, and untried, that was found only at uvicorn's bind.
    where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                   flags=socket.AI_PASSIVE)
    except OSError as e:
        return f"cannot listen on {where}: {e} (check {ENV_PREFIX}HOST or --host)"
    for family, kind, proto, _, address in dict.fromkeys(infos):
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                probe.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            try:
                probe.bind(address)
            except OSError as e:
                hint = {errno.EADDRINUSE: "another process listens there? choose another "
                                          f"port with --port or {ENV_PREFIX}PORT",
                        errno.EACCES: "a port below 1024 needs privileges: choose another "
                                      f"with --port or {ENV_PREFIX}PORT",
                        errno.EADDRNOTAVAIL: "no interface of this machine has that "
                                             f"address: check {ENV_PREFIX}HOST or --host"}
                return (f"cannot listen on {where}: {e.strerror or e}"
                        + (f" ({hint[e.errno]})" if e.errno in hint else ""))
    return None


def main(argv: list[str] | None = None) -> None:
    """`python -m service` once its imports are done, and a preloaded server
    (`service.preloader`, which the suite starts in its place): `serve`, with a Ctrl-C
    before uvicorn takes SIGINT said as a stopped command says it (one line, 130), not as
    a traceback. (The console script's `serve` is said so by `trainer.cli`'s commands.)"""
    from trainer.stopping import stop_said

    with stop_said():
        serve(argv)


def serve(argv: list[str] | None = None) -> None:
    """Parse flags, configure logging and threads, run uvicorn until stopped."""
    settings = build_settings(argv)  # first: --help and bad flags answer before heavy imports
    taken = address_taken(settings.host, settings.port)
    if taken:
        raise SystemExit(f"safety-estimator serve: {taken}")

    import uvicorn

    from service.app import create_app
    from service.logging_setup import configure_logging
    from service.threads import limit_compute_threads

    configure_logging(settings.log_level, settings.log_json)
    limit_compute_threads(settings.compute_threads)
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=settings.access_log,
        # uvicorn closes the connection (1009) on a frame over ws_max_size; with room above
        # the setting, a message over the limit gets the stream's own 413 naming it instead,
        # and the connection stays open.
        ws_max_size=WS_FRAME_FACTOR * settings.max_body_bytes,
        # Compressed frames are inflated before reading pauses: a megabyte on the wire was
        # a gigabyte of memory. The stream's messages are small JSON: sent as they are.
        ws_per_message_deflate=False,
        ws=bounded_pong_protocol(max(PONG_BACKLOG_BYTES,
                                     WS_FRAME_FACTOR * settings.max_body_bytes)),
        server_header=False,
        timeout_graceful_shutdown=settings.shutdown_grace_s,  # type: ignore[arg-type]
        http=bounded_head_protocol(settings.header_timeout_s, settings.max_header_bytes),
    )
