"""Keep numerical libraries to a few threads, so that they do not fight requests for cores.

The model is tiny: a BLAS thread pool costs more in wake-ups than it saves,
and on a small machine its spinning threads steal the cores that the event
loop and the learner need (docs/SERVICE.md, performance notes). Environment
variables only work before numpy is imported, so this also calls OpenBLAS's
own setter through ctypes, which works at any time; both are best effort.
"""

from __future__ import annotations

import ctypes
import logging
import os

log = logging.getLogger(__name__)

_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)


def set_env_defaults(n: int = 1) -> None:
    """Before numpy/torch are imported: default every pool to n threads."""
    for name in _ENV:
        os.environ.setdefault(name, str(n))


def _openblas_libraries() -> list[str]:
    try:
        with open("/proc/self/maps", encoding="utf-8") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line.lower()}
    except OSError:  # not Linux: nothing to find this way
        return []
    return sorted(p for p in paths if ".so" in p)


def limit_compute_threads(n: int) -> None:
    """Set torch's and (loaded) OpenBLAS's thread pools to n threads."""
    import numpy  # noqa: F401  (loads OpenBLAS so that it can be found)
    import torch

    torch.set_num_threads(n)
    for path in _openblas_libraries():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _SETTERS:
            setter = getattr(lib, name, None)
            if setter is not None:
                setter(ctypes.c_int(n))
                log.debug("set %s threads via %s", path, name)
                break
