"""The transition log's identity record, kept beside its SQLite file.

The record (`IDENTITY_NAME`) holds the log's id and its last acknowledged
sequence number. A missing, emptied or replaced SQLite file would otherwise
start as an empty log and hand out sequence number 1 again, so a start checks
the log it opens against the record. Starting anyway takes ACCEPT_LOST_LOG set
to the lost log's id; the new log then continues above every number the lost
one reserved.
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import time
from pathlib import Path
from typing import Any

from service import ENV_PREFIX
from service.log_errors import IdentityUnwritten, LogError, said

log = logging.getLogger(__name__)

SEQ_RESERVATION = 100_000
"""Sequence numbers reserved ahead by one durable write of the identity record."""
IDENTITY_NAME = "log-identity.json"
"""The log's identity record beside the SQLite file."""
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


def _whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


class LogIdentity:
    """The identity record of the log in `directory`: read and checked at the log's open,
    rewritten after each commit (`note_commit`)."""

    def __init__(self, directory: Path) -> None:
        self.path = Path(directory) / IDENTITY_NAME
        self.reserved = 0
        """Sequence numbers up to this one are reserved by a record on disk."""
        self.lost: list[dict[str, Any]] = []
        """The lost logs an operator accepted losing (ACCEPT_LOST_LOG), oldest first."""

    def read(self) -> dict[str, Any] | None:
        """The record as on disk (None: there is none); LogError if it is unreadable or not
        a record."""
        try:
            doc = json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as e:
            raise LogError(f"{IDENTITY_NAME} in the data dir is unreadable ({e}); it records "
                           "which log this data dir holds: restore it or move the data dir "
                           "aside") from None
        if not (isinstance(doc, dict) and _whole(doc.get("last_seq"))
                and _whole(doc.get("reserved_seq", 0))
                and isinstance(doc.get("log_id", ""), str)
                and isinstance(doc.get("lost", []), list)
                and all(isinstance(x, dict) for x in doc.get("lost", []))):
            raise LogError(f"{IDENTITY_NAME} in the data dir is not a log identity record "
                           "(last_seq and reserved_seq whole numbers, log_id a string, lost "
                           "a list of records): restore it or move the data dir aside")
        return doc

    def write(self, log_id: str, last_seq: int, durable: bool,
              reserved: int | None = None) -> None:
        """Atomically replace the record; fsync only when a new reservation (`reserved`,
        default the current one) is made."""
        doc = {"log_id": log_id, "last_seq": last_seq,
               "reserved_seq": self.reserved if reserved is None else reserved,
               "lost": self.lost}
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w") as f:
            json.dump(doc, f)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def note_commit(self, log_id: str, last_seq: int) -> None:
        """The record after a commit up to `last_seq`; IdentityUnwritten if it cannot be
        written (the rows committed stand)."""
        # Sequence numbers are reserved ahead in durable steps, so that a log started after
        # a loss continues above every number ever acknowledged, even one whose record
        # update was not yet on disk; the plain last_seq is rewritten on every commit.
        # A reservation counts once it is on disk: one whose write failed is made again at
        # the next commit (durably), not taken as made.
        try:
            if last_seq >= self.reserved:
                reserved = last_seq + SEQ_RESERVATION
                self.write(log_id, last_seq, True, reserved)
                self.reserved = reserved
            else:
                self.write(log_id, last_seq, False)
        except OSError as e:
            raise IdentityUnwritten(e.errno, f"the log's identity record {IDENTITY_NAME} "
                                             f"cannot be written ({said(e)}); the rows "
                                             "committed before stand") from e

    def check(self, conn: sqlite3.Connection, log_id: str, last_seq: int, count: int,
              accept_lost: str | None) -> int:
        """Refuse (LogError) a log that lost rows its record says were acknowledged, unless
        `accept_lost` names the lost log. Returns the sequence number the log goes on from:
        `last_seq`, or above every number the lost log reserved (then set in SQLite's
        AUTOINCREMENT record on `conn`, so that a reopen continues from there too)."""
        record = self.read()
        self.lost = list(record.get("lost", [])) if record else []
        self.reserved = int(record.get("reserved_seq", 0)) if record else 0
        if record is None or (record["last_seq"] == 0 and record.get("log_id") != log_id):
            self.reserved = max(self.reserved, last_seq)
            self.write(log_id, last_seq, True)
            return last_seq
        same = record.get("log_id") == log_id
        if same and last_seq >= record["last_seq"]:
            return last_seq
        lost_id = str(record.get("log_id"))
        what = (f"holds rows up to sequence number {last_seq} only" if same
                else LOST_FILE if count == 0 and not same else "is another log (replaced)")
        if accept_lost != lost_id:
            raise _lost_log(record, what)
        log.warning("starting although log %s lost acknowledged rows (up to seq %d)",
                    lost_id, record["last_seq"])
        self.lost.append({"log_id": lost_id, "last_seq": record["last_seq"],
                          "accepted_at": time.time()})
        start = max(record["last_seq"], self.reserved, last_seq)
        # AUTOINCREMENT's own record: reopening continues from `start` even before a row.
        conn.execute("DELETE FROM sqlite_sequence WHERE name = 'transitions'")
        conn.execute("INSERT INTO sqlite_sequence (name, seq) VALUES ('transitions', ?)",
                     (start,))
        self.reserved = start
        self.write(log_id, start, True)
        return start

    def refuse_a_lost_file(self, db_path: Path, accept_lost: str | None) -> None:
        """A log file missing or emptied while its record says rows were acknowledged is
        refused before SQLite makes one, so that nothing stands beside the file to restore
        (`check` refuses one that opens, under the same message)."""
        if db_path.exists() and db_path.stat().st_size > 0:
            return
        record = self.read()
        if record is None or record["last_seq"] == 0 or accept_lost == str(
                record.get("log_id")):
            return
        raise _lost_log(record, LOST_FILE)
