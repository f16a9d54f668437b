"""The online learner: tails the durable log, trains a private copy, publishes snapshots.

It runs on its own thread, off the request path, and is the only owner of
its `OnlineEstimator` (trainer.online: the double buffer U_s / U_v sampled
1:1 and the same eq. 11-12 update the offline trainer runs). Requests talk
to it only through plain attributes (rate, pause) and a command queue
(reload, export for a checkpoint); queries read the published snapshot in
the `ModelStore` and never touch the learner.

Feeding: after every commit the log hands the learner the arrays it just
wrote (`Handoff`) and wakes it; the learner adds them to the buffers in
sequence order. Reading them back from SQLite instead cost more than their
validation (on the learner's thread, but holding the GIL against
requests). The log stays the record: whenever the handed batches do not
continue exactly from the learner's last sequence number (at start, after a
reload, or when the handoff overflowed because the learner fell behind), it
reads the missing rows from the log by sequence number. Each logged transition adds
`updates_per_transition` owed updates (capped by `max_pending_updates`);
the learner pays them in chunks of `learner_chunk` and publishes a new
snapshot every `publish_every` updates. While paused it still feeds the
buffers but owes nothing, so resuming does not start with a burst.

(Re)basing: on start and on reload the learner builds a fresh
`OnlineEstimator` from the checkpoint, whose replay core seeds the buffers
(so a stream of only-safe transitions cannot wash out the unsafe set learned
offline), then replays the newest log rows on top: a restart, even after
`kill -9`, starts from buffers holding every acknowledged transition that
still fits. Online weights themselves are not persisted implicitly: write a
checkpoint (POST /v1/checkpoints) to keep them.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import os
import queue
import sys
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.model_store import ModelStore, Snapshot
from service.settings import Settings
from service.transition_log import Committed, LogReader, Rows, TransitionLog
from service.validation import TransitionBatch
from trainer.checkpoint import Checkpoint, ReplayCore
from trainer.estimator import Estimator
from trainer.online import OnlineConfig, OnlineEstimator

log = logging.getLogger(__name__)

TAIL_ROWS = 4096
"""Most log rows read per look (bounds the time between two command checks)."""
MAX_DIVERGENCES = 3
"""Non-finite losses in a row (each undone) before the learner gives up as failed."""
HANDOFF_ROWS = 100_000
"""Most rows the handoff holds; beyond that the oldest are dropped and read from the log."""


def _lower_thread_priority(nice: int) -> None:
    """Make the calling thread `nice` (Linux schedules threads, so only this one).

    Learning is background work: on a small machine the OS should give the
    event loop (queries, acknowledgements) the core first. Raising one's own
    niceness needs no privilege; where it is not supported this does nothing.
    """
    if nice <= 0 or not sys.platform.startswith("linux"):
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except OSError as e:  # pragma: no cover (a sandbox that forbids it)
        log.warning("could not lower the learner's priority: %s", e)


class Handoff:
    """Committed batches on their way from the log's writer thread to the learner."""

    def __init__(self, max_rows: int = HANDOFF_ROWS) -> None:
        self.max_rows = max_rows
        self._items: deque[Committed] = deque()
        self._rows = 0
        self._lock = threading.Lock()

    def put(self, committed: list[Committed]) -> None:
        with self._lock:
            for c in committed:
                self._items.append(c)
                self._rows += len(c.batch)
            while self._rows > self.max_rows:  # the log has them: a gap, read back later
                self._rows -= len(self._items.popleft().batch)

    def take(self, after_seq: int, max_rows: int) -> list[TransitionBatch]:
        """Batches continuing exactly from `after_seq`, oldest first; stops at a gap."""
        out: list[TransitionBatch] = []
        taken = 0
        with self._lock:
            while self._items and taken < max_rows:
                c = self._items[0]
                if c.last_seq <= after_seq:  # already in the buffers (read from the log)
                    self._items.popleft()
                    self._rows -= len(c.batch)
                    continue
                if c.first_seq != after_seq + 1:
                    break  # rows missing in between (or a batch read in part): use the log
                self._items.popleft()
                self._rows -= len(c.batch)
                out.append(c.batch)
                taken += len(c.batch)
                after_seq = c.last_seq
        return out


@dataclass(frozen=True)
class Export:
    """The learner's private weights and buffers at one moment, for a checkpoint."""

    base: Checkpoint
    layers: list[tuple[np.ndarray, np.ndarray]]
    activation: str
    replay_core: ReplayCore
    updates: int
    transitions_seen: int
    last_seq: int
    log_id: str
    core_complete: bool
    """The replay core holds every transition of the buffers (none cut by its size)."""
    model_version: int
    """The published version that serves exactly these weights."""


