"""Helpers for tests and benchmarks: quick checkpoints and a real server in a subprocess.

`make_checkpoint` writes a valid pendulum checkpoint in milliseconds: random
weights (of the trainer's network shape) and a replay core of real pendulum
transitions, safe and unsafe. It exercises every part of the service; it
is not a trained model (use the trainer for one).

`ServerProcess` runs `python -m service` on a free loopback port with its
own data dir, waits until /health/ready answers, and can stop it with
SIGTERM or kill it with SIGKILL, which is how the durability tests crash it.
With `preloaded=True` the process is forked from one that has already
imported the service (`Preloader`), so that a suite of servers pays the
imports (most of a start) once rather than per server.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from service.client import transition
from trainer.checkpoint import Checkpoint, Provenance, ReplayCore, save_checkpoint
from trainer.envs.pendulum import PendulumParams, dynamics
from trainer.monitor import monitor_inputs
from trainer.system import SystemSpec, pendulum_spec
from trainer.transitions import Transitions


def random_layers(spec: SystemSpec, hidden: tuple[int, ...] = (32, 32), seed: int = 0
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """nn.Linear-style initialisation for the spec's input and output sizes."""
    rng = np.random.default_rng(seed)
    sizes = [spec.input_dim, *hidden, spec.n_actions]
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
        bound = 1.0 / np.sqrt(fan_in)
        layers.append((rng.uniform(-bound, bound, (fan_in, fan_out)).astype(np.float32),
                       rng.uniform(-bound, bound, fan_out).astype(np.float32)))
    return layers


def pendulum_transitions(n: int, seed: int = 0, spread: float = 0.45) -> Transitions:
    """n random pendulum transitions from upright states, with the monitor's locations."""
    spec = pendulum_spec()
    monitor = spec.monitor
    rng = np.random.default_rng(seed)
    states = np.stack([rng.uniform(-spread, spread, n), rng.uniform(-2.0, 2.0, n)], axis=1)
    upright = monitor.index("Upright")
    locations = monitor.step(np.full(n, upright),
                             monitor_inputs(spec.state_names, states, np.zeros(n)))
    actions = rng.integers(0, spec.n_actions, n)
    theta, omega = dynamics(states[:, 0], states[:, 1], actions, PendulumParams())
    next_states = np.stack([theta, omega], axis=1)
    next_locations = monitor.step(locations,
                                  monitor_inputs(spec.state_names, next_states, actions))
    return Transitions(states, locations, actions, next_states, next_locations).stored()


def wire_transitions(t: Transitions, spec: SystemSpec | None = None) -> list[dict[str, Any]]:
    """The record as the API's JSON transitions (location names, action indices)."""
    names = (spec or pendulum_spec()).monitor.locations
    return [transition(s.tolist(), names[loc], int(a), s2.tolist(), names[loc2])
            for s, loc, a, s2, loc2 in zip(t.states, t.locations, t.actions, t.next_states,
                                       t.next_locations, strict=True)]


WRITE_TOKEN = "write-secret"
"""The write token of the apps that tests start (`tests/conftest.py`)."""

def pendulum_wire(n: int, seed: int = 0) -> list[dict[str, Any]]:
    """n random pendulum transitions as the API's JSON (`pendulum_transitions`)."""
    return wire_transitions(pendulum_transitions(n, seed))


def wait_until(check: Callable[[], bool], timeout: float = 60.0,
               show: Callable[[], Any] | None = None) -> None:
    """Poll until `check` holds; AssertionError (with `show()`) after `timeout` s. A bound
    on waiting for a condition, not a timing assertion."""
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not reached in time: {show() if show else ''}")
        time.sleep(0.02)


