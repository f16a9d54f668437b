"""The safety estimator's web service: mask queries, streamed transitions, online learning.

`create_app(settings)` builds the FastAPI app; `serve(argv)` runs it with
uvicorn (what `safety-estimator serve` and `python -m service` call).
See docs/SERVICE.md.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