@dataclass
class _Command:
    kind: str
    future: concurrent.futures.Future[Any]
    checkpoint: Checkpoint | None = None


class Learner:
    """Background trainer; see the module docstring for the protocol."""

    def __init__(self, settings: Settings, store: ModelStore, transition_log: TransitionLog
                 ) -> None:
        self.settings = settings
        self.store = store
        self.log = transition_log
        self.config = OnlineConfig(buffer_capacity=settings.learner_buffer,
                                   batch_size=settings.learner_batch, lr=settings.learner_lr,
                                   seed=settings.learner_seed)
        # Controls: written by requests, read by the learner thread (plain attributes).
        self.enabled = settings.learning_enabled
        self.updates_per_transition = settings.updates_per_transition
        self.publish_every = settings.publish_every
        # Status: written by the learner thread only.
        self.state = "starting"
        self.seq = 0
        self.transitions_seen = 0
        self.updates = 0
        self.total_updates = 0
        """All updates this process made, across reloads (a Prometheus counter)."""
        self.pending = 0.0
        self.buffer_sizes = (0, 0)
        self.last_loss: float | None = None
        self.last_error: str | None = None
        self.divergences = 0
        self.quarantined_last: str | None = None

        self._base: Checkpoint | None = None
        self._oe: OnlineEstimator | None = None
        self._since_publish = 0
        self._commands: queue.SimpleQueue[_Command] = queue.SimpleQueue()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._loaded = threading.Event()
        self._idle = threading.Event()
        """Set while the learner waits with nothing to feed and nothing owed."""
        self._thread: threading.Thread | None = None
        self._handoff = Handoff()
        transition_log.add_listener(self._on_commit)

    def _on_commit(self, committed: list[Committed]) -> None:
        self._handoff.put(committed)  # on the log's writer thread
        self._wake.set()

    # -- called from request handlers / lifespan
    def start(self, checkpoint: Checkpoint, timeout: float = 300.0) -> None:
        """Start the learner and wait until it has replayed the log.

        Rows logged before the replay are learned from without owing updates;
        waiting here means every transition acknowledged once the service is up
        goes through `_feed` and owes its updates (a post racing the replay
        could otherwise be absorbed silently).
        """
        self._base = checkpoint
        self._thread = threading.Thread(target=self._run, name="online-learner", daemon=True)
        self._thread.start()
        if not self._loaded.wait(timeout):
            log.warning("learner still replaying the log after %.0f s; serving anyway", timeout)

    def restart(self, timeout: float = 300.0) -> None:
        """Start a learner that failed (or stopped) again: its base checkpoint plus the log.

        Quarantined rows are skipped on the replay. A running learner is left alone.
        """
        if self.state in ("failed", "stopped") and self._thread is not None:
            self._thread.join(30.0)  # it may still be on its way out
        if self.alive:
            return
        self._stop.clear()
        self._loaded.clear()
        self.last_error, self.divergences = None, 0
        self._handoff = Handoff()  # what it held is in the log: the replay reads it
        assert self._base is not None
        self.start(self._base, timeout)

    def stop(self, timeout: float = 30.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def wait_idle(self, timeout: float) -> bool:
        """Wait until the learner waits for work: every handed row fed, no update owed.

        True when it is (or becomes) idle, False after `timeout`. Idle is
        cleared before the learner's `seq` can move, so idle seen after
        `status()["learner_seq"]` reached a value means that the learner has
        also paid (or, paused, not owed) what those transitions owe.
        """
        return self._idle.wait(timeout)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def control(self, enabled: bool | None = None, updates_per_transition: float | None = None,
                publish_every: int | None = None) -> None:
        """Pause/resume and set the rate; takes effect at the learner's next look."""
        if updates_per_transition is not None:
            self.updates_per_transition = float(updates_per_transition)
        if publish_every is not None:
            self.publish_every = int(publish_every)
        if enabled is not None:
            self.enabled = bool(enabled)
        self._wake.set()

    def rebase(self, checkpoint: Checkpoint) -> concurrent.futures.Future[Snapshot]:
        """Replace the base model; resolves with the published snapshot, or the error."""
        return self._command(_Command("rebase", concurrent.futures.Future(), checkpoint))

    def export(self) -> concurrent.futures.Future[Export]:
        """Copy the current private weights and buffers (for POST /v1/checkpoints)."""
        return self._command(_Command("export", concurrent.futures.Future()))

    def _command(self, cmd: _Command) -> concurrent.futures.Future[Any]:
        if not self.alive:
            cmd.future.set_exception(RuntimeError(
                f"the learner is not running (state {self.state}"
                + (f", last error: {self.last_error})" if self.last_error else ")")))
            return cmd.future
        self._commands.put(cmd)
        self._wake.set()
        return cmd.future

    def status(self) -> dict[str, Any]:
        safe, unsafe = self.buffer_sizes
        state = self.state
        if state in ("running", "paused"):
            state = "running" if self.enabled else "paused"
        return {
            "state": state,
            "learning_enabled": self.enabled,
            "updates_per_transition": self.updates_per_transition,
            "publish_every": self.publish_every,
            "transitions_logged": self.log.count,
            "last_seq": self.log.last_seq,
            "learner_seq": self.seq,
            "transitions_seen": self.transitions_seen,
            "updates": self.updates,
            "pending_updates": int(self.pending),
            "buffer_safe": safe,
            "buffer_unsafe": unsafe,
            "last_loss": self.last_loss,
            "model_version": self.store.version,
            "last_error": self.last_error,
            "quarantined": self.log.quarantined,
            "last_quarantine": self.quarantined_last,
        }

    # -- the learner thread
    def _run(self) -> None:
        import torch

        # Tiny networks: one thread is fastest, and on a busy machine a spinning OpenMP
        # pool makes an update many times slower. With OpenMP (the CPU wheels) the
        # setting is per thread, so this sizes the learner's pool only.
        torch.set_num_threads(self.settings.compute_threads)
        _lower_thread_priority(self.settings.learner_nice)
        reader = self.log.reader()
        try:
            assert self._base is not None
            try:
                self._load(self._base, reader, publish=False)
            finally:
                self._loaded.set()  # also on failure: start() must not hang
            while not self._stop.is_set():
                self._wake.clear()  # before looking, so a commit after the look wakes us
                self._idle.clear()  # before `seq` can move
                self._run_commands(reader)
                fed = self._feed(reader)
                if self._train():
                    continue
                if not self.enabled and self._since_publish:
                    self._publish()  # pausing shows every update made so far
                if fed == 0:
                    self._idle.set()
                    self._wake.wait(timeout=1.0)
        except Exception as e:  # keep serving queries; report why learning stopped
            log.exception("online learner failed")
            self.last_error = f"{type(e).__name__}: {e}"
            self.state = "failed"
        else:
            self.state = "stopped"
        finally:
            reader.close()
            while True:  # nobody will answer these any more
                try:
                    cmd = self._commands.get_nowait()
                except queue.Empty:
                    break
                cmd.future.set_exception(RuntimeError("the learner stopped"))

    def _load(self, checkpoint: Checkpoint, reader: LogReader, publish: bool) -> Snapshot | None:
        """Fresh OnlineEstimator from the checkpoint + the newest log rows; swap it in."""
        self.state = "replaying"
        oe = OnlineEstimator(checkpoint, self.config)
        monitor = checkpoint.spec.monitor
        unsafe = [monitor.index(name) for name in monitor.unsafe_locations]
        covered = self._covered_seq(checkpoint)
        rows, upto = reader.newest(self.config.buffer_capacity, unsafe, after_seq=covered)
        if len(rows):
            self._add(oe, rows, rows.seqs)
        seen = reader.count_upto(upto)
        self._oe, self._base = oe, checkpoint
        self.seq, self.transitions_seen = upto, int(seen)
        self.updates, self.pending, self._since_publish = 0, 0.0, 0
        self.buffer_sizes = oe.buffer_sizes
        self.last_loss = None
        log.info("learner loaded base", extra={
            "base_sha256": checkpoint.sha256, "replayed": len(rows), "upto_seq": upto,
            "covered_by_core": covered,
            "buffer_safe": oe.buffer_sizes[0], "buffer_unsafe": oe.buffer_sizes[1]})
        self.state = "running"
        if publish:
            return self.store.publish_checkpoint(checkpoint)
        return None

    def _covered_seq(self, checkpoint: Checkpoint) -> int:
        """Log rows that the checkpoint's replay core already stands for (seq <= this).

        A checkpoint this service wrote from this very log (same log id),
        with its buffers saved whole in the replay core, records the last
        sequence number they had taken in: replaying those rows again would
        put them into the buffers twice, next to their copies in the core. A
        truncated core or any other checkpoint covers none (the newest rows
        are replayed; with a truncated core some may then be there twice,
        which is better than losing the ones the core left out).
        """
        extra = checkpoint.meta.provenance.model_extra or {}
        last_seq = extra.get("last_seq")
        if (extra.get("log_id") == self.log.log_id and extra.get("replay_core_complete") is True
                and type(last_seq) is int and last_seq > 0):
            return last_seq
        return 0

    def _add(self, oe: OnlineEstimator, rows: Rows | TransitionBatch,
             seqs: np.ndarray | None = None) -> None:
        """Screened rows into the buffers; the others are quarantined by sequence number."""
        keep, reason = self._screen(oe, rows)
        if reason is not None:
            bad = np.flatnonzero(~keep)
            if seqs is not None:
                self._quarantine([int(q) for q in seqs[bad]], reason)
            log.warning("quarantined %d transition(s): %s", bad.size, reason)
        if not keep.any():
            return
        take = (lambda a: a) if keep.all() else (lambda a: a[keep])
        oe.add_transitions(take(rows.states).astype(np.float32), take(rows.locations),
                           take(rows.actions), take(rows.next_states).astype(np.float32),
                           take(rows.next_locations))

    def _screen(self, oe: OnlineEstimator, rows: Rows | TransitionBatch
                ) -> tuple[np.ndarray, str | None]:
        """Which rows may be trained on: (n,) bool, and why the others may not.

        A row is refused when it is out of the model's domain (logs from before
        the ingest check may hold such rows) or when the current network's
        eq. 11 loss on it is not finite: one such row in a minibatch would turn
        the weights into NaN for good.
        """
        import torch

        from trainer.estimator import SafetyBatch, encode_inputs_torch, estimator_loss

        with torch.inference_mode():
            broken = not bool(torch.isfinite(oe.net.flat).all())
        if broken:  # the network, not the data: judge the rows with the last good weights
            log.warning("online weights not finite: back to the last good weights")
            self._restore_good(oe)
        spec = oe.spec
        domain = spec.domain
        keep = np.ones(len(rows), dtype=bool)
        for states, locs in ((rows.states, rows.locations),
                             (rows.next_states, rows.next_locations)):
            keep &= np.isfinite(states).all(axis=1)
            outside = domain.outside(np.where(np.isfinite(states), states, 0.0), locs)
            if outside is not None:
                keep &= ~outside
        if not keep.all():
            return keep, "out of the model's domain"
        scales = torch.as_tensor(spec.scales(), dtype=torch.float32)
        n_loc = spec.n_locations

        def enc(states: np.ndarray, locs: np.ndarray) -> torch.Tensor:
            return encode_inputs_torch(torch.as_tensor(states, dtype=torch.float32),
                                       torch.as_tensor(locs, dtype=torch.int64), scales,
                                       n_loc)[None]

        with torch.inference_mode():
            g = torch.as_tensor(spec.monitor.outputs_of(rows.next_locations),
                                dtype=torch.float32)[None]
            batch = SafetyBatch(enc(rows.states, rows.locations),
                                torch.as_tensor(rows.actions, dtype=torch.int64)[None], g,
                                enc(rows.next_states, rows.next_locations))
            if bool(torch.isfinite(estimator_loss(oe.net, batch, oe.config.rule)).all()):
                return keep, None
            q = torch.cat([oe.net(batch.inputs), oe.net(batch.next_inputs)], dim=-1)[0]
            keep &= torch.isfinite(q).all(dim=-1).numpy()
        if keep.all():  # the loss is not finite, yet no row alone: refuse the batch
            keep[:] = False
        return keep, "the online loss on it is not finite"

    def _quarantine(self, seqs: list[int], reason: str) -> None:
        if not seqs:
            return
        fut = self.log.quarantine(seqs, reason)
        try:
            fut.result(timeout=60.0)
            self.log.quarantined += len(seqs)
        except Exception as e:  # the rows stay out of the buffers of this process anyway
            log.warning("could not record the quarantine of %d row(s): %s", len(seqs), e)
        self.quarantined_last = f"{len(seqs)} transition(s) (seq {seqs[0]}..{seqs[-1]}): " \
            f"{reason}"

    def _run_commands(self, reader: LogReader) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                if cmd.kind == "rebase":
                    assert cmd.checkpoint is not None
                    cmd.future.set_result(self._load(cmd.checkpoint, reader, publish=True))
                elif cmd.kind == "export":
                    cmd.future.set_result(self._export())
                else:  # pragma: no cover
                    raise ValueError(f"unknown learner command {cmd.kind!r}")
            except Exception as e:
                log.warning("learner command %s failed: %s", cmd.kind, e)
                self.state = "running"
                cmd.future.set_exception(e)

    def _export(self) -> Export:
        oe, base = self._oe, self._base
        assert oe is not None and base is not None
        # Updates made since the last publication are published first: a written
        # checkpoint is exactly the version it reports (and that version serves it).
        version = self._publish().version if self._since_publish else self.store.version
        core = oe.replay_core(self.settings.replay_core_size)
        complete = (len(core.safe["actions"]), len(core.unsafe["actions"])) == oe.buffer_sizes
        return Export(base=base, layers=oe.layers(), activation=oe.activation,
                      replay_core=core, core_complete=complete,
                      updates=oe.updates, transitions_seen=self.transitions_seen,
                      last_seq=self.seq, log_id=self.log.log_id, model_version=version)

    def _feed(self, reader: LogReader) -> int:
        """New transitions into the buffers: handed over if they continue, else from the log."""
        assert self._oe is not None
        handed = self._handoff.take(self.seq, TAIL_ROWS)
        if handed:
            n = sum(len(b) for b in handed)
            # One add for all (a call has a fixed cost however few rows: a backlog of
            # one-transition batches would otherwise hold the learner for a long time).
            self._add(self._oe, TransitionBatch.concat(handed),
                      np.arange(self.seq + 1, self.seq + n + 1))
            last_seq = self.seq + n
        else:
            rows = reader.after(self.seq, TAIL_ROWS)
            n = len(rows)
            if n:
                self._add(self._oe, rows, rows.seqs)
                last_seq = rows.last_seq
        if n:
            if self.enabled:  # owed before `seq` moves: a status read never sees fed-but-unowed
                owed = self.pending + n * self.updates_per_transition
                self.pending = min(owed, float(self.settings.max_pending_updates))
            self.transitions_seen += n
            self.buffer_sizes = self._oe.buffer_sizes
            self.seq = last_seq
        return n

    def _train(self) -> bool:
        """Pay up to one chunk of owed updates; False when there is nothing to do."""
        if not self.enabled or self.pending < 1.0:
            return False
        oe = self._oe
        assert oe is not None
        # Never step past a publication point: a version every `publish_every` updates.
        k = min(int(self.pending), self.settings.learner_chunk,
                max(1, self.publish_every - self._since_publish))
        loss = oe.update(k)
        if not math.isfinite(loss):
            if oe.buffer_sizes == (0, 0):  # empty buffers: nothing to learn from
                self.pending = 0.0
                return False
            # Diverged: these weights are never published. Go back to the last good ones
            # (the last published, or the base) with a fresh optimizer, and go on; only a
            # divergence again and again, with nothing good in between, stops learning.
            self.divergences += 1
            if self.divergences > MAX_DIVERGENCES:
                raise FloatingPointError(
                    f"the online loss became non-finite {self.divergences} times in a row; "
                    "learning stopped and the last published model keeps serving "
                    "(POST /v1/learner {\"restart\": true} starts again)")
            log.warning("online loss not finite: back to the last good weights")
            self._restore_good(oe)
            return True
        self.divergences = 0
        self.pending -= k
        self.last_loss = loss
        self._since_publish += k
        if self._since_publish >= self.publish_every:
            self._publish()
        # After the publication: a status that shows these updates shows their version too.
        self.updates = oe.updates
        self.total_updates += k
        return True

    def _restore_good(self, oe: OnlineEstimator) -> None:
        """The last published weights (or the base's) and a fresh optimizer."""
        import torch

        from trainer.nets import make_adam

        snap = self.store.current
        assert self._base is not None
        layers = snap.estimator.layers if snap is not None else self._base.layers
        with torch.inference_mode():
            oe.net.load_member_arrays(0, layers)
            oe.optimizer = make_adam(oe.net, self.config.lr)

    def _publish(self) -> Snapshot:
        oe, base = self._oe, self._base
        assert oe is not None and base is not None
        est = Estimator(base.spec, oe.layers(), oe.activation, base.meta.mask_threshold,
                        base.meta.mask_margin)
        self._since_publish = 0
        snap = self.store.publish(est, base.meta, base.path, base.sha256, oe.updates,
                                  self.transitions_seen)
        log.debug("published model", extra={"model_version": snap.version,
                                             "updates": oe.updates})
        return snap
