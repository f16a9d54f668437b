"""What the transition log's SQLite file holds, and the SQL that writes and reads it.

States are stored as little-endian float64 blobs of length n_state (exactly
the JSON numbers that were sent); locations and actions as indices of the
system layout, which is recorded in the `meta` table: a data dir belongs to
one system, and a checkpoint of another layout is refused rather than
misreading old rows.
"""

from __future__ import annotations

import functools
import json
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trainer.system import SystemSpec
from trainer.transitions import COLUMNS, KEYS

SCHEMA_VERSION = 3
"""2: quarantine records say for which models they hold (`scope`). 3: the records of an
operator's forget carry its number (`forget`: 1, 2, ... in order), so a checkpoint that
learned from rows forgotten after it was written is known (`LogReader.forgotten_since`).
An older log is migrated on open (its records hold for every model, as they did, and
none is a forget's)."""
OLD_VERSIONS = (1, 2)
ADDED_COLUMNS = (("scope", "TEXT"), ("forget", "INTEGER"))
"""The quarantine columns that versions after 1 added, in order."""
DB_NAME = "transitions.sqlite3"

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


def chunk_sizes(n: int, most: int) -> list[int]:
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
def insert_sql(n_rows: int) -> str:
    one = "(" + ", ".join("?" * len(INSERT_COLUMNS)) + ")"
    return (f"INSERT INTO transitions ({', '.join(INSERT_COLUMNS)}) VALUES "
            + ", ".join([one] * n_rows))
SELECTED = ", ".join(("seq", *KEYS))
"""What a read selects: the sequence number, then the record's columns in order."""
QUARANTINED = "SELECT count(*) FROM quarantine"
"""Rows in the quarantine table, whatever scope each record holds for."""
RECORD_QUARANTINE = (
    "INSERT INTO quarantine (seq, reason, quarantined_at, scope, forget) {rows} "
    "ON CONFLICT(seq) DO UPDATE SET reason = excluded.reason, "
    "quarantined_at = excluded.quarantined_at, scope = excluded.scope, "
    "forget = excluded.forget WHERE quarantine.scope IS NOT NULL")
"""The one way a quarantine record is written, `{rows}` giving (seq, reason, time, scope,
forget): a row another scope had refused takes the new record, but a record for every model
(scope NULL: forgotten by the operator, or a version-1 log's) is never narrowed to one, nor
renumbered (the first forget of a row is the one a checkpoint missed or not)."""
NEXT_FORGET = "(SELECT coalesce(max(forget), 0) + 1 FROM quarantine)"
"""The number of the forget being recorded (a subquery of no row of its own: evaluated once
per statement)."""
FORGOTTEN = "forgotten by the operator: "
"""How the reason of a forget's records begins (`TransitionLog.forget`)."""


def trainable(scopes: Sequence[str]) -> str:
    """The condition of the rows a learner may train on: every row but those quarantined
    for every model (scope NULL: a version-1 log's records) or for one of `scopes` (its
    domain's fingerprint, its network's scope), each a parameter. Rows another domain or
    network refused are read again (and screened by this one)."""
    marks = ", ".join("?" * len(scopes))
    held = f"scope IS NULL OR scope IN ({marks})" if scopes else "scope IS NULL"
    return f"seq NOT IN (SELECT seq FROM quarantine WHERE {held})"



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



def layout_from_json(text: str) -> Layout:
    doc = json.loads(text)
    outputs = doc.get("outputs")
    return Layout(doc["system"], tuple(doc["state_names"]), tuple(doc["actions"]),
                  tuple(doc["locations"]), None if outputs is None else tuple(outputs))



def connect(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=30.0)
    conn.execute("PRAGMA busy_timeout = 30000")
    return conn


def connect_existing(path: Path) -> sqlite3.Connection:
    """A reader's connection through the file's name that never makes a file there (one
    that is gone stays gone, for `_check_files` to see)."""
    conn = sqlite3.connect(f"{path.absolute().as_uri()}?mode=ro", uri=True,
                           isolation_level=None, check_same_thread=False, timeout=30.0)
    conn.execute("PRAGMA busy_timeout = 30000")
    return conn
