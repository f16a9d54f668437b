"""A long training stopped by a signal: between two of its steps, keeping what it learned.

`train` and the experiment take the first Ctrl-C or SIGTERM as "end where you are and
keep what was learned" and a second one as "stop at once"; the experiment's worker
processes take theirs from their parent (`trainer.parallel`). What a stopped training
keeps is saved uncalibrated (`trainer.loop.TrainResult.save_uncalibrated`), and
`calibrate_command` says how to judge it.
"""

from __future__ import annotations

import contextlib
import shlex
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

INTERRUPTED = 130
"""The exit status of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it)."""
TERMINATED = 143
"""The exit status of a command stopped by SIGTERM (128 + SIGTERM)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (`kill`, `timeout`, a batch system's stop), raised where the command is, so that
    it stops as on Ctrl-C: `train` saves a finished training first, the experiment stops its
    workers (Python's own SIGTERM ends the process with no clean-up at all)."""


def exit_status(signum: int) -> int:
    """The exit status of a command stopped by `signum` (SIGINT or SIGTERM)."""
    return TERMINATED if signum == signal.SIGTERM else INTERRUPTED


def signal_name(signum: int) -> str:
    """How a user knows the signal: Ctrl-C for SIGINT."""
    return "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name


def say_stopped(signum: int) -> int:
    """Say on stderr, in one line and not as a traceback through whatever the command was
    doing, that `signum` stopped it; its exit status (`exit_status`)."""
    how = "terminated" if signum == signal.SIGTERM else "interrupted"
    print(f"\n{how} ({signal_name(signum)})", file=sys.stderr)
    return exit_status(signum)


@contextlib.contextmanager
def stop_said() -> Iterator[None]:
    """An entry point's start, before its command says its own stops: a Ctrl-C there (the
    imports of torch and the app take a second or two) ends the process as a stopped
    command does (`say_stopped`), not with a traceback through the imports."""
    try:
        yield
    except KeyboardInterrupt as e:
        raise SystemExit(say_stopped(signal.SIGTERM if isinstance(e, Terminated)
                                     else signal.SIGINT)) from None


TRAINING_NOTICE = "the training stops after this step and is saved as it is"
"""What `train` says at the first signal."""


class Stopping:
    """The first of `signals` while a training steps, asked for between two of its steps
    (`requested`, the `stop` of `trainer.loop.train`): a long training ends where it is and
    keeps what it learned. `notice`: said on stderr at that first signal (None: nothing,
    a worker's). A second one raises at once, as a signal does elsewhere, where
    `again_at_once`; otherwise it is the same request again (an experiment's worker, whose
    parent asks it to stop and, at its own second signal, kills it: a batch system's
    SIGTERM to every process of the job must not make the parent's request a second one).
    Only the main thread receives signals; elsewhere nothing is installed."""

    def __init__(self, notice: str | None = TRAINING_NOTICE,
                 signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM),
                 again_at_once: bool = True) -> None:
        self.signal: int | None = None
        self._notice, self._signals, self._again = notice, tuple(signals), again_at_once
        self._previous: dict[int, Any] = {}

    def requested(self) -> bool:
        return self.signal is not None

    def _on_signal(self, signum: int, frame: object) -> None:
        if self.signal is not None:
            if self._again:
                raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt
            return
        self.signal = signum
        if self._notice is not None:
            print(f"\n{signal_name(signum)}: {self._notice} (again: stop at once, saving "
                  "nothing)", file=sys.stderr)

    def __enter__(self) -> Stopping:
        if threading.current_thread() is threading.main_thread():
            for signum in self._signals:
                # One the process ignores stays ignored (a script's `train ... &` ignores
                # Ctrl-C, and the terminal's must not stop its background training).
                if signal.getsignal(signum) is not signal.SIG_IGN:
                    self._previous[signum] = signal.signal(signum, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)


def calibrate_command(checkpoint: Path, system: str | None) -> str:
    """The `calibrate` command line that judges a training saved uncalibrated to
    `checkpoint`: calibrate requires its --out, and a system file's hooks come only with
    --system (`system`: the name or file the training was given, None for the pendulum)."""
    calibrated = checkpoint.with_name(
        f"{checkpoint.stem}-calibrated{checkpoint.suffix or '.safetensors'}")
    named = [] if system is None else ["--system", system]
    return shlex.join(["safety-estimator", "calibrate", str(checkpoint), "--out",
                       str(calibrated), *named])
