"""What a container runtime does to the service's process: `docker stop` (SIGTERM, then
SIGKILL after its grace period of 10 s), on the real server on a loopback port."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from service.settings import Settings
from service.testing import ServerProcess, free_port, make_checkpoint

TOKEN = "container-test-token"
ROOT = Path(__file__).resolve().parent.parent
DOCKER_STOP_GRACE_S = 10.0
"""`docker stop`'s default: SIGKILL this long after SIGTERM."""


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ck") / "base.safetensors"
    make_checkpoint(path, seed=3)
    return path


def test_a_stop_with_a_request_half_sent_ends_within_docker_stops_grace(
        checkpoint: Path, tmp_path: Path) -> None:
    # Before, uvicorn waited 10 s for requests in flight: one client that had sent half a
    # body held the stop for docker's whole grace period, so `docker stop` ended
    # every such stop with SIGKILL and the service's close never ran.
    grace = 1.0  # the default's relation to docker's grace is asserted below
    server = ServerProcess(checkpoint, tmp_path / "data", preloaded=True,
                           env={"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN,
                                "SAFETY_ESTIMATOR_SHUTDOWN_GRACE_S": str(grace)}).start()
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as half:
            half.sendall(b"POST /v1/transitions HTTP/1.1\r\nHost: x\r\n"
                         b"Authorization: Bearer " + TOKEN.encode() + b"\r\n"
                         b"Content-Type: application/json\r\nContent-Length: 1000\r\n"
                         b"Expect: 100-continue\r\n\r\n")
            # The 100 comes when the route first reads the body: the request is in flight.
            assert half.recv(64).startswith(b"HTTP/1.1 100 "), "no 100 Continue"
            half.sendall(b"[")  # and never the rest
            started = time.monotonic()
            code = server.stop(timeout=DOCKER_STOP_GRACE_S + 5)
            took = time.monotonic() - started
    finally:
        server.kill()  # where an assert stopped the test before the stop
    assert took < grace + 3, f"the stop took {took:.1f} s"
    assert Settings.model_fields["shutdown_grace_s"].default <= DOCKER_STOP_GRACE_S / 2
    assert code is not None and code in (0, -15, 143), code
    log = server.log()
    assert "service stopped" in log  # the close ran
    # The cancelled request is a warning of one line, not an ERROR with a traceback.
    assert "cancelled unanswered (nothing of it was acknowledged)" in log, log[-3000:]
    assert "Exception in ASGI application" not in log and "Traceback" not in log


def test_a_stop_while_the_learner_pays_a_long_chunk_ends_within_docker_stops_grace(
        checkpoint: Path, tmp_path: Path) -> None:
    # The learner looked at its stop only between chunks: with a large minibatch a chunk
    # of 10,000 owed updates took minutes (256, the most a chunk may be now, still about
    # 26 s), the close waited 30 s for the learner and then closed the log under it, and
    # `docker stop` would have SIGKILLed it first.
    from service.client import SafetyClient
    from service.testing import pendulum_wire, wait_until

    server = ServerProcess(checkpoint, tmp_path / "data", preloaded=True,
                           env={"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN,
                                "SAFETY_ESTIMATOR_SHUTDOWN_GRACE_S": "1",
                                # The largest of both: a chunk of about 26 s.
                                "SAFETY_ESTIMATOR_LEARNER_BATCH": "65536",
                                "SAFETY_ESTIMATOR_LEARNER_CHUNK": "256",
                                "SAFETY_ESTIMATOR_PUBLISH_EVERY": "1000000",
                                "SAFETY_ESTIMATOR_UPDATES_PER_TRANSITION": "100"}).start()
    try:
        with SafetyClient(server.url, token=TOKEN) as client:
            client.post_transitions(pendulum_wire(100))
            # Owed as the rows are fed, and paid at once after, on the same thread.
            wait_until(lambda: client.learner()["pending_updates"] >= 1)
        started = time.monotonic()
        code = server.stop(timeout=DOCKER_STOP_GRACE_S + 5)
        took = time.monotonic() - started
    finally:
        server.kill()  # where an assert stopped the test before the stop
    assert code is not None and code in (0, -15, 143), (code, server.log()[-2000:])
    assert took < DOCKER_STOP_GRACE_S, f"the stop took {took:.1f} s"
    assert "service stopped" in server.log()  # the close ran


def _pid_1_wrapper() -> list[str]:
    """`unshare` making the command PID 1 of a new PID namespace, as a container's is, or
    [] where this machine cannot (no unshare, no privilege, no user namespaces)."""
    unshare = shutil.which("unshare")
    if unshare is None:
        return []
    for extra in ([], ["--map-root-user"]):
        command = [unshare, "--fork", "--pid", "--kill-child", *extra]
        if subprocess.run([*command, "true"], capture_output=True).returncode == 0:
            return command
    return []


