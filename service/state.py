"""The running service: checkpoint, model store, transition log and learner, wired once.

`start_service` does the blocking start-up work (read and verify the
checkpoint, open the log, replay it into the learner's buffers on the
learner's thread) and `Service.close` undoes it in reverse order, so that a
clean shutdown commits everything queued before the process exits.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import orjson
from fastapi import HTTPException

from service.checkpoint_files import CheckpointUnreadable, read_bounded
from service.coalesce import MaskCoalescer
from service.learner import RESTART, Learner
from service.log_errors import LogError
from service.log_schema import Layout
from service.model_store import ModelStore, Snapshot
from service.permissions import access_problem
from service.security import Auth
from service.settings import ENV_PREFIX, Settings
from service.transition_log import TransitionLog
from service.validation import Validator
from trainer.checkpoint import (
    Checkpoint,
    CheckpointError,
    default_checkpoint_path,
    remove_unfinished_writes,
)
from trainer.system import SystemSpec
from trainer.transitions import wire_record

log = logging.getLogger(__name__)

T = TypeVar("T")


class StartupError(RuntimeError):
    """The service cannot start; the message says why and what to change."""


@dataclass
class Service:
    settings: Settings
    store: ModelStore
    log: TransitionLog
    learner: Learner
    started_with: Path
    coalescer: MaskCoalescer = field(init=False)
    """Single-state mask queries, several to a forward pass (`service.coalesce`)."""
    _validator: Validator | None = field(init=False, default=None, repr=False)
    _checks: ThreadPoolExecutor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.coalescer = MaskCoalescer(self.snapshot, self.refuse_out_of_domain,
                                       self.settings.max_batch)
        # One thread: batches are checked in the order they came, and only one such
        # check at a time competes with the event loop for the interpreter.
        self._checks = ThreadPoolExecutor(1, thread_name_prefix="ingest-checks")
        self._checks.submit(int)  # its thread now, not at the first batch's expense

    async def checked(self, check: Callable[..., T], *args: Any) -> T:
        """`check(*args)` (a batch's validation, `service.validation`) on the ingest
        thread, not the event loop.

        A batch of transitions takes a millisecond or more to check (the domain, the
        monitor's labels), far more than a mask query; on the event loop, every query
        that arrives meanwhile waits for it (docs/DESIGN_NOTES.md, "Checks off the event
        loop"). Its BadInput reaches the caller as if the check had run inline.
        """
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._checks, functools.partial(check, *args))

    @property
    def validator(self) -> Validator:
        """The checks of the served model's system. A reload may bring another domain or
        monitor of the same layout: ingest refuses what the loaded model's learner would
        quarantine, and takes what it vouches for."""
        spec = self.snapshot().meta.system
        v = self._validator
        if v is None or v.spec is not spec:
            v = self._validator = Validator(spec, self.settings.max_batch,
                                            self.settings.max_transitions_per_batch)
        return v

    def cannot_vouch(self) -> str | None:
        """Why the service cannot vouch for an answer now, or None: the transition log
        does not take writes (its files are gone, its writer stopped, or its writes
        fail), or the online learner failed. Transitions, falls among them, then go
        unrecorded and unlearned, so mask queries are refused (fail closed) and readiness
        says not ready, with this reason. While writes fail, the log's writer probes on
        its own (`service.transition_log.PROBE_EVERY_S`), so a disk with room again brings the
        answers back with nobody asking."""
        if self.log.broken is not None:
            return f"the transition log is broken: {self.log.broken}"
        if not self.log.healthy:
            return "the transition log writer is not running"
        if self.log.write_error is not None:
            return f"writes to the transition log fail: {self.log.write_error}"
        learner = self.learner
        if learner.state == "failed":  # its error read after: a restart clears it
            error = learner.last_error or "restarting"
            # Never a restart where one cannot mend it (`service.learner.way_out`).
            return f"the online learner failed: {error} ({learner.way_out})"
        if learner.recovering:
            return ("the online learner is starting again after a failure and replays the "
                    "log; the failed run's weights do not serve meanwhile")
        if not learner.alive and learner.state != "stopped":  # however it ended
            return (f"the online learner is not running (state {learner.state}) "
                    f"({RESTART})")
        return None

    @property
    def refuse_out_of_domain(self) -> bool:
        return self.settings.out_of_domain == "reject"

    def snapshot(self) -> Snapshot:
        snap = self.store.current
        if snap is None:  # pragma: no cover  (published before the first request)
            raise HTTPException(503, "no model is loaded yet")
        return snap

    def gauges(self) -> dict[str, float]:
        status = self.learner.status()
        return {
            "learner_failed": 1.0 if status["state"] == "failed" else 0.0,
            "log_write_failing": 1.0 if self.log.write_error is not None else 0.0,
            "log_write_failures_total": self.log.write_failures,
            "learner_quarantined": self.log.quarantined,
            "model_version": self.store.version,
            "log_transitions": self.log.count,
            "log_last_seq": self.log.last_seq,
            "mask_passes_total": self.coalescer.passes,
            "mask_pass_queries_total": self.coalescer.queries,
            "learner_seq": status["learner_seq"],
            "learner_pending_updates": status["pending_updates"],
            "learner_buffer_safe": status["buffer_safe"],
            "learner_buffer_unsafe": status["buffer_unsafe"],
            "learner_enabled": 1.0 if status["learning_enabled"]
            and status["state"] not in ("failed", "stopped") else 0.0,
            "learner_base_updates": status["updates"],
            "learner_updates_total": self.learner.total_updates,
        }

    def close(self) -> None:
        self._checks.shutdown(wait=True)  # no request is left to check (the server stopped)
        self.learner.stop()
        self.log.close()
        log.info("service stopped", extra={"last_seq": self.log.last_seq})


START_PROBE_TIMEOUT_S = 30.0
"""How long the start waits for its write probe (`TransitionLog.check_writes`)."""


def largest_batch(settings: Settings, spec: SystemSpec) -> int:
    """The most transitions one batch can bring: MAX_TRANSITIONS_PER_BATCH, or fewer where
    MAX_BODY_BYTES cannot carry that many of the shortest records (zeros, the shortest
    location name, the action by index)."""
    shortest = min(spec.monitor.locations, key=len)
    zeros = [0] * spec.n_state
    record = len(orjson.dumps(wire_record(zeros, shortest, 0, zeros, shortest))) + 1
    return max(1, min(settings.max_transitions_per_batch, settings.max_body_bytes // record))


def load_start_checkpoint(settings: Settings) -> Checkpoint:
    path = settings.resolved_checkpoint()
    if settings.checkpoint is None and not path.exists():
        raise StartupError(
            f"the bundled default checkpoint is missing ({path.name} in the trainer package); "
            f"name one with --checkpoint or {ENV_PREFIX}CHECKPOINT"
        )
    try:
        # Read as every reload of it is (`read_bounded`): a start the size limit lets
        # through is one its own reload takes, and a FIFO or /dev/zero cannot hang it.
        return read_bounded(path, str(path), settings.max_checkpoint_bytes, follow_link=True)
    except (CheckpointError, CheckpointUnreadable) as e:
        raise StartupError(f"cannot serve checkpoint: {e}") from e


def _remove_unfinished_writes(settings: Settings) -> None:
    """The data dir is this process's now (the log's lock): what a killed checkpoint write
    left goes. Best effort: a checkpoints/ that cannot be read or cleaned (a file there, a
    read-only mount) is said, and stops nothing."""
    # A link is the operator's to make (a client names files, never folders): a bigger or
    # shared volume, on purpose. Followed, as a link is, but said, since what it holds is
    # then not in the data dir that the operator backs up or wipes.
    if settings.checkpoints_dir.is_symlink():
        log.warning("checkpoints/ in the data dir is a symbolic link: written checkpoints go "
                    "where it points (%s), outside the data dir, and reloads by name read "
                    "from there; make it a folder to keep them in the data dir",
                    os.path.realpath(settings.checkpoints_dir))
    try:
        removed = remove_unfinished_writes(settings.checkpoints_dir)
    except OSError as e:
        log.warning("could not look for unfinished checkpoint writes in checkpoints/: %s",
                    e.strerror or e)
        return
    if removed:
        log.warning("removed %d unfinished checkpoint writes from checkpoints/ (a process "
                    "was killed while writing them): %s", len(removed), ", ".join(removed))
    # Said at the start, not first by a POST /v1/checkpoints hours later; it stops nothing
    # (the masks and the log need no checkpoints/, which may be a read-only mount on purpose).
    if (problem := access_problem(settings.checkpoints_dir, os.W_OK | os.X_OK,
                                  settings.data_dir)):
        log.warning("POST /v1/checkpoints will answer 503: %s", problem)


def start_service(settings: Settings, auth: Auth) -> Service:
    """Load, open, replay, start; raises StartupError with the reason. `auth` is the app's
    (the start-up log says what it allows)."""
    checkpoint = load_start_checkpoint(settings)
    store = ModelStore()
    store.publish_checkpoint(checkpoint)
    spec = checkpoint.spec
    transition_log = TransitionLog(settings.data_dir, Layout.of(spec), settings.log_synchronous,
                                   settings.log_check_s)
    transition_log.accept_lost = settings.accept_lost_log
    try:
        transition_log.open()
    except LogError as e:
        raise StartupError(str(e)) from e
    except OSError as e:  # the data dir is a file, cannot be made, is not writable...
        raise StartupError(f"cannot use the data dir {settings.data_dir} "
                           f"({ENV_PREFIX}DATA_DIR): {e.strerror or e}") from e
    try:  # from here a start that fails leaves the log closed and the data dir free
        transition_log.check_writes(largest_batch(settings, spec), START_PROBE_TIMEOUT_S)
        _remove_unfinished_writes(settings)
        learner = Learner(settings, store, transition_log)
        learner.start(checkpoint)
    except BaseException:
        transition_log.close()
        raise
    is_default = checkpoint.path is not None and settings.checkpoint is None \
        and checkpoint.path == default_checkpoint_path()
    log.info("service started", extra={
        "checkpoint": str(checkpoint.path), "default_checkpoint": is_default,
        "sha256": checkpoint.sha256, "system": spec.name, "data_dir": str(settings.data_dir),
        "transitions_logged": transition_log.count, "writes_enabled":
        auth.writes_enabled, "reads_open": auth.reads_open})
    return Service(settings, store, transition_log, learner,
                   checkpoint.path or settings.resolved_checkpoint())