def make_checkpoint(path: str | os.PathLike[str], seed: int = 0,
                    hidden: tuple[int, ...] = (32, 32), core_size: int = 400,
                    threshold: float = -0.8, vouched: bool = False) -> Checkpoint:
    """A valid pendulum checkpoint with random weights and a real replay core.

    `vouched`: record a passed calibration at `threshold`, as if the closed-loop rule had
    chosen it (for tests of what the service does with a calibrated base; the weights are
    still random, so the record is a stand-in, and says so).
    """
    spec = pendulum_spec()
    core = None
    if core_size:
        t = pendulum_transitions(4 * core_size, seed)
        unsafe = np.flatnonzero(t.to_unsafe(spec.monitor))
        safe = np.flatnonzero(~t.to_unsafe(spec.monitor))
        core = ReplayCore(safe=t.take(safe[:core_size]), unsafe=t.take(unsafe[:core_size]))
    calibration = None if not vouched else {
        "served_threshold": threshold, "served_margin": 0.0, "passed": True,
        "rule": {"rule": "a stand-in record of service.testing.make_checkpoint (tests only)"},
        "tried": [], "closed_loop": {}}
    return save_checkpoint(path, spec, random_layers(spec, hidden, seed), "tanh", threshold,
                           Provenance(variant="double", seed=seed,
                                      command="service.testing.make_checkpoint"),
                           {"note": "random weights for tests"}, core, calibration=calibration)


def free_port() -> int:
    """A TCP port that was free a moment ago on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Preloader:
    """One process that has imported the service and forks a server on request.

    The same `serve(argv)` as `python -m service` runs in each child, after
    the same `set_env_defaults()`, with the child's own environment, log file
    and process: it can be stopped with SIGTERM and crashed with SIGKILL like
    any server. Requests and replies are JSON lines on the preloader's stdin
    and stdout; it reports each child's exit status, and kills its children
    when its stdin closes (its parent exited). One per test process
    (`Preloader.shared`); not for benchmarks, whose servers must be exactly
    what a deployment starts.
    """

    _shared: Preloader | None = None
    _shared_lock = threading.Lock()

    def __init__(self) -> None:
        root = Path(__file__).resolve().parent.parent
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(root), env.get("PYTHONPATH")) if p)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from service.testing import preloader_main; preloader_main()"],
            env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self._lock = threading.Lock()  # one request, one reply at a time
        self._changed = threading.Condition()
        self._replies: list[dict[str, Any]] = []
        self.exits: dict[int, int] = {}
        self._reader = threading.Thread(target=self._read, name="preloader-replies", daemon=True)
        self._reader.start()

    @classmethod
    def shared(cls) -> Preloader:
        with cls._shared_lock:
            if cls._shared is None or cls._shared.proc.poll() is not None:
                cls._shared = cls()
            return cls._shared

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            msg = json.loads(line)
            with self._changed:
                if "exit" in msg:
                    self.exits[int(msg["exit"])] = int(msg["code"])
                else:
                    self._replies.append(msg)
                self._changed.notify_all()
        with self._changed:  # the preloader ended: so did every child it had
            self._replies.append({"error": f"the preloader exited with {self.proc.wait()}"})
            self._changed.notify_all()

    def spawn(self, argv: list[str], env: Mapping[str, str], log_path: Path,
              timeout: float = 60.0) -> ForkedServer:
        """Fork `serve(argv)` with this environment, stdout and stderr appended to log_path."""
        assert self.proc.stdin is not None
        with self._lock:
            request = {"argv": argv, "env": dict(env), "log": str(log_path)}
            self.proc.stdin.write(json.dumps(request).encode() + b"\n")
            self.proc.stdin.flush()
            with self._changed:
                if not self._changed.wait_for(lambda: self._replies, timeout):
                    raise RuntimeError(f"the preloader did not fork in {timeout} s")
                reply = self._replies.pop(0)
        if "error" in reply:
            raise RuntimeError(reply["error"])
        return ForkedServer(self, int(reply["pid"]))

    def wait(self, pid: int, timeout: float | None) -> int:
        with self._changed:
            if not self._changed.wait_for(lambda: pid in self.exits or self.proc.poll() is not None,
                                          timeout):
                raise subprocess.TimeoutExpired(f"server {pid}", timeout or 0.0)
            return self.exits.get(pid, -signal.SIGKILL)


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
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):  # it ended a moment ago
                os.kill(self.pid, sig)


def preloader_main() -> None:
    """The preloader's loop (`Preloader`): import once, fork a server per request line."""
    import selectors

    from service.threads import set_env_defaults

    set_env_defaults()  # as `python -m service` does, before numpy and torch
    # What every server imports before it answers: paid here once.
    import uvicorn.protocols.http.httptools_impl  # noqa: F401

    import service.app  # noqa: F401
    from service.main import serve

    out = sys.stdout.fileno()
    children: set[int] = set()
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # the wake-up fd is what tells
    sel = selectors.DefaultSelector()
    sel.register(sys.stdin.buffer, selectors.EVENT_READ)
    sel.register(wake_r, selectors.EVENT_READ)

    def reply(msg: dict[str, Any]) -> None:
        os.write(out, json.dumps(msg).encode() + b"\n")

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

    while True:
        for key, _ in sel.select():
            if key.fileobj == wake_r:
                os.read(wake_r, 4096)
                reap()
                continue
            line = sys.stdin.buffer.readline()
            if not line:  # the parent is gone: so are its servers
                for pid in children:
                    os.kill(pid, signal.SIGKILL)
                return
            request = json.loads(line)
            pid = os.fork()
            if pid == 0:
                os.close(wake_r)
                os.close(wake_w)
                _run_child(serve, request)  # never returns
            children.add(pid)
            reply({"pid": pid})


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when the preloader ends, however it ends (a preloader
    killed outright cannot kill its servers itself)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the preloader's own cleanup must do
        return
    if os.getppid() == 1:  # the preloader ended before the call took effect
        os._exit(1)


