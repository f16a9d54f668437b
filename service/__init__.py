"""The safety estimator's web service: mask queries, streamed transitions, online learning.

`create_app(settings)` builds the FastAPI app; `serve(argv)` runs it with
uvicorn (what `safety-estimator serve` and `python -m service` call).
See docs/SERVICE.md.
"""

__version__ = "0.1.0"

ENV_PREFIX = "SAFETY_ESTIMATOR_"
"""Of every setting's environment variable (`service.settings`); here, with the defaults of
where the service listens, so that what needs only these (the container's health probe)
imports nothing heavy."""
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
DEFAULT_URL = f"http://{DEFAULT_HOST}:{DEFAULT_PORT}"
"""Where a service started with the defaults answers: the clients' default `base_url`."""
WS_FRAME_FACTOR = 2
"""The service's WebSocket frame cap, in multiples of SAFETY_ESTIMATOR_MAX_BODY_BYTES (here,
so that the client can say it where the service closes a stream on a message over it)."""


def env_name(variable: str) -> str:
    """A variable's name as the settings match it: pydantic-settings reads names of any
    case, so `safety_estimator_port` is `SAFETY_ESTIMATOR_PORT` (compare this of both)."""
    return variable.upper()


def token_problem(token: str) -> str | None:
    """Why `token` can be no token of a service, as an Authorization header carries it; None
    where it can be one. Visible ASCII only: one with a space, a control character or a
    character beyond ASCII could never match (the service reads a request's token with the
    spaces around it cut, `service.security`), and a header could not carry it as it is. The
    one rule of the service's settings and of its clients; no part of the token is said,
    so that the problem can be logged."""
    bad = next((i for i, c in enumerate(token) if not "!" <= c <= "~"), None)
    if bad is None:
        return None
    return (f"a token must be visible ASCII characters only (no spaces, no control "
            f"characters, no characters beyond ASCII; character {bad + 1} of {len(token)} is "
            "not): an Authorization header could never carry it as it is")


__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "DEFAULT_URL", "ENV_PREFIX", "WS_FRAME_FACTOR",
           "__version__", "env_name", "token_problem"]
