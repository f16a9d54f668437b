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

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "ENV_PREFIX", "__version__"]
