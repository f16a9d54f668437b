"""The durable, append-only log of acknowledged transitions (SQLite in WAL mode).

One writer thread owns the write connection. Requests hand it validated
batches and wait for a future; the writer takes every batch that is waiting
(group commit), inserts them with multi-row INSERTs in one transaction, commits,
and only then resolves the futures, so an acknowledgement always means "on
disk". A crash (even `kill -9`) before the commit loses only unacknowledged
batches: SQLite rolls an unfinished transaction back on the next open.

Durability: WAL with `synchronous=FULL` fsyncs the WAL at every commit, so
acknowledged transitions survive a power loss too. `NORMAL` skips that fsync
(still safe against a process crash, since the WAL pages are in the OS page
cache before COMMIT returns) for faster ingest on hardware without a
battery-backed cache; it is a setting, `FULL` is the default.

Sequence numbers: the writer is the only writer (an exclusive lock file
keeps a second service off the same data dir), so it assigns them itself,
consecutively from the highest ever used (`AUTOINCREMENT` keeps SQLite from
reusing numbers, should rows ever be deleted). A batch therefore gets a
contiguous range, which is what the acknowledgement reports.

Idempotency: a batch with an id is recorded in `batches` with a digest of
its content in the same transaction as its rows; the same id again returns
the first acknowledgement (`duplicate: true`) and stores nothing, the same id
with other content is refused (`BatchConflict`).

Beside it: the file's tables and SQL (`service.log_schema`), reading rows back
(`service.log_reader`), the data dir's lock (`service.data_dir_lock`) and the
log's errors (`service.log_errors`).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import os
import queue
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np

# The acknowledgement is a protocol type: the writer makes exactly what the client reads.
from service import ENV_PREFIX
from service.data_dir_lock import LOCK_NAME, DataDirLock
from service.log_errors import (
    BatchConflict,
    LogError,
    damaged,
    damaged_remedy,
    integrity_problem,
    out_of_space,
    said,
)
from service.log_identity import IDENTITY_NAME, LogIdentity
from service.log_reader import LogReader
from service.log_schema import (
    ADDED_COLUMNS,
    DB_NAME,
    FORGOTTEN,
    INSERT_COLUMNS,
    MAX_ROWS_PER_INSERT,
    NEXT_FORGET,
    OLD_VERSIONS,
    QUARANTINED,
    RECORD_QUARANTINE,
    SCHEMA,
    SCHEMA_VERSION,
    Layout,
    chunk_sizes,
    connect,
    connect_existing,
    insert_sql,
    layout_from_json,
)
from service.permissions import access_problem
from service.schemas import MAX_BATCH_ID_LENGTH, TransitionAck
from service.validation import TransitionBatch
from trainer.transitions import COLUMNS

log = logging.getLogger(__name__)

CHECK_FAILURES = 3
"""Integrity checks in a row that cannot read the file before the log counts as broken."""
IDLE_CHECK_S = 1.0
"""How often an idle writer looks whether the log's files are still those it opened."""
PROBE_ROW_BYTES = 1 << 20
"""The largest scratch row of a write probe (a larger probe writes several)."""
PROBE_EVERY_S = 0.25
"""How often, while writes fail, the writer probes whether they work again (readiness
probes at each call too)."""
GROUP_MAX_ROWS = 50_000
"""Most rows in one group commit (bounds one transaction's size and latency)."""


@dataclass(frozen=True)
class Committed:
    """A batch as committed: its rows hold seq first_seq .. first_seq + len(batch) - 1."""

    first_seq: int
    batch: TransitionBatch

    @property
    def last_seq(self) -> int:
        return self.first_seq + len(self.batch) - 1


@dataclass
class _Request:
    batch: TransitionBatch
    future: concurrent.futures.Future[TransitionAck]


Statements = list[tuple[str, tuple[Any, ...]]]
"""SQL texts with their arguments, run in one transaction."""


@dataclass
class _Chore:
    """Work for the writer besides batches: a quarantine record, a write probe."""

    transactions: list[Statements]
    """Committed one after the other (the probe's scratch row must be on disk before its
    delete: in one transaction the two would cancel out and write nothing)."""
    size: int
    """Bytes it writes (see `TransitionLog._wrote`)."""
    future: concurrent.futures.Future[None]
    probe: bool = False
    """A write probe: its failure is the one already said, not logged again."""


