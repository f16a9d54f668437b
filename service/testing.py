"""Helpers for tests and benchmarks: quick checkpoints and a real server in a subprocess.

`make_checkpoint` writes a valid pendulum checkpoint in milliseconds: random
weights (of the trainer's network shape) and a replay core of real pendulum
transitions, safe and unsafe. It exercises every part of the service; it
is not a trained model (use the trainer for one).

`ServerProcess` runs `python -m service` on a free loopback port with its
own data dir, waits until /health/ready answers, and can stop it with
SIGTERM or kill it with SIGKILL, which is how the durability tests crash it.
With `preloaded=True` the process is forked from one that has already
imported the service (`service.preloader`), so that a suite of servers pays
the imports (most of a start) once rather than per server.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Mapping
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from service.client import transition
from service.preloader import ForkedServer, Preloader
from trainer.checkpoint import Checkpoint, Provenance, ReplayCore, save_checkpoint
from trainer.envs.pendulum import PendulumParams, dynamics
from trainer.monitor import monitor_inputs
from trainer.system import SystemSpec, pendulum_spec
from trainer.transitions import Transitions

if TYPE_CHECKING:
    from service.transition_log import TransitionLog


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


def overflowing_layers(spec: SystemSpec, layers: list[tuple[np.ndarray, np.ndarray]]
                       ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Finite weights for a relu network (at least two hidden layers' shapes of `layers`)
    whose output is NaN for every input: each first unit's location weight plus its bias
    overflows float32 to inf, and the next layer adds and subtracts those infinities."""
    out = [(w.copy(), b.copy()) for w, b in layers]
    (w0, b0), (w1, _) = out[0], out[1]
    w0[:spec.n_state], w0[spec.n_state:], b0[:] = 0.0, 3e38, 3e38
    w1[:] = np.where(np.arange(w1.shape[0])[:, None] % 2 == 0, 1.0, -1.0)
    return out


def pendulum_transitions(n: int, seed: int = 0, spread: float = 0.34) -> Transitions:
    """n random pendulum transitions from upright states (|theta| < `spread`, within the
    monitor's 0.35), with the monitor's locations; those near the edge fall."""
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


def load_script(path: str | os.PathLike[str]) -> ModuleType:
    """A script of the repo's bench/ or examples/ (no package) as a module, for tests and
    benchmarks that call its functions. It is in `sys.modules` under its file's stem only
    while it runs (its dataclasses look their module up then), so that no caller leaves
    it behind for the next."""
    path = Path(path)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path} as a module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules[path.stem]
    return module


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
                    threshold: float = -0.8, vouched: bool = False,
                    failed: bool = False) -> Checkpoint:
    """A valid pendulum checkpoint with random weights and a real replay core.

    `vouched`: record a passed calibration at `threshold`, as if the closed-loop rule had
    chosen it, so that the file serves `threshold` (for tests of what the service does with
    a calibrated base; the weights are still random, so the record is a stand-in, and says
    so). Without it the file has no record and serves every action blocked
    (`Checkpoint.vouches`). `failed`: record a failed one and store `threshold` anyway, as
    files written before a failed calibration blocked every action did.
    """
    if vouched and failed:
        raise ValueError("a calibration either passed or failed")
    spec = pendulum_spec()
    core = None
    if core_size:
        t = pendulum_transitions(4 * core_size, seed)
        unsafe = np.flatnonzero(t.to_unsafe(spec.monitor))
        safe = np.flatnonzero(~t.to_unsafe(spec.monitor))
        core = ReplayCore(safe=t.take(safe[:core_size]), unsafe=t.take(unsafe[:core_size]))
    calibration = None if not (vouched or failed) else {
        "served_threshold": None if failed else threshold,
        "served_margin": None if failed else 0.0, "passed": vouched,
        "rule": {"rule": "a stand-in record of service.testing.make_checkpoint (tests only)"},
        "tried": [], "closed_loop": {}}
    return save_checkpoint(path, spec, random_layers(spec, hidden, seed), "tanh", threshold,
                           Provenance(variant="double", seed=seed,
                                      command="service.testing.make_checkpoint"),
                           {"note": "random weights for tests"}, core, calibration=calibration)


def cap_log_pages(log: TransitionLog, pages: int | None) -> None:
    """Cap a log's SQLite file at its size + `pages` (None: lift the cap), on its writer
    thread.

    SQLite's max_page_count fails a write that would grow the file past it with
    SQLITE_FULL, as a file-size limit or an almost full disk does: a small write fits,
    a batch does not.
    """
    with contextlib.closing(sqlite3.connect(log.path)) as db:
        size = int(db.execute("PRAGMA page_count").fetchone()[0])
    cap = 2**31 - 2 if pages is None else size + pages
    log._submit_chore([[(f"PRAGMA max_page_count = {cap}", ())]], 0).result(10)


def free_port() -> int:
    """A TCP port that was free a moment ago on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """`python -m service` in a subprocess, for tests and benchmarks.

    `preloaded`: fork it from the shared `service.preloader.Preloader` instead (the
    same `serve` in its own process, without paying the imports again).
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
        log_file = open(self.log_path, "ab")  # noqa: SIM115 (a bad path fails here, either way)
        try:
            if self.preloaded:
                self.proc = Preloader.shared(env).spawn(argv, env, os.getcwd(), self.log_path)
            else:
                self.proc = subprocess.Popen([sys.executable, "-m", "service", *argv],
                                             env=env, stdout=log_file, stderr=subprocess.STDOUT)
        finally:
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
