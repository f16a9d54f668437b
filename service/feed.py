"""How transitions reach the learner's buffers: in sequence order, screened, none twice.

After every commit the log's writer thread hands over the batches it just
wrote (`Handoff`); the learner thread takes them in order. Reading them back
from SQLite instead cost more than their validation (docs/DESIGN_NOTES.md).
The log stays the record: whenever the handed batches do not continue exactly
from the last sequence number fed (at start, after a reload, or when the
handoff overflowed because the learner fell behind), `Feed` reads the missing
rows from the log by sequence number.

Every row is screened (`OnlineEstimator.screen`) before it enters the
buffers; the rows refused are quarantined in the log by sequence number, so
a replay skips them too: under models of the same domain (`Domain.fingerprint`)
where the domain refused them, since a reload to a wider domain may take them;
under the network that refused them (`OnlineEstimator.model_scope`: a checkpoint's,
or its online weights after so many updates) where the loss did, since the network
is at fault, not the rows.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable

import numpy as np

from service.log_reader import LogReader
from service.transition_log import Committed, TransitionLog
from service.validation import TransitionBatch
from trainer.checkpoint import Checkpoint
from trainer.online import OnlineEstimator
from trainer.system import Domain
from trainer.transitions import Transitions

log = logging.getLogger(__name__)

TAIL_ROWS = 4096
"""Most log rows read per look (bounds the time between two command checks)."""
HANDOFF_ROWS = 100_000
"""Most rows the handoff holds; beyond that the oldest are dropped and read from the log."""


def _scopes(oe: OnlineEstimator) -> tuple[str, str]:
    """The quarantine scopes that hold for this learner: its domain's and its network's."""
    return oe.spec.domain.fingerprint, oe.model_scope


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


class Feed:
    """Moves logged transitions into one learner's `OnlineEstimator`, in sequence order.

    Used from the learner thread only, apart from `on_commit` (the log's writer
    thread). `restore` brings back the last good weights when the network is not
    finite, so that rows are judged by a working network.
    """

    def __init__(self, transition_log: TransitionLog,
                 restore: Callable[[OnlineEstimator], None]) -> None:
        self.log = transition_log
        self.restore = restore
        self.handoff = Handoff()
        self.quarantined_last: str | None = None
        """The last quarantine, with its sequence numbers and reason."""

    def on_commit(self, committed: list[Committed]) -> None:
        self.handoff.put(committed)

    def reset(self) -> None:
        """Forget what the handoff holds (the log has it: the next replay reads it)."""
        self.handoff = Handoff()

    def replay(self, oe: OnlineEstimator, reader: LogReader, checkpoint: Checkpoint,
               capacity: int) -> tuple[int, int, int, int]:
        """Fill a fresh estimator's buffers from the log's newest rows.

        Returns (rows replayed, the sequence number fed up to, the rows this round has
        taken in, the sequence number the checkpoint's replay core covers): rows the core
        already stands for are not replayed again. This round's rows are those logged up
        to there that the checkpoint had not learned from (`learned_from`) and this
        learner may train on, counted after the replay's screening: neither a forgotten
        row nor one refused (by it, or before), as `next` counts. Rows older than the
        replay reads count too, as they did before the restart: the count stays what the
        learner has been fed, whichever process fed it.
        """
        monitor = checkpoint.spec.monitor
        unsafe = monitor.indices(monitor.unsafe_locations).tolist()
        covered = self.covered_seq(checkpoint)
        scopes = _scopes(oe)
        rows, upto = reader.newest(capacity, unsafe, after_seq=covered, scopes=scopes)
        if len(rows):
            self.add(oe, reader, rows, rows.seqs)
        taken = reader.count_clean(self.learned_from(checkpoint)[0] + 1, upto, scopes)
        return len(rows), upto, taken, covered

    def learned_from(self, checkpoint: Checkpoint) -> tuple[int, int]:
        """(the last seq of this log a checkpoint learned from, the number of the last
        forget it had left out): a checkpoint this service wrote from this very log (same
        log id) records both (`last_seq`, `forgets_applied`); any other checkpoint learned
        from none of its rows, (0, 0). Its weights learned from those rows whatever its
        replay core kept of them."""
        extra = checkpoint.meta.provenance.model_extra or {}
        last_seq, forgets = extra.get("last_seq"), extra.get("forgets_applied", 0)
        if extra.get("log_id") != self.log.log_id or type(last_seq) is not int or last_seq <= 0:
            return 0, 0
        return last_seq, forgets if type(forgets) is int and forgets >= 0 else 0

    def covered_seq(self, checkpoint: Checkpoint) -> int:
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
        last_seq, _ = self.learned_from(checkpoint)
        return last_seq if extra.get("replay_core_complete") is True else 0

    def next(self, oe: OnlineEstimator, reader: LogReader,
             after_seq: int) -> tuple[int, int, int]:
        """Feed the transitions after `after_seq`: handed over if they continue, else from
        the log. Returns (rows fed, the sequence number fed up to, rows taken into the
        buffers: those fed less those the screening quarantined)."""
        handed = self.handoff.take(after_seq, TAIL_ROWS)
        if handed:
            n = sum(len(b) for b in handed)
            # What ingest checked under this model's domain is not checked again (a batch
            # validated before a reload is: it was checked under the model before).
            checked = handed[0].checked_by
            if any(b.checked_by is not checked for b in handed):
                checked = None
            # One add for all (a call has a fixed cost however few rows: a backlog of
            # one-transition batches would otherwise hold the learner for a long time).
            kept = self.add(oe, reader, Transitions.concat(handed),
                            np.arange(after_seq + 1, after_seq + n + 1), checked)
            return n, after_seq + n, kept
        rows = reader.after(after_seq, TAIL_ROWS, scopes=_scopes(oe))
        if len(rows):
            kept = self.add(oe, reader, rows, rows.seqs)
            return len(rows), rows.last_seq, kept
        return 0, after_seq, 0

    def add(self, oe: OnlineEstimator, reader: LogReader, rows: Transitions, seqs: np.ndarray,
            checked_by: Domain | None = None) -> int:
        """Screened rows into the buffers (`OnlineEstimator.screen`, which is told the
        domain that already checked them, if one did); the others are quarantined by
        sequence number, for the models each refusal holds for. Returns how many went in."""
        if not oe.finite():  # the network, not the data: judge the rows with good weights
            log.warning("online weights not finite: back to the last good weights")
            self.restore(oe)
        keep, refusals = oe.screen(rows, checked_by)
        for r in refusals:
            bad = np.flatnonzero(r.rows)
            self.quarantine(reader, [int(q) for q in seqs[bad]], r.reason, r.scope)
            log.warning("quarantined %d transition(s): %s", bad.size, r.reason)
        if keep.all():
            oe.add_transitions(rows.record())
        elif keep.any():
            oe.add_transitions(rows.take(keep))
        return int(keep.sum())

    def quarantine(self, reader: LogReader, seqs: list[int], reason: str, scope: str) -> None:
        if not seqs:
            return
        fut = self.log.quarantine(seqs, reason, scope)
        try:
            fut.result(timeout=60.0)
            # Counted again: a row another domain had refused was in the table already.
            self.log.quarantined = reader.quarantined()
        except Exception as e:  # the rows stay out of the buffers of this process anyway
            log.warning("could not record the quarantine of %d row(s): %s", len(seqs), e)
        self.quarantined_last = (f"{len(seqs)} transition(s) (seq {seqs[0]}..{seqs[-1]}): "
                                 f"{reason}")
