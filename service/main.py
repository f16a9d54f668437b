"""serve(argv): run the service with uvicorn; `safety-estimator serve` delegates here.

Only --checkpoint, --host and --port are flags; every other setting comes
from the environment (SAFETY_ESTIMATOR_*), which is also where these three
come from when the flags are left out.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pydantic import ValidationError

from service.settings import ENV_PREFIX, Settings

log = logging.getLogger(__name__)

WS_FRAME_FACTOR = 2
"""uvicorn's WebSocket frame cap, in multiples of SAFETY_ESTIMATOR_MAX_BODY_BYTES."""


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="safety-estimator serve",
        description="Serve action masks and learn online (settings: "
                    f"{ENV_PREFIX}* environment variables, see docs/SERVICE.md).",
    )
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="checkpoint to serve (default: the bundled default checkpoint)")
    parser.add_argument("--host", default=None, help="interface to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    return parser.parse_args(argv)


def build_settings(argv: list[str] | None) -> Settings:
    args = parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    try:
        return Settings(**overrides)
    except ValidationError as e:
        problems = "; ".join(f"{ENV_PREFIX}{'.'.join(map(str, err['loc'])).upper()}: "
                             f"{err['msg']}" for err in e.errors())
        raise SystemExit(f"safety-estimator serve: invalid settings: {problems}") from None


def serve(argv: list[str] | None = None) -> None:
    """Parse flags, configure logging and threads, run uvicorn until stopped."""
    settings = build_settings(argv)  # first: --help and bad flags answer before heavy imports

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
        server_header=False,
        timeout_graceful_shutdown=10,
    )
