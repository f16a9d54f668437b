"""Servers forked from the preloaded service (`service.preloader`) are the servers asked for.

The suite starts most of its real servers this way, so a mix-up here (a start
handed another start's process, a path read from the wrong directory) would
make other tests test the wrong server.
"""

from __future__ import annotations

import json
import urllib.request
from pathlib import Path

import pytest

from service.testing import ServerProcess, make_checkpoint


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ck") / "base.safetensors", seed=2).path


def _model(server: ServerProcess) -> dict:
    with urllib.request.urlopen(server.url + "/v1/model", timeout=10) as r:
        return json.loads(r.read())


def test_a_start_that_gives_up_leaves_the_next_ones_their_own_servers(
        checkpoint: Path, tmp_path: Path) -> None:
    given_up = ServerProcess(checkpoint, tmp_path / "a", preloaded=True)
    with pytest.raises(RuntimeError, match="not ready"):
        given_up.start(timeout=0.001)
    assert given_up.proc is not None and given_up.proc.poll() is not None  # killed, not left
    with ServerProcess(checkpoint, tmp_path / "b", preloaded=True) as b, \
            ServerProcess(checkpoint, tmp_path / "c", preloaded=True) as c:
        assert b.proc is not None and c.proc is not None
        assert len({given_up.proc.pid, b.proc.pid, c.proc.pid}) == 3
        for server in (b, c):  # each answers on its own port, from its own data dir
            assert _model(server)["version"] >= 1
            assert (server.data_dir / "transitions.sqlite3").exists()
            assert f"127.0.0.1:{server.port}" in server.log()
    assert b.proc.poll() is not None and c.proc.poll() is not None


def test_relative_paths_are_read_from_the_callers_directory(
        checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "ck.safetensors").write_bytes(checkpoint.read_bytes())
    monkeypatch.chdir(tmp_path)
    with ServerProcess(Path("ck.safetensors"), Path("data"), preloaded=True,
                       log_path=Path("server.log")) as server:
        assert _model(server)["version"] >= 1
    assert (tmp_path / "data" / "transitions.sqlite3").exists()
    assert "Application startup complete" in (tmp_path / "server.log").read_text()


def test_a_log_that_cannot_be_written_is_named(checkpoint: Path, tmp_path: Path) -> None:
    server = ServerProcess(checkpoint, tmp_path / "data", preloaded=True,
                           log_path=tmp_path / "missing" / "server.log")
    with pytest.raises(FileNotFoundError, match="missing"):
        server.start()
    assert server.proc is None


def test_a_ctrl_c_before_uvicorn_ends_a_preloaded_server_as_python_m_service(
        tmp_path: Path) -> None:
    # Before: `python -m service` said a Ctrl-C before uvicorn takes SIGINT (its settings,
    # the app's build) in one line and exited 130, but a preloaded server, which the suite
    # starts in its place, printed a KeyboardInterrupt traceback and exited 1. The real
    # preloader runs here, with its `serve` interrupted where uvicorn has not started.
    import os
    import subprocess
    import sys

    code = ("import service.main\n"
            "def interrupted(argv=None):\n"
            "    raise KeyboardInterrupt\n"
            "service.main.serve = interrupted\n"
            "from service.preloader import main\n"
            "main()\n")
    replies_r, replies_w = os.pipe()
    proc = subprocess.Popen([sys.executable, "-c", code, str(replies_w)],
                            stdin=subprocess.PIPE, pass_fds=(replies_w,))
    os.close(replies_w)
    log = tmp_path / "server.log"
    try:
        with os.fdopen(replies_r, "rb") as replies:
            assert json.loads(replies.readline()) == {"ready": True}
            assert proc.stdin is not None
            proc.stdin.write(json.dumps({"id": 1, "argv": [], "env": dict(os.environ),
                                         "cwd": str(tmp_path), "log": str(log)}).encode()
                             + b"\n")
            proc.stdin.flush()
            pid = json.loads(replies.readline())["pid"]
            assert json.loads(replies.readline()) == {"exit": pid, "code": 130}
    finally:
        proc.kill()
        proc.wait()
    assert log.read_text().strip() == "interrupted (Ctrl-C)", log.read_text()
