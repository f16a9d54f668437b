"""The data dir's lock: one service process per data dir, and who holds it when refused."""

from __future__ import annotations

import errno
import logging
import os
import socket
from collections.abc import Callable
from pathlib import Path

from service.log_errors import LogError

try:  # POSIX advisory locks; elsewhere the lock file is only informative
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

LOCK_NAME = "service.lock"
"""The lock file in the data dir; it names the process that holds it."""


def open_lock_file(path: Path) -> tuple[int, bool]:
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


class DataDirLock:
    """The hold of one data dir: `take()` it (LogError naming the holder if another process
    has it), `release()` it."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self._fds: list[int] = []

    def take(self) -> None:
        """Hold the data dir: an flock on `LOCK_NAME`, which says who holds it, and one on
        the directory itself. The file's alone would not do: an operator who deletes a
        "stale" lock file would let a second process in beside the first. (A file system
        that cannot lock a directory, as some network ones, keeps the file's, and says so.)
        """
        if fcntl is None:  # pragma: no cover
            return
        path = self.directory / LOCK_NAME
        fd, created = open_lock_file(path)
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
        self._fds = fds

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

    def release(self) -> None:
        for fd in self._fds:
            os.close(fd)  # closing the descriptor drops the flock
        self._fds = []
