"""What the commands and configs check before any work: seeds, and where a command writes."""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path


def seed_problem(value: object, name: str) -> str | None:
    """Why `value` cannot be the seed `name`: every generator here takes a whole number in
    [0, 2**63); None where it can."""
    if type(value) is int and 0 <= value < 2**63:
        return None
    return f"{name} must be a whole number in [0, 2**63), got {value!r}"


def seed_arg(text: str) -> int:
    """A `--seed` (`seed_problem`)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a seed must be a whole number, got {text!r}"
                                         ) from None
    problem = seed_problem(value, "a seed")
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return value


def output_problem(path: Path, flag: str, folder: bool) -> str | None:
    """Why `path` cannot be written as a file (`folder` False) or made as a folder, found
    before the work that would end in writing it; None where nothing stands in the way.

    A file where the folder should be, or a folder where the file should be, any part of
    the path above it that is a file (a mkdir would fail there only after hours of
    training), and a folder that takes no new file (read-only, another user's, a file
    system such as /proc): the nearest folder of the path that exists is tried with a file
    made and removed at once, which asks the file system itself (a permission check alone
    would pass for root on a read-only mount).
    """
    try:
        if folder and path.exists() and not path.is_dir():
            return f"{flag} {path} is a file; give a folder"
        if not folder and path.is_dir():
            return f"{flag} {path} is a directory; give the file's name"
        nearest = path if folder and path.is_dir() else None
        for above in path.parents:
            if nearest is not None:
                break
            if above.exists():
                if not above.is_dir():
                    return f"{flag} {path}: {above} is a file, not a folder"
                nearest = above
    except OSError as e:  # a folder above it that cannot be looked into (another user's)
        return f"{flag} {path}: {e.filename or path} cannot be looked up ({e.strerror or e})"
    if nearest is None:
        return None
    try:
        fd, probe = tempfile.mkstemp(prefix=".safety-estimator-probe.", dir=nearest)
    except OSError as e:
        return f"{flag} {path}: no file can be written in {nearest} ({e.strerror or e})"
    os.close(fd)
    try:
        os.unlink(probe)
    except OSError as e:  # a folder that takes new files and lets none go (append-only)
        return f"{flag} {path}: {nearest} takes a file but lets none be removed ({probe} " \
               f"stays: {e.strerror or e})"
    return None
