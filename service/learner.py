"""The online learner: tails the durable log, trains a private copy, publishes snapshots.

It runs on its own thread, off the request path, and is the only owner of
its `OnlineEstimator` (trainer.online: the double buffer U_s / U_v sampled
1:1 and the same eq. 11-12 update the offline trainer runs). Requests talk
to it only through plain attributes (rate, pause) and a command queue
(reload, export for a checkpoint); queries read the published snapshot in
the `ModelStore` and never touch the learner.

Feeding (`service.feed`): committed batches reach the buffers in sequence
order, from the log writer's handoff or, where it has a gap, from the log;
screened rows only, the rest quarantined. Each logged transition adds
`updates_per_transition` owed updates (capped by `max_pending_updates`);
the learner pays them in chunks of `learner_chunk` and publishes a new
snapshot every `publish_every` updates. While paused it still feeds the
buffers but owes nothing, so resuming does not start with a burst.

(Re)basing: on start and on reload the learner builds a fresh
`OnlineEstimator` from the checkpoint, whose replay core seeds the buffers
(so a stream of only-safe transitions cannot wash out the unsafe set learned
offline), then replays the newest log rows on top: a restart, even after
`kill -9`, starts from buffers holding every acknowledged transition that
still fits. The replayed rows owe their updates again, so what online
learning had blocked beyond the base is learned back from them. Online weights
themselves are not persisted implicitly: write a checkpoint
(POST /v1/checkpoints) to keep them.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import os
import queue
import sys
import threading
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from service.feed import Feed
from service.log_reader import LogReader
from service.log_schema import FORGOTTEN
from service.model_store import ModelStore, Snapshot
from service.settings import ENV_PREFIX, Settings
from service.transition_log import Committed, TransitionLog
from trainer.checkpoint import CalibrationRecord, Checkpoint, Floor, ReplayCore
from trainer.estimator import Estimator
from trainer.limits import BLOCK_EVERY_ACTION
from trainer.online import OnlineConfig, OnlineEstimator

log = logging.getLogger(__name__)

MAX_DIVERGENCES = 3
"""Non-finite losses in a row (each undone) before the learner gives up as failed."""


COMMAND_TIMEOUT_S = 60.0
"""How long a reload on a learner that was restarted beside it waits for its answer (a
command that reaches a thread on its way out is never answered)."""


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


class LearnerNotRunning(RuntimeError):
    """A command sent to a learner that has stopped or failed: nobody will carry it out."""


@dataclass(frozen=True)
class Export:
    """The learner's private weights and buffers at one moment, for a checkpoint."""

    base: Checkpoint
    layers: list[tuple[np.ndarray, np.ndarray]]
    activation: str
    replay_core: ReplayCore
    floors: list[Floor]
    """What the served values never exceed (`Estimator.floors`): a checkpoint written with
    them serves exactly what this version serves."""
    floor_sources: list[str | None]
    """The sha256 of the checkpoint each floor came from."""
    calibration: CalibrationRecord | None
    """What vouches for the weights, where they are the loaded checkpoint's own (it serves
    itself until the first publication); None for online weights (their floors vouch)."""
    updates: int
    transitions_seen: int
    last_seq: int
    log_id: str
    core_complete: bool
    """The replay core holds every transition of the buffers (none cut by its size)."""
    forgets_applied: int
    """The number of the last forget the weights and buffers leave out (`LogReader.forgets`
    when the learner last loaded its base): a checkpoint of them records it."""
    model_version: int
    """The published version that serves exactly these weights."""


class NotForgotten(ValueError):
    """A forget that does not fit the log or the base (nothing was recorded); says why."""


class RelearnFailed(RuntimeError):
    """The rows were forgotten (recorded for good), but the base could not be relearned
    without them: the learner stops (failed), since all it holds learned from them; says
    why."""


class ForgetUnconfirmed(RuntimeError):
    """The log did not say in time whether it recorded a forget (it may yet): the learner
    has not relearned; says what to do."""