def _sigterm_caught(pid: int) -> bool:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("entry", ["console script", "python -m service",
                                   "python -m trainer.cli"])
def test_ctrl_c_while_an_entry_point_imports_is_one_line_and_130(entry: str,
                                                                 tmp_path: Path) -> None:
    # Before, Ctrl-C in the first second or two of any command (torch being imported) was
    # a KeyboardInterrupt traceback through the imports; after them it was one line. The
    # console script was mended first; `python -m service` (docs/SERVICE.md's "same entry
    # point") still printed the traceback, and `python -m trainer.cli` (the console
    # script's commands but `serve`) did until its imports came under the same rule.
    env = {**os.environ,
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    init = ["init", "--out", str(tmp_path / "x")]
    argv = {"console script": ["-c", "import sys; from service.cli import main; "
                                     "sys.exit(main())", *init],
            "python -m service": ["-m", "service", "--port", str(free_port())],
            "python -m trainer.cli": ["-m", "trainer.cli", *init]}[entry]
    proc = subprocess.Popen([sys.executable, *argv], cwd=tmp_path,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _assert_ctrl_c_said_once(proc, lambda: "/torch/" in Path(
        f"/proc/{proc.pid}/maps").read_text())


def _assert_ctrl_c_said_once(proc: subprocess.Popen[bytes], ready: Callable[[], bool]
                             ) -> None:
    """Ctrl-C to `proc` once `ready()`: it must end with one line and 130, no traceback."""
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not ready():
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.005)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    text = err.decode(errors="replace")
    assert proc.returncode == 130 and "Traceback" not in text, text
    assert text.strip() == "interrupted (Ctrl-C)", text


_HELD_AT_TRAINER = """\
import importlib.abc, os, sys, time
class Held(importlib.abc.MetaPathFinder):  # `import trainer` (numpy, Gymnasium) takes a while
    def find_spec(self, name, path, target=None):
        if name == "trainer":
            sys.meta_path.remove(self)
            open(os.environ["HELD_MARK"], "w").close()
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                time.sleep(0.01)
        return None
sys.meta_path.insert(0, Held())
"""
"""Run first: the entry point's import of the trainer package (its first, before any stop
is said by its rule, `trainer.stopping`) holds one second, marking the file HELD_MARK."""


@pytest.mark.parametrize("entry", ["console script", "python -m service"])
def test_ctrl_c_while_an_entry_point_loads_the_rule_that_says_it_is_one_line_and_130(
        entry: str, tmp_path: Path) -> None:
    # Before, the entry points said a Ctrl-C in one line from `with stop_said()` on, but
    # the import of `trainer.stopping` ahead of it loads the trainer package (numpy and
    # Gymnasium: a third of a second): a Ctrl-C there was still a KeyboardInterrupt
    # traceback, the process ended by SIGINT (-2).
    mark = tmp_path / "held"
    run = ("import sys; from service.cli import main; sys.exit(main())"
           if entry == "console script" else
           "import runpy; runpy.run_module('service', run_name='__main__', alter_sys=True)")
    argv = ["init", "--out", str(tmp_path / "x")] if entry == "console script" else [
        "--port", str(free_port())]
    env = {**os.environ, "HELD_MARK": str(mark),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", _HELD_AT_TRAINER + run, *argv],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    _assert_ctrl_c_said_once(proc, mark.exists)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("entry", ["console script", "python -m service"])
def test_sigterm_early_in_a_start_stops_it_also_as_pid_1(
        entry: str, checkpoint: Path, tmp_path: Path) -> None:
    # Before, nothing handled SIGTERM until uvicorn did, seconds into a start (the imports of
    # torch and the service): as a container's PID 1 (the image's exec-form CMD) the kernel
    # dropped a `docker stop` sent meanwhile, and the service went on to start and serve
    # until the SIGKILL 10 s later.
    code = ("import sys; from service.cli import main; sys.exit(main())"
            if entry == "console script" else "import runpy; runpy.run_module("
            "'service', run_name='__main__', alter_sys=True)")
    argv = [*(["serve"] if entry == "console script" else []), "--checkpoint",
            str(checkpoint), "--host", "127.0.0.1", "--port", str(free_port())]
    env = {**os.environ, "SAFETY_ESTIMATOR_DATA_DIR": str(tmp_path / "data"),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    wrapper = _pid_1_wrapper()
    log = tmp_path / "server.log"
    with log.open("wb") as out:
        proc = subprocess.Popen([*wrapper, sys.executable, "-c", code, *argv], env=env,
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        pid = proc.pid
        deadline = time.monotonic() + 30
        while wrapper and time.monotonic() < deadline:  # the command, unshare's child
            children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
            if children:
                pid = int(children[0])
                break
            time.sleep(0.005)  # a poll: the child's start needs the core more than this loop
        # Well before uvicorn's handlers: torch is being imported.
        while time.monotonic() < deadline and "/torch/" not in Path(
                f"/proc/{pid}/maps").read_text():
            assert proc.poll() is None, log.read_text()
            time.sleep(0.005)
        assert _sigterm_caught(pid), "SIGTERM is not handled while the service imports"
        os.kill(pid, signal.SIGTERM)
        code = proc.wait(5)
    finally:
        proc.kill()
        proc.wait()
    assert "Application startup complete" not in log.read_text()
    # As PID 1 it exits 143 (128 + SIGTERM), as a shell reports a process the signal ended;
    # elsewhere the signal itself ends it (unshare passes its child's status on).
    assert code == (143 if wrapper else -signal.SIGTERM), (code, log.read_text()[-2000:])


SERVICE_UID = 10001
"""The image's user (Dockerfile: USER 10001:10001)."""


def test_a_log_whose_files_the_service_cannot_write_refuses_the_start() -> None:
    # Before, SQLite opened a log file the service's user may not write (a volume a root
    # container wrote first, or `chown` of the folder alone) read-only without a word: the
    # service started, logged the traceback of its failed write probe and stayed not ready
    # for good ("attempt to write a readonly database"), naming neither file nor user.
    from service.log_errors import LogError
    from service.log_schema import Layout
    from service.transition_log import TransitionLog
    from trainer.system import pendulum_spec

    layout = Layout.of(pendulum_spec())
    top = Path(tempfile.mkdtemp(prefix="se-uid-"))  # /tmp: a path another user can walk
    try:
        top.chmod(0o755)
        data = top / "data"
        first = TransitionLog(data, layout)  # this process's files, as a root container's
        first.open()
        first.close()
        if os.geteuid() != 0:
            (data / "transitions.sqlite3").chmod(0o444)
            with pytest.raises(LogError, match=r"transitions\.sqlite3: this process .* cannot "
                                               r"write it .*chown -R"):
                TransitionLog(data, layout).open()
            return
        os.chown(data, SERVICE_UID, SERVICE_UID)  # the folder is the service's, its files not
        said = _open_as(SERVICE_UID, data, layout)
        assert f"service.lock: this process (uid {SERVICE_UID}) cannot write it (owner uid 0" \
            in said and f"chown -R {SERVICE_UID} {data}" in said, said
        (data / "service.lock").unlink()  # "a stale lock": SQLite's file is what is left
        said = _open_as(SERVICE_UID, data, layout)
        assert "transitions.sqlite3: this process (uid 10001) cannot write it (owner uid 0" \
            in said, said
        # The uid that opens the files is the effective one: a real-uid check passed a
        # process whose real uid is root's, and SQLite opened the log read-only.
        said = _open_as(SERVICE_UID, data, layout, real_root=True)
        assert "transitions.sqlite3: this process (uid 10001) cannot write it" in said, said
    finally:
        shutil.rmtree(top)


def test_a_data_dir_on_a_read_only_mount_is_named_so_not_given_a_chown(
        checkpoint: Path) -> None:
    # `docker run -v se-data:/data:ro`: the folder is the service's user's and its mode
    # lets it write, yet nothing can. Before, the refusal said "chown -R 0 ..." to the
    # user who owned it already.
    top = Path(tempfile.mkdtemp(prefix="se-ro-"))
    data = top / "data"
    data.mkdir()
    mounted = subprocess.run(["mount", "--bind", "-o", "ro", str(data), str(data)],
                             capture_output=True).returncode == 0
    try:
        if not mounted or os.access(data, os.W_OK):  # no privilege to mount here
            pytest.skip("cannot mount a read-only folder on this machine")
        env = {**os.environ, "SAFETY_ESTIMATOR_DATA_DIR": str(data),
               "PYTHONPATH": str(ROOT)}
        run = subprocess.run([sys.executable, "-m", "service", "--checkpoint",
                              str(checkpoint), "--port", "0"], env=env,
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 3, run.stderr[-2000:]
        assert f"{data}: it is on a read-only file system" in run.stderr, run.stderr[-2000:]
        assert "chown" not in run.stderr
    finally:
        if mounted:
            subprocess.run(["umount", str(data)], check=True)
        shutil.rmtree(top)


def test_a_data_dir_the_service_cannot_write_refuses_the_start_naming_it() -> None:
    # The files are the service's, the folder not (`chown` of the files alone, a mount point
    # another user owns). Before, the check of the files passed and SQLite, which makes the
    # log's -wal and -shm in the folder, refused with "cannot open the transition log
    # (attempt to write a readonly database)", naming neither the folder, the user nor a fix.
    from service.log_errors import LogError
    from service.log_schema import Layout
    from service.transition_log import TransitionLog
    from trainer.system import pendulum_spec

    layout = Layout.of(pendulum_spec())
    top = Path(tempfile.mkdtemp(prefix="se-uid-"))  # /tmp: a path another user can walk
    data = top / "data"
    try:
        top.chmod(0o755)
        first = TransitionLog(data, layout)  # a clean stop: SQLite removed its -wal and -shm
        first.open()
        first.close()
        if os.geteuid() != 0:
            data.chmod(0o555)
            with pytest.raises(LogError, match=rf"{data}: this process .* cannot write it "
                                               r".*chown -R"):
                TransitionLog(data, layout).open()
            return
        for f in data.iterdir():
            os.chown(f, SERVICE_UID, SERVICE_UID)
        data.chmod(0o755)  # root's folder
        said = _open_as(SERVICE_UID, data, layout)
        assert said.startswith(f"{data}: this process (uid {SERVICE_UID}) cannot write it "
                               "(owner uid 0") and f"chown -R {SERVICE_UID} {data}" in said, said
    finally:
        data.chmod(0o755)
        shutil.rmtree(top)

def _open_as(uid: int, data: Path, layout: object, real_root: bool = False) -> str:
    """What TransitionLog(data).open() refuses with (LogError) in a child run as `uid`
    (`real_root`: as its effective uid alone, its real uid still root's)."""
    from service.log_errors import LogError
    from service.transition_log import TransitionLog

    def open_it() -> str:
        try:
            TransitionLog(data, layout).open()  # type: ignore[arg-type]
        except LogError as e:
            return str(e)
        raise AssertionError("opened (SQLite: read-only)")

    return _as_user(uid, open_it, real_root)


def _as_user(uid: int, work: Callable[[], str], real_root: bool = False) -> str:
    """What `work()` returns in a forked child run as `uid` (`real_root`: as its effective
    uid alone); what it raises fails the test."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover  (the child)
        code = 2
        try:
            os.close(read)
            os.setgroups([])
            if real_root:
                os.setresgid(0, uid, 0)
                os.setresuid(0, uid, 0)
            else:
                os.setgid(uid)
                os.setuid(uid)
            try:
                os.write(write, work().encode())
                code = 0
            except BaseException as e:
                os.write(write, repr(e).encode())
                code = 1
        finally:
            os._exit(code)
    os.close(write)
    with os.fdopen(read, "rb") as said:
        message = said.read().decode()
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0, message
    return message


def test_a_checkpoints_folder_the_service_cannot_write_is_said_at_the_start() -> None:
    # Before, a checkpoints/ another user owns (a root container's, a restore) was found
    # only by the first POST /v1/checkpoints, hours into a deployment. The start says it
    # and serves on: the masks and the log need no checkpoints/.
    import json
    import logging

    from fastapi.testclient import TestClient

    from service.app import create_app

    top = Path(tempfile.mkdtemp(prefix="se-uid-"))  # /tmp: a path another user can walk
    ck, data = top / "ck.safetensors", top / "data"

    def start(data: Path) -> str:
        said: list[str] = []
        handler = logging.Handler(logging.WARNING)
        handler.emit = lambda record: said.append(record.getMessage())  # type: ignore[method-assign]
        logging.getLogger("service.state").addHandler(handler)
        try:
            with TestClient(create_app(Settings(checkpoint=ck, data_dir=data,
                                                write_token="t"))) as c:
                ready = c.get("/health/ready").status_code
                written = c.post("/v1/checkpoints", json={},
                                 headers={"authorization": "Bearer t"})
        finally:
            logging.getLogger("service.state").removeHandler(handler)
        return json.dumps({"ready": ready, "written": written.status_code,
                           "detail": written.json().get("detail"), "said": said})

    try:
        top.chmod(0o755)
        make_checkpoint(ck)
        # A checkpoints/ it may write: nothing said, the write is made. (It also imports, in
        # this process, what a child run as another user could not read.)
        mine = json.loads(start(top / "mine"))
        assert mine["written"] == 201 and not [m for m in mine["said"] if "503" in m], mine
        (data / "checkpoints").mkdir(parents=True)
        if os.geteuid() != 0:
            (data / "checkpoints").chmod(0o555)
            got, uid = json.loads(start(data)), os.geteuid()
        else:
            os.chown(data, SERVICE_UID, SERVICE_UID)  # the folder is the service's, not this
            got, uid = json.loads(_as_user(SERVICE_UID, lambda: start(data))), SERVICE_UID
        assert got["ready"] == 200, got
        assert [m for m in got["said"] if m.startswith(
            f"POST /v1/checkpoints will answer 503: {data / 'checkpoints'}: this process "
            f"(uid {uid}) cannot write it") and f"chown -R {uid} {data}" in m], got
        assert got["written"] == 503 and "Permission denied" in got["detail"], got
    finally:
        (data / "checkpoints").chmod(0o755)
        shutil.rmtree(top)
