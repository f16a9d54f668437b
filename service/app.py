"""create_app(settings): the FastAPI app with its routes, middleware and lifespan.

Start-up (in a worker thread, off the event loop): read and verify the
checkpoint, publish it as model version 1, open the transition log, start
the learner (which replays the log into its buffers on its own thread).
The app is ready as soon as the model is published; the heap built so far
is then frozen out of the garbage collector (`service.gc_policy`). Shutdown: stop the
learner, commit what is queued, close the log, unfreeze.
"""

from __future__ import annotations

import inspect
import logging
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager, nullcontext
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import __version__, problems
from service.allow import AllowMiddleware
from service.body_limit import BodyLimitMiddleware
from service.gc_policy import startup_heap_frozen
from service.metrics import Metrics, MetricsMiddleware
from service.openapi import install
from service.query_params import QueryParamsMiddleware
from service.routes import ROUTERS
from service.routes.common import bad_input_response
from service.routes.mask import ENDPOINTS, MaskRoutes
from service.routes.stream import no_stream_here
from service.security import Auth
from service.settings import Settings
from service.state import Service, StartupError, start_service
from service.validation import BadInput, errors_from
from trainer.system import SystemSpec

log = logging.getLogger(__name__)

DESCRIPTION = """\
Action masks from a bounded-Q safety estimator, learned from an imperfect
safety monitor, and online learning from the transitions controllers post.

* `POST /v1/mask`, `POST /v1/masks`: which actions are safe in (state, location).
* `POST /v1/transitions`, `WS /v1/stream`: transitions into the durable log.
* `GET /v1/model`, `GET /v1/learner`: what is served and what the learner does.

Write routes need `Authorization: Bearer <SAFETY_ESTIMATOR_WRITE_TOKEN>`.
"""


def _telemetry_option(settings: Settings) -> dict[str, Any]:
    """FastAPI's native OpenTelemetry hooks: off unless asked for.

    Releases that have them look up the global tracer and meter providers on
    every request, a visible share of a mask query's time (docs/DESIGN_NOTES.md); the service's
    Prometheus metrics (`/metrics`) already count and time every route.
    Releases without them take no such argument.
    """
    if settings.opentelemetry or "telemetry" not in inspect.signature(FastAPI).parameters:
        return {}
    return {"telemetry": {"tracing": False, "metrics": False, "logs": False}}


def _startup_failure_said_once(lifespan: ASGIApp) -> ASGIApp:
    """The router's lifespan, less the traceback of a StartupError.

    Starlette reports a failed start-up to the server with the traceback as the
    message, and uvicorn logs it: 70-100 lines for a checkpoint that is not there.
    A StartupError is a reason the lifespan has already logged in one line
    ("cannot start: ..."), so its report carries no message; anything else keeps
    its traceback. (Starlette sends the report while handling the exception, so the
    exception is the one being handled.)
    """
    async def wrapped(scope: Scope, receive: Receive, send: Send) -> None:
        async def report(message: Message) -> None:
            if message["type"] == "lifespan.startup.failed" and isinstance(
                    sys.exc_info()[1], StartupError):
                message = {**message, "message": ""}
            await send(message)

        await lifespan(scope, receive, report)

    return wrapped


def _websocket_not_found(not_found: ASGIApp) -> ASGIApp:
    """The router's default, less its bare 403 to a handshake at a path without a WebSocket
    (`service.routes.stream.no_stream_here` answers it); HTTP requests keep its 404."""
    async def default(scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":
            await no_stream_here(scope, receive, send)
        else:
            await not_found(scope, receive, send)

    return default


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app for one service process (settings from the environment if not given)."""
    settings = settings or Settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            svc: Service = await run_in_threadpool(start_service, settings, app.state.auth)
        except StartupError as e:
            log.error("cannot start: %s", e)
            raise
        app.state.svc = svc
        with startup_heap_frozen() if settings.gc_freeze else nullcontext():
            try:
                yield
            finally:
                app.state.svc = None
                await run_in_threadpool(svc.close)

    # No trailing-slash redirects: Starlette's 307 (no body, a status the OpenAPI does not
    # list) gives an absolute http:// Location built from the Host header, which a client
    # behind a TLS proxy follows in clear text, token and all; the 404 names the route.
    app = FastAPI(title="Safety estimator", version=__version__, description=DESCRIPTION,
                  lifespan=lifespan, redirect_slashes=False, **_telemetry_option(settings))
    app.router.default = _websocket_not_found(app.router.default)  # type: ignore[method-assign]
    app.router.lifespan = _startup_failure_said_once(app.router.lifespan)  # type: ignore[method-assign]
    app.state.settings = settings
    app.state.auth = Auth(settings)
    app.state.metrics = metrics
    app.state.svc = None
    metrics.watch(lambda: app.state.svc.gauges() if app.state.svc is not None else None)

    for router in ROUTERS:
        app.include_router(router)

    @app.exception_handler(BadInput)
    async def bad_input(_: Request, exc: BadInput) -> Response:
        return bad_input_response(exc)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        return problems.http_problem(request.scope, exc)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_: Request, exc: RequestValidationError) -> Response:
        return bad_input_response(BadInput(errors_from(exc.errors())))

    @app.exception_handler(ClientDisconnect)
    async def client_left(_: Request, exc: ClientDisconnect) -> Response:
        # Nobody reads this answer; the status is what the request metrics record.
        return Response(status_code=problems.CLIENT_CLOSED)

    @app.exception_handler(Exception)
    async def server_error(_: Request, exc: Exception) -> Response:
        log.error("request failed", exc_info=exc)
        return problems.response(500, problems.INTERNAL_ERROR)

    # Starlette wraps in reverse order: metrics outside the body limit, so that 413s are
    # counted too; both outside the mask routes, which are mounted ahead of the router.
    app.add_middleware(MaskRoutes)
    app.add_middleware(QueryParamsMiddleware)  # ahead of the mask routes too
    app.add_middleware(AllowMiddleware)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes,
                       timeout_s=settings.body_timeout_s)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    def loaded_spec() -> SystemSpec | None:
        svc = getattr(app.state, "svc", None)
        current = svc.store.current if svc is not None else None
        return None if current is None else current.meta.system

    install(app, {path: endpoint.openapi() for path, endpoint in ENDPOINTS.items()},
            reads_open=app.state.auth.reads_open, spec=loaded_spec,
            limits=(settings.max_batch, settings.max_transitions_per_batch))
    return app
