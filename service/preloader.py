"""Servers forked from one process that has imported the service: a test suite's fast start.

Most of a server's start is importing torch, numpy and the service. A
`Preloader` pays that once: it is a subprocess that imports what
`python -m service` imports (after the same `set_env_defaults()`), then forks
one child per request, and each child runs the same `service.main.main(argv)` with the
requested environment, working directory and log file, in its own process
(it can be stopped with SIGTERM and crashed with SIGKILL like any server).

Protocol: JSON lines, no pickle. Requests go to the preloader's stdin, each
with an id; replies come back on a pipe of their own (the preloader's stdout
and stderr are the test process's, so a stray print cannot corrupt them):
``ready`` once the imports are done, ``{id, pid}`` or ``{id, error}`` per
fork, ``{id, sent}`` per signal, and ``{exit, code}`` when a child ends. The
preloader signals its children itself: as their parent it knows a pid is
still its own (a pid signalled from outside may already belong to another
process). When its stdin closes (the test process ended) it kills its
children; a child also dies with the preloader however it ends
(PR_SET_PDEATHSIG).

A preloaded interpreter saw the environment it was started with: variables
read at import time (thread pools, PYTHON*) come from there. `Preloader.shared`
therefore starts a new preloader when the environment a server asks for
differs from it in anything but the service's own settings (read at run time);
the one it replaces ends with its last server.

A child also inherits the preloader's frozen heap (frozen before the first fork, so
that each server's start-up collection walks only what it built): with
`GC_FREEZE=false` its imported modules stay frozen anyway, and with the default the
service's policy finds the heap frozen by someone else and leaves it so at exit
(`service.gc_policy`). What the service answers does not depend on it.

For tests only: a benchmark's server must be exactly what a deployment starts.
"""

from __future__ import annotations

import gc
import json
import os
import selectors
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from service import ENV_PREFIX

RUNTIME_PREFIX = ENV_PREFIX
"""Environment variables read when the server starts, not at import: free per child."""
_RUNTIME_KEYS = ("PYTHONUNBUFFERED",)
_IGNORED_PREFIXES = ("PYTEST_",)
"""pytest's own bookkeeping (PYTEST_CURRENT_TEST changes with every test); no server reads it."""
READY_TIMEOUT_S = 120.0
"""Longest wait for a new preloader's imports (on a busy machine they take seconds)."""
REPLY_TIMEOUT_S = 60.0
"""Longest wait for the reply to a request (a fork takes milliseconds): a preloader that
takes longer is stopped, since what it did with the request is unknown."""


def _import_time(env: Mapping[str, str]) -> dict[str, str]:
    """The part of an environment a preloaded interpreter has already read."""
    return {k: v for k, v in env.items()
            if not k.startswith((RUNTIME_PREFIX, *_IGNORED_PREFIXES)) and k not in _RUNTIME_KEYS}


class PreloaderError(RuntimeError):
    """The preloader did not answer as the protocol says; it has been stopped."""