def _size(b: TransitionBatch) -> int:
    """The bytes a batch's rows carry into the log (`_bytes`)."""
    id_bytes = 0 if b.batch_id is None else len(b.batch_id.encode())
    return _bytes(len(b), sum(getattr(b, c.name).size for c in COLUMNS), id_bytes)


def _bytes(rows: int, values: int, id_bytes: int) -> int:
    """The bytes `rows` rows of `values` numbers in all carry into the log: every value at 8
    bytes (a state as its float64 blob), the sequence number, the time and a batch id of
    `id_bytes` (twice, with its `batches` row; 0: none). An upper bound of what SQLite
    stores, since it packs small integers."""
    key = 0 if id_bytes == 0 else id_bytes + 40
    return values * 8 + rows * (16 + key) + key


_STOP = object()


def _running_future() -> concurrent.futures.Future[Any]:
    """A future the writer resolves, already running: a waiter that gives up (a readiness
    probe's timeout, a closed WebSocket) cancels its own wrapper, never this one, so the
    writer's result always lands, and the write goes on all the same."""
    fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
    fut.set_running_or_notify_cancel()
    return fut


class TransitionLog:
    """The log of one data dir: open() it, append() batches, read with reader()."""

    def __init__(self, directory: Path, layout: Layout, synchronous: str = "FULL",
                 check_every_s: float = 300.0) -> None:
        if synchronous not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous must be FULL or NORMAL, got {synchronous!r}")
        if not check_every_s > 0:
            raise ValueError(f"check_every_s must be > 0, got {check_every_s!r}")
        self.check_every_s = check_every_s
        """How often the checker thread runs `integrity_problem` on the open log."""
        self._checker: threading.Thread | None = None
        self._checking: sqlite3.Connection | None = None
        """The checker's connection while a check runs (`close` interrupts it)."""
        self._check_lock = threading.Lock()
        """Held to set `_checking` and to interrupt it: an interrupt of a connection being
        closed in another thread is undefined in SQLite."""
        self._stopping = threading.Event()
        self.checks = 0
        """Integrity checks completed since the log opened."""
        self.directory = Path(directory)
        self.path = self.directory / DB_NAME
        self._dir_lock = DataDirLock(self.directory)
        self.identity = LogIdentity(self.directory)
        self.layout = layout
        self.synchronous = synchronous
        self.last_seq = 0
        """Highest sequence number committed (0: none)."""
        self.count = 0
        """Rows in the log."""
        self.log_id = ""
        """Random id of this log, fixed at its creation: a checkpoint written from it records
        it with its last_seq, so a reload can tell which rows its replay core stands for."""
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._conn: sqlite3.Connection | None = None
        self._listeners: list[Callable[[list[Committed]], None]] = []
        self._rows_per_statement = 1
        self._closed = True
        self.write_error: str | None = None
        """Why the last write failed; None once a write as large succeeds (`_wrote`), and
        the identity record, if it was its write that failed, is written again."""
        self._identity_error: str | None = None
        """Why the last write of the identity record failed (None: it is up to date)."""
        self._needed = 0
        """Bytes of the largest write that failed since write_error was last cleared."""
        self.write_failures = 0
        self.quarantined = 0
        """Rows in the quarantine table."""
        self.accept_lost: str | None = None
        """The lost log's id that the operator accepts losing (setting ACCEPT_LOST_LOG)."""
        self.broken: str | None = None
        """Why the log's files can no longer hold what it acknowledges (deleted, replaced
        or truncated while open, `_check_files`; damaged in place, `_check_integrity` and
        the writer's errors): every write is refused from then on, and only a restart
        mends it (which `LogIdentity.check` and the open's integrity check judge)."""
        self._files: dict[Path, tuple[int, int, int]] = {}
        """The SQLite file and its WAL as opened: (device, inode, largest size seen)."""

    # -- lifecycle
    def open(self) -> None:
        """Take the data dir, create or check the schema, start the writer thread."""
        self.directory.mkdir(parents=True, exist_ok=True)
        self._refuse_files_it_cannot_write()  # SQLite would open them read-only
        self._dir_lock.take()
        conn: sqlite3.Connection | None = None
        try:
            # Before SQLite makes one: the data dir stays as found.
            self.identity.refuse_a_lost_file(self.path, self.accept_lost)
            conn = connect(self.path)
            # Before anything is written into it: a damaged file is left as it was found.
            if (problem := integrity_problem(conn)) is not None:
                raise LogError(f"{self.path}: the transition log is damaged (SQLite's "
                               f"quick_check: {problem}): {damaged_remedy(self.path)}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise LogError(f"{self.path}: SQLite refused WAL mode (got {mode!r})")
            conn.execute(f"PRAGMA synchronous = {self.synchronous}")
            # The WAL is rewound, never cut, by this connection (`_check_files`).
            conn.execute("PRAGMA journal_size_limit = -1")
            conn.executescript(SCHEMA)
            self._check_meta(conn)
            row = conn.execute("SELECT coalesce(max(seq), 0), count(*) FROM transitions").fetchone()
            used = conn.execute(
                "SELECT seq FROM sqlite_sequence WHERE name = 'transitions'").fetchone()
            self.last_seq = max(int(row[0]), int(used[0]) if used else 0)
            self.count = int(row[1])
            self.quarantined = int(conn.execute(QUARANTINED).fetchone()[0])
            self.last_seq = self.identity.check(conn, self.log_id, self.last_seq, self.count,
                                                self.accept_lost)
        except BaseException as e:
            if conn is not None:
                conn.close()  # a refused log leaves no open WAL behind
            self._dir_lock.release()
            if isinstance(e, sqlite3.DatabaseError):
                raise LogError(f"{self.path}: cannot open the transition log ({e})" + (
                    f": {damaged_remedy(self.path)}" if damaged(e) else "")) from e
            raise
        self._conn = conn
        self._files = {}
        self._check_files()  # what it opened, to know them again
        # Python >= 3.11 reads SQLite's limit; 999 is the smallest any build has had.
        limit = (conn.getlimit(sqlite3.SQLITE_LIMIT_VARIABLE_NUMBER)
                 if hasattr(conn, "getlimit") else 999)
        self._rows_per_statement = max(1, min(MAX_ROWS_PER_INSERT, limit // len(INSERT_COLUMNS)))
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="transition-log-writer",
                                        daemon=True)
        self._thread.start()
        self._stopping.clear()
        self._checker = threading.Thread(target=self._check_integrity,
                                         name="transition-log-checker", daemon=True)
        self._checker.start()
        log.info("transition log open", extra={"path": str(self.path), "rows": self.count,
                                               "last_seq": self.last_seq,
                                               "synchronous": self.synchronous})

    def close(self) -> None:
        """Commit what is queued, stop the writer, release the data dir."""
        if self._closed:
            return
        self._closed = True
        self._stopping.set()
        with self._check_lock:  # never beside the checker's own close of that connection
            if self._checking is not None:  # a check under way stops at once
                self._checking.interrupt()
        self._queue.put(_STOP)
        if self._thread is not None:
            self._thread.join()
        if self._checker is not None:
            self._checker.join()
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        self._dir_lock.release()

    @property
    def healthy(self) -> bool:
        return not self._closed and self._thread is not None and self._thread.is_alive()

    def add_listener(self, callback: Callable[[list[Committed]], None]) -> None:
        """Called on the writer thread after each commit with what it added, in seq order.

        Listeners get the validated arrays that were just written, so that a
        reader in this process can skip reading them back; the log stays the
        record (a listener that misses some reads them with `reader()`).
        """
        self._listeners.append(callback)

    def _note_commit(self) -> None:
        self.identity.note_commit(self.log_id, self.last_seq)
        self._identity_error = None

    def _refuse_files_it_cannot_write(self) -> None:
        """SQLite opens a log file that this process may not write read-only, without a word:
        the service started, its write probe failed ("attempt to write a readonly
        database"), and it stayed not ready for good. Files another user made (a container
        run as root before, a restore, `chown` of the folder alone) are refused at the start,
        naming the file and both users, as is a lock file of theirs, and a data dir of
        theirs whose files are the service's (`chown` of the files alone): SQLite makes its
        -wal and -shm there, and the log's record is replaced by a rename in it."""
        if (problem := access_problem(self.directory, os.W_OK | os.X_OK, self.directory)):
            raise LogError(problem)
        rw = os.R_OK | os.W_OK
        needs = [(LOCK_NAME, rw), (DB_NAME, rw), (f"{DB_NAME}-wal", rw),
                 (f"{DB_NAME}-shm", rw), (f"{DB_NAME}-journal", rw),
                 (IDENTITY_NAME, os.R_OK)]  # replaced by a rename, never written in place
        for name, mode in needs:
            if (problem := access_problem(self.directory / name, mode, self.directory)):
                raise LogError(problem)

    def _check_meta(self, conn: sqlite3.Connection) -> None:
        meta = dict(conn.execute("SELECT key, value FROM meta").fetchall())
        version = meta.get("schema_version")
        if version is not None and (not str(version).isdigit() or int(version) not in (
                *OLD_VERSIONS, SCHEMA_VERSION)):
            # Said with what to do: a newer service migrated the log (versions only go up),
            # and this one is its rollback, which must not misread or rewrite it.
            newer = str(version).isdigit() and int(version) > SCHEMA_VERSION
            raise LogError(
                f"{self.path}: log schema version {str(version)[:20]!r} is not supported "
                f"(this service reads versions {', '.join(map(str, OLD_VERSIONS))} and "
                f"{SCHEMA_VERSION}): "
                + ("a newer service wrote it; run that version or a newer one on this data "
                   "dir, or restore the data dir backed up before the upgrade" if newer else
                   "the file is not a log this service wrote; restore the data dir from a "
                   "backup or move it aside"))
        columns = {row[1] for row in conn.execute("PRAGMA table_info(quarantine)")}
        missing = [(c, t) for c, t in ADDED_COLUMNS if c not in columns]
        if missing or (version is not None and int(version) != SCHEMA_VERSION):
            # An older version (its records hold for every model, none is a forget's): the
            # columns and the version in one transaction, so an older service never meets
            # a half-migrated log.
            conn.execute("BEGIN IMMEDIATE")
            try:
                for column, kind in missing:
                    conn.execute(f"ALTER TABLE quarantine ADD COLUMN {column} {kind}")
                if version is not None:
                    conn.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)",
                                 (str(SCHEMA_VERSION),))
                conn.execute("COMMIT")
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            # Said once, when it happens: an older release refuses the log from now on, so a
            # rollback needs the data dir as it was before this start.
            log.warning("%s: the transition log was migrated from schema version %s to %d; "
                        "releases that read only the older version refuse it from now on",
                        self.path, "none recorded" if version is None else version,
                        SCHEMA_VERSION)
        self.log_id = meta.get("log_id") or uuid.uuid4().hex
        if "log_id" not in meta:  # new log (or one from before log ids): name it once
            conn.execute("INSERT OR REPLACE INTO meta VALUES ('log_id', ?)", (self.log_id,))
        stored = meta.get("layout")
        if stored is None:
            conn.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)",
                         (str(SCHEMA_VERSION),))
            conn.execute("INSERT OR REPLACE INTO meta VALUES ('layout', ?)",
                         (self.layout.to_json(),))
            return
        theirs = layout_from_json(stored)
        if not theirs.compatible(self.layout):
            raise LogError(
                f"{self.path} holds transitions of system {theirs.describe()}, but the "
                f"checkpoint is for {self.layout.describe()}; use another data dir"
            )
        if theirs.outputs is None:  # a log from before the outputs were recorded: once
            conn.execute("INSERT OR REPLACE INTO meta VALUES ('layout', ?)",
                         (self.layout.to_json(),))

    # -- writing
    def _check_files(self, committed: int | None = None) -> None:
        """Refuse to go on where the files this log opened are no longer those on disk
        (LogError, and `broken` from then on). SQLite writes on through its open
        descriptors whatever happens to the names: rows committed into a deleted or
        replaced file, or a cut one, would be acknowledged and then be gone. A file that
        is smaller than it was may be SQLite's own doing (another connection's
        `wal_checkpoint(TRUNCATE)` or VACUUM, a backup tool's): then the rows up to
        `committed` (default: `last_seq`) are still read back through the name, and it is
        taken as it is now; otherwise the log is broken."""
        if self.broken is not None:
            raise LogError(self.broken)
        for path in (self.path, self.path.with_name(self.path.name + "-wal")):
            try:
                st = os.stat(path)
            except FileNotFoundError:
                st = None
            known = self._files.get(path)
            if known is None:
                if st is not None:  # SQLite made it: this is the one to follow
                    self._files[path] = (st.st_dev, st.st_ino, st.st_size)
                continue
            what = ("was deleted" if st is None else
                    "was replaced by another file" if (st.st_dev, st.st_ino) != known[:2] else
                    f"was cut to {st.st_size} bytes from {known[2]}"
                    if st.st_size < known[2] and not self._rows_on_disk(
                        self.last_seq if committed is None else committed) else None)
            if what is None:
                self._files[path] = (*known[:2], st.st_size)  # type: ignore[union-attr]
                continue
            self._break(f"{path.name} in the data dir {what} while the service ran: what it "
                        "held since its last commit is not on disk",
                        "restart the service, which checks the log against its record")
            raise LogError(self.broken)

    def _check_integrity(self) -> None:
        """Every `check_every_s`, SQLite's quick_check of the file through its name, on a
        connection of its own (a reader in WAL mode: the writer goes on). `_check_files`
        sees a file deleted, replaced or cut, not one written over in place (a stray
        writer, a failing disk): rows acknowledged into it may no longer read back, so a
        finding breaks the log as those do."""
        failed = 0  # checks in a row that could not read the file
        while not self._stopping.wait(self.check_every_s) and self.broken is None:
            try:
                conn = connect_existing(self.path)
                with self._check_lock:
                    self._checking = conn
                try:
                    problem = integrity_problem(conn)
                finally:
                    with self._check_lock:
                        self._checking = None
                    conn.close()
            except sqlite3.Error as e:
                if self._stopping.is_set():
                    return  # interrupted by close()
                failed += 1
                # A file that is gone breaks the log at the writer's next look (a second);
                # one that cannot be read, check after check (an I/O error), breaks here.
                if failed >= CHECK_FAILURES:
                    self._break(f"{self.path.name} in the data dir could not be read by "
                                f"{failed} integrity checks in a row ({e})")
                elif failed == 1:
                    log.warning("transition log integrity check could not run: %s", e)
                continue
            failed = 0
            self.checks += 1
            if problem is not None:
                self._break(f"{self.path.name} in the data dir fails SQLite's integrity check "
                            f"({problem}): rows it acknowledged may no longer read back")

    def _break(self, why: str, remedy: str | None = None) -> None:
        """From now on every write is refused (and readiness and masks say why); `remedy`
        (default: restore or move the damaged file aside) says what the operator does."""
        if self.broken is None:
            self.broken = (f"{why}, so no write is taken (nor acknowledged) from now on; "
                           f"{remedy or 'stop the service and ' + damaged_remedy(self.path)}")
            log.error("transition log broken: %s", self.broken)

    def _rows_on_disk(self, committed: int) -> bool:
        """Whether a new connection through the file's name reads every row up to
        `committed` (what the log has acknowledged)."""
        try:
            conn = connect_existing(self.path)
            try:
                found = conn.execute("SELECT coalesce(max(seq), 0) FROM transitions").fetchone()
            finally:
                conn.close()
        except sqlite3.Error:
            return False
        return int(found[0]) >= committed

    def submit(self, batch: TransitionBatch) -> concurrent.futures.Future[TransitionAck]:
        """Queue a batch for the writer; the future resolves after the commit."""
        if self._closed:
            raise LogError("the transition log is closed")
        if self.broken is not None:
            raise LogError(self.broken)
        if not self.healthy:
            raise LogError("the transition log writer is not running")
        self._queue.put(_Request(batch, fut := _running_future()))
        return fut

    async def append(self, batch: TransitionBatch) -> TransitionAck:
        """Append and wait (without blocking the event loop) until committed."""
        return await asyncio.wrap_future(self.submit(batch))

    def append_sync(self, batch: TransitionBatch, timeout: float | None = 60.0) -> TransitionAck:
        return self.submit(batch).result(timeout)

    def _run(self) -> None:
        stop = False
        probe_due = 0.0
        while not stop:
            if self.write_error is not None and self.broken is None \
                    and time.monotonic() >= probe_due:
                # Writes fail: look again on its own (readiness asks too), so that room
                # again is seen with nobody asking, and while only batches smaller than
                # the failed one come (`_wrote`).
                self._chore(self._probe_chore(_running_future()))
                probe_due = time.monotonic() + PROBE_EVERY_S
            try:
                item = self._queue.get(timeout=PROBE_EVERY_S if self.write_error is not None
                                       else IDLE_CHECK_S)
            except queue.Empty:  # idle: are its files still there? (readiness asks)
                with contextlib.suppress(LogError):
                    self._check_files()
                continue
            if item is _STOP:
                break
            if isinstance(item, _Chore):
                self._chore(item)  # catches what it raises: the writer must not die
                continue
            group: list[_Request] = [item]
            rows = len(item.batch)
            while rows < GROUP_MAX_ROWS:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is _STOP:
                    stop = True
                    break
                if isinstance(nxt, _Chore):
                    self._chore(nxt)
                    continue
                group.append(nxt)
                rows += len(nxt.batch)
            try:
                self._commit(group)
            except Exception as e:  # never let the writer die: fail this group only
                self._failed(e, sum(_size(req.batch) for req in group))
                err = LogError(f"could not commit to the transition log: {said(e)}",
                               out_of_space(e))
                for req in group:
                    if not req.future.done():
                        req.future.set_exception(err)

    def _failed(self, e: BaseException, size: int = 0, probe: bool = False) -> None:
        """A write of `size` bytes failed (0: not one of the SQLite file's); a `probe`'s
        failure counts only when it says something new. One that SQLite says found the file
        damaged breaks the log."""
        if damaged(e):
            self._break(f"{self.path.name} in the data dir is damaged ({e})")
        full = out_of_space(e)
        # The size, and what decides it: the start's probe is the largest batch the limits
        # admit, and its own scratch pages can fill a small device, which without the size
        # read as a disk full of something else.
        error = (f"no space left on the data dir's device for a write of {size:,} bytes "
                 "(writes are taken again once one as large works: free space, or lower "
                 f"{ENV_PREFIX}MAX_TRANSITIONS_PER_BATCH and {ENV_PREFIX}MAX_BODY_BYTES, "
                 "which size the start's probe)") if full and size else \
            "no space left on the data dir's device" if full else said(e)
        if probe and error == self.write_error:
            return
        self.write_failures += 1
        self._needed = max(self._needed, size)
        self.write_error = error
        # A full disk is an operating condition, not a bug: no traceback for it, nor for a
        # broken log (`_break` said why, once).
        log.error("transition log write failed: %s", self.write_error,
                  exc_info=not (full or isinstance(e, LogError)))

    def _wrote(self, size: int) -> None:
        """A write of `size` bytes committed: the write error is cleared only if it is at
        least as large as the largest that failed. A file-size limit or an almost full disk
        takes a small write and refuses every real batch, so a small success proves
        nothing (readiness would flap to ready while each batch is refused)."""
        if size >= self._needed and self.broken is None and self._identity_error is None:
            self.write_error = None
            self._needed = 0

    def _chore(self, chore: _Chore) -> None:
        conn = self._conn
        assert conn is not None
        try:
            self._check_files()
            for statements in chore.transactions:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    for sql, args in statements:
                        conn.execute(sql, args)
                    conn.execute("COMMIT")
                except BaseException:
                    if conn.in_transaction:
                        conn.execute("ROLLBACK")
                    raise
            self._check_files()
            if chore.probe and self._identity_error is not None:
                self._note_commit()  # the record is a write too: the error stands until it works
        except Exception as e:
            self._failed(e, chore.size, chore.probe)
            chore.future.set_exception(LogError(said(e), out_of_space(e)))
        except BaseException as e:  # pragma: no cover  (the writer must not die of it)
            log.exception("transition log chore failed")
            chore.future.set_exception(e)
        else:
            self._wrote(chore.size)
            chore.future.set_result(None)

    def _submit_chore(self, transactions: list[Statements], size: int
                      ) -> concurrent.futures.Future[None]:
        fut: concurrent.futures.Future[None] = _running_future()
        if self._closed:
            fut.set_exception(LogError("the transition log is closed"))
        else:
            self._queue.put(_Chore(transactions, size, fut))
        return fut

    def check_writes(self, rows: int, timeout: float) -> None:
        """At start, whether the log takes a batch of `rows` rows (the largest the service
        accepts): a probe of its size (`probe`). The write error a full disk left is not on
        disk, so without this a restart there would say ready until the next batch failed.
        A failure is the write error readiness reports, as at run time, and so is a probe
        not done within `timeout` (a stalled disk); the writer's probes clear it once such
        a write works."""
        values = rows * sum(len(self.layout.state_names) if c.is_state else 1 for c in COLUMNS)
        self._needed = max(self._needed, _bytes(rows, values, MAX_BATCH_ID_LENGTH))
        try:
            self.probe().result(timeout)
        except LogError:
            pass  # said by `_failed`
        except concurrent.futures.TimeoutError:
            # Said here: the probe may still commit, and `_wrote` then clears it; if it
            # commits first, the next probe (every PROBE_EVERY_S while this stands) does.
            self.write_error = f"the start's write probe had not committed after {timeout:g} s"

    def probe(self) -> concurrent.futures.Future[None]:
        """Does the log take writes again (after a failure)? A write as large as the largest
        that failed: a scratch row of that many bytes, committed (a rolled-back write could
        stay in the page cache and never meet the full disk), then deleted."""
        fut: concurrent.futures.Future[None] = _running_future()
        if self._closed:
            fut.set_exception(LogError("the transition log is closed"))
        else:
            self._queue.put(self._probe_chore(fut))
        return fut

    def _probe_chore(self, fut: concurrent.futures.Future[None]) -> _Chore:
        # Scratch rows of at most PROBE_ROW_BYTES each: SQLite refuses a blob over its
        # length limit (1e9 bytes by default), which no disk could then ever take.
        size = max(1, self._needed)
        rows = [(f"write_probe.{i}", min(PROBE_ROW_BYTES, size - start))
                for i, start in enumerate(range(0, size, PROBE_ROW_BYTES))]
        return _Chore([[("INSERT OR REPLACE INTO meta VALUES (?, zeroblob(?))", row)
                        for row in rows],
                       [("DELETE FROM meta WHERE key GLOB 'write_probe*'", ())]], size, fut,
                      probe=True)

    def quarantine(self, seqs: list[int], reason: str, scope: str | None
                   ) -> concurrent.futures.Future[None]:
        """Record rows a model must not train on: those of one domain (its fingerprint) or
        one network (`OnlineEstimator.model_scope`), or any model (`scope` None, as a
        version-1 log's records); replays under them skip the rows from now on. A row
        another scope had refused gets this record instead (`RECORD_QUARANTINE`)."""
        now = time.time()
        reason = reason[:500]
        sql = RECORD_QUARANTINE.format(rows="VALUES (?, ?, ?, ?, NULL)")
        return self._submit_chore([[(sql, (int(q), reason, now, scope)) for q in seqs]],
                                  len(seqs) * (len(reason.encode(errors="replace")) + 48))

    def forget(self, first_seq: int, last_seq: int, reason: str
               ) -> concurrent.futures.Future[None]:
        """Quarantine the logged rows first_seq..last_seq for every model, for good, as the
        next forget (`forget`): no replay trains on them again
        (`service.learner.Learner.forget` relearns without them). One statement, however
        long the range.

        Its size for the write-error rule (`_wrote`) is 0: what it writes depends on
        which rows exist and which were forgotten before (none, at a repeat), so its
        success proves nothing about the batches a full disk refused."""
        now = time.time()
        reason = (FORGOTTEN + reason)[:500]
        sql = RECORD_QUARANTINE.format(
            rows=f"SELECT seq, ?, ?, NULL, {NEXT_FORGET} FROM transitions "
                 "WHERE seq BETWEEN ? AND ?")
        return self._submit_chore([[(sql, (reason, now, int(first_seq), int(last_seq)))]], 0)

    def _commit(self, group: list[_Request]) -> None:
        conn = self._conn
        assert conn is not None
        now = time.time()
        results: list[TransitionAck | Exception] = []
        committed: list[Committed] = []
        next_seq = self.last_seq + 1
        added = 0
        written = 0
        self._check_files()  # not into a file that is gone
        conn.execute("BEGIN IMMEDIATE")
        try:
            for req in group:
                b = req.batch
                digest = b.digest() if b.batch_id is not None else ""
                if b.batch_id is not None:
                    row = conn.execute(
                        "SELECT first_seq, last_seq, count, digest FROM batches "
                        "WHERE batch_id = ?", (b.batch_id,)).fetchone()
                    if row is not None:
                        if row[3] != digest:
                            results.append(BatchConflict(
                                f"batch_id {b.batch_id!r} was already used for other "
                                f"transitions (seq {row[0]}..{row[1]}); use a new id"))
                        else:
                            results.append(TransitionAck(
                                count=int(row[2]), first_seq=int(row[0]), last_seq=int(row[1]),
                                batch_id=b.batch_id, duplicate=True))
                        continue
                n = len(b)
                self._insert(conn, self._rows(b, next_seq, now))
                if b.batch_id is not None:
                    conn.execute("INSERT INTO batches VALUES (?, ?, ?, ?, ?, ?)",
                                 (b.batch_id, next_seq, next_seq + n - 1, n, digest, now))
                results.append(TransitionAck(count=n, first_seq=next_seq,
                                             last_seq=next_seq + n - 1, batch_id=b.batch_id))
                committed.append(Committed(next_seq, b))
                next_seq += n
                added += n
                written += _size(b)
            conn.execute("COMMIT")
            self._check_files(next_seq - 1)  # committed where the log is: then acknowledged
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        self.last_seq = next_seq - 1
        self.count += added
        self._wrote(written)  # before the identity record, whose failure must stand
        if added:
            try:
                self._note_commit()
            except OSError as e:  # the rows are committed: their acks stand
                self._identity_error = said(e)
                self._failed(e)
        for req, res in zip(group, results, strict=True):
            # A waiter that has gone (a closed WebSocket) cancelled only its own wrapper
            # (`_running_future`): its rows are committed all the same.
            if isinstance(res, Exception):
                req.future.set_exception(res)
            else:
                req.future.set_result(res)
        if added:
            for callback in self._listeners:
                try:
                    callback(committed)
                except Exception:  # a listener must not break the writer
                    log.exception("transition log listener failed")

    def _insert(self, conn: sqlite3.Connection, rows: list[tuple[Any, ...]]) -> None:
        """Insert rows with a few multi-row INSERTs rather than one step per row.

        `executemany` releases and retakes the GIL around every row's step: a
        thousand hand-overs per batch, each of which can wait for another
        thread's switch interval while the learner and the event loop run. A
        statement of many VALUES tuples steps once, which costs less CPU per row
        even alone (docs/DESIGN_NOTES.md).
        """
        i = 0
        for size in chunk_sizes(len(rows), self._rows_per_statement):
            conn.execute(insert_sql(size), list(chain.from_iterable(rows[i:i + size])))
            i += size

    @staticmethod
    def _rows(b: TransitionBatch, first: int, now: float) -> list[tuple[Any, ...]]:
        n = len(b)
        values = [
            [r.tobytes() for r in np.ascontiguousarray(getattr(b, c.name), dtype="<f8")]
            if c.is_state else getattr(b, c.name).tolist() for c in COLUMNS]
        return list(zip(range(first, first + n), [b.batch_id] * n, *values, [now] * n,
                        strict=True))

    def reader(self) -> LogReader:
        """A read connection for the calling thread (WAL readers never block the writer)."""
        return LogReader(self.path, len(self.layout.state_names))
