"""Progress bars on stderr (tqdm), shared by the commands and the experiment."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager


@contextmanager
def progress_bar(total: int, desc: str, enabled: bool) -> Iterator[Callable[[int, int], None]]:
    """A bar of `total` episodes; yields `update(done, total)`, the `progress` callback of
    `trainer.loop.train` (it only moves forward)."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="ep", disable=not enabled, file=sys.stderr,
               dynamic_ncols=True)

    def update(done: int, _total: int) -> None:
        if done > bar.n:
            bar.update(done - bar.n)

    try:
        yield update
    finally:
        bar.close()
