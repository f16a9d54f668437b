"""Shared test settings, and a guard on process-wide state that a test must not leak."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest
import torch

# The networks under test are tiny: intra-op threads only add contention (on a busy
# 2-core machine a training step is several times slower with 2 threads than with 1).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def gc_state_restored() -> Iterator[None]:
    """Fail a test that leaves the collector frozen or its thresholds changed, and undo it.

    Apps freeze their start-up heap (service.gc_policy) and must undo that on
    shutdown; otherwise a later test would see a frozen heap it never froze.
    """
    thresholds, frozen, enabled = gc.get_threshold(), gc.get_freeze_count(), gc.isenabled()
    yield
    leaked = (gc.get_threshold(), gc.get_freeze_count() > 0, gc.isenabled()) != (
        thresholds, frozen > 0, enabled)
    if leaked:
        found = (gc.get_threshold(), gc.get_freeze_count(), gc.isenabled())
        gc.set_threshold(*thresholds)
        if not frozen:
            gc.unfreeze()
        if enabled:
            gc.enable()
        pytest.fail(f"the test left the garbage collector changed: thresholds, frozen "
                    f"objects, enabled = {found}, before {(thresholds, frozen, enabled)}")