class Preloader:
    """One preloading process and the test process's side of its protocol."""

    _shared: Preloader | None = None
    _shared_lock = threading.Lock()
    _retired: list[Preloader] = []
    """Replaced preloaders: each ends once its last server has."""

    def __init__(self, env: Mapping[str, str]) -> None:
        self.env = dict(env)
        replies_r, replies_w = os.pipe()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", "from service.preloader import main; main()",
                 str(replies_w)],
                env=self.env, stdin=subprocess.PIPE, pass_fds=(replies_w,))
        finally:
            os.close(replies_w)
        self._replies = os.fdopen(replies_r, "rb")
        self._lock = threading.Lock()  # one request and its reply at a time
        self._changed = threading.Condition()
        self._answers: dict[int, dict[str, Any]] = {}
        self._next_id = 0
        self._ready = False
        self._ended: str | None = None
        self.exits: dict[int, int] = {}
        self._reader = threading.Thread(target=self._read, name="preloader-replies", daemon=True)
        self._reader.start()

    @classmethod
    def shared(cls, env: Mapping[str, str]) -> Preloader:
        """This process's preloader for servers with environment `env`: the running one
        if it was started with the same import-time environment, else a new one (the
        old one keeps its running servers)."""
        with cls._shared_lock:
            current = cls._shared
            if (current is None or current.proc.poll() is not None
                    or _import_time(current.env) != _import_time(env)):
                if current is not None and current.proc.poll() is None:
                    current._request({"retire": True})
                    cls._retired.append(current)
                cls._shared = cls(env)
            return cls._shared

    @classmethod
    def running(cls) -> list[Preloader]:
        """This process's preloaders that have not ended (the shared one and any retired
        one still serving)."""
        with cls._shared_lock:
            cls._retired = [p for p in cls._retired if p.proc.poll() is None]
            return [p for p in (cls._shared, *cls._retired)
                    if p is not None and p.proc.poll() is None]

    def _read(self) -> None:
        for line in self._replies:
            try:
                msg = json.loads(line)
            except ValueError:
                msg = {"broken": line[:200].decode(errors="replace")}
            with self._changed:
                if "exit" in msg:
                    self.exits[int(msg["exit"])] = int(msg["code"])
                elif "ready" in msg:
                    self._ready = True
                elif "id" in msg:
                    self._answers[int(msg["id"])] = msg
                else:
                    self._ended = f"the preloader sent {msg}"
                self._changed.notify_all()
        code = self.proc.wait()
        with self._changed:  # the preloader ended: so did every child it had
            self._ended = self._ended or f"the preloader exited with {code}"
            self._changed.notify_all()

    def _request(self, request: dict[str, Any], timeout: float = REPLY_TIMEOUT_S
                 ) -> dict[str, Any]:
        """Send one request and wait for its reply. A preloader that does not answer in
        time is stopped: the state of the request it may still carry out is unknown."""
        assert self.proc.stdin is not None
        with self._lock:
            with self._changed:
                if not self._changed.wait_for(lambda: self._ready or self._ended,
                                              READY_TIMEOUT_S):
                    self.stop()
                    raise PreloaderError(f"the preloader was not ready in {READY_TIMEOUT_S} s")
                if self._ended:
                    raise PreloaderError(self._ended)
                self._next_id += 1
                ident = self._next_id
            try:
                self.proc.stdin.write(json.dumps({**request, "id": ident}).encode() + b"\n")
                self.proc.stdin.flush()
            except OSError as e:
                self.stop()
                raise PreloaderError(f"the preloader does not take requests: {e}") from e
            with self._changed:
                if not self._changed.wait_for(
                        lambda: ident in self._answers or self._ended, timeout):
                    self.stop()
                    raise PreloaderError(f"the preloader did not answer in {timeout} s")
                if ident not in self._answers:
                    raise PreloaderError(str(self._ended))
                return self._answers.pop(ident)

    def spawn(self, argv: list[str], env: Mapping[str, str], cwd: str, log_path: Path
              ) -> ForkedServer:
        """Fork `serve(argv)` with this environment and working directory, its stdout and
        stderr appended to log_path (the caller waits for it to be ready)."""
        reply = self._request({"argv": argv, "env": dict(env), "cwd": cwd,
                               "log": str(log_path)})
        if "error" in reply:
            raise RuntimeError(f"the preloader could not fork a server: {reply['error']}")
        return ForkedServer(self, int(reply["pid"]))

    def signal(self, pid: int, sig: int) -> bool:
        """Send sig to a child that has not ended; whether it was sent."""
        if self.proc.poll() is not None:
            return False
        try:
            return bool(self._request({"signal": pid, "sig": int(sig)})["sent"])
        except PreloaderError:
            return False

    def wait(self, pid: int, timeout: float | None) -> int:
        """A child's exit status (as `Popen.returncode`); subprocess.TimeoutExpired after
        timeout s. A child of a preloader that ended was killed with it."""
        with self._changed:
            if not self._changed.wait_for(lambda: pid in self.exits or self._ended, timeout):
                raise subprocess.TimeoutExpired(f"server {pid}", timeout or 0.0)
            return self.exits.get(pid, -signal.SIGKILL)

    def stop(self) -> None:
        """Kill the preloader (its children die with it)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        with self._shared_lock:
            if Preloader._shared is self:
                Preloader._shared = None


class ForkedServer:
    """A preloader's child, with the part of `subprocess.Popen` that ServerProcess uses."""

    def __init__(self, preloader: Preloader, pid: int) -> None:
        self.preloader = preloader
        self.pid = pid

    @property
    def returncode(self) -> int | None:
        return self.poll()

    def poll(self) -> int | None:
        try:
            return self.preloader.wait(self.pid, 0.0)
        except subprocess.TimeoutExpired:
            return None

    def wait(self, timeout: float | None = None) -> int:
        return self.preloader.wait(self.pid, timeout)

    def send_signal(self, sig: int) -> None:
        self.preloader.signal(self.pid, sig)


