"""What a container runtime does to the service's process: `docker stop` (SIGTERM, then
SIGKILL after its grace period of 10 s), on the real server on a loopback port."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest

from service.main import GRACEFUL_SHUTDOWN_S
from service.testing import ServerProcess, make_checkpoint

TOKEN = "container-test-token"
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
    # body held the stop for docker's whole grace period (10.2 s), so `docker stop` ended
    # every such stop with SIGKILL and the service's close never ran.
    server = ServerProcess(checkpoint, tmp_path / "data", preloaded=True,
                           env={"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN}).start()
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
    assert took < DOCKER_STOP_GRACE_S - 2, f"the stop took {took:.1f} s"
    assert GRACEFUL_SHUTDOWN_S <= DOCKER_STOP_GRACE_S / 2
    assert code is not None and code in (0, -15, 143), code
    assert "service stopped" in server.log()  # the close ran
