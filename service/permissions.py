"""Whether this process may use a file of the data dir, and what to do where it may not.

One check for the log's files and for checkpoints/: a container run as root before, a
restore or a `chown` of the folder alone leaves files another user owns, and the
service's user finds out only when it writes (SQLite even opens such a log read-only
without a word).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path


def access_problem(path: Path, mode: int, data_dir: Path) -> str | None:
    """Why this process cannot use `path` in `mode` (`os.R_OK`, `os.W_OK`, ...), naming the
    file, both users and the fix; None where it can, or where `path` is not there."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    # The effective uid, which opens the files (a process whose real uid differs, set-uid
    # or a partial privilege drop, would pass a real-uid check).
    if os.access(path, mode, effective_ids=os.access in os.supports_effective_ids):
        return None
    if mode & os.W_OK and _read_only_mount(path):
        # No owner or mode would help: named as a user's, the remedy read "chown -R" to
        # the very user who owns it (a read-only volume, `docker run -v ...:ro`).
        return (f"{path}: it is on a read-only file system: the data dir must be on a "
                "writable one (mount it read-write)")
    euid = os.geteuid() if hasattr(os, "geteuid") else None  # none on Windows
    who = "this process" if euid is None else f"this process (uid {euid})"
    fix = f"chown -R {euid} {data_dir}" if euid is not None else "the files' permissions"
    verb = "write" if mode & os.W_OK else "read"
    return (f"{path}: {who} cannot {verb} it (owner uid {st.st_uid}, "
            f"{stat.filemode(st.st_mode)}): the data dir and every file in it must be "
            f"writable by the service's user ({fix})")


def _read_only_mount(path: Path) -> bool:
    """Whether `path` lies on a file system mounted read-only (False where that cannot be
    told: no statvfs, as on Windows)."""
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except (AttributeError, OSError):
        return False
