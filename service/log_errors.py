"""Why the transition log refuses: its errors, and how SQLite's and the OS's are said."""

from __future__ import annotations

import errno
import os
import sqlite3
from pathlib import Path

from service import ENV_PREFIX


class LogError(RuntimeError):
    """The log cannot be opened or written; the message says why."""

    def __init__(self, message: str, no_space: bool = False) -> None:
        super().__init__(message)
        self.no_space = no_space
        """The device is full (ENOSPC, SQLITE_FULL): a 507, not a 503."""


def out_of_space(e: BaseException) -> bool:
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return getattr(e, "sqlite_errorcode", None) == SQLITE_FULL or "disk is full" in str(e)


SQLITE_FULL = 13
DAMAGED_CODES = (11, 26)
"""SQLite's result codes for a damaged file: SQLITE_CORRUPT, SQLITE_NOTADB."""


class IdentityUnwritten(OSError):
    """The log's identity record could not be written (`strerror` says so, without a
    path); the rows of the commit before it stand."""


def said(e: BaseException) -> str:
    """An error as the API may say it: no absolute path (an OSError names its file)."""
    if isinstance(e, IdentityUnwritten):
        return str(e.strerror)
    if isinstance(e, OSError) and e.strerror:
        where = f" ({Path(os.fsdecode(e.filename)).name})" if e.filename else ""
        return f"{type(e).__name__}: {e.strerror}{where}"
    return f"{type(e).__name__}: {e}"


def damaged(e: BaseException) -> bool:
    # An extended code (SQLITE_CORRUPT_INDEX is 779) carries its primary one in its low byte.
    code = getattr(e, "sqlite_errorcode", None)
    return isinstance(code, int) and code & 0xFF in DAMAGED_CODES


def integrity_problem(conn: sqlite3.Connection) -> str | None:
    """What SQLite's `quick_check` finds wrong with the log's file (its first finding), or
    None: every page and record is well formed. It reads the whole file (its cost grows
    with the log); it does not see a flipped bit inside a stored value."""
    try:
        found = conn.execute("PRAGMA quick_check(1)").fetchone()
    except sqlite3.DatabaseError as e:
        if damaged(e):
            return str(e)
        raise
    if found is not None and found[0] == "ok":
        return None
    # Its report is several lines ("*** in database main ***", "Page 95: ..."): one here.
    said = " ".join(str(None if found is None else found[0]).split())
    return said.removeprefix("*** in database main *** ")


def damaged_remedy(path: Path) -> str:
    return (f"restore the data dir from a backup, or move {path.name} and its -wal aside "
            f"and start again (the service then asks you to accept the loss with "
            f"{ENV_PREFIX}ACCEPT_LOST_LOG)")


class BatchConflict(Exception):
    """A batch id that was already used for different transitions."""
