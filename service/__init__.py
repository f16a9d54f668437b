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


def env_name(variable: str) -> str:
    """A variable's name as the settings match it: pydantic-settings reads names of any
    case, so `safety_estimator_port` is `SAFETY_ESTIMATOR_PORT` (compare this of both)."""
    return variable.upper()


__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "ENV_PREFIX", "__version__", "env_name"]
