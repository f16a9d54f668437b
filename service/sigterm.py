"""SIGTERM ends the process from the entry points' first line, also as a container's PID 1.

The image runs `safety-estimator serve` as PID 1 of its PID namespace, and the kernel does
not deliver to that process a signal whose action is the default: until uvicorn installs
its handlers (after the imports of torch and the app) a `docker stop` was dropped, so
the service went on to start and serve, and was killed 10 s later (a command such as
`train` ignored it throughout). The entry points install `stop_on_sigterm()` before they
import anything heavy; uvicorn replaces it while it serves and puts it back after.

They hold a Ctrl-C from there too (`hold_ctrl_c`), until the rule that says a stop in one
line (`trainer.stopping.stop_said`) is loaded and takes it (`release_ctrl_c`).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType


def _stop(signum: int, frame: FrameType | None) -> None:
    signal.signal(signum, signal.SIG_DFL)
    signal.raise_signal(signum)  # any other process ends here, as without a handler
    # Still running: PID 1 of a PID namespace, which the kernel spared the default action.
    raise SystemExit(128 + signum)


def stop_on_sigterm() -> None:
    """End the process on SIGTERM (at once; as PID 1 with SystemExit), unless a handler is
    already installed (or where it cannot be: only the main thread installs handlers)."""
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
        signal.signal(signal.SIGTERM, _stop)


_held: list[int] = []
"""The Ctrl-Cs that came while `hold_ctrl_c` held them."""


def _hold(signum: int, frame: FrameType | None) -> None:
    _held.append(signum)


def hold_ctrl_c() -> None:
    """Hold a Ctrl-C until `release_ctrl_c`: the entry points' first imports load the rule
    that says a stop (`trainer.stopping`, with the trainer package: numpy and Gymnasium, a
    third of a second), and a Ctrl-C there would be a traceback through them. Left alone
    where Ctrl-C is not Python's own (ignored, as in `cmd &`) or off the main thread."""
    if (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
        signal.signal(signal.SIGINT, _hold)


def release_ctrl_c() -> None:
    """Give Ctrl-C back to Python (KeyboardInterrupt), raising the one `hold_ctrl_c` held:
    called inside `trainer.stopping.stop_said`, which says it."""
    if signal.getsignal(signal.SIGINT) is _hold:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if _held:
        _held.clear()
        raise KeyboardInterrupt



@contextlib.contextmanager
def ctrl_c_said() -> Iterator[None]:
    """The rest of an entry point's start, a Ctrl-C in it (or one `hold_ctrl_c` held) said
    as a stopped command says it (`trainer.stopping.stop_said`: one line, 130). Imported
    here, not at the top: it loads the trainer package (numpy), after the entry point's
    thread defaults."""
    from trainer.stopping import stop_said

    with stop_said():
        release_ctrl_c()
        yield
