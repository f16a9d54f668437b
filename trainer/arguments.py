"""What the commands and configs check before any work: seeds, and where a command writes."""

from __future__ import annotations

import argparse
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

    A file where the folder should be, or a folder where the file should be, and any
    part of the path above it that is a file (a mkdir would fail there only after hours
    of training). Permissions are left to the write itself.
    """
    if folder and path.exists() and not path.is_dir():
        return f"{flag} {path} is a file; give a folder"
    if not folder and path.is_dir():
        return f"{flag} {path} is a directory; give the file's name"
    for above in path.parents:
        if above.exists():
            if not above.is_dir():
                return f"{flag} {path}: {above} is a file, not a folder"
            break
    return None