# ----------------------------------------------------------------- the preloading process


def main() -> None:
    """The preloader: import once, then fork a server per request (module docstring)."""
    replies = int(sys.argv[1])
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the test process

    from service.threads import set_env_defaults

    set_env_defaults()  # as `python -m service` does, before numpy and torch
    # What every server imports before it answers: paid here once. No cyclic collection
    # meanwhile: the imports' heap is collected once and frozen right after, so the full
    # collections they would set off on the way find nothing that this one does not.
    gc.disable()
    import uvicorn.protocols.http.httptools_impl  # noqa: F401

    import service.app  # noqa: F401
    from service.main import main as serve  # what `python -m service` runs after its imports

    # Frozen here, what every child inherits stays out of its collector's sight: a
    # server's start-up collection (`service.gc_policy`) then walks only what that
    # server built, and the inherited pages stay shared instead of being touched.
    gc.collect()
    gc.freeze()
    gc.enable()  # before the first fork: each server starts with the collector on

    children: set[int] = set()
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # the wake-up fd is what tells
    sel = selectors.DefaultSelector()
    sel.register(0, selectors.EVENT_READ)
    sel.register(wake_r, selectors.EVENT_READ)

    def reply(msg: dict[str, Any]) -> None:
        os.write(replies, json.dumps(msg).encode() + b"\n")

    def reap() -> None:
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            children.discard(pid)
            reply({"exit": pid, "code": os.waitstatus_to_exitcode(status)})

    retiring = False

    def handle(request: dict[str, Any]) -> None:
        nonlocal retiring
        ident = request["id"]
        if "retire" in request:  # replaced: end with the last server
            retiring = True
            reply({"id": ident, "retiring": True})
            return
        if "signal" in request:
            pid = int(request["signal"])
            reap()  # a child that ended is no longer ours to signal
            if pid in children:
                os.kill(pid, int(request["sig"]))
            reply({"id": ident, "sent": pid in children})
            return
        parent = os.getpid()
        try:
            pid = os.fork()
        except OSError as e:
            reply({"id": ident, "error": str(e)})
            return
        if pid == 0:
            sel.close()
            for fd in (wake_r, wake_w, replies):
                os.close(fd)
            _run_child(serve, request, parent)  # never returns
        children.add(pid)
        reply({"id": ident, "pid": pid})

    reply({"ready": True})
    pending = b""
    while True:
        for key, _ in sel.select():
            if key.fileobj == wake_r:
                os.read(wake_r, 4096)
                reap()
                if retiring and not children:
                    return
                continue
            chunk = os.read(0, 65536)
            if not chunk:  # the test process is gone: so are its servers
                for pid in children:
                    os.kill(pid, signal.SIGKILL)
                return
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for line in lines:
                if line.strip():
                    handle(json.loads(line))
            if retiring and not children:
                return


def _run_child(serve: Callable[[list[str]], None], request: dict[str, Any], parent: int
               ) -> None:
    code = 1
    try:
        _die_with(parent)
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        os.chdir(request["cwd"])  # first: every path of the request is the caller's
        log = os.open(request["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.close(null)
        os.close(log)
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        os.environ.clear()
        os.environ.update(request["env"])
        from service.threads import set_env_defaults

        set_env_defaults()  # what `python -m service` adds to the environment it was given
        serve(request["argv"])
        code = 0
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:
            print(e.code, file=sys.stderr)
    except BaseException:  # noqa: BLE001 (reported in the log, then the child ends)
        import traceback

        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def _die_with(parent: int) -> None:
    """Linux: SIGKILL this process when the preloader ends, however it ends (a preloader
    killed outright cannot kill its servers itself)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the preloader's own cleanup must do
        return
    if os.getppid() != parent:  # the preloader ended before the call took effect
        os._exit(1)
