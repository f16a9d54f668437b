"""The durable, append-only log of acknowledged transitions (SQLite in WAL mode).

One writer thread owns the write connection. Requests hand it validated
batches and wait for a future; the writer takes every batch that is waiting
(group commit), inserts them with `executemany` in one transaction, commits,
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

States are stored as little-endian float64 blobs of length n_state (exactly
the JSON numbers that were sent); locations and actions as indices of the
system layout, which is recorded in the `meta` table: a data dir belongs to
one system, and a checkpoint of another layout is refused rather than
misreading old rows.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import errno
import functools
import json
import logging
import os
import queue
import socket
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np

# The acknowledgement is a protocol type: the writer makes exactly what the client reads.
from service import ENV_PREFIX
from service.permissions import access_problem
from service.schemas import MAX_BATCH_ID_LENGTH, TransitionAck
from service.validation import TransitionBatch
from trainer.system import SystemSpec
from trainer.transitions import COLUMNS, KEYS, Transitions

try:  # POSIX advisory locks; elsewhere the lock file is only informative
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

SCHEMA_VERSION = 3
"""2: quarantine records say for which models they hold (`scope`). 3: the records of an
operator's forget carry its number (`forget`: 1, 2, ... in order), so a checkpoint that
learned from rows forgotten after it was written is known (`LogReader.forgotten_since`).
An older log is migrated on open (its records hold for every model, as they did, and
none is a forget's)."""
OLD_VERSIONS = (1, 2)
_ADDED_COLUMNS = (("scope", "TEXT"), ("forget", "INTEGER"))
"""The quarantine columns that versions after 1 added, in order."""
DB_NAME = "transitions.sqlite3"
CHECK_FAILURES = 3
"""Integrity checks in a row that cannot read the file before the log counts as broken."""
IDLE_CHECK_S = 1.0
"""How often an idle writer looks whether the log's files are still those it opened."""
PROBE_ROW_BYTES = 1 << 20
"""The largest scratch row of a write probe (a larger probe writes several)."""
PROBE_EVERY_S = 0.25
"""How often, while writes fail, the writer probes whether they work again (readiness
probes at each call too)."""
LOCK_NAME = "service.lock"
GROUP_MAX_ROWS = 50_000
"""Most rows in one group commit (bounds one transaction's size and latency)."""

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS transitions (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    batch_id TEXT,
{record}    received_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS quarantine (
    seq INTEGER PRIMARY KEY,
    reason TEXT NOT NULL,
    quarantined_at REAL NOT NULL,
    scope TEXT,
    forget INTEGER
);
CREATE TABLE IF NOT EXISTS batches (
    batch_id TEXT PRIMARY KEY,
    first_seq INTEGER NOT NULL,
    last_seq INTEGER NOT NULL,
    count INTEGER NOT NULL,
    digest TEXT NOT NULL,
    received_at REAL NOT NULL
);
""".replace("{record}", "".join(
    f"    {c.key} {'BLOB' if c.is_state else 'INTEGER'} NOT NULL,\n" for c in COLUMNS))
"""The log's tables; a transition's columns are the record's (trainer.transitions), a state
stored as its float64 bytes."""

INSERT_COLUMNS = ("seq", "batch_id", *KEYS, "received_at")
MAX_ROWS_PER_INSERT = 1000
"""Rows per multi-row INSERT (also capped by SQLite's limit on bound parameters)."""


def _chunk_sizes(n: int, most: int) -> list[int]:
    """Full statements of `most` rows, the rest in powers of two.

    Each size is its own SQL text, compiled once and cached: the powers of two
    keep that to a dozen statements whatever the batch sizes are.
    """
    sizes = [most] * (n // most)
    rest = n % most
    bit = 1 << max(0, rest.bit_length() - 1)
    while rest:
        if rest >= bit:
            sizes.append(bit)
            rest -= bit
        bit >>= 1
    return sizes


@functools.lru_cache(maxsize=64)
def _insert_sql(n_rows: int) -> str:
    one = "(" + ", ".join("?" * len(INSERT_COLUMNS)) + ")"
    return (f"INSERT INTO transitions ({', '.join(INSERT_COLUMNS)}) VALUES "
            + ", ".join([one] * n_rows))
SELECTED = ", ".join(("seq", *KEYS))
"""What a read selects: the sequence number, then the record's columns in order."""
_QUARANTINED = "SELECT count(*) FROM quarantine"
"""Rows in the quarantine table, whatever scope each record holds for."""
_RECORD_QUARANTINE = (
    "INSERT INTO quarantine (seq, reason, quarantined_at, scope, forget) {rows} "
    "ON CONFLICT(seq) DO UPDATE SET reason = excluded.reason, "
    "quarantined_at = excluded.quarantined_at, scope = excluded.scope, "
    "forget = excluded.forget WHERE quarantine.scope IS NOT NULL")
"""The one way a quarantine record is written, `{rows}` giving (seq, reason, time, scope,
forget): a row another scope had refused takes the new record, but a record for every model
(scope NULL: forgotten by the operator, or a version-1 log's) is never narrowed to one, nor
renumbered (the first forget of a row is the one a checkpoint missed or not)."""
_NEXT_FORGET = "(SELECT coalesce(max(forget), 0) + 1 FROM quarantine)"
"""The number of the forget being recorded (a subquery of no row of its own: evaluated once
per statement)."""
FORGOTTEN = "forgotten by the operator: "
"""How the reason of a forget's records begins (`TransitionLog.forget`)."""


def _clean(scopes: Sequence[str]) -> str:
    """The condition of the rows a learner may train on: every row but those quarantined
    for every model (scope NULL: a version-1 log's records) or for one of `scopes` (its
    domain's fingerprint, its network's scope), each a parameter. Rows another domain or
    network refused are read again (and screened by this one)."""
    marks = ", ".join("?" * len(scopes))
    held = f"scope IS NULL OR scope IN ({marks})" if scopes else "scope IS NULL"
    return f"seq NOT IN (SELECT seq FROM quarantine WHERE {held})"


class LogError(RuntimeError):
    """The log cannot be opened or written; the message says why."""

    def __init__(self, message: str, no_space: bool = False) -> None:
        super().__init__(message)
        self.no_space = no_space
        """The device is full (ENOSPC, SQLITE_FULL): a 507, not a 503."""


def _no_space(e: BaseException) -> bool:
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return getattr(e, "sqlite_errorcode", None) == SQLITE_FULL or "disk is full" in str(e)


SQLITE_FULL = 13
_DAMAGED = (11, 26)
"""SQLite's result codes for a damaged file: SQLITE_CORRUPT, SQLITE_NOTADB."""


class IdentityUnwritten(OSError):
    """The log's identity record could not be written (`strerror` says so, without a
    path); the rows of the commit before it stand."""


def _said(e: BaseException) -> str:
    """An error as the API may say it: no absolute path (an OSError names its file)."""
    if isinstance(e, IdentityUnwritten):
        return str(e.strerror)
    if isinstance(e, OSError) and e.strerror:
        where = f" ({Path(os.fsdecode(e.filename)).name})" if e.filename else ""
        return f"{type(e).__name__}: {e.strerror}{where}"
    return f"{type(e).__name__}: {e}"


def _damaged(e: BaseException) -> bool:
    # An extended code (SQLITE_CORRUPT_INDEX is 779) carries its primary one in its low byte.
    code = getattr(e, "sqlite_errorcode", None)
    return isinstance(code, int) and code & 0xFF in _DAMAGED


def integrity_problem(conn: sqlite3.Connection) -> str | None:
    """What SQLite's `quick_check` finds wrong with the log's file (its first finding), or
    None: every page and record is well formed. It reads the whole file (its cost grows
    with the log); it does not see a flipped bit inside a stored value."""
    try:
        found = conn.execute("PRAGMA quick_check(1)").fetchone()
    except sqlite3.DatabaseError as e:
        if _damaged(e):
            return str(e)
        raise
    if found is not None and found[0] == "ok":
        return None
    # Its report is several lines ("*** in database main ***", "Page 95: ..."): one here.
    said = " ".join(str(None if found is None else found[0]).split())
    return said.removeprefix("*** in database main *** ")


def _damaged_remedy(path: Path) -> str:
    return (f"restore the data dir from a backup, or move {path.name} and its -wal aside "
            f"and start again (the service then asks you to accept the loss with "
            f"{ENV_PREFIX}ACCEPT_LOST_LOG)")


SEQ_RESERVATION = 100_000
"""Sequence numbers reserved ahead by one durable write of the identity record."""
IDENTITY_NAME = "log-identity.json"
"""The log's identity record beside the SQLite file (see `TransitionLog.open`)."""


class BatchConflict(Exception):
    """A batch id that was already used for different transitions."""


@dataclass(frozen=True)
class Layout:
    """What the rows of the log mean: state dimensions, actions, locations and the
    monitor's output G at each location (which rows are the trusted -1 signals)."""

    system: str
    state_names: tuple[str, ...]
    actions: tuple[str, ...]
    locations: tuple[str, ...]
    outputs: tuple[int, ...] | None = None
    """G(l) per location; None in a log from before the outputs were recorded."""

    @classmethod
    def of(cls, spec: SystemSpec) -> Layout:
        return cls(spec.name, tuple(spec.state_names), tuple(spec.actions),
                   tuple(spec.monitor.locations),
                   tuple(int(g) for g in spec.monitor.output_array))

    def to_json(self) -> str:
        doc: dict[str, Any] = {"system": self.system, "state_names": list(self.state_names),
                               "actions": list(self.actions), "locations": list(self.locations)}
        if self.outputs is not None:
            doc["outputs"] = list(self.outputs)
        return json.dumps(doc, sort_keys=True)

    def compatible(self, other: Layout) -> bool:
        # The system's name may change (a renamed spec); the meaning of the rows may not:
        # a location whose G changed would turn the log's unsafe transitions into safe
        # ones (or the reverse) for the learner that replays them.
        same_outputs = None in (self.outputs, other.outputs) or self.outputs == other.outputs
        return same_outputs and (self.state_names, self.actions, self.locations) == (
            other.state_names, other.actions, other.locations)

    def describe(self) -> str:
        places = list(self.locations) if self.outputs is None else [
            f"{name} (G {g:+d})" for name, g in zip(self.locations, self.outputs, strict=True)]
        return (f"{self.system!r} (state {list(self.state_names)}, actions {list(self.actions)}, "
                f"locations {places})")


@dataclass(frozen=True)
class Rows(Transitions):
    """Transitions read back from the log, oldest first, with their sequence numbers."""

    seqs: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(n,) int64."""

    @property
    def last_seq(self) -> int:
        return int(self.seqs[-1]) if len(self) else 0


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


LOST_FILE = "is another log (a missing, emptied or replaced file)"


def _lost_log(record: dict[str, Any], what: str) -> LogError:
    """The refusal of a log that lost acknowledged rows its record (`IDENTITY_NAME`) names:
    the log in the data dir `what`."""
    lost_id = str(record.get("log_id"))
    return LogError(
        f"the transition log in the data dir {what}, but its record ({IDENTITY_NAME}) says log "
        f"{lost_id} had acknowledged rows up to sequence number {record['last_seq']}: "
        f"acknowledged transitions are missing. Restore the log file, or start with "
        f"{ENV_PREFIX}ACCEPT_LOST_LOG={lost_id} to accept the loss (sequence numbers "
        "continue above the lost ones)")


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


def _connect(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=30.0)
    conn.execute("PRAGMA busy_timeout = 30000")
    return conn


def _connect_existing(path: Path) -> sqlite3.Connection:
    """A reader's connection through the file's name that never makes a file there (one
    that is gone stays gone, for `_check_files` to see)."""
    conn = sqlite3.connect(f"{path.absolute().as_uri()}?mode=ro", uri=True,
                           isolation_level=None, check_same_thread=False, timeout=30.0)
    conn.execute("PRAGMA busy_timeout = 30000")
    return conn


def _open_lock_file(path: Path) -> tuple[int, bool]:
    """The lock file's descriptor, and whether this call made the file."""
    while True:
        try:
            return os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644), True
        except FileExistsError:
            pass
        try:
            return os.open(path, os.O_RDWR), False
        except FileNotFoundError:  # deleted between the two opens: try again
            continue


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
        self._lock_fds: list[int] = []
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
        self._reserved = 0
        self._lost: list[dict[str, Any]] = []
        self.broken: str | None = None
        """Why the log's files can no longer hold what it acknowledges (deleted, replaced
        or truncated while open, `_check_files`; damaged in place, `_check_integrity` and
        the writer's errors): every write is refused from then on, and only a restart
        mends it (which `_check_identity` and the open's integrity check judge)."""
        self._files: dict[Path, tuple[int, int, int]] = {}
        """The SQLite file and its WAL as opened: (device, inode, largest size seen)."""

    # -- lifecycle
    def open(self) -> None:
        """Take the data dir, create or check the schema, start the writer thread."""
        self.directory.mkdir(parents=True, exist_ok=True)
        self._refuse_files_it_cannot_write()  # SQLite would open them read-only
        self._take_lock()
        conn: sqlite3.Connection | None = None
        try:
            self._refuse_a_lost_file()  # before SQLite makes one: the data dir stays as found
            conn = _connect(self.path)
            # Before anything is written into it: a damaged file is left as it was found.
            if (problem := integrity_problem(conn)) is not None:
                raise LogError(f"{self.path}: the transition log is damaged (SQLite's "
                               f"quick_check: {problem}): {_damaged_remedy(self.path)}")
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
            self.quarantined = int(conn.execute(_QUARANTINED).fetchone()[0])
            self._check_identity(conn)
        except BaseException as e:
            if conn is not None:
                conn.close()  # a refused log leaves no open WAL behind
            self._release_lock()
            if isinstance(e, sqlite3.DatabaseError):
                raise LogError(f"{self.path}: cannot open the transition log ({e})" + (
                    f": {_damaged_remedy(self.path)}" if _damaged(e) else "")) from e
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
        self._release_lock()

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

    def _take_lock(self) -> None:
        """Hold the data dir: an flock on `LOCK_NAME`, which says who holds it, and one on
        the directory itself. The file's alone would not do: an operator who deletes a
        "stale" lock file would let a second process in beside the first. (A file system
        that cannot lock a directory, as some network ones, keeps the file's, and says so.)
        """
        if fcntl is None:  # pragma: no cover
            return
        path = self.directory / LOCK_NAME
        fd, created = _open_lock_file(path)
        fds = [fd]
        try:
            try:
                self._lock(fds[0], lambda: os.pread(fds[0], 320, 0).decode(errors="replace"))
            except OSError as e:
                raise LogError(f"{self.directory}: cannot lock {LOCK_NAME} ({e}): the data "
                               "dir must be on a file system that takes locks") from None
            fds.append(os.open(self.directory, os.O_RDONLY))
            try:
                self._lock(fds[1], lambda: (self.directory / LOCK_NAME).read_text(
                    errors="replace"))
            except OSError as e:  # not "in use": this file system does not lock it
                os.close(fds.pop())
                log.warning("the data dir %s cannot be locked itself (%s): only %s guards it, "
                            "so do not delete that file while the service runs",
                            self.directory, e, LOCK_NAME)
            os.ftruncate(fds[0], 0)
            # The host too: a process of another container (another PID namespace, the
            # same volume) has a pid that means nothing here, often 1; its host name is
            # the container's.
            os.pwrite(fds[0], f"{os.getpid()} on {socket.gethostname()[:255]}\n".encode(), 0)
        except BaseException:
            if created:  # refused: leave no empty lock file behind to mislead the next reader
                path.unlink(missing_ok=True)
            for fd in fds:
                os.close(fd)
            raise
        self._lock_fds = fds

    def _lock(self, fd: int, holder: Callable[[], str]) -> None:
        """flock `fd`; LogError naming the holder where another process has it, OSError
        where the file system cannot lock it."""
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise
            try:
                who = holder().strip()
            except OSError:
                who = ""
            pid = f"pid {who}" if who else (
                f"pid unknown: the {LOCK_NAME} that names it was deleted, or it is starting "
                f"and has not written it yet; `fuser -v {self.directory}` finds it")
            raise LogError(
                f"{self.directory}: the data dir is in use by another service process "
                f"({pid}); give each process its own data dir (an upgrade in place: stop "
                f"the old process first, or wait for it to have stopped)"
            ) from None

    def _release_lock(self) -> None:
        for fd in self._lock_fds:
            os.close(fd)  # closing the descriptor drops the flock
        self._lock_fds = []

    # -- the log's identity, recorded outside the SQLite file
    @property
    def identity_path(self) -> Path:
        return self.directory / IDENTITY_NAME

    def _read_identity(self) -> dict[str, Any] | None:
        try:
            doc = json.loads(self.identity_path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as e:
            raise LogError(f"{IDENTITY_NAME} in the data dir is unreadable ({e}); it records "
                           "which log this data dir holds: restore it or move the data dir "
                           "aside") from None
        def integer(value: Any) -> bool:
            return isinstance(value, int) and not isinstance(value, bool) and value >= 0

        if not (isinstance(doc, dict) and integer(doc.get("last_seq"))
                and integer(doc.get("reserved_seq", 0))
                and isinstance(doc.get("log_id", ""), str)
                and isinstance(doc.get("lost", []), list)
                and all(isinstance(x, dict) for x in doc.get("lost", []))):
            raise LogError(f"{IDENTITY_NAME} in the data dir is not a log identity record "
                           "(last_seq and reserved_seq whole numbers, log_id a string, lost "
                           "a list of records): restore it or move the data dir aside")
        return doc

    def _write_identity(self, durable: bool, reserved: int | None = None) -> None:
        """Atomically replace the record; fsync only when a new reservation (`reserved`,
        default the current one) is made."""
        doc = {"log_id": self.log_id, "last_seq": self.last_seq,
               "reserved_seq": self._reserved if reserved is None else reserved,
               "lost": self._lost}
        tmp = self.identity_path.with_suffix(".tmp")
        with open(tmp, "w") as f:
            json.dump(doc, f)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, self.identity_path)

    def _note_commit(self) -> None:
        # Sequence numbers are reserved ahead in durable steps, so that a log started after
        # a loss continues above every number ever acknowledged, even one whose record
        # update was not yet on disk; the plain last_seq is rewritten on every commit.
        # A reservation counts once it is on disk: one whose write failed is made again at
        # the next commit (durably), not taken as made.
        try:
            if self.last_seq >= self._reserved:
                reserved = self.last_seq + SEQ_RESERVATION
                self._write_identity(True, reserved)
                self._reserved = reserved
            else:
                self._write_identity(False)
        except OSError as e:
            raise IdentityUnwritten(e.errno, f"the log's identity record {IDENTITY_NAME} "
                                             f"cannot be written ({_said(e)}); the rows "
                                             "committed before stand") from e
        self._identity_error = None

    def _check_identity(self, conn: sqlite3.Connection) -> None:
        """Refuse a log that lost rows its record says were acknowledged.

        The record (`log-identity.json`) holds the log's id and its last
        acknowledged sequence number. A missing, emptied or replaced SQLite file
        would otherwise start as an empty log and hand out sequence number 1
        again. Starting anyway takes ACCEPT_LOST_LOG set to the lost log's id; the
        new log then continues above every number the lost one reserved.
        """
        record = self._read_identity()
        self._lost = list(record.get("lost", [])) if record else []
        self._reserved = int(record.get("reserved_seq", 0)) if record else 0
        if record is None or (record["last_seq"] == 0 and record.get("log_id") != self.log_id):
            self._reserved = max(self._reserved, self.last_seq)
            self._write_identity(True)
            return
        same = record.get("log_id") == self.log_id
        if same and self.last_seq >= record["last_seq"]:
            return
        lost_id = str(record.get("log_id"))
        what = (f"holds rows up to sequence number {self.last_seq} only" if same
                else LOST_FILE if self.count == 0 and not same else "is another log (replaced)")
        if self.accept_lost != lost_id:
            raise _lost_log(record, what)
        log.warning("starting although log %s lost acknowledged rows (up to seq %d)",
                    lost_id, record["last_seq"])
        self._lost.append({"log_id": lost_id, "last_seq": record["last_seq"],
                           "accepted_at": time.time()})
        start = max(record["last_seq"], self._reserved, self.last_seq)
        # AUTOINCREMENT's own record: reopening continues from `start` even before a row.
        conn.execute("DELETE FROM sqlite_sequence WHERE name = 'transitions'")
        conn.execute("INSERT INTO sqlite_sequence (name, seq) VALUES ('transitions', ?)",
                     (start,))
        self.last_seq = start
        self._reserved = start
        self._write_identity(True)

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

    def _refuse_a_lost_file(self) -> None:
        """A log file missing or emptied while its record says rows were acknowledged is
        refused before SQLite makes one, so that nothing stands beside the file to restore
        (`_check_identity` refuses one that opens, under the same message)."""
        if self.path.exists() and self.path.stat().st_size > 0:
            return
        record = self._read_identity()
        if record is None or record["last_seq"] == 0 or self.accept_lost == str(
                record.get("log_id")):
            return
        raise _lost_log(record, LOST_FILE)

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
        missing = [(c, t) for c, t in _ADDED_COLUMNS if c not in columns]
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
                conn = _connect_existing(self.path)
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
                           f"{remedy or 'stop the service and ' + _damaged_remedy(self.path)}")
            log.error("transition log broken: %s", self.broken)

    def _rows_on_disk(self, committed: int) -> bool:
        """Whether a new connection through the file's name reads every row up to
        `committed` (what the log has acknowledged)."""
        try:
            conn = _connect_existing(self.path)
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
                err = LogError(f"could not commit to the transition log: {_said(e)}",
                               _no_space(e))
                for req in group:
                    if not req.future.done():
                        req.future.set_exception(err)

    def _failed(self, e: BaseException, size: int = 0, probe: bool = False) -> None:
        """A write of `size` bytes failed (0: not one of the SQLite file's); a `probe`'s
        failure counts only when it says something new. One that SQLite says found the file
        damaged breaks the log."""
        if _damaged(e):
            self._break(f"{self.path.name} in the data dir is damaged ({e})")
        full = _no_space(e)
        error = "no space left on the data dir's device" if full else _said(e)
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
            chore.future.set_exception(LogError(_said(e), _no_space(e)))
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
        another scope had refused gets this record instead (`_RECORD_QUARANTINE`)."""
        now = time.time()
        reason = reason[:500]
        sql = _RECORD_QUARANTINE.format(rows="VALUES (?, ?, ?, ?, NULL)")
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
        sql = _RECORD_QUARANTINE.format(
            rows=f"SELECT seq, ?, ?, NULL, {_NEXT_FORGET} FROM transitions "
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
                self._identity_error = _said(e)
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
        for size in _chunk_sizes(len(rows), self._rows_per_statement):
            conn.execute(_insert_sql(size), list(chain.from_iterable(rows[i:i + size])))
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


def layout_from_json(text: str) -> Layout:
    doc = json.loads(text)
    outputs = doc.get("outputs")
    return Layout(doc["system"], tuple(doc["state_names"]), tuple(doc["actions"]),
                  tuple(doc["locations"]), None if outputs is None else tuple(outputs))


class LogReader:
    """Reads transitions back by sequence number; one per thread."""

    def __init__(self, path: Path, n_state: int) -> None:
        self.n_state = n_state
        self._conn = _connect(path)

    def close(self) -> None:
        self._conn.close()

    def _decode(self, rows: list[tuple[Any, ...]]) -> Rows:
        n, s = len(rows), self.n_state
        if n == 0:
            return Rows.empty(s, seqs=np.zeros(0, dtype=np.int64))
        seq, *values = zip(*rows, strict=True)
        return Rows(
            **{c.name: np.frombuffer(b"".join(v), dtype="<f8").reshape(n, s) if c.is_state
               else np.asarray(v, dtype=np.int64) for c, v in zip(COLUMNS, values, strict=True)},
            seqs=np.asarray(seq, dtype=np.int64))

    def after(self, seq: int, limit: int, scopes: Sequence[str] = ()) -> Rows:
        """Up to `limit` transitions with sequence number > seq, oldest first, less those
        quarantined for every model or for one of `scopes` (`_clean`)."""
        rows = self._conn.execute(
            f"SELECT {SELECTED} FROM transitions WHERE seq > ? AND {_clean(scopes)} "
            "ORDER BY seq LIMIT ?", (seq, *scopes, limit)).fetchall()
        return self._decode(rows)

    def quarantined(self) -> int:
        """Rows in the quarantine table."""
        return int(self._conn.execute(_QUARANTINED).fetchone()[0])

    def forgotten_since(self, forget: int, upto_seq: int) -> tuple[int, int, int]:
        """Rows with seq <= upto_seq that forgets after number `forget` took: (how many,
        the lowest seq, the highest), (0, 0, 0) for none. A checkpoint written from this log
        through `upto_seq` when `forget` forgets were recorded learned from those rows."""
        n, low, high = self._conn.execute(
            "SELECT count(*), coalesce(min(seq), 0), coalesce(max(seq), 0) FROM quarantine "
            "WHERE forget > ? AND seq <= ?", (forget, upto_seq)).fetchone()
        return int(n), int(low), int(high)

    def forgets(self) -> int:
        """The number of the last forget that took a row (0: none)."""
        return int(self._conn.execute(
            "SELECT coalesce(max(forget), 0) FROM quarantine").fetchone()[0])

    def count_clean(self, first_seq: int, last_seq: int, scopes: Sequence[str] = ()) -> int:
        """Rows with first_seq <= seq <= last_seq that a learner of `scopes` may train on
        (`_clean`): with no scopes, those no record for every model (a forget) holds."""
        row = self._conn.execute(
            f"SELECT count(*) FROM transitions WHERE seq BETWEEN ? AND ? AND {_clean(scopes)}",
            (first_seq, last_seq, *scopes))
        return int(row.fetchone()[0])

    def count_between(self, first_seq: int, last_seq: int) -> int:
        """Rows with first_seq <= sequence number <= last_seq."""
        row = self._conn.execute("SELECT count(*) FROM transitions WHERE seq BETWEEN ? AND ?",
                                 (first_seq, last_seq))
        return int(row.fetchone()[0])

    def newest(self, per_group: int, unsafe_locations: list[int], after_seq: int = 0,
               scopes: Sequence[str] = ()) -> tuple[Rows, int]:
        """The newest `per_group` transitions into unsafe and into safe locations.

        That is all a double buffer of capacity `per_group` can hold, so a
        replay after a restart reads at most 2 * capacity rows however long
        the log is; only rows with seq > `after_seq` count, less those quarantined for
        every model or for one of `scopes` (`_clean`). Returns the rows
        (oldest first) and the highest sequence number at the time of
        reading, from which tailing continues.
        """
        conn = self._conn
        conn.execute("BEGIN")
        try:
            upto = int(conn.execute(
                "SELECT coalesce(max(seq), 0) FROM transitions").fetchone()[0])
            marks = ",".join("?" * len(unsafe_locations))
            clean = _clean(scopes)
            parts: list[tuple[Any, ...]] = []
            if unsafe_locations:
                parts += conn.execute(
                    f"SELECT {SELECTED} FROM transitions WHERE seq > ? AND seq <= ? AND "
                    f"next_location IN ({marks}) AND {clean} ORDER BY seq DESC LIMIT ?",
                    (after_seq, upto, *unsafe_locations, *scopes, per_group)).fetchall()
                safe_sql = (f"SELECT {SELECTED} FROM transitions WHERE seq > ? AND seq <= ? "
                            f"AND next_location NOT IN ({marks}) AND {clean} "
                            "ORDER BY seq DESC LIMIT ?")
            else:
                safe_sql = (f"SELECT {SELECTED} FROM transitions WHERE seq > ? AND seq <= ? "
                            f"AND {clean} ORDER BY seq DESC LIMIT ?")
            parts += conn.execute(safe_sql, (after_seq, upto, *unsafe_locations, *scopes,
                                             per_group)).fetchall()
        finally:
            conn.execute("COMMIT")
        parts.sort(key=lambda r: r[0])
        return self._decode(parts), upto
