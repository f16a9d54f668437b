"""Checkpoints by name: what a reload may read, how it reads it, how responses name it.

A reload names a checkpoint, never a path: a file in the data dir's
`checkpoints/` folder (`online-1.safetensors`, the `.safetensors` may be
left out) or the bundled default (`bundled:default`). Only regular files are
read (no FIFO, device or symlink), at most MAX_CHECKPOINT_BYTES, within
RELOAD_TIMEOUT_S; a write token must not let anyone read /dev/zero or
/etc/shadow through the service.

Responses name checkpoints relative to the data dir (`checkpoints/x.safetensors`),
as `bundled:default`, or by file name for the start-up checkpoint outside the
data dir (`start:x.safetensors`): no absolute path ever leaves the process.
"""

from __future__ import annotations

import errno
import os
import re
import stat
from pathlib import Path

from service import problems
from service.schemas import CHECKPOINT_NAME_PATTERN, CHECKPOINT_SUFFIX
from service.settings import ENV_PREFIX, Settings
from trainer.checkpoint import Checkpoint, CheckpointError, checkpoint_from_bytes
from trainer.checkpoint import default_checkpoint_path as bundled_path
from trainer.online import trained_rule

BUNDLED = "bundled:default"
SUFFIX = CHECKPOINT_SUFFIX
_NAME = re.compile(CHECKPOINT_NAME_PATTERN)


REQUEST_ERRNOS = frozenset({errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.ELOOP,
                            errno.ENAMETOOLONG, errno.ENXIO})
"""The read errors a reload's name is at fault for: it names no file, a folder, a link,
a name too long. Every other (EIO, EACCES, EPERM, EMFILE, ENOMEM...) is the server's: its
disk, its permissions, its limits, which no other name would mend."""


class CheckpointUnreadable(RuntimeError):
    """A checkpoint file the server could not read for a reason of its own (`REQUEST_ERRNOS`
    lists those that are the request's): a reload answers 503 with it, not the 422 of a
    name that holds no checkpoint, and the model keeps serving."""


def read_error(e: OSError, where: str) -> CheckpointError | CheckpointUnreadable:
    """The one judgement of a checkpoint read's OSError: the request's (CheckpointError,
    a 422 on the name) or the server's (CheckpointUnreadable, a 503)."""
    text = f"{where}: cannot read checkpoint ({e.strerror or e})"
    if e.errno in REQUEST_ERRNOS:
        return CheckpointError(text)
    return CheckpointUnreadable(f"{text}; the server's fault, not the name's: "
                                         "check the file's permissions and the disk, then "
                                         "send the reload again")


def display_name(path: Path | None, settings: Settings) -> str | None:
    """How a response names a checkpoint file: never an absolute path.

    The bundled checkpoint (or a link to it) by its reload name, wherever the data dir
    is; else a file in the data dir by its place there, as named first (a link there
    is named where it is, not where it points), then resolved; else `start:<file
    name>` (the start checkpoint from elsewhere).
    """
    if path is None:
        return None
    try:
        resolved, root = path.resolve(), settings.data_dir.resolve()
    except (OSError, RuntimeError):  # RuntimeError: a symlink loop (Python 3.11)
        resolved = root = None
    if resolved is not None and resolved == bundled_path().resolve():
        return BUNDLED
    for place, where in ((Path(os.path.abspath(path)), Path(os.path.abspath(settings.data_dir))),
                         (resolved, root)):
        if place is not None and where is not None and place.is_relative_to(where):
            return place.relative_to(where).as_posix()
    return f"start:{path.name}"


def resolve(name: str, settings: Settings) -> Path:
    """The file a reload name stands for; CheckpointError for a name that is no name."""
    if name == BUNDLED:
        return bundled_path()
    return named_path(name, settings)


def named_path(name: str, settings: Settings) -> Path:
    """The file of a checkpoint name in the data dir's checkpoints/ folder, `SUFFIX` added
    if missing (what a reload reads and POST /v1/checkpoints writes); CheckpointError for
    a name that is no name.

    The pattern judges a name without its `SUFFIX`: the name and its suffix is the same
    file as the name, however long (the longest names' files could otherwise not be
    written or reloaded by the file name a write answers)."""
    if not _NAME.fullmatch(name):
        raise CheckpointError(
            f"{problems.quoted(name)} is not a checkpoint name: use a file name in the data dir's "
            f"checkpoints/ folder (letters, digits, '.', '_', '-') or {BUNDLED!r}")
    return settings.checkpoints_dir / (name if name.endswith(SUFFIX) else name + SUFFIX)


def read_bounded(path: Path, where: str, max_bytes: int, follow_link: bool = False
                 ) -> Checkpoint:
    """Read and parse a regular file of at most `max_bytes`; errors never quote its bytes.

    A link is refused unless `follow_link`: a name in checkpoints/ (a folder clients write)
    must be the file itself, while the start checkpoint is the operator's path, which may
    be a link swapped to the next model (a Kubernetes ConfigMap mount, `ln -sfn`); it is
    read through it at the start and on each reload of it.
    """
    flags = os.O_RDONLY | (0 if follow_link else getattr(os, "O_NOFOLLOW", 0)) \
        | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        # Without O_NOFOLLOW, ELOOP is a loop of links (or too many): no link to refuse.
        if e.errno == errno.ELOOP and not follow_link:
            raise CheckpointError(f"{where}: is a symbolic link; name the file itself") from None
        raise read_error(e, where) from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise CheckpointError(f"{where}: not a regular file")
        if info.st_size > max_bytes:
            raise CheckpointError(f"{where}: {info.st_size} bytes, over the limit of "
                                  f"{max_bytes} (setting {ENV_PREFIX}MAX_CHECKPOINT_BYTES)")
        chunks: list[bytes] = []
        size = 0
        while chunk := os.read(fd, 1 << 20):
            size += len(chunk)
            if size > max_bytes:  # grew while being read
                raise CheckpointError(f"{where}: over the limit of {max_bytes} bytes")
            chunks.append(chunk)
    except OSError as e:
        raise read_error(e, where) from None
    finally:
        os.close(fd)
    return learnable(checkpoint_from_bytes(b"".join(chunks), path, where), where)


def learnable(checkpoint: Checkpoint, where: str) -> Checkpoint:
    """`checkpoint`, if the online learner can go on from it: its training recorded an
    update rule this trainer has (`trainer.online.trained_rule`); CheckpointError naming
    `where` if not, before the learner is handed it."""
    try:
        trained_rule(checkpoint)
    except ValueError as e:
        raise CheckpointError(f"{where}: {e}") from None
    return checkpoint
