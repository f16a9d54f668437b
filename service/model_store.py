"""The published model: an immutable snapshot behind one reference.

Queries read `store.current` (a plain attribute read, atomic under the GIL)
and use that snapshot for the whole request, so they never wait for the
learner and never see half-updated weights. The learner builds a fresh
`Estimator` from copied weights and swaps the reference; old snapshots live
on until the last query holding them finishes.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

from service.engine import QueryEngine
from trainer.checkpoint import Checkpoint, CheckpointMeta
from trainer.estimator import Estimator

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Snapshot:
    """One published model version. Never mutated after publication."""

    version: int
    estimator: Estimator
    meta: CheckpointMeta
    """Metadata of the base checkpoint (spec, network, threshold, provenance)."""
    base_path: Path | None
    base_sha256: str
    updates: int = 0
    """Online updates applied on top of the base checkpoint."""
    vouched: bool = False
    """Whether something vouches for the served mask in closed loop (`Checkpoint.vouches`,
    or online weights served tighten-only under such a base); False: every action is
    served blocked, and an all-blocked answer's fallback is the network's guess."""
    transitions_seen: int = 0
    published_at: str = field(default_factory=lambda: dt.datetime.now(dt.UTC).isoformat())
    batch_invariant: bool | None = None
    """`Estimator.batch_invariant` where the publisher knows it; None: check it here."""
    engine: QueryEngine = field(init=False, repr=False)
    """What the request path calls (precomputed from `estimator`)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "engine", QueryEngine(self.estimator, self.batch_invariant))

    @property
    def threshold(self) -> float:
        return self.estimator.threshold


class ModelStore:
    """Holds the current snapshot; versions only ever increase within a process."""

    def __init__(self) -> None:
        self.current: Snapshot | None = None
        self._lock = threading.Lock()  # serialises writers only; readers never take it
        # Batch invariance by `Estimator.kernel_layout`: the check is some hundred small
        # forward passes, and the learner publishes a network of the same layout again
        # and again, from its own thread, where those passes would take the GIL from the
        # queries in small pieces.
        self._invariant: dict[tuple[object, ...], bool] = {}

    @property
    def version(self) -> int:
        snap = self.current
        return snap.version if snap is not None else 0

    def publish_checkpoint(self, checkpoint: Checkpoint) -> Snapshot:
        """Serve a freshly loaded checkpoint as the next version."""
        if not checkpoint.vouches:  # served blocked: say why, once per load
            cal = checkpoint.meta.calibration
            log.warning("serving every action blocked (threshold %g): nothing vouches for this "
                        "checkpoint's mask (%s); `safety-estimator calibrate` judges it",
                        checkpoint.served_threshold,
                        "its calibration failed" if cal is not None else
                        "it has no calibration record")
        return self.publish(
            checkpoint.estimator(), checkpoint.meta, checkpoint.path, checkpoint.sha256, 0, 0,
            checkpoint.vouches,
        )

    def publish(
        self,
        estimator: Estimator,
        meta: CheckpointMeta,
        base_path: Path | None,
        base_sha256: str,
        updates: int,
        transitions_seen: int,
        vouched: bool,
    ) -> Snapshot:
        """Swap in a new snapshot with version + 1 and return it."""
        with self._lock:
            layout = estimator.kernel_layout
            if layout not in self._invariant:
                self._invariant[layout] = estimator.batch_invariant()
            snap = Snapshot(
                version=self.version + 1,
                estimator=estimator,
                meta=meta,
                base_path=base_path,
                base_sha256=base_sha256,
                updates=updates,
                transitions_seen=transitions_seen,
                vouched=vouched,
                batch_invariant=self._invariant[layout],
            )
            self.current = snap
            return snap
