"""Keep Python's cyclic garbage collector off the request path.

A 1024-state mask query or a 1000-transition batch builds about a thousand
container objects (orjson's lists and dicts), so with the default gen-0
threshold of 700 the collector runs on every request, and every so often a
full collection walks the whole heap: torch, numpy, FastAPI and pydantic
leave a few hundred thousand tracked objects behind after start-up
(docs/DESIGN_NOTES.md has what the policy below saved). The heap that
exists once the service has started is long-lived
(modules, the model, the routes), so it is collected once and frozen into
the permanent generation; the gen-0 threshold is raised so that a request's
short-lived containers are reclaimed by reference counting rather than
scanned. Cycles still get collected, only less often.
"""

from __future__ import annotations

import gc
import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger(__name__)

GEN0_THRESHOLD = 20_000
"""Allocations between two young collections: ~20 large requests, not one."""

_lock = threading.Lock()
_holders = 0
_saved: tuple[int, int, int] | None = None
"""The thresholds before the first holder froze the heap (None: this module froze nothing)."""


@contextmanager
def startup_heap_frozen() -> Iterator[None]:
    """Collect, then move every object alive now out of the collector's sight; undo on exit.

    The collector's state is process-wide, so several apps in one process (tests)
    share one freeze: the first to enter freezes and raises the threshold, the
    last to leave unfreezes and puts the thresholds back, and a heap frozen by
    someone else before is left frozen.
    """
    global _holders, _saved
    with _lock:
        _holders += 1
        if _holders == 1:
            _saved = gc.get_threshold() if gc.get_freeze_count() == 0 else None
            gc.collect()
            gc.freeze()
            _, gen1, gen2 = gc.get_threshold()
            gc.set_threshold(GEN0_THRESHOLD, gen1, gen2)
            log.debug("froze %d objects; gc thresholds %s", gc.get_freeze_count(),
                      gc.get_threshold())
    try:
        yield
    finally:
        with _lock:
            _holders -= 1
            if _holders == 0 and _saved is not None:
                gc.set_threshold(*_saved)
                gc.unfreeze()
                _saved = None