class LearnedFromForgotten(ValueError):
    """A checkpoint written from this log before some of the rows it learned from were
    forgotten: loading it would serve and train on them again; says which, and what to
    load instead (`WAY_OUT`: a restart cannot help, whether it is the base or the start
    checkpoint)."""

    WAY_OUT = ("reload one that did not learn from them (POST /v1/model/reload): one "
               "written after the forget, or one not written from this log, such as "
               "bundled:default")


RESTART = 'POST /v1/learner {"restart": true}'
"""The way out of a learner failure that a fresh start of the learner may mend."""


def out_of_memory(e: BaseException) -> bool:
    """A failure to allocate: Python's MemoryError, or torch's allocator refusing (a
    RuntimeError: "DefaultCPUAllocator: can't allocate memory")."""
    return isinstance(e, MemoryError) or (
        isinstance(e, RuntimeError) and any(
            words in str(e) for words in ("can't allocate memory", "out of memory",
                                          "Cannot allocate memory")))


def way_out(e: BaseException, settings: Settings) -> str:
    """What mends a learner failure `e`: readiness and the refused queries say it. A
    restart only where it may help: the base that learned from forgotten rows is refused
    again, and the buffers are allocated again at the same size."""
    if isinstance(e, LearnedFromForgotten):
        return LearnedFromForgotten.WAY_OUT
    if out_of_memory(e):
        # The buffers are allocated whole at the start, a minibatch at each update: either
        # may be what did not fit, and the error does not say which.
        return (f"its buffers ({ENV_PREFIX}LEARNER_BUFFER={settings.learner_buffer} rows "
                f"each of U_s and U_v), its minibatch ({ENV_PREFIX}LEARNER_BATCH="
                f"{settings.learner_batch}) and networks did not fit in memory, and a restart "
                f"allocates them again: lower {ENV_PREFIX}LEARNER_BUFFER or "
                f"{ENV_PREFIX}LEARNER_BATCH, or give the process more memory, and start the "
                "service again")
    return RESTART


@dataclass(frozen=True)
class Forgotten:
    """What a forget did: the logged rows of the range, quarantined for every model, and
    the snapshot that serves the base relearned without them."""

    rows: int
    snapshot: Snapshot


@dataclass(frozen=True)
class ForgetRange:
    first_seq: int
    last_seq: int
    reason: str


