"""Settings from the environment, `serve()` flags, start-up errors, threads, logging."""

from __future__ import annotations

import io
import json
import logging
import socket
import sys
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service import main as service_main
from service.app import create_app
from service.logging_setup import JsonFormatter, TextFormatter
from service.settings import Settings
from service.state import StartupError
from service.testing import make_checkpoint


def test_settings_come_from_prefixed_environment(monkeypatch: pytest.MonkeyPatch,
                                                 tmp_path: Path) -> None:
    monkeypatch.setenv("SAFETY_ESTIMATOR_PORT", "9123")
    monkeypatch.setenv("SAFETY_ESTIMATOR_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("SAFETY_ESTIMATOR_WRITE_TOKEN", "s3cret")
    monkeypatch.setenv("SAFETY_ESTIMATOR_LEARNING_ENABLED", "false")
    monkeypatch.setenv("SAFETY_ESTIMATOR_CHECKPOINT", "")
    s = Settings()
    assert s.port == 9123 and s.data_dir == tmp_path and s.learning_enabled is False
    assert s.write_token is not None and s.write_token.get_secret_value() == "s3cret"
    assert "s3cret" not in repr(s)  # secrets do not leak into logs
    assert s.checkpoint is None and s.host == "127.0.0.1"


def test_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in [n for n in os.environ if n.startswith("SAFETY_ESTIMATOR_")]:
        monkeypatch.delenv(name)
    s = Settings()
    assert (s.host, s.port, s.data_dir) == ("127.0.0.1", 8000, Path("data"))
    assert s.write_token is None and s.read_token is None
    assert s.resolved_checkpoint().name == "default.safetensors"
    assert Settings(write_token="").write_token is None


@pytest.mark.parametrize("token", ["s3cr3t ", " s3cr3t", "s3\tcr3t", "s3cr\u00f6t", "   "])
def test_a_token_no_header_could_carry_is_refused(token: str,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    # Such a token never matches a request's, so writes would be shut while "on".
    for name in ("WRITE_TOKEN", "READ_TOKEN"):
        with monkeypatch.context() as env:
            env.setenv(f"SAFETY_ESTIMATOR_{name}", token)
            with pytest.raises(SystemExit, match="visible ASCII") as info:
                service_main.build_settings([])
        assert f"SAFETY_ESTIMATOR_{name}" in str(info.value)
        assert "s3" not in str(info.value)  # the secret is not echoed
    assert Settings(write_token="A-z0~9!$").write_token is not None


def test_a_read_token_that_is_the_write_token_refuses_the_start(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # The write token reads too: set as the read token it gave every reader the writes.
    monkeypatch.setenv("SAFETY_ESTIMATOR_WRITE_TOKEN", "s3cr3t")
    monkeypatch.setenv("SAFETY_ESTIMATOR_READ_TOKEN", "s3cr3t")
    with pytest.raises(SystemExit, match="SAFETY_ESTIMATOR_READ_TOKEN: .*the read token is "
                                         "the write token") as info:
        service_main.build_settings([])
    assert "s3cr3t" not in str(info.value)
    monkeypatch.setenv("SAFETY_ESTIMATOR_READ_TOKEN", "r3ad")
    assert service_main.build_settings([]).read_token is not None


def test_serve_flags_override_the_environment(monkeypatch: pytest.MonkeyPatch,
                                              tmp_path: Path) -> None:
    monkeypatch.setenv("SAFETY_ESTIMATOR_PORT", "9999")
    monkeypatch.setenv("SAFETY_ESTIMATOR_HOST", "127.0.0.2")
    s = service_main.build_settings(["--port", "8123", "--checkpoint", str(tmp_path / "c")])
    assert s.port == 8123 and s.host == "127.0.0.2" and s.checkpoint == tmp_path / "c"
    # A bad value is named where it came from: the flag, or the variable.
    with pytest.raises(SystemExit, match="settings: --port: "):
        service_main.build_settings(["--port", "70000"])
    monkeypatch.setenv("SAFETY_ESTIMATOR_PORT", "70000")
    with pytest.raises(SystemExit, match="settings: SAFETY_ESTIMATOR_PORT: "):
        service_main.build_settings([])
    monkeypatch.delenv("SAFETY_ESTIMATOR_PORT")
    # An empty host would bind every interface (a template's empty variable opened a
    # loopback service to the network): refused, named where it came from.
    for where, flags in (("SAFETY_ESTIMATOR_HOST", []), ("--host", ["--host", " "])):
        monkeypatch.setenv("SAFETY_ESTIMATOR_HOST", "")
        with pytest.raises(SystemExit, match=f"settings: {where}: .*empty: name the interface"):
            service_main.build_settings(flags)
    monkeypatch.delenv("SAFETY_ESTIMATOR_HOST")
    # So would an empty data dir be the working directory: refused too.
    monkeypatch.setenv("SAFETY_ESTIMATOR_DATA_DIR", " ")
    with pytest.raises(SystemExit, match="SAFETY_ESTIMATOR_DATA_DIR: .*empty: name the folder"):
        service_main.build_settings([])


def test_an_unknown_setting_refuses_the_start_and_names_the_one_it_is_near(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # pydantic-settings ignores a variable that names no setting: a misspelled read token
    # would leave reads open, a misspelled write token writes shut, without a word.
    monkeypatch.setenv("SAFETY_ESTIMATOR_READTOKEN", "s3cr3t")
    monkeypatch.setenv("safety_estimator_Colour", "blue")
    with pytest.raises(SystemExit, match="unknown settings") as info:
        service_main.build_settings([])
    said = str(info.value)
    assert "SAFETY_ESTIMATOR_READTOKEN (did you mean SAFETY_ESTIMATOR_READ_TOKEN?)" in said
    assert "safety_estimator_Colour" in said and "s3cr3t" not in said
    monkeypatch.delenv("SAFETY_ESTIMATOR_READTOKEN")
    monkeypatch.delenv("safety_estimator_Colour")
    monkeypatch.setenv("safety_estimator_read_token", "s3cr3t")  # any case names a setting
    assert service_main.build_settings([]).read_token is not None


def test_a_setting_two_variables_name_refuses_the_start_naming_both(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Names are read in any case, and pydantic-settings took whichever the environment
    # listed last: here the empty one, so reads were open beside a read token that was set.
    monkeypatch.setenv("SAFETY_ESTIMATOR_READ_TOKEN", "s3cr3t")
    monkeypatch.setenv("safety_estimator_read_token", "")
    with pytest.raises(SystemExit, match="given twice") as info:
        service_main.build_settings([])
    said = str(info.value)
    assert "SAFETY_ESTIMATOR_READ_TOKEN and safety_estimator_read_token" in said, said
    assert "s3cr3t" not in said  # a value is never said
    monkeypatch.delenv("safety_estimator_read_token")
    assert service_main.build_settings([]).read_token is not None


def test_serve_runs_uvicorn_with_the_settings(monkeypatch: pytest.MonkeyPatch,
                                              tmp_path: Path) -> None:
    import uvicorn

    seen: dict[str, Any] = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(app=app, **kw))
    monkeypatch.setenv("SAFETY_ESTIMATOR_MAX_BODY_BYTES", "65536")
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    # What configure_logging sets on uvicorn's loggers, given back after (no leak).
    theirs = {name: (lg, lg.handlers[:], lg.filters[:], lg.propagate) for name in
              ("uvicorn", "uvicorn.error", "uvicorn.access")
              for lg in [logging.getLogger(name)]}
    with socket.socket() as probe:  # a port free now (serve tries it before it starts)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    try:
        service_main.serve(["--host", "127.0.0.1", "--port", str(port)])
    finally:
        root.handlers, root.level = handlers, level
        for lg, hs, fs, prop in theirs.values():
            lg.handlers, lg.filters, lg.propagate = hs, fs, prop
    assert seen["host"] == "127.0.0.1" and seen["port"] == port
    assert seen["ws_max_size"] == 2 * 65536 and seen["log_config"] is None
    assert seen["ws_per_message_deflate"] is False  # no inflating of compression bombs
    assert seen["ws"].__name__ == "BoundedPongProtocol"
    assert seen["app"].title == "Safety estimator"


def test_a_port_in_use_refuses_the_start_before_anything_starts(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # uvicorn binds after the app's start-up: the log was opened and "startup complete"
    # said before "address already in use". Now nothing starts, and the way out is named.
    import uvicorn

    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: pytest.fail("uvicorn started"))
    monkeypatch.setenv("SAFETY_ESTIMATOR_DATA_DIR", str(tmp_path / "data"))
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        with pytest.raises(SystemExit, match=f"cannot listen on 127.0.0.1:{port}: ") as info:
            service_main.serve(["--port", str(port)])
    assert "--port" in str(info.value) and not (tmp_path / "data").exists()


def test_a_host_no_interface_has_refuses_the_start_on_any_free_port_too(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # With port 0 the address went untried: the log was opened, "startup complete" said,
    # and uvicorn's bind failed with a bare "Cannot assign requested address", exit 3.
    import uvicorn

    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: pytest.fail("uvicorn started"))
    monkeypatch.setenv("SAFETY_ESTIMATOR_DATA_DIR", str(tmp_path / "data"))
    with pytest.raises(SystemExit, match="cannot listen on 192.0.2.1:0: ") as info:
        service_main.serve(["--host", "192.0.2.1", "--port", "0"])  # TEST-NET-1
    assert "HOST" in str(info.value) and not (tmp_path / "data").exists()


def test_the_address_is_tried_as_uvicorn_binds_it() -> None:
    # Every address of the host, IPv6 sockets v6-only (as asyncio binds them): "::" is free
    # beside a process on 0.0.0.0, and each error names its own way out.
    with socket.socket() as held:
        held.bind(("0.0.0.0", 0))
        held.listen()
        port = held.getsockname()[1]
        said = str(service_main.address_taken("0.0.0.0", port))
        assert "Address already in use" in said and "--port" in said, said
        if socket.has_ipv6:
            try:
                with socket.socket(socket.AF_INET6) as six:
                    six.bind(("::1", 0))
            except OSError:
                pass  # no IPv6 on this machine
            else:
                assert service_main.address_taken("::", port) is None
    assert "no interface of this machine has that address" in str(
        service_main.address_taken("192.0.2.1", port))  # TEST-NET-1: on no interface
    assert service_main.address_taken("127.0.0.1", 0) is None


def test_missing_checkpoint_refuses_to_start(tmp_path: Path) -> None:
    app = create_app(Settings(checkpoint=tmp_path / "nope.safetensors", data_dir=tmp_path))
    with pytest.raises(StartupError, match="nope.safetensors"), TestClient(app):
        pass


def test_a_start_checkpoint_link_that_loops_is_named_a_loop(tmp_path: Path) -> None:
    # The start path may be a link (it is read through it): one that leads nowhere is
    # a loop of links, not "a symbolic link; name the file itself", which it may be.
    loop = tmp_path / "current.safetensors"
    loop.symlink_to(loop)
    app = create_app(Settings(checkpoint=loop, data_dir=tmp_path / "data"))
    with pytest.raises(StartupError) as e, TestClient(app):
        pass
    assert "current.safetensors" in str(e.value)
    assert "name the file itself" not in str(e.value), e.value
    assert "symbolic links" in str(e.value), e.value  # the system's word: too many levels


def _startup_reports(app: Any) -> list[dict[str, Any]]:
    """What the app's lifespan tells the server when it is asked to start."""
    import asyncio

    sent: list[dict[str, Any]] = []
    pending = [{"type": "lifespan.startup"}]

    async def receive() -> dict[str, Any]:
        if pending:
            return pending.pop()
        await asyncio.sleep(30)  # a shutdown that never comes: the start must fail first
        return {"type": "lifespan.shutdown"}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    with pytest.raises(StartupError):
        asyncio.run(app({"type": "lifespan", "asgi": {"version": "3.0"}, "state": {}},
                        receive, send))
    return sent


def test_a_failed_start_is_one_line_not_a_traceback(tmp_path: Path,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    # uvicorn logs the message of a startup.failed report: the reason is logged once by the
    # app ("cannot start: ..."), so the report carries no traceback.
    (tmp_path / "a-file").write_text("")
    ck = tmp_path / "ck.safetensors"
    make_checkpoint(ck)
    for settings, said in (
            (Settings(checkpoint=tmp_path / "nope.safetensors", data_dir=tmp_path / "d"),
             "nope.safetensors"),
            (Settings(checkpoint=ck, data_dir=tmp_path / "a-file"),
             "cannot use the data dir")):
        caplog.clear()
        with caplog.at_level(logging.ERROR, logger="service.app"):
            assert _startup_reports(create_app(settings)) == [
                {"type": "lifespan.startup.failed", "message": ""}]
        assert [r.getMessage() for r in caplog.records if said in r.getMessage()], said


def test_data_dir_of_another_process_refuses_to_start(tmp_path: Path) -> None:
    ck = tmp_path / "ck.safetensors"
    make_checkpoint(ck)
    settings = Settings(checkpoint=ck, data_dir=tmp_path / "data")
    with TestClient(create_app(settings)), pytest.raises(StartupError, match="in use"), \
            TestClient(create_app(settings)):
        pass


def test_a_start_removes_what_killed_checkpoint_writes_left(tmp_path: Path,
                                                            caplog: pytest.LogCaptureFixture
                                                            ) -> None:
    # Before, a kill between a checkpoint's write and its rename left its temporary file
    # in checkpoints/ for good (each crash one more).
    import os

    ck = tmp_path / "ck.safetensors"
    make_checkpoint(ck)
    folder = tmp_path / "data" / "checkpoints"
    folder.mkdir(parents=True)
    left = folder / ".online-v3.safetensors.k2x_9q0a.tmp"  # mkstemp's form
    writing = folder / ".online-v4.safetensors.abcdefgh.tmp"  # another process's, just now
    mine = [folder / ".notes.tmp", folder / "kept.safetensors"]  # not the writes' form
    for f in (left, writing, *mine):
        f.write_bytes(b"x")
    os.utime(left, (1e9, 1e9))
    with caplog.at_level(logging.WARNING, logger="service.state"), \
            TestClient(create_app(Settings(checkpoint=ck, data_dir=tmp_path / "data"))):
        pass
    assert not left.exists() and writing.exists() and all(f.exists() for f in mine)
    assert "removed 1 unfinished checkpoint writes" in caplog.text and left.name in caplog.text
    # A checkpoints/ that cannot be looked into stops nothing (it is said).
    other = tmp_path / "other"
    other.mkdir()
    (other / "checkpoints").write_text("not a folder")
    with TestClient(create_app(Settings(checkpoint=ck, data_dir=other))) as c:
        assert c.get("/health/ready").status_code == 200
    assert "could not look for unfinished checkpoint writes" in caplog.text


def test_a_start_that_fails_after_the_log_opened_leaves_the_data_dir_free(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import threading

    from service.learner import Learner

    ck = tmp_path / "ck.safetensors"
    make_checkpoint(ck)
    settings = Settings(checkpoint=ck, data_dir=tmp_path / "data")

    def fails(self: Learner, checkpoint: object) -> None:
        raise StartupError("the learner did not start")

    monkeypatch.setattr(Learner, "start", fails)
    with pytest.raises(StartupError, match="did not start"), TestClient(create_app(settings)):
        pass
    assert not [t for t in threading.enumerate() if t.name.startswith("transition-log")]
    monkeypatch.undo()
    with TestClient(create_app(settings)) as c:  # not "in use by another service process"
        assert c.get("/health/ready").status_code == 200


def test_log_formats() -> None:
    record = logging.LogRecord("service.x", logging.INFO, __file__, 1, "hello %s", ("you",), None)
    record.rows = 3
    doc = json.loads(JsonFormatter().format(record))
    assert doc["message"] == "hello you" and doc["rows"] == 3 and doc["level"] == "INFO"
    assert "rows=3" in TextFormatter().format(record)
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    handler.setFormatter(JsonFormatter())
    lg = logging.getLogger("service.test_log_formats")
    lg.addHandler(handler)
    lg.propagate = False
    lg.warning("with extra", extra={"seq": 7})
    assert json.loads(stream.getvalue())["seq"] == 7


def test_uvicorns_records_carry_no_credential_and_no_client_made_traceback() -> None:
    # Before, uvicorn's WebSocket line logged `?token=...` as sent (at INFO, whatever
    # ACCESS_LOG says), and any client could write an ERROR traceback with a bad frame.
    from service.logging_setup import UvicornRecords

    def said(name: str, msg: str, args: tuple, exc: bool = False) -> logging.LogRecord:
        try:
            raise UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte")
        except UnicodeDecodeError:
            info = sys.exc_info() if exc else None
        record = logging.LogRecord(name, logging.ERROR if exc else logging.INFO, __file__, 1,
                                   msg, args, info)
        assert UvicornRecords().filter(record)
        return record

    line = said("uvicorn.error", '%s - "WebSocket %s" 403',
                ("127.0.0.1:5", "/v1/stream?t=w-SECRET&n=3"))
    text = TextFormatter().format(line)
    assert "SECRET" not in text and "/v1/stream?<redacted>" in text  # the stream takes none
    access = said("uvicorn.access", '%s - "%s %s HTTP/%s" %d',
                  ("127.0.0.1:5", "POST", "/v1/transitions?batch_id=b-7&api_key=k-SECRET",
                   "1.1", 200))
    text = TextFormatter().format(access)
    assert "SECRET" not in text and "batch_id=b-7" in text and "api_key=<redacted>" in text
    utf8 = said("uvicorn.error", "Invalid UTF-8 sequence received from client.", (), exc=True)
    assert utf8.levelname == "WARNING" and utf8.exc_info is None
    assert "Traceback" not in TextFormatter().format(utf8)
    ours = said("service.x", "GET %s", ("/v1/x?token=kept",))  # not uvicorn's: as it is
    assert ours.args == ("/v1/x?token=kept",)


def test_compute_threads_can_be_limited() -> None:
    import torch

    from service.threads import limit_compute_threads

    before = torch.get_num_threads()
    try:
        limit_compute_threads(1)
        assert torch.get_num_threads() == 1
    finally:
        limit_compute_threads(before)


def test_docs_list_every_setting() -> None:
    text = (Path(__file__).resolve().parent.parent / "docs" / "SERVICE.md").read_text()
    for name in Settings.model_fields:
        assert f"`SAFETY_ESTIMATOR_{name.upper()}`" in text, name


def test_default_checkpoint_is_served(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from trainer.checkpoint import default_checkpoint_path

    if not default_checkpoint_path().exists():
        pytest.skip("no bundled default checkpoint in this checkout")
    monkeypatch.delenv("SAFETY_ESTIMATOR_CHECKPOINT", raising=False)
    with TestClient(create_app(Settings(data_dir=tmp_path))) as client:
        info = client.get("/v1/model").json()
        assert info["base_checkpoint"] == "bundled:default"  # a name, never a path
        upright = client.post("/v1/mask", json={"state": [0.0, 0.0], "location": "Upright"})
        assert upright.status_code == 200 and upright.json()["mask"] == [1, 1]


def test_a_learning_rate_no_learner_survives_is_refused_at_start_up(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # 1e38 passed once, and the learner failed at its first update.
    monkeypatch.setenv("SAFETY_ESTIMATOR_LEARNER_LR", "1e38")
    with pytest.raises(SystemExit, match="SAFETY_ESTIMATOR_LEARNER_LR"):
        service_main.build_settings([])
    assert Settings(learner_lr=1.0).learner_lr == 1.0


@pytest.mark.parametrize(("name", "value"), [
    # -1 passed, and the learner failed at the start: the service up, never ready.
    ("SAFETY_ESTIMATOR_LEARNER_SEED", "-1"),
    # Unbounded, 10**6 had torch and OpenBLAS start threads until the machine refused
    # every new process (its own shell's included).
    ("SAFETY_ESTIMATOR_COMPUTE_THREADS", "1000000"),
    # 1e-6 ran the log's integrity checks back to back: a core at 100%, the WAL growing.
    ("SAFETY_ESTIMATOR_LOG_CHECK_S", "0.000001"),
    # 10**12 asked torch for 64 TB at the learner's start: up, never ready.
    ("SAFETY_ESTIMATOR_LEARNER_BUFFER", str(10**12)),
    # The start's write probe grows with both: about 1 GB of scratch rows at 10**9.
    ("SAFETY_ESTIMATOR_MAX_BODY_BYTES", str(10**9)),
    ("SAFETY_ESTIMATOR_MAX_TRANSITIONS_PER_BATCH", str(10**9)),
    # One query of as many states as a body carries: a GB of lists for one request.
    ("SAFETY_ESTIMATOR_MAX_BATCH", str(10**9)),
    # A cap on owed updates that caps nothing (days of work queued by one burst).
    ("SAFETY_ESTIMATOR_MAX_PENDING_UPDATES", str(10**18)),
    # 10**12 failed the learner at its first update's allocation: up, never ready.
    ("SAFETY_ESTIMATOR_LEARNER_BATCH", str(10**12)),
    # Commands wait for the chunk being paid: with a large one every export, reload and
    # forget ran past the routes' 60 s.
    ("SAFETY_ESTIMATOR_LEARNER_CHUNK", str(10**9)),
])
def test_a_setting_the_start_cannot_run_with_is_refused_naming_it(
        name: str, value: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(SystemExit, match=name):
        service_main.build_settings([])


def test_every_core_may_compute_and_any_seed_from_0_is_taken() -> None:
    import os

    cores = os.cpu_count() or 1
    assert Settings(compute_threads=cores, learner_seed=0).compute_threads == cores
    assert Settings(learner_seed=2**64).learner_seed == 2**64


def test_the_bounds_of_the_bounded_settings_are_taken() -> None:
    from service.settings import (
        LEARNER_BATCH_MAX,
        LEARNER_BUFFER_MAX,
        LEARNER_CHUNK_MAX,
        LOG_CHECK_S_MIN,
        MAX_BATCH_MAX,
        MAX_BODY_BYTES_MAX,
        MAX_PENDING_UPDATES_MAX,
        MAX_TRANSITIONS_PER_BATCH_MAX,
    )

    edge = Settings(log_check_s=LOG_CHECK_S_MIN, learner_buffer=LEARNER_BUFFER_MAX,
                    max_body_bytes=MAX_BODY_BYTES_MAX,
                    max_transitions_per_batch=MAX_TRANSITIONS_PER_BATCH_MAX,
                    max_batch=MAX_BATCH_MAX, max_pending_updates=MAX_PENDING_UPDATES_MAX,
                    learner_batch=LEARNER_BATCH_MAX, learner_chunk=LEARNER_CHUNK_MAX)
    assert (edge.log_check_s, edge.learner_buffer, edge.max_body_bytes,
            edge.max_transitions_per_batch) == (10.0, 1_000_000, 64 * 1024 * 1024, 100_000)
    assert (edge.max_batch, edge.max_pending_updates, edge.learner_batch,
            edge.learner_chunk) == (65_536, 1_000_000, 65_536, 256)
