"""Shared test settings, app fixtures, and a guard on process-wide state a test must not leak."""

from __future__ import annotations

import gc
import os
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from service import ENV_PREFIX, env_name
from service.preloader import Preloader

if TYPE_CHECKING:
    from fastapi.testclient import TestClient

# torch, fastapi and the service's app are imported where a fixture needs them, not here:
# with xdist the controlling process loads this file too, runs no test, and would import
# them (seconds of CPU) before it starts the workers. The workers import them anyway, in
# the test modules they collect.

# No cyclic collection while the test modules are collected: asserts rewritten into
# thousands of short-lived AST nodes, on a heap that holds torch, set off repeated full
# collections that find next to nothing (that garbage has no cycles and is freed as it
# goes). The collector is on again before any test runs (and `gc_state_restored` checks
# every test against that state).
gc.disable()


@pytest.hookimpl(wrapper=True)
def pytest_collection(session: pytest.Session) -> Generator[None, object, object]:
    try:
        return (yield)
    finally:
        gc.enable()


def pytest_collection_finish(session: pytest.Session) -> None:
    """The collector on again also where this file was imported during the collection (not
    an initial conftest: pytest run from above the project), after the hook above was
    called; where it ran first (xdist's controller collects nothing), that hook does it."""
    gc.enable()


def pytest_unconfigure(config: pytest.Config) -> None:
    """The run is over: freeze the heap, so that the interpreter's exit does not walk it.

    Its finalization collects the whole heap (torch, the test modules, every fixture
    still referenced), and xdist's controller waits for each worker to have exited.
    Frozen objects are still freed as their modules are cleared; only cycles among
    them are left to the process's end."""
    gc.freeze()


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread() -> None:
    """The networks under test are tiny: intra-op threads only add contention (on a busy
    2-core machine a training step is several times slower with 2 threads than with 1)."""
    import torch

    torch.set_num_threads(1)


@pytest.fixture(autouse=True, scope="session")
def no_service_settings_from_the_shell() -> Iterator[None]:
    """The service's settings as each test gives them: a SAFETY_ESTIMATOR_* variable of the
    caller's shell would reach every app and server under test (and one that names no
    setting stops every start). Given back after the session."""
    with pytest.MonkeyPatch.context() as env:
        for name in [n for n in os.environ if env_name(n).startswith(ENV_PREFIX)]:
            env.delenv(name)
        yield


@pytest.fixture(autouse=True)
def gc_state_restored() -> Iterator[None]:
    """Fail a test that leaves the collector frozen or its thresholds changed, and undo it.

    Apps freeze their start-up heap (service.gc_policy) and must undo that on
    shutdown; otherwise a later test would see a frozen heap it never froze.
    """
    thresholds, frozen, enabled = gc.get_threshold(), gc.get_freeze_count(), gc.isenabled()
    yield
    leaked = (gc.get_threshold(), gc.get_freeze_count() > 0, gc.isenabled()) != (
        thresholds, frozen > 0, enabled)
    if leaked:
        found = (gc.get_threshold(), gc.get_freeze_count(), gc.isenabled())
        gc.set_threshold(*thresholds)
        if not frozen:
            gc.unfreeze()
        if enabled:
            gc.enable()
        pytest.fail(f"the test left the garbage collector changed: thresholds, frozen "
                    f"objects, enabled = {found}, before {(thresholds, frozen, enabled)}")


def _live_descendants() -> list[str]:
    """Command lines of this process's descendants that are still running (Linux /proc),
    less the server preloaders (`service.preloader`), which live as long as the test
    process; the servers they fork are counted, and said to be forked servers."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if fields[0] != "Z":
                parents[int(stat.parent.name)] = int(fields[1])
        except (OSError, IndexError, ValueError):
            continue  # the process ended while being read
    exempt = {p.proc.pid for p in Preloader.running()}
    ours, grown = {os.getpid()}, True
    while grown:
        found = {pid for pid, parent in parents.items() if parent in ours} - ours
        ours |= found
        grown = bool(found)
    out = []
    for pid in sorted(ours - {os.getpid()} - exempt):
        try:
            line = (Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
                    .decode(errors="replace").strip())
        except OSError:
            continue
        out.append(f"server {pid} forked by the preloader" if parents[pid] in exempt
                   else f"{pid}: {line}")
    return out


@pytest.fixture(autouse=True, scope="module")
def no_process_outlives_its_module() -> Iterator[None]:
    """Fail a module that leaves a server (or any child process) running after its
    fixtures are torn down: it would hold a port and a CPU share into later tests."""
    yield
    if not Path("/proc/self/stat").exists():
        return
    left = _live_descendants()
    if left:
        pytest.fail(f"child processes still running after the module: {left}")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weight pendulum checkpoint with a replay core and a stand-in passed
    calibration record, so that it serves its threshold -0.8 (a module may define its own;
    one without a record would serve every action blocked: `Checkpoint.vouches`)."""
    from service.testing import make_checkpoint

    path = tmp_path_factory.mktemp("ck") / "base.safetensors"
    make_checkpoint(path, seed=0, vouched=True)
    return path


@pytest.fixture
def make_client(checkpoint: Path, tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    """Start an app with settings overrides; every client is closed (lifespan ends) after.

    The heap freeze is off unless a test asks for it (`gc_freeze=True`): its full
    collection of the suite's heap costs more than the rest of an app's start, and
    the tests of `service.gc_policy` (and every real server the suite starts) run it.
    """
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings
    from service.testing import WRITE_TOKEN

    clients: list[TestClient] = []

    def make(**overrides: Any) -> TestClient:
        values: dict[str, Any] = {"checkpoint": checkpoint, "data_dir": tmp_path / "data",
                                  "write_token": WRITE_TOKEN, "publish_every": 5,
                                  "gc_freeze": False}
        values.update(overrides)
        client = TestClient(create_app(Settings(**values)))
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for c in clients:
        c.__exit__(None, None, None)