@dataclass
class _Command:
    kind: str
    future: concurrent.futures.Future[Any]
    checkpoint: Checkpoint | None = None
    forget: ForgetRange | None = None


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
        self.way_out = RESTART
        """What mends the last failure (`way_out`), said with `last_error`."""
        self.divergences = 0
        self.recovering = False
        """Between a restart after a failure and the load that publishes its base: the
        version still current is the failed run's (`Service.cannot_vouch` refuses it)."""

        self._base: Checkpoint | None = None
        self._forgets_applied = 0
        """The number of the last forget the current weights and buffers leave out."""
        self._base_estimator: Estimator | None = None
        self._oe: OnlineEstimator | None = None
        self._since_publish = 0
        self._serving_base = True
        """Whether the version serving is the loaded checkpoint itself (nothing published
        from the online weights since the load: `_export`)."""
        self._commands: queue.SimpleQueue[_Command] = queue.SimpleQueue()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._loaded = threading.Event()
        self._idle = threading.Event()
        """Set while the learner waits with nothing to feed and nothing owed."""
        self._thread: threading.Thread | None = None
        self._loaded_snapshot: Snapshot | None = None
        self._restarting = threading.Lock()
        """Held by a restart, so that two (a reload and a restart, say) start one thread."""
        self._leaving = threading.Lock()
        """Held over a command's look at the learner and its place in the queue, and over
        the thread's last state change and last look at the queue (`_leave`): a command
        is queued before that look, which answers it, or sees the state and is refused."""
        self._feed = Feed(transition_log, self._restore_good)
        transition_log.add_listener(self._on_commit)

    def _on_commit(self, committed: list[Committed]) -> None:
        self._feed.on_commit(committed)  # on the log's writer thread
        self._wake.set()

    # -- called from request handlers / lifespan
    def start(self, checkpoint: Checkpoint, timeout: float = 300.0) -> None:
        """Start the learner and wait until it has replayed the log.

        Rows logged before the replay owe their updates once the replay is done
        (`_load`); waiting here means every transition acknowledged once the
        service is up goes through `_feed` and owes its updates (a post racing
        the replay could otherwise be absorbed silently).
        """
        self._start(checkpoint, timeout, publish=False)

    def _start(self, checkpoint: Checkpoint, timeout: float, publish: bool) -> Snapshot | None:
        """The learner thread on `checkpoint` + the log. With `publish` it serves the
        checkpoint once loaded and returns the snapshot (LearnerNotRunning if the load
        failed, TimeoutError while it still replays); without, it returns None."""
        if self._base is None:
            self._base = checkpoint  # the base until a load succeeds (`_load`)
        self._loaded_snapshot = None
        self._load_error: LearnedFromForgotten | None = None
        self.state = "starting"  # not "failed": the new thread takes commands
        self._thread = threading.Thread(target=self._run, args=(checkpoint, publish),
                                        name="online-learner", daemon=True)
        self._thread.start()
        if not self._loaded.wait(timeout):
            log.warning("learner still replaying the log after %.0f s; serving anyway", timeout)
            if publish:  # it serves the checkpoint once loaded: nothing to ask it again
                raise TimeoutError(f"the learner is still replaying the log after "
                                   f"{timeout:.0f} s; the checkpoint serves once it is done")
        elif publish and self._loaded_snapshot is None:
            self._thread.join(30.0)  # the load failed: the thread is on its way out
            if self._load_error is not None:
                raise self._load_error
            raise LearnerNotRunning(f"the learner could not start on it: {self.last_error}")
        return self._loaded_snapshot

    def restart(self, timeout: float = 300.0, checkpoint: Checkpoint | None = None
                ) -> Snapshot | None:
        """Start a learner that failed (or stopped) again: its base checkpoint plus the log,
        or `checkpoint` as the new base, served once loaded as a new version (its snapshot
        is returned; LearnerNotRunning, with the reason, if it does not load; TimeoutError
        while it still replays). The base serves, not the failed run's last weights: the
        fresh learner holds the base's, and a checkpoint written next must be what serves.

        Quarantined rows are skipped on the replay. A running learner is left alone (None).
        """
        with self._restarting:
            if self.state in ("failed", "stopped") and self._thread is not None:
                self._thread.join(30.0)  # it may still be on its way out
            if self.alive:
                return None
            self._stop.clear()
            self._loaded.clear()
            # The failed run's last version serves until the load publishes the base: what
            # it learned may be why it failed (a relearn after a forget that failed).
            self.recovering = self.recovering or self.state == "failed"
            self.last_error, self.divergences, self.way_out = None, 0, RESTART
            self._feed.reset()  # what it held is in the log: the replay reads it
            assert self._base is not None
            return self._start(checkpoint or self._base, timeout, publish=True)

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
        """Replace the base model; resolves with the published snapshot, or the error.

        A learner that failed starts again on the new base: a reload is a way out of a
        failure, as a restart is (one whose cause is in the base or its replay). One that
        stopped (the service is closing) is not started again.
        """
        # "failed" is said before the thread has ended (it is still on its way out): such a
        # learner takes no command, and `restart` waits for it to end.
        if self._thread is None or self.state != "failed":
            return self._command(_Command("rebase", concurrent.futures.Future(), checkpoint))
        future: concurrent.futures.Future[Snapshot] = concurrent.futures.Future()

        def again() -> None:
            if not future.set_running_or_notify_cancel():  # withdrawn before it started
                return
            try:
                snap = self.restart(checkpoint=checkpoint)  # raises if it does not load
                if snap is None:  # running again: another reload or restart got there first
                    snap = self._command(_Command("rebase", concurrent.futures.Future(),
                                                  checkpoint)).result(COMMAND_TIMEOUT_S)
                future.set_result(snap)
            except Exception as e:
                future.set_exception(e)

        threading.Thread(target=again, name="learner-restart", daemon=True).start()
        return future

    def forget(self, first_seq: int, last_seq: int, reason: str
               ) -> concurrent.futures.Future[Forgotten]:
        """Quarantine the logged rows first_seq..last_seq for every model and relearn from
        the base without them (its replay core plus the rest of the log, as a reload of the
        same checkpoint): the online weights that learned from them are dropped at once.

        Carried out on the learner thread between updates, so no reload comes in between
        the check, the record and the relearn. NotForgotten (nothing recorded) for a range
        beyond the log, or one the base's replay core holds (a checkpoint this service
        wrote from the log): no replay can leave those rows out of the buffers.
        """
        return self._command(_Command("forget", concurrent.futures.Future(),
                                      forget=ForgetRange(first_seq, last_seq, reason)))

    def export(self) -> concurrent.futures.Future[Export]:
        """Copy the current private weights and buffers (for POST /v1/checkpoints)."""
        return self._command(_Command("export", concurrent.futures.Future()))

    def _not_running(self) -> LearnerNotRunning:
        return LearnerNotRunning(f"the learner is not running (state {self.state}"
                                 + (f", last error: {self.last_error})" if self.last_error
                                    else ")"))

    def _command(self, cmd: _Command) -> concurrent.futures.Future[Any]:
        with self._leaving:  # queued before the thread's last look at the queue, or refused
            # A thread on its way out (failed or stopped, not yet ended) takes no command.
            if not self.alive or self.state in ("failed", "stopped"):
                cmd.future.set_exception(self._not_running())
                return cmd.future
            self._commands.put(cmd)
        self._wake.set()
        return cmd.future

    def _leave(self, outcome: str) -> None:
        """The learner thread's last act: say how it ended and answer every command still
        queued "not running" (under `_leaving`, so none is queued after this look)."""
        with self._leaving:
            self.state = outcome
            while True:
                try:
                    cmd = self._commands.get_nowait()
                except queue.Empty:
                    return
                if cmd.future.set_running_or_notify_cancel():  # unless withdrawn
                    cmd.future.set_exception(self._not_running())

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
            "last_quarantine": self._feed.quarantined_last,
        }

    # -- the learner thread
    def _run(self, checkpoint: Checkpoint, publish: bool) -> None:
        outcome = "failed"
        reader: LogReader | None = None
        try:
            try:  # everything of the start inside: a thread that dies says so (`_leave`)
                import torch

                # Tiny networks: one thread is fastest, and on a busy machine a spinning
                # OpenMP pool makes an update many times slower. With OpenMP (the CPU
                # wheels) the setting is per thread, so this sizes the learner's pool only.
                torch.set_num_threads(self.settings.compute_threads)
                _lower_thread_priority(self.settings.learner_nice)
                reader = self.log.reader()
                self._loaded_snapshot = self._load(checkpoint, reader, publish=publish)
            except Exception as e:
                if isinstance(e, LearnedFromForgotten):  # `_start` says it as it is (a 409)
                    self._load_error = e
                # Failed before it says "loaded": the start it lets go on must find it
                # failed (`Service.cannot_vouch`), not still replaying, while it leaves.
                self._failed(e)
                raise
            finally:
                self._loaded.set()  # also on failure: start() must not hang
            assert reader is not None
            while not self._stop.is_set():
                self._wake.clear()  # before looking, so a commit after the look wakes us
                self._idle.clear()  # before `seq` can move
                self._run_commands(reader)
                fed = self._take_in(reader)
                if self._train():
                    continue
                if not self.enabled and self._since_publish:
                    self._publish()  # pausing shows every update made so far
                if fed == 0:
                    self._idle.set()
                    self._wake.wait(timeout=1.0)
        except Exception as e:  # report why learning stopped (`Service.cannot_vouch`)
            log.exception("online learner failed")
            self._failed(e)
        else:
            outcome = "stopped"
        finally:
            if reader is not None:
                reader.close()
            self._leave(outcome)  # nobody will answer queued commands any more

    def _failed(self, e: Exception) -> None:
        """Say why learning stopped, and what mends it: mask queries are refused with it
        from now on."""
        self.way_out = way_out(e, self.settings)
        self.last_error, self.state = f"{type(e).__name__}: {e}", "failed"

    def _load(self, checkpoint: Checkpoint, reader: LogReader, publish: bool) -> Snapshot | None:
        """Fresh OnlineEstimator from the checkpoint + the newest log rows; swap it in.

        Everything that can fail comes before the swap: a load that fails leaves the
        learner on its old base and weights, serving what it served (a reload answered
        "not loaded" must not take effect later through the next publish)."""
        self.state = "replaying"
        self._refuse_what_learned_from_forgotten(checkpoint, reader)
        oe = OnlineEstimator(checkpoint, self.config)
        replayed, upto, seen, covered = self._feed.replay(oe, reader, checkpoint,
                                                          self.config.buffer_capacity)
        base_estimator = checkpoint.estimator()  # what `_served` builds on
        snap = self.store.publish_checkpoint(checkpoint) if publish else None
        self.recovering = self.recovering and snap is None
        self._oe, self._base, self._base_estimator = oe, checkpoint, base_estimator
        # Forgets come only from this thread (`_forget`), so none came during the replay.
        self._forgets_applied = reader.forgets()
        # The replayed rows owe their updates again: the online weights learned from them
        # died with the last process (they live in memory), and what they had blocked
        # beyond the base (after a logged fall, say) is to be learned again. Owed before
        # `seq` moves, as in `_take_in`; a paused learner owes nothing, as for new rows.
        self.updates, self._since_publish, self.pending = 0, 0, 0.0
        self._serving_base = True  # published above, or by the service before the start
        self._owe(replayed)
        self.seq, self.transitions_seen = upto, int(seen)
        self.buffer_sizes = oe.buffer_sizes
        self.last_loss = None
        log.info("learner loaded base", extra={
            "base_sha256": checkpoint.sha256, "replayed": replayed, "upto_seq": upto,
            "covered_by_core": covered, "rule": asdict(oe.rule),
            "reservoir": oe.reservoir,
            "buffer_safe": oe.buffer_sizes[0], "buffer_unsafe": oe.buffer_sizes[1]})
        self.state = "running"
        return snap

    def _run_commands(self, reader: LogReader) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            if not cmd.future.set_running_or_notify_cancel():  # its caller withdrew it
                log.info("learner command %s withdrawn before it ran", cmd.kind)
                continue
            try:
                if cmd.kind == "rebase":
                    assert cmd.checkpoint is not None
                    cmd.future.set_result(self._load(cmd.checkpoint, reader, publish=True))
                elif cmd.kind == "forget":
                    assert cmd.forget is not None
                    cmd.future.set_result(self._forget(reader, cmd.forget))
                elif cmd.kind == "export":
                    cmd.future.set_result(self._export())
                else:  # pragma: no cover
                    raise ValueError(f"unknown learner command {cmd.kind!r}")
            except Exception as e:
                log.warning("learner command %s failed: %s", cmd.kind, e)
                if isinstance(e, RelearnFailed):  # what it holds learned from forgotten rows
                    # Failed before the answer goes out: from then on the mask queries are
                    # refused (`Service.cannot_vouch`), as the answer says.
                    self._failed(e)
                    cmd.future.set_exception(e)
                    raise  # the thread ends: `_run` says why
                cmd.future.set_exception(e)
                self.state = "running"

    def _refuse_what_learned_from_forgotten(self, checkpoint: Checkpoint, reader: LogReader
                                             ) -> None:
        """LearnedFromForgotten for a checkpoint written from this log that learned from
        rows forgotten after it was written (its weights, and its replay core, hold them:
        no replay can take them out)."""
        learned, applied = self._feed.learned_from(checkpoint)
        n, low, high = reader.forgotten_since(applied, learned)
        if n:
            raise LearnedFromForgotten(
                f"checkpoint {checkpoint.path.name if checkpoint.path else '(unnamed)'} was "
                f"written from this log through seq {learned}, before {n} of the rows it "
                f"learned from (seq {low}..{high}) were forgotten: its weights and its "
                f"replay core hold them")

    def _forget(self, reader: LogReader, f: ForgetRange) -> Forgotten:
        base = self._base
        assert base is not None
        logged = self.log.last_seq
        if f.last_seq > logged:
            raise NotForgotten(f"last_seq {f.last_seq} is beyond the log, whose last sequence "
                               f"number is {logged}: only logged rows can be forgotten")
        learned, _ = self._feed.learned_from(base)
        if learned >= f.first_seq and reader.count_clean(
                f.first_seq, min(f.last_seq, learned)):
            raise NotForgotten(
                f"the base checkpoint was written by this service from this log through seq "
                f"{learned}: its weights learned from rows of the range, and its replay core "
                f"may hold them, which no replay can leave out. Reload the start "
                f"checkpoint, or one written before seq {f.first_seq}, then forget them")
        rows = reader.count_between(f.first_seq, f.last_seq)
        try:
            self.log.forget(f.first_seq, f.last_seq, f.reason).result(timeout=60.0)
        except TimeoutError:  # not the route's own wait (`wait_for`): the log's
            raise ForgetUnconfirmed(
                "the log did not record the forget within 60 s and may still record it; "
                "the learner has not relearned, so the version serving may have learned "
                "from the range: forget it again (a repeat is harmless)") from None
        self.log.quarantined = reader.quarantined()
        self._feed.quarantined_last = (f"{rows} transition(s) (seq {f.first_seq}.."
                                       f"{f.last_seq}): {FORGOTTEN}{f.reason}")
        log.warning("forgot %d transition(s) (seq %d..%d): %s; relearning from the base",
                    rows, f.first_seq, f.last_seq, f.reason)
        try:
            snap = self._load(base, reader, publish=True)
        except Exception as e:
            raise RelearnFailed(
                f"forgot {rows} transition(s) (seq {f.first_seq}..{f.last_seq}: no replay "
                f"trains on them again), but could not relearn the base without them: {e}. "
                f"The learner stops, since what it holds learned from them, and the mask "
                f"queries are refused until it runs again (POST /v1/learner "
                f'{{"restart": true}} relearns without them)') from e
        assert snap is not None
        return Forgotten(rows, snap)

    def _export(self) -> Export:
        """The version serving now, as a checkpoint: a written file is exactly the version
        it reports. Updates made since the last publication are published first. Where
        nothing was published since the load, the loaded checkpoint itself serves (its own
        weights, floors and calibration, whatever the online weights became since: a
        divergence undone, say), and that is what is written."""
        oe, base = self._oe, self._base
        assert oe is not None and base is not None
        snap = self._publish() if self._since_publish else self.store.current
        assert snap is not None
        core = oe.replay_core(self.settings.replay_core_size)
        complete = (len(core.safe), len(core.unsafe)) == oe.buffer_sizes
        served = snap.estimator
        floors = served.floors()
        # Outermost first: an online version's floor is the base, then the floors the base
        # already served under; the base serving itself has only its own.
        sources = [*([] if self._serving_base else [base.sha256]),
                   *(f.source_sha256 for f in base.meta.floors)][:len(floors)]
        return Export(base=base, layers=served.layers, activation=served.activation,
                      floors=floors, floor_sources=sources,
                      calibration=base.meta.calibration if self._serving_base else None,
                      replay_core=core, core_complete=complete,
                      updates=0 if self._serving_base else oe.updates,
                      transitions_seen=self.transitions_seen,
                      last_seq=self.seq, log_id=self.log.log_id, model_version=snap.version,
                      forgets_applied=self._forgets_applied)

    def _take_in(self, reader: LogReader) -> int:
        """Feed new transitions into the buffers and owe their updates; returns how many."""
        assert self._oe is not None
        n, last_seq, kept = self._feed.next(self._oe, reader, self.seq)
        if n:
            self._owe(n)  # before `seq` moves: a status read never sees fed-but-unowed
            self.transitions_seen += kept
            self.buffer_sizes = self._oe.buffer_sizes
            self.seq = last_seq
        return n

    def _owe(self, n: int) -> None:
        """The updates n transitions fed owe: `updates_per_transition` each, capped by
        `max_pending_updates`; nothing while paused (resuming starts without a burst)."""
        if self.enabled:
            owed = self.pending + n * self.updates_per_transition
            self.pending = min(owed, float(self.settings.max_pending_updates))

    def _train(self) -> bool:
        """Pay up to one chunk of owed updates; False when there is nothing to do."""
        if not self.enabled or self.pending < 1.0:
            return False
        oe = self._oe
        assert oe is not None
        # Never step past a publication point: a version every `publish_every` updates.
        k = min(int(self.pending), self.settings.learner_chunk,
                max(1, self.publish_every - self._since_publish))
        loss = oe.update(k, stop=self._stop.is_set)
        if self._stop.is_set():
            # Stopping: the steps made of this chunk are never published (online weights
            # end with the process). Before, a stop waited for the whole chunk: with a large
            # minibatch, for longer than any runtime's grace before its SIGKILL.
            return True
        # The loss reported is the last step's before its update: the step itself may
        # still have turned the weights non-finite, and such weights are never published.
        if not (math.isfinite(loss) and oe.finite()):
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
                    "learning stopped, and mask queries are refused until it runs again "
                    "(POST /v1/learner {\"restart\": true} or a reload starts it)")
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

    def _served(self, layers: list[tuple[np.ndarray, np.ndarray]]) -> Estimator:
        """The estimator that serves online weights: tighten-only (the default) on a base
        that vouches for its mask, at the base's threshold and margin and never above the
        base's values, because nothing recalibrates the online weights before they serve.

        Otherwise (`ONLINE_PUBLISH=replace`, or a base nothing vouches for: `init`, a failed
        calibration, no record) nothing vouches for the online network alone, so it serves
        every action blocked, as the checkpoint `POST /v1/checkpoints` writes of it does
        (`Checkpoint.vouches`); a query may pass its own threshold, and `calibrate` on a
        written checkpoint is what lets it serve.
        """
        assert self._base is not None and self._base_estimator is not None
        base = self._base_estimator
        if self._vouched():
            return base.tightened(layers)
        return Estimator(base.spec, layers, base.activation, BLOCK_EVERY_ACTION, base.margin,
                         domain=base.domain)

    def _vouched(self) -> bool:
        """Whether the base vouches for what the online weights serve (`_served`)."""
        assert self._base is not None
        return self.settings.online_publish == "tighten" and self._base.vouches

    def _publish(self) -> Snapshot:
        oe, base = self._oe, self._base
        assert oe is not None and base is not None
        if not oe.finite():  # an invariant (`_train` undoes a divergence at once), checked
            # where breaking it would serve NaN weights
            raise FloatingPointError("the online weights are not finite: not published")
        # Tighten-only (the default): the calibrated base stays an upper bound on the served
        # values, since nothing recalibrates the online weights before they serve.
        est = self._served(oe.layers())
        self._since_publish = 0
        self._serving_base = False
        snap = self.store.publish(est, base.meta, base.path, base.sha256, oe.updates,
                                  self.transitions_seen, self._vouched())
        log.debug("published model", extra={"model_version": snap.version,
                                             "updates": oe.updates})
        return snap