def _run_child(serve: Callable[[list[str]], None], request: dict[str, Any]) -> None:
    code = 1
    try:
        _die_with_parent()
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        log = os.open(request["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        os.environ.clear()
        os.environ.update(request["env"])
        serve(request["argv"])
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
        if not isinstance(e.code, int) and e.code is not None:
            print(e.code, file=sys.stderr)
    except BaseException:  # noqa: BLE001 (reported in the log, then the child ends)
        import traceback

        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


class ServerProcess:
    """`python -m service` in a subprocess, for tests and benchmarks.

    `preloaded`: fork it from the shared `Preloader` instead (the same `serve`
    in its own process, without paying the imports again).
    """

    def __init__(self, checkpoint: Path, data_dir: Path, env: Mapping[str, str] | None = None,
                 port: int | None = None, log_path: Path | None = None,
                 preloaded: bool = False) -> None:
        self.checkpoint = Path(checkpoint)
        self.data_dir = Path(data_dir)
        self.port = port or free_port()
        self.extra_env = dict(env or {})
        self.log_path = log_path or self.data_dir.parent / f"server-{self.port}.log"
        self.preloaded = preloaded
        self.proc: subprocess.Popen[bytes] | ForkedServer | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self, timeout: float = 60.0) -> ServerProcess:
        """Start the process and wait until it is ready (RuntimeError if it is running:
        a second process on the same port would fail to bind while the first answered
        the readiness probe, and the first would outlive the caller)."""
        if self.running:
            raise RuntimeError(f"the server on port {self.port} is already running")
        env = {**os.environ, "SAFETY_ESTIMATOR_DATA_DIR": str(self.data_dir),
               "PYTHONUNBUFFERED": "1", **self.extra_env}
        root = Path(__file__).resolve().parent.parent
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(root), env.get("PYTHONPATH")) if p)
        argv = ["--checkpoint", str(self.checkpoint), "--host", "127.0.0.1",
                "--port", str(self.port)]
        if self.preloaded:
            self.proc = Preloader.shared().spawn(argv, env, self.log_path, timeout)
        else:
            log_file = open(self.log_path, "ab")  # noqa: SIM115 (lives as long as the process)
            self.proc = subprocess.Popen([sys.executable, "-m", "service", *argv],
                                         env=env, stdout=log_file, stderr=subprocess.STDOUT)
            log_file.close()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            if self._ready():
                return self
            time.sleep(0.05)
        self.kill()
        raise RuntimeError(f"server not ready after {timeout} s:\n{self.log()}")

    def _ready(self) -> bool:
        try:
            with urllib.request.urlopen(self.url + "/health/ready", timeout=1) as r:
                return bool(r.status == 200)
        except OSError:
            return False

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-5000:]
        except OSError:
            return ""

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs (a crash)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self, timeout: float = 20.0) -> int | None:
        """SIGTERM and wait: a clean shutdown."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.proc.returncode

    def __enter__(self) -> ServerProcess:
        """Starts the server unless it is running (`with ServerProcess(...).start() as s`)."""
        return self if self.running else self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
