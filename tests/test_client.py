"""The sync and async clients against servers that misbehave: every failure raises, none
is read as an answer, a call keeps to its timeout, and a lost batch keeps its id.

The servers are real, on free loopback ports: a scripted one (`Scripted`) for answers the
service never gives (a proxy's page, a stall, a dropped connection), and the service itself
for its 413 on a body over its limit.
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import http.server
import json
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.aclient import AsyncSafetyClient
from service.client import (
    Mask,
    SafetyClient,
    ServiceError,
    ServiceTimeout,
    ServiceUnreachable,
    transition,
)
from service.testing import ServerProcess, make_checkpoint

Reply = Callable[[http.server.BaseHTTPRequestHandler], None]
T = transition([0.1, 0.0], "Upright", 1, [0.1, 0.05], "Upright")


def _head(h: http.server.BaseHTTPRequestHandler, status: int, length: int,
          content_type: str = "application/json", extra: dict[str, str] | None = None) -> None:
    """An answer's status line and headers, announcing `length` bytes of body."""
    h.send_response(status)
    h.send_header("Content-Type", content_type)
    h.send_header("Content-Length", str(length))
    for k, v in (extra or {}).items():
        h.send_header(k, v)
    h.end_headers()


def _send(status: int, body: bytes, content_type: str = "application/json",
          extra: dict[str, str] | None = None) -> Reply:
    def reply(h: http.server.BaseHTTPRequestHandler) -> None:
        _head(h, status, len(body), content_type, extra)
        h.wfile.write(body)
    return reply


def _drop(h: http.server.BaseHTTPRequestHandler) -> None:
    h.close_connection = True
    h.connection.shutdown(socket.SHUT_RDWR)  # read the request, answer nothing


class Scripted:
    """An HTTP server on a free loopback port that answers every request with `reply`,
    counting the requests it read."""

    def __init__(self) -> None:
        self.reply: Reply = _send(200, b'{"status": "ready"}')
        self.requests = 0
        self.read_body = True
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def _any(self) -> None:
                if outer.read_body:
                    self.body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                else:  # answer at once and hang up, as a service does on a body over its limit
                    self.close_connection = True
                outer.requests += 1
                outer.reply(self)

            do_GET = do_POST = _any  # noqa: N815

            def log_message(self, *args: object) -> None:
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.01,),
                                       daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def fake() -> Iterator[Scripted]:
    s = Scripted()
    yield s
    s.close()


def _both(fake: Scripted, call: str, *args: object, **client: object) -> list[object]:
    """What the sync and the async client's `call` return, or raise (the exception)."""
    out: list[object] = []
    with SafetyClient(fake.url, backoff_s=0.01, **client) as c:  # type: ignore[arg-type]
        try:
            out.append(getattr(c, call)(*args))
        except Exception as e:
            out.append(e)

    async def go() -> object:
        async with AsyncSafetyClient(fake.url, backoff_s=0.01, **client) as c:  # type: ignore[arg-type]
            try:
                return await getattr(c, call)(*args)
            except Exception as e:
                return e
    out.append(asyncio.run(go()))
    return out


@pytest.mark.parametrize(("reply", "status", "says"), [
    (_send(500, b"Internal Server Error", "text/plain"), 500, "Internal Server Error"),
    (_send(502, b"<html><body>Bad Gateway</body></html>", "text/html"), 502, "Bad Gateway"),
    (_send(200, b""), 200, "the answer is empty"),
    (_send(200, b"<html>captive portal</html>", "text/html"), 200, "the answer is not JSON"),
    (_send(307, b"", extra={"Location": "http://elsewhere/v1/mask"}), 307, "empty"),
    # A body its Content-Encoding does not decode (the async client's httpx raised its own
    # DecodingError, which escaped as no ServiceError, and ready() raised it too).
    (_send(200, b"not gzip at all", extra={"Content-Encoding": "gzip"}), 200,
     "the answer is not JSON"),
])
def test_an_answer_that_is_not_the_services_is_an_error(
        fake: Scripted, reply: Reply, status: int, says: str) -> None:
    fake.reply = reply
    for got in _both(fake, "mask", [0.1, -0.2], "Upright"):
        assert isinstance(got, ServiceError), got
        assert got.status == status and says in str(got.detail), got
    for got in _both(fake, "ready"):
        assert got is False


def test_ready_is_true_only_when_the_service_says_ready(fake: Scripted) -> None:
    assert _both(fake, "ready") == [True, True]
    fake.reply = _send(200, b'{"status": "starting"}')
    assert _both(fake, "ready") == [False, False]
    fake.reply = _send(204, b"")
    assert _both(fake, "ready") == [False, False]


def test_the_timeout_bounds_the_whole_call_and_a_stall_is_not_sent_again(
        fake: Scripted) -> None:
    stalled = threading.Event()

    def stall(h: http.server.BaseHTTPRequestHandler) -> None:
        stalled.wait(10)

    fake.reply = stall
    try:
        t0 = time.monotonic()
        got = _both(fake, "mask", [0.1, -0.2], "Upright", timeout=0.5, retries=3)
        assert all(isinstance(e, TimeoutError) for e in got), got
        assert time.monotonic() - t0 < 2 * 0.5 + 1.0  # two calls of 0.5 s, not 4 tries each
        assert fake.requests == 2  # one per client: not sent again into a stalled service
    finally:
        stalled.set()


def test_the_example_loop_says_a_timeout_is_one(
        fake: Scripted, capsys: pytest.CaptureFixture[str]) -> None:
    # Before, a service that took the call and did not answer was said to have "refused".
    from test_service_server import load_controller_loop

    stalled = threading.Event()
    fake.reply = lambda h: stalled.wait(10)  # type: ignore[assignment,return-value]
    try:
        with pytest.raises(SystemExit):
            load_controller_loop().main(["--url", fake.url, "--timeout", "0.3"])
    finally:
        stalled.set()
    err = capsys.readouterr().err
    assert "did not answer in time" in err and "timeout of 0.3 s" in err, err
    assert "refused" not in err


def test_the_example_loop_names_the_timeouts_it_takes(
        capsys: pytest.CaptureFixture[str]) -> None:
    # --timeout is refused from 1e9 s on (and inf) too, not only at 0: the refusal must say
    # the range, not "> 0" of a value that is > 0.
    from test_service_server import load_controller_loop

    loop = load_controller_loop()
    for value in ("1e9", "inf", "0"):
        with pytest.raises(SystemExit):
            loop.main(["--url", "http://127.0.0.1:9", "--timeout", value])
        err = capsys.readouterr().err
        assert f"--timeout must be in (0, 1e+09) seconds, got {float(value)}" in err, err


def test_a_batch_whose_answers_were_lost_keeps_its_id_and_is_sent_again_under_it(
        fake: Scripted) -> None:
    fake.reply = _drop
    sync, asy = _both(fake, "post_transitions", [T])
    for e in (sync, asy):  # no answer: both clients say so with one type, naming the cause
        assert isinstance(e, ServiceUnreachable) and e.status is None, e
        assert isinstance(e, ConnectionError) and "tried 4 times" in str(e), e
        assert len(e.batch_id) == 32  # type: ignore[attr-defined]
        assert any(e.batch_id in note for note in e.__notes__)  # type: ignore[attr-defined]
    assert sync.batch_id != asy.batch_id  # type: ignore[attr-defined]
    assert fake.requests == 8  # 1 + 3 retries each, all under the one id
    fake.reply = _send(422, b'{"detail": "refused"}')
    refused = _both(fake, "post_transitions", [T], "mine-1")
    assert [e.batch_id for e in refused] == ["mine-1", "mine-1"]  # type: ignore[attr-defined]


@pytest.mark.parametrize("part", ["body", "headers"])
def test_a_trickled_answer_cannot_hold_a_call_past_its_timeout(fake: Scripted, part: str
                                                               ) -> None:
    # Its status line, headers and body are read against one deadline: before, the sync
    # client bounded each read of the headers, not their sum, and a header trickled a
    # byte at a time held it for as long as it lasted.
    def trickle(h: http.server.BaseHTTPRequestHandler) -> None:
        if part == "body":
            _head(h, 200, 40)
        else:
            h.wfile.write(b"HTTP/1.1 200 OK\r\nX-Slow: ")
        for _ in range(40):
            h.wfile.write(b" " if part == "body" else b"a")
            h.wfile.flush()
            time.sleep(0.1)

    fake.reply = trickle
    t0 = time.monotonic()
    got = _both(fake, "mask", [0.1, -0.2], "Upright", timeout=0.5)
    assert all(isinstance(e, ServiceTimeout) and isinstance(e, TimeoutError) for e in got), got
    assert all("timeout of 0.5 s" in str(e) for e in got), got
    assert time.monotonic() - t0 < 2 * 0.5 + 1.0  # not the 4 s the answer takes


def test_an_answer_cut_short_is_a_connection_error_and_tried_again(fake: Scripted) -> None:
    def cut(h: http.server.BaseHTTPRequestHandler) -> None:
        _head(h, 200, 100)
        h.wfile.write(b'{"status": "re')
        h.close_connection = True

    fake.reply = cut
    with SafetyClient(fake.url, backoff_s=0.01, retries=2) as c, \
            pytest.raises(ServiceUnreachable) as cut_short:
        c.model()
    assert isinstance(cut_short.value.__cause__, http.client.IncompleteRead)
    assert fake.requests == 3


def test_an_answer_of_another_shape_is_an_error_not_a_crash(fake: Scripted) -> None:
    for body, call, args in ((b'{"detail": "x"}', "mask", ([0.1, -0.2], "Upright")),
                             (b"[1, 2]", "mask", ([0.1, -0.2], "Upright")),
                             (b'{"mask": [1, 0]}', "masks", ([[0.1, -0.2]], "Upright")),
                             (b'{"detail": "x"}', "post_transitions", ([T],))):
        fake.reply = _send(200, body)
        for got in _both(fake, call, *args):
            assert isinstance(got, ServiceError) and got.status == 200, (call, got)
            assert "the answer is not" in str(got.detail), (call, got)


def test_an_answer_that_disagrees_with_itself_or_the_question_is_no_answer(
        fake: Scripted) -> None:
    # Before, these were taken: a row short of the states asked, masks wider than the
    # safety values, "all_blocked": false over a mask of zeros (which a masked policy reads
    # as "take any action"), actions allowed out of domain, a fallback of -1 (read as the
    # last action), masks of "1" and 2. A proxy or a broken service might send them.
    good = {"mask": [1, 0], "safety": [0.9, -0.9], "all_blocked": False, "fallback": 0,
            "state_value": 0.0, "threshold": 0.5, "out_of_domain": False, "reason": None,
            "model_version": 1}
    bad_rows = [({"mask": [0, 0]}, "all_blocked disagrees"),
                ({"mask": [1, 0, 1]}, "3 actions per state, safety 2"),
                ({"mask": ["1", "0"]}, "mask holds no row"),
                ({"mask": [2, 0]}, "values other than 0 and 1"),
                ({"out_of_domain": True}, "out of domain has an action allowed"),
                ({"fallback": -1}, "a fallback is no action"),
                ({"fallback": True}, "fallback holds no value"),
                ({"mask": [[1], 0]}, "mask holds")]
    for change, why in bad_rows:
        fake.reply = _send(200, json.dumps({**good, **change}).encode())
        for got in _both(fake, "mask", [0.1, -0.2], "Upright"):
            assert isinstance(got, ServiceError) and got.status == 200, (change, got)
            assert why in str(got.detail), (change, got)
        columns = {k: [v] for k, v in {**good, **change}.items()}
        fake.reply = _send(200, json.dumps({**columns, "count": 1}).encode())
        for got in _both(fake, "masks", [[0.1, -0.2]], "Upright"):
            assert isinstance(got, ServiceError) and why in str(got.detail), (change, got)
    # One row for two states asked.
    fake.reply = _send(200, json.dumps({**{k: [v] for k, v in good.items()},
                                        "count": 1}).encode())
    for got in _both(fake, "masks", [[0.1, -0.2], [0.0, 0.0]], "Upright"):
        assert isinstance(got, ServiceError) and "for the 2 states asked" in str(got.detail)
    # And the good answer is one.
    fake.reply = _send(200, json.dumps(good).encode())
    for got in _both(fake, "mask", [0.1, -0.2], "Upright"):
        assert not isinstance(got, Exception) and got.mask == [1, 0], got


def test_a_refusal_carries_the_problems_list_of_errors(fake: Scripted) -> None:
    problem = {"type": "about:blank", "title": "Unprocessable Entity", "status": 422,
               "detail": "body: at most 10 transitions per batch, got 11",
               "errors": [{"loc": ["body"], "msg": "at most 10 transitions per batch, got 11",
                           "type": "too_long"}]}
    fake.reply = _send(422, json.dumps(problem).encode(), "application/problem+json")
    for got in _both(fake, "post_transitions", [T]):
        assert isinstance(got, ServiceError) and got.status == 422, got
        assert got.errors == problem["errors"] and got.detail == problem["detail"], got


def test_numpy_views_and_wide_floats_are_sent_as_their_numbers() -> None:
    # Before, a column slice, a transpose and longdouble values were refused as "cannot be
    # sent as JSON" (orjson writes only C-contiguous arrays of the common dtypes itself).
    from service.client import _encoded

    grid = np.arange(8.0).reshape(2, 4)
    assert _encoded({"states": grid[:, ::2]}) == b'{"states":[[0.0,2.0],[4.0,6.0]]}'
    assert _encoded({"states": grid.T[:1]}) == b'{"states":[[0.0,4.0]]}'
    assert _encoded({"state": np.array([0.25, -0.5], np.longdouble)}) == \
        b'{"state":[0.25,-0.5]}'
    assert _encoded({"threshold": np.longdouble(0.5)}) == b'{"threshold":0.5}'
    with pytest.raises(ValueError, match="not native-endianness"):  # said, not guessed
        _encoded({"state": np.array([0.25], ">f8")})


def test_what_json_cannot_carry_is_refused_before_sending(fake: Scripted) -> None:
    nan = dict(T, next_state=[0.1, math.nan])
    for got in _both(fake, "post_transitions", [T, nan]):
        assert isinstance(got, ValueError) and "transition 1: next_state" in str(got), got
    for got in _both(fake, "mask", [10**20, 0.0], "Upright"):
        assert isinstance(got, ValueError) and "cannot be sent as JSON" in str(got), got
    assert fake.requests == 0
    for bad in ({"retries": -1}, {"retries": 1.5}, {"backoff_s": -0.1},
                {"backoff_s": math.inf}):
        with pytest.raises(ValueError, match="retries|backoff_s"):
            SafetyClient(fake.url, **bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="retries|backoff_s"):
            AsyncSafetyClient(fake.url, **bad)  # type: ignore[arg-type]


def test_a_cancelled_post_names_its_batch(fake: Scripted) -> None:
    # A post cancelled (or interrupted) after it was sent may be committed all the same: the
    # id must reach the caller, or the only resend is under a new id and stores it twice.
    stalled, arrived = threading.Event(), threading.Event()
    fake.reply = lambda h: (arrived.set(), stalled.wait(10))  # type: ignore[assignment,return-value]

    async def go() -> BaseException:
        async with AsyncSafetyClient(fake.url) as c:
            task = asyncio.create_task(c.post_transitions([T], batch_id="cancel-me"))
            # Cancelled once the server has read the post (was: a 0.3 s sleep for it).
            assert await asyncio.to_thread(arrived.wait, 10)
            task.cancel()
            try:
                await task
            except BaseException as e:  # noqa: BLE001
                return e
        raise AssertionError("not cancelled")

    try:
        e = asyncio.run(go())
    finally:
        stalled.set()
    assert isinstance(e, asyncio.CancelledError) and e.batch_id == "cancel-me"  # type: ignore[attr-defined]


def test_a_413_sent_before_the_body_is_read_reaches_the_caller(
        fake: Scripted, monkeypatch: pytest.MonkeyPatch) -> None:
    import service.client as client

    early = []
    real = client._early_answer
    monkeypatch.setattr(client, "_early_answer",
                        lambda conn: early.append(1) or real(conn))  # type: ignore[func-returns-value]
    fake.read_body = False
    fake.reply = _send(413, b'{"detail": "body over 20000 bytes"}')
    with SafetyClient(fake.url, backoff_s=0.01) as c, pytest.raises(ServiceError) as big:
        c.post_transitions([T] * 40_000)  # some 5 MB: the write fails when the peer hangs up
    assert big.value.status == 413 and "20000 bytes" in str(big.value.detail)
    assert early and fake.requests == 1  # read from the failed write's connection, not resent


@pytest.mark.parametrize("timeout", [None, 0, -1.0, math.inf, "10", 1e10])
def test_a_timeout_that_bounds_nothing_is_refused_by_name(timeout: object) -> None:
    # 1e10 s: past what a lock's or a socket's wait takes, where a call raised OverflowError
    # from inside, after it was made, instead of the client refusing it at its making.
    with pytest.raises(ValueError, match="timeout must be a number of seconds > 0"):
        SafetyClient("http://127.0.0.1:9", timeout=timeout)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="timeout must be a number of seconds > 0"):
        AsyncSafetyClient("http://127.0.0.1:9", timeout=timeout)  # type: ignore[arg-type]


@pytest.mark.parametrize("threshold", [math.nan, math.inf, -math.inf, np.float64("nan"), 1.5])
def test_a_threshold_json_cannot_carry_or_the_service_refuses_is_refused_before_sending(
        fake: Scripted, threshold: float) -> None:
    for got in _both(fake, "mask", [0.1, -0.2], "Upright", threshold) + _both(
            fake, "masks", [[0.1, -0.2]], "Upright", threshold):
        assert isinstance(got, ValueError) and "threshold must be in [-1, 1]" in str(got)
    assert fake.requests == 0  # never sent: null would have read as "the served threshold"


def test_a_state_json_cannot_carry_is_refused_before_sending(fake: Scripted) -> None:
    for got in _both(fake, "mask", [math.nan, 0.0], "Upright") + _both(
            fake, "masks", np.array([[0.0, 0.0], [0.0, math.inf]]), "Upright"):
        assert isinstance(got, ValueError) and "NaN or infinite" in str(got)
    assert fake.requests == 0
    fake.reply = _send(422, b'{"detail": "body.state.0: Input should be a valid number"}')
    for got in _both(fake, "mask", [None, 0.0], "Upright"):  # no number: the service says so
        assert isinstance(got, ServiceError) and "valid number" in str(got.detail), got


def test_choose_takes_only_an_action_index() -> None:
    m = Mask(mask=[0, 1], safety=[-0.9, 0.5], all_blocked=False, fallback=1, state_value=0.0,
             threshold=0.0, model_version=1, out_of_domain=False, reason=None)
    assert m.choose(0) == 1 and m.choose(np.int64(1)) == 1
    for bad in (-1, 2, True, 1.0, "1"):
        with pytest.raises(ValueError, match=r"action index in \[0, 2\)"):
            m.choose(bad)


def test_an_idle_connection_the_service_closed_is_not_written_into(
        fake: Scripted, monkeypatch: pytest.MonkeyPatch) -> None:
    import service.client as client

    monkeypatch.setattr(client, "KEEPALIVE_IDLE_S", 0.05)
    with SafetyClient(fake.url, retries=0) as c:
        assert c.ready()
        first = c._conn
        time.sleep(0.1)
        assert c.ready() and c._conn is not first  # a fresh connection, no failed write


def test_the_stream_url_of_an_ipv6_host_is_bracketed(monkeypatch: pytest.MonkeyPatch) -> None:
    import service.client as client

    seen = []
    monkeypatch.setattr(client.StreamClient, "__init__",
                        lambda self, url, *settings: seen.append((url, settings)))
    SafetyClient("http://[::1]:8123", "t", 5.0, retries=2, backoff_s=0.5).stream()
    # The client's token, timeout and retry policy go with it.
    assert seen == [("ws://[::1]:8123/v1/stream", ("t", 5.0, 2, 0.5))]


def _server(tmp_path_factory: pytest.TempPathFactory, name: str, env: dict[str, str]
            ) -> Iterator[ServerProcess]:
    """A real service on a checkpoint nothing vouches for, in a folder of its own."""
    root = tmp_path_factory.mktemp(name)
    ck = make_checkpoint(root / "ck.safetensors").path
    with ServerProcess(ck, root / "data", env=env, preloaded=True) as server:
        yield server


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """The service on a checkpoint nothing vouches for, with a small body limit."""
    yield from _server(tmp_path_factory, "client", {
        "SAFETY_ESTIMATOR_WRITE_TOKEN": "tok", "SAFETY_ESTIMATOR_MAX_BODY_BYTES": "20000"})


def test_a_body_over_the_limit_gets_the_services_413_not_a_reset(
        service: ServerProcess) -> None:
    # The service answers 413 before it reads such a body and closes: the client reads that
    # answer instead of failing on the write (and a 413 is no reason to send it again).
    with SafetyClient(service.url, token="tok") as c:
        with pytest.raises(ServiceError) as big:
            c.post_transitions([T] * 40_000)  # some 5 MB
        assert big.value.status == 413 and "SAFETY_ESTIMATOR_MAX_BODY_BYTES" in str(
            big.value.detail)
        assert c.post_transitions([T]).count == 1  # and the client goes on


def test_the_example_loop_says_when_nothing_vouches_for_the_mask(
        service: ServerProcess, capsys: pytest.CaptureFixture[str]) -> None:
    from test_service_server import load_controller_loop

    loop = load_controller_loop()
    loop.main(["--url", service.url, "--token", "tok", "--steps", "3"])
    out = capsys.readouterr()
    assert "nothing vouches for the mask" in out.err and "3 steps" in out.out
    for flag, value, said in (("--steps", "0", ">= 1, got 0"), ("--batch", "0", ">= 1, got 0"),
                              ("--epsilon", "1.5", "in [0, 1], got 1.5"),
                              ("--epsilon", "nan", "in [0, 1], got nan"),
                              ("--timeout", "0", "in (0, 1e+09) seconds, got 0.0")):
        with pytest.raises(SystemExit):
            loop.main(["--url", service.url, flag, value])
        assert f"{flag} must be {said}" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # no token: the example's own flag is named
        loop.main(["--url", service.url, "--steps", "3"])
    assert "pass the service's write token, SAFETY_ESTIMATOR_WRITE_TOKEN, with --token" in \
        capsys.readouterr().err
    # Another system than the pendulum it simulates is named before a step is asked.
    from trainer.registry import load_system

    assert loop.another_system(load_system("inverse_pendulum").spec.to_json()) is None
    said = loop.another_system(load_system("tank").spec.to_json())
    assert said is not None and "system 'tank'" in said


def test_the_example_loop_says_when_the_answers_turn_unvouched_within_a_run(
        capsys: pytest.CaptureFixture[str]) -> None:
    # Before, it looked at GET /v1/model once, at the start: a version the learner publishes
    # under ONLINE_PUBLISH=replace (or a reload, a restart) that vouches for nothing went
    # unsaid, and the loop ran on the network's fallback without a word.
    from test_service_server import load_controller_loop

    class Flipping:  # vouched for steps 0-1, not for 2-4, again for 5, not for 6-7
        base_url = "http://127.0.0.1:9"
        said = [True, True, False, False, False, True, False, False]

        def mask(self, state: list[float], location: str) -> Mask:
            ok = self.said.pop(0)
            return Mask(mask=[1, 1] if ok else [0, 0], safety=[0.5, 0.5], all_blocked=not ok,
                        fallback=0, state_value=0.5, threshold=0.9, model_version=8 - len(
                            self.said), out_of_domain=False, reason=None, vouched=ok)

        def post_transitions(self, items: list, batch_id: str) -> object:
            return object()

    stats = load_controller_loop().run(Flipping(), steps=8)  # type: ignore[arg-type]
    err = capsys.readouterr().err
    assert stats.unvouched == 5
    assert err.count("nothing vouches") == 2 and "from model version 3," in err and (
        "from model version 7," in err)


def test_the_example_loop_splits_a_batch_too_large_for_the_service() -> None:
    # Before, the example kept its own batch queue beside SafetyMask's and dropped a batch
    # the service refused for its size (every transition in it lost); both now go by the
    # one rule of trainer.outbox.Outbox, which splits it and cuts the later ones to fit.
    from test_service_server import load_controller_loop

    class Small:  # takes at most 4 transitions per batch, as a service with a low limit
        base_url = "http://127.0.0.1:9"
        taken: list[tuple[str, int]] = []

        def mask(self, state: list[float], location: str) -> Mask:
            return Mask(mask=[1, 1], safety=[0.5, 0.5], all_blocked=False, fallback=0,
                        state_value=0.5, threshold=0.0, model_version=1,
                        out_of_domain=False, reason=None, vouched=True)

        def post_transitions(self, items: list, batch_id: str) -> object:
            if len(items) > 4:
                raise ServiceError(413, "the body is over the limit")
            self.taken.append((batch_id, len(items)))
            return object()

    client = Small()
    stats = load_controller_loop().run(client, steps=30, batch_size=10)  # type: ignore[arg-type]
    assert stats.dropped == 0 and not stats.unsent
    assert sum(n for _, n in client.taken) == 30 and max(n for _, n in client.taken) <= 4
    assert len({batch_id for batch_id, _ in client.taken}) == len(client.taken)
    assert stats.outbox is not None and stats.outbox.batch_size <= 4


def test_the_example_loop_names_the_outage_that_left_its_batches_unsent() -> None:
    # A batch the service refused (dropped), then the service gone: the batches kept are
    # kept for the outage, and `post_error` (what main's exit names, with its remedy) must
    # say so. Before, the outbox held the first failure of the flush, the refusal, so main
    # said "the service refused: HTTP 422" of transitions an unreachable service left unsent.
    from test_service_server import load_controller_loop

    class Flaky:  # down, then refuses the oldest batch, then down again
        base_url = "http://127.0.0.1:9"
        calls = 0

        def mask(self, state: list[float], location: str) -> Mask:
            return Mask(mask=[1, 1], safety=[0.5, 0.5], all_blocked=False, fallback=0,
                        state_value=0.5, threshold=0.0, model_version=1,
                        out_of_domain=False, reason=None, vouched=True)

        def post_transitions(self, items: list, batch_id: str) -> object:
            self.calls += 1
            if self.calls == 3:
                raise ServiceError(422, "bad", errors=[{"loc": ["body"], "type": "x",
                                                        "msg": "refused"}])
            raise ServiceUnreachable("no answer from the service")

    # 25 steps in batches of 10: the first batch fails at steps 10 and 20; the flush at
    # the end posts it (refused: dropped), then the second (no answer: it and the last kept).
    stats = load_controller_loop().run(Flaky(), steps=25, batch_size=10)  # type: ignore[arg-type]
    assert stats.dropped == 10 and sum(len(rows) for _, rows in stats.unsent) == 15
    assert isinstance(stats.post_error, ServiceUnreachable), repr(stats.post_error)
    # Within a run too: a try whose only batch is refused leaves nothing unsent, and no
    # error behind (the refusal is what the try returns, to be said once).
    from trainer.outbox import Outbox

    class Refusing:
        def post_transitions(self, items: list, batch_id: str) -> object:
            raise ServiceError(422, "bad")

    outbox = Outbox(Refusing(), 2)
    assert outbox.add([T, T])
    said = outbox.try_post()
    assert isinstance(said, ServiceError) and said.status == 422
    assert not outbox.unsent and outbox.dropped == 2 and outbox.error is None
    # The flush raises its first failure (the refusal, as SafetyMask.close does), and its
    # note names what left the rest unsent (before, the outage went unsaid).
    flaky = Flaky()
    flaky.calls = 2  # the next post is refused, the ones after it find no service
    outbox = Outbox(flaky, 2, name="tracker")
    outbox.add([T] * 6)
    with pytest.raises(ServiceError) as raised:
        outbox.flush()
    assert raised.value.status == 422 and isinstance(outbox.error, ServiceUnreachable)
    note = " ".join(raised.value.__notes__)
    assert "4 transitions not taken are kept in tracker.unsent" in note, note
    assert "left unsent by ServiceUnreachable: no answer from the service" in note, note
    # What main says of a post that raised something else than the service's answer.
    loop = load_controller_loop()
    said = loop.failure("http://127.0.0.1:9", ValueError("a state that is NaN"))
    assert said == ("posting to the service at http://127.0.0.1:9 failed: ValueError: "
                    "a state that is NaN"), said


def test_the_client_forgets_a_batch_by_its_ack(service: ServerProcess) -> None:
    with SafetyClient(service.url, token="tok") as c:
        ack = c.post_transitions([T] * 3)
        done = c.forget(ack.first_seq, ack.last_seq, "a test's batch")
        assert (done["forgotten"], done["first_seq"], done["last_seq"]) == (
            3, ack.first_seq, ack.last_seq)
        assert done["model_version"] == c.model()["version"]
        with pytest.raises(ServiceError) as beyond:
            c.forget(ack.last_seq + 1, ack.last_seq + 1, "not logged yet")
        assert beyond.value.status == 409 and "beyond the log" in str(beyond.value.detail)


def test_the_stream_fails_as_the_other_clients_do(service: ServerProcess, fake: Scripted
                                                   ) -> None:
    # Before, each failure came out as one of the websockets library's own exceptions.
    from service.client import StreamClient

    with SafetyClient(service.url, token="tok").stream() as stream:
        many = stream.masks([[0.1, 0.0], [0.0, 0.1]], "Upright")
        assert many["mask"].shape == (2, 2) and many["count"] == 2
        with pytest.raises(ValueError, match="id and type"):
            stream.call("mask", {"id": 7, "state": [0.1, 0.0], "location": "Upright"})
        with pytest.raises(ServiceError, match="frame limit") as closed:
            stream.post_transitions([T] * 400)  # a message over the service's frame limit
        # Closed on for its size (1009), nothing of it read: the 413 it is, not an outage.
        assert closed.value.status == 413 and not isinstance(closed.value, ServiceUnreachable)
        assert closed.value.batch_id  # type: ignore[attr-defined]
        # The next call opens the stream afresh (before, it stayed closed for good, and a
        # sink on it could never post again).
        assert stream.mask([0.1, 0.0], "Upright").model_version >= 1
        assert stream.post_transitions([T] * 2).count == 2
    with pytest.raises(RuntimeError, match="was closed"):  # close() is for good
        stream.mask([0.1, 0.0], "Upright")
    fake.reply = _send(403, b'{"detail": "a read token is required"}')
    with pytest.raises(ServiceError) as refused:
        StreamClient(fake.url.replace("http", "ws") + "/v1/stream")
    assert refused.value.status == 403 and "read token" in str(refused.value)
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    with pytest.raises(ServiceUnreachable, match="did not open"):
        StreamClient(f"ws://127.0.0.1:{port}/v1/stream", timeout=2)


def test_a_body_under_a_few_limits_gets_its_413_in_the_async_client_too(
        service: ServerProcess) -> None:
    # httpx reads an answer only once the body is sent: the service reads a body of up to
    # DRAIN_FACTOR limits to its end before its 413 (before, the async client saw a reset
    # and sent the body three more times).
    async def go() -> BaseException:
        async with AsyncSafetyClient(service.url, token="tok") as c:
            try:
                await c.post_transitions([T] * 300)  # some 40 kB, over 20000 bytes
            except ServiceError as e:
                return e
        raise AssertionError("not refused")

    e = asyncio.run(go())
    assert e.status == 413 and "SAFETY_ESTIMATOR_MAX_BODY_BYTES" in str(e)  # type: ignore[attr-defined]


def test_the_admin_calls_write_a_checkpoint_and_load_it(service: ServerProcess) -> None:
    with SafetyClient(service.url, token="tok") as c:
        written = c.write_checkpoint("from-the-client")
        assert written["name"] == "from-the-client.safetensors"
        with pytest.raises(ServiceError) as again:
            c.write_checkpoint("from-the-client")  # exists: refused, not overwritten
        assert again.value.status == 409
        written = c.write_checkpoint("from-the-client", overwrite=True)
        c.reload(written["name"])
        assert c.model()["base_sha256"] == written["sha256"]
    with SafetyClient(service.url) as anonymous, pytest.raises(ServiceError) as refused:
        anonymous.write_checkpoint("nope")
    assert refused.value.status in (401, 403)


def _answer_of(state: list[float]) -> dict[str, object]:
    """A mask answer that says which state it answers: action 0 allowed where x > 0."""
    right = state[0] > 0
    return {"mask": [int(right), int(not right)], "safety": [0.9, -0.9] if right else
            [-0.9, 0.9], "all_blocked": False, "fallback": 0, "state_value": 0.0,
            "threshold": 0.5, "out_of_domain": False, "reason": None, "model_version": 1}


def test_threads_that_share_a_client_take_turns_and_each_gets_its_own_answer(
        fake: Scripted) -> None:
    # Before, a second thread's call went out while the first's answer was still to be
    # read: http.client refused it (CannotSendRequest), the client closed the connection
    # under the first call and sent both again, and calls failed as "no answer from" a
    # service that was answering.
    first_in, second_in, release = threading.Event(), threading.Event(), threading.Event()

    def answer(h: http.server.BaseHTTPRequestHandler) -> None:
        if first_in.is_set():
            second_in.set()
        else:
            first_in.set()
            release.wait(10)  # the first call waits for its answer
        _send(200, json.dumps(_answer_of(json.loads(h.body)["state"])).encode())(h)  # type: ignore[attr-defined]

    fake.reply = answer
    got: dict[float, object] = {}

    def ask(c: SafetyClient, x: float) -> None:
        try:
            got[x] = c.mask([x, 0.0], "Upright").mask
        except Exception as e:
            got[x] = e

    with SafetyClient(fake.url, timeout=5, backoff_s=0.01) as c:
        first = threading.Thread(target=ask, args=(c, 0.1))
        first.start()
        assert first_in.wait(5)
        second = threading.Thread(target=ask, args=(c, -0.1))
        second.start()
        # The second call waits for its turn: nothing of it reaches the service meanwhile.
        assert not second_in.wait(0.5), "a second request went out during the first's"
        release.set()
        first.join(5)
        second.join(5)
    assert got == {0.1: [1, 0], -0.1: [0, 1]}, got
    assert fake.requests == 2  # each sent once
    # A call whose timeout ends before its turn comes says so.
    first_in.clear()
    release.clear()
    with SafetyClient(fake.url, timeout=5, backoff_s=0.01) as c:
        first = threading.Thread(target=ask, args=(c, 0.1))
        first.start()
        assert first_in.wait(5)
        c.timeout = 0.3  # the next call's, shorter than what the first one still waits
        with pytest.raises(ServiceTimeout, match="waited for another thread's"):
            c.mask([-0.1, 0.0], "Upright")
        release.set()
        first.join(5)


def test_threads_that_share_a_stream_take_turns(service: ServerProcess) -> None:
    # Before, two threads' calls on one stream read each other's replies: websockets refused
    # the second reader (ConcurrencyError), or a call dropped the other's reply as "not its
    # id" and that one timed out.
    with SafetyClient(service.url, token="tok", timeout=10).stream() as stream:
        errors: list[BaseException] = []
        answers: dict[tuple[int, int], tuple[list[float], object]] = {}

        def ask(t: int) -> None:
            rng = np.random.default_rng(t)
            for i in range(25):
                state = [float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-1, 1))]
                try:
                    answers[(t, i)] = (state, stream.mask(state, "Upright").safety)
                except BaseException as e:
                    errors.append(e)

        threads = [threading.Thread(target=ask, args=(t,)) for t in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert not errors, errors[:3]
        assert len(answers) == 100
        # Each answer is its own state's: the same state asked alone gets the same values.
        for state, safety in list(answers.values())[::10]:
            assert stream.mask(state, "Upright").safety == safety


def test_a_call_waiting_for_its_turn_when_the_stream_is_closed_does_not_open_it_again(
        ) -> None:
    # close() "for good": a second thread's call that waited for its turn while the stream
    # was closed under the first opened it again after the close (and got an answer on a
    # connection nothing closes), as the check of close() came before the turn.
    from websockets.sync.server import serve

    from service.client import StreamClient

    first_in, release = threading.Event(), threading.Event()
    opened: list[object] = []

    def handler(ws: object) -> None:
        opened.append(ws)
        for raw in ws:  # type: ignore[attr-defined]
            first_in.set()
            release.wait(10)
            try:
                ws.send(json.dumps({"id": json.loads(raw)["id"], "type": "ok"}))  # type: ignore[attr-defined]
            except Exception:
                return

    class Watched:
        """The stream's lock, saying when a second call has come to wait for its turn."""

        def __init__(self, lock: threading.Lock) -> None:
            self.lock, self.waiting = lock, threading.Event()

        def acquire(self, timeout: float) -> bool:
            if self.lock.locked():
                self.waiting.set()
            return self.lock.acquire(timeout=timeout)

        def release(self) -> None:
            self.lock.release()

    got: dict[str, object] = {}

    def ask(name: str) -> None:
        try:
            got[name] = stream.call("x", {})
        except Exception as e:
            got[name] = e

    with serve(handler, "127.0.0.1", 0) as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        stream = StreamClient(f"ws://127.0.0.1:{server.socket.getsockname()[1]}", timeout=5)
        lock = stream._lock = Watched(stream._lock)  # type: ignore[assignment]
        first = threading.Thread(target=ask, args=("first",))
        first.start()
        assert first_in.wait(5)
        second = threading.Thread(target=ask, args=("second",))
        second.start()
        assert lock.waiting.wait(5)
        stream.close()
        release.set()
        first.join(5)
        second.join(5)
        assert isinstance(got["first"], ServiceUnreachable), got
        assert isinstance(got["second"], RuntimeError) and "close()" in str(got["second"]), got
        assert len(opened) == 1 and stream._connection is None
        server.shutdown()


def _logged(url: str) -> int:
    with SafetyClient(url) as c:
        return int(c.learner()["transitions_logged"])


def _post_by(how: str, url: str, token: str | None, rows: object,
             batch_id: str | None = None) -> object:
    """What `post_transitions` of one client (`how`) returns, or raises (the exception)."""
    try:
        if how == "async":
            async def go() -> object:
                async with AsyncSafetyClient(url, token=token) as c:
                    return await c.post_transitions(rows, batch_id)  # type: ignore[arg-type]
            return asyncio.run(go())
        with SafetyClient(url, token=token) as c:
            if how == "stream":
                with c.stream() as s:
                    return s.post_transitions(rows, batch_id)  # type: ignore[arg-type]
            return c.post_transitions(rows, batch_id, ndjson=how == "ndjson")  # type: ignore[arg-type]
    except Exception as e:
        return e


WRITE_TOKEN_AS_TOKEN = "pass the service's write token, SAFETY_ESTIMATOR_WRITE_TOKEN, as token="
"""The client's hint on a 401 of a post: what its caller does, after the service's why."""
READ_TOKEN_ON_A_WRITE = ("HTTP 403: insufficient scope: the bearer token is the read token, "
                         "which may read but not write; writes need the write token "
                         "(SAFETY_ESTIMATOR_WRITE_TOKEN)")
"""The service's refusal of the read token on a write, as the client says it."""


@pytest.mark.parametrize("how", ["json", "ndjson", "async", "stream"])
@pytest.mark.parametrize("token", ["wrong", None])
def test_a_batch_refused_for_its_write_token_says_so_and_hands_its_rows_back(
        service: ServerProcess, how: str, token: str | None) -> None:
    # A controller with a wrong (or no) write token: the refusal must name the token, must
    # not read as "it may have been stored", and must hand back the rows (given here as a
    # generator, which the post used up: the caller holds nothing else).
    from service.testing import pendulum_wire

    rows = pendulum_wire(4, seed=11)
    before = _logged(service.url)
    e = _post_by(how, service.url, token, (r for r in rows))
    assert isinstance(e, ServiceError) and e.status == 401, e
    # The cause once, the service's; then what this client's caller does. Before, the
    # client said the cause again ("the write token: this client's is missing or not the
    # service's ...") between the two.
    said = ("invalid bearer token for a write route" if token else
            "missing bearer token: send 'Authorization: Bearer <write token>'")
    assert str(e) == f"HTTP 401: {said} ({WRITE_TOKEN_AS_TOKEN})", e
    assert "not stored" in " ".join(e.__notes__), e.__notes__
    assert e.transitions == rows  # type: ignore[attr-defined]
    assert _logged(service.url) == before  # nothing was taken
    ack = _post_by(how, service.url, "tok", e.transitions,  # type: ignore[attr-defined]
                   e.batch_id)  # type: ignore[attr-defined]
    assert ack.count == 4 and not ack.duplicate, ack  # type: ignore[attr-defined]
    assert _logged(service.url) == before + 4


@pytest.fixture(scope="module")
def read_guarded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """The service with a read token ("reader") beside its write token ("tok")."""
    yield from _server(tmp_path_factory, "client-read", {
        "SAFETY_ESTIMATOR_WRITE_TOKEN": "tok", "SAFETY_ESTIMATOR_READ_TOKEN": "reader"})


@pytest.mark.parametrize("how", ["json", "ndjson", "async", "stream"])
def test_a_batch_posted_with_the_read_token_says_the_token_may_not_write(
        read_guarded: ServerProcess, how: str, caplog: pytest.LogCaptureFixture) -> None:
    # The service answers 403 insufficient_scope (RFC 6750): the token is valid, it may
    # read, it may not write. Before, a 401 "invalid bearer token", which the client said
    # as "missing or not the service's token": a controller's operator went looking for a
    # typo in a token that was right, only of the wrong kind.
    from service.testing import pendulum_wire

    rows = pendulum_wire(3, seed=12)
    e = _post_by(how, read_guarded.url, "reader", rows)
    assert isinstance(e, ServiceError) and e.status == 403, e
    assert e.bearer_error == "insufficient_scope", e
    assert str(e) == f"{READ_TOKEN_ON_A_WRITE} (pass the write token as token=)", e
    assert "not stored" in " ".join(e.__notes__) and e.transitions == rows  # type: ignore[attr-defined]
    with SafetyClient(read_guarded.url, token="reader") as reader:
        assert reader.learner()["transitions_logged"] == 0  # it reads; nothing was stored
        if how == "json":  # a shield's outbox says it so too, not "failed, posted again"
            from trainer.outbox import Outbox

            outbox = Outbox(reader, 3)
            outbox.add(rows)
            with caplog.at_level(logging.WARNING, logger="trainer.outbox"):
                assert isinstance(outbox.try_post(), ServiceError)
            assert caplog.messages == [
                f"transitions refused ({READ_TOKEN_ON_A_WRITE} (pass the write token as "
                "token=)); 1 batch(es) kept until the token is put right, 0 transitions "
                "dropped so far"], caplog.messages
            assert len(outbox.unsent) == 1 and outbox.dropped == 0


def test_an_outbox_refused_for_writes_off_says_no_token_mends_it(
        caplog: pytest.LogCaptureFixture) -> None:
    # A service that takes no writes (or a proxy's 403) keeps the outbox's batches until
    # the service takes writes: before, the warning said "until the token is put right",
    # which sent the operator after a token that was not at fault.
    from service.client import _decoded, _posting
    from service.problems import body
    from trainer.outbox import Outbox

    class WritesOff:
        def post_transitions(self, transitions: Any, batch_id: str | None = None) -> Any:
            with _posting(batch_id or "b", list(transitions)):
                _decoded(403, body(403, "write routes are disabled: set "
                                        "SAFETY_ESTIMATOR_WRITE_TOKEN"))

    outbox = Outbox(WritesOff(), 1)
    outbox.add([T])
    with caplog.at_level(logging.WARNING, logger="trainer.outbox"):
        assert isinstance(outbox.try_post(), ServiceError)
    [said] = caplog.messages
    assert said.endswith("1 batch(es) kept until the service takes writes, 0 transitions "
                         "dropped so far"), said
    assert "put right" not in said and len(outbox.unsent) == 1


def test_the_example_loop_tells_a_read_token_from_a_wrong_one_and_from_writes_off(
        read_guarded: ServerProcess, capsys: pytest.CaptureFixture[str]) -> None:
    # Before, every 401 and 403 got one hint, "pass the service's write token with --token;
    # the service takes transitions only with SAFETY_ESTIMATOR_WRITE_TOKEN set": an operator
    # who passed the read token went on to check a token that was right, one whose service
    # takes no writes was told to pass a token no token would mend, and a 400 of two
    # Authorization headers (a proxy's beside the loop's) got no hint at all. Then a refused
    # post said its cause three times: the service's detail, the client's note ("this
    # client's token lacks write permission ...") and the loop's hint ("--token is a read
    # token ..."). Now the cause is the service's, once, and each says what to do next in
    # its own terms: the exact line an operator reads is held here.
    from test_service_server import load_controller_loop

    from service.client import _decoded
    from service.problems import body

    loop = load_controller_loop()

    def said(*argv: str) -> str:
        with pytest.raises(SystemExit) as exited:
            loop.main(["--url", read_guarded.url, "--steps", "10", "--batch", "5", *argv])
        assert exited.value.code == 1
        return capsys.readouterr().err

    url = read_guarded.url
    err = said("--token", "reader")  # it reads (masks come), its posts are refused
    assert err.splitlines()[-1] == (
        f"10 transitions not taken (2 batches, each under its batch id): the service at "
        f"{url} refused: {READ_TOKEN_ON_A_WRITE} (pass the write token with --token: it "
        "reads too)"), err
    err = said("--token", "wrong")  # refused at the first read, before any step
    assert err.splitlines()[-1] == (
        f"the service at {url} refused: HTTP 401: invalid bearer token (pass the service's "
        "write token, SAFETY_ESTIMATOR_WRITE_TOKEN, with --token: it reads too)"), err

    def hint(status: int, detail: str, code: str | None = None) -> str:
        try:
            _decoded(status, body(status, detail, bearer_error=code))
        except ServiceError as e:
            return str(loop.failure("http://x", e))
        raise AssertionError("no refusal")

    # Writes off, as the client says it to its caller (`_posting`: a post's refusal)...
    from service.client import _posting

    with pytest.raises(ServiceError) as refused, _posting("b-1", []):
        _decoded(403, body(403, "write routes are disabled: set SAFETY_ESTIMATOR_WRITE_TOKEN"))
    assert str(refused.value) == (
        "HTTP 403: write routes are disabled: set SAFETY_ESTIMATOR_WRITE_TOKEN (once the "
        "service has a write token (SAFETY_ESTIMATOR_WRITE_TOKEN), pass it as token=; a proxy "
        "before the service may refuse so too)")
    # ... and as the loop says it to its operator: its --token for the client's token=.
    off = hint(403, "write routes are disabled: set SAFETY_ESTIMATOR_WRITE_TOKEN")
    assert off == ("the service at http://x refused: HTTP 403: write routes are disabled: "
                   "set SAFETY_ESTIMATOR_WRITE_TOKEN (once the service has a write token "
                   "(SAFETY_ESTIMATOR_WRITE_TOKEN), pass it with --token; a proxy before the "
                   "service may refuse so too)"), off
    proxy = hint(400, "the Authorization header is given 2 times", "invalid_request")
    assert proxy == ("the service at http://x refused: HTTP 400: the Authorization header "
                     "is given 2 times (the loop sends one, its --token's: a proxy between "
                     "that adds its own or changes the loop's must pass the loop's as it "
                     "is)"), proxy


def test_a_token_of_spaces_alone_is_refused_before_any_client_sends_it(
        capsys: pytest.CaptureFixture[str]) -> None:
    # The service answers `Authorization: Bearer` with no token after it 400
    # invalid_request (RFC 6750 3.1). Before, a client given token=" " sent just that
    # (the header's trailing spaces dropped on the way), and got a 401 "missing bearer
    # token" for a token it was given; now each client says what is wrong at its start.
    from test_service_server import load_controller_loop

    from service.client import StreamClient

    blank = r"token is blank \('  '\): pass the service's token, or None for none"
    for make in (lambda: SafetyClient("http://127.0.0.1:9", token="  "),
                 lambda: AsyncSafetyClient("http://127.0.0.1:9", token="  "),
                 lambda: StreamClient("ws://127.0.0.1:9/v1/stream", token="  ")):
        with pytest.raises(ValueError, match=blank):
            make()
    SafetyClient("http://127.0.0.1:9", token="").close()  # empty: no token, as None
    with pytest.raises(SystemExit) as exited:
        load_controller_loop().main(["--url", "http://127.0.0.1:9", "--token", "  "])
    assert exited.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1].endswith(
        "error: --token must be the service's token, not blank, got '  '")


@pytest.mark.parametrize("how", ["json", "async", "stream"])
def test_a_token_read_with_its_newline_posts_and_one_no_service_has_is_refused_unsaid(
        service: ServerProcess, how: str, capsys: pytest.CaptureFixture[str]) -> None:
    # The service reads a request's token with the spaces around it cut, and holds only
    # tokens of visible ASCII (service.settings). Before, a token read from a file with its
    # newline ("tok\n") got to the first call, where http.client refused the header with
    # a ValueError that carried the token ("Invalid header value b'Bearer tok\\n'"): a
    # secret in a traceback, for a token the service would have taken. One with a space
    # inside or beyond ASCII, which no service holds, got as far as a 401.
    from test_service_server import load_controller_loop

    from service.client import StreamClient
    from service.testing import pendulum_wire

    ack = _post_by(how, service.url, "tok\n", pendulum_wire(2, seed=31))
    assert getattr(ack, "count", None) == 2, ack
    for token in ("sec ret", "sécret", "sec\x00ret"):
        for make in (SafetyClient, AsyncSafetyClient, StreamClient):
            url = (f"ws://127.0.0.1:{service.port}/v1/stream" if make is StreamClient
                   else service.url)
            with pytest.raises(ValueError, match="visible ASCII") as refused:
                make(url, token=token)
            assert "ret" not in str(refused.value), refused.value  # no part of the token
    with pytest.raises(SystemExit) as exited:
        load_controller_loop().main(["--url", service.url, "--token", "sec ret"])
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert "--token" in err and "visible ASCII" in err and "ret" not in err, err


def test_an_outbox_keeps_batches_refused_for_a_repeated_authorization_header() -> None:
    # A proxy that adds its own Authorization header to the client's gets every write
    # answered 400 invalid_request (RFC 6750: which token counts is open). Before, the
    # outbox took that 400 for a batch refused for what it holds and dropped it: every
    # transition lost, where a wrong token (401, 403) keeps them until it is put right.
    from service.client import _decoded
    from service.problems import body
    from trainer.outbox import Outbox

    answer = body(400, "the Authorization header is given 2 times: a request carries one, "
                       "or it is not clear which one is meant", bearer_error="invalid_request")

    class BehindAProxy:
        def post_transitions(self, items: list, batch_id: str) -> object:
            return _decoded(400, answer)  # raises the ServiceError the client raises

    outbox = Outbox(BehindAProxy(), 2)
    outbox.add([T, T, T])
    said = outbox.try_post()
    assert isinstance(said, ServiceError) and said.bearer_error == "invalid_request", said
    assert outbox.dropped == 0 and [len(b) for _, b in outbox.unsent] == [2], outbox.unsent
    with pytest.raises(ServiceError):
        outbox.flush()
    assert outbox.dropped == 0 and sum(len(b) for _, b in outbox.unsent) == 3


def test_a_shield_with_a_wrong_write_token_keeps_its_transitions_and_close_raises(
        service: ServerProcess) -> None:
    # Before, SafetyMask dropped every batch refused with a 401 (as a batch the service
    # cannot take), and close() returned quietly: a wrong token lost every transition.
    import gymnasium as gym

    from trainer import EstimatorSource, SafetyMask, load_estimator

    before = _logged(service.url)
    with SafetyClient(service.url, token="wrong") as sink:
        env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                         EstimatorSource(load_estimator()), sink=sink, batch_size=5)
        env.reset(seed=0)
        said = []
        for _ in range(12):
            _, _, terminated, truncated, info = env.step(0)
            said.append(info.get("stream_error", ""))
            if terminated or truncated:
                env.reset()
        with pytest.raises(ServiceError) as refused:
            env.close()
        tracker = env.tracker
        assert tracker.dropped == 0
        assert refused.value.status == 401 and "write token" in str(refused.value)
        assert "12 transitions not taken are kept" in " ".join(refused.value.__notes__)
        assert sum("write token" in s for s in said) == 2, said  # the two full batches
        assert sum(len(b) for _, b in tracker.unsent) == tracker.steps == 12
        assert _logged(service.url) == before
        sink.token = "tok"  # the token put right: what was kept goes out
        tracker.flush()
        assert not tracker.unsent and _logged(service.url) == before + 12


def _ack_body(n: int, batch_id: str) -> bytes:
    return json.dumps({"count": n, "first_seq": 1, "last_seq": n, "batch_id": batch_id,
                       "duplicate": False}).encode()


def test_a_batch_answered_not_now_is_sent_again_under_its_id_and_a_query_is_not(
        fake: Scripted) -> None:
    # A 503 (the service starting, its log unable to commit) or a proxy's 429 says "not
    # now": the batch goes again under its id within the call's timeout, as after a lost
    # connection. Before, the first such answer raised, and a caller that gave up lost it.
    answers: list[Reply] = []
    bodies: list[dict[str, object]] = []

    def scripted(h: http.server.BaseHTTPRequestHandler) -> None:
        if h.body:
            bodies.append(json.loads(h.body))
        answers.pop(0)(h)

    fake.reply = scripted
    busy = [_send(503, b'{"detail": "the service is starting or stopping"}'),
            _send(429, b'{"detail": "slow down"}', extra={"Retry-After": "0"})]
    answers += [*busy, _send(200, _ack_body(1, "b-1"))] * 2
    sync, asy = _both(fake, "post_transitions", [T], "b-1")
    assert sync == asy and sync.count == 1, (sync, asy)  # type: ignore[attr-defined]
    assert [b["batch_id"] for b in bodies] == ["b-1"] * 6 and fake.requests == 6
    # A mask query is not asked again: its answer would be for a state gone by.
    answers += [_send(503, b'{"detail": "no model"}')] * 2
    refused = _both(fake, "mask", [0.1, 0.0], "Upright")
    assert [e.status for e in refused] == [503, 503] and fake.requests == 8  # type: ignore[attr-defined]
    # A Retry-After beyond the call's timeout is not waited for: the 429 raises at once,
    # its batch not stored and handed back.
    answers += [_send(429, b'{"detail": "slow down"}', extra={"Retry-After": "3600"})] * 2
    late = _both(fake, "post_transitions", [T], "b-2")
    assert [e.status for e in late] == [429, 429] and fake.requests == 10  # type: ignore[attr-defined]
    for e in late:
        assert e.transitions == [T] and "not stored" in " ".join(e.__notes__)  # type: ignore[attr-defined]
    # One still busy after every retry raises its last answer (a 503 may have been stored).
    answers += [busy[0]] * 8
    down = _both(fake, "post_transitions", [T], "b-3")
    assert [e.status for e in down] == [503, 503] and fake.requests == 18  # type: ignore[attr-defined]
    assert all("may have been stored" in " ".join(e.__notes__) for e in down)  # type: ignore[attr-defined]
    # A 403 (a proxy's, or a service that takes no writes) names the write token too.
    answers += [_send(403, b'{"detail": "forbidden"}')] * 2
    forbidden = _both(fake, "post_transitions", [T])
    assert all(str(e) == "HTTP 403: forbidden (once the service has a write token "
               "(SAFETY_ESTIMATOR_WRITE_TOKEN), pass it as token=; a proxy before the service "
               "may refuse so too)" for e in forbidden), forbidden
    assert fake.requests == 20


@pytest.mark.parametrize("retry_after", ["\u00b2", "-5", "1.5", "soon",
                                         "Wed, 21 Oct 99999 07:28:00 GMT", ""])
def test_a_retry_after_that_is_neither_seconds_nor_a_date_is_read_as_none(
        fake: Scripted, retry_after: str) -> None:
    # A proxy's Retry-After is read as delay-seconds (ASCII digits) or an HTTP-date, or
    # not at all: the backoff stands (a year past 9999 is no date datetime can hold).
    # '²' (a Latin-1 byte a header may carry) passed str.isdigit() and then failed
    # float(): the sync post raised a ValueError, which no caller takes for a failed
    # post (not a ServiceError), instead of sending the batch again.
    answers = [_send(429, b'{"detail": "slow down"}', extra={"Retry-After": retry_after}),
               _send(200, _ack_body(1, "b-9"))] * 2
    fake.reply = lambda h: answers.pop(0)(h)
    acks = _both(fake, "post_transitions", [T], "b-9")
    assert all(getattr(a, "count", None) == 1 for a in acks), acks
    assert fake.requests == 4


def test_a_refusal_after_a_try_whose_answer_was_lost_does_not_say_not_stored(
        fake: Scripted) -> None:
    # The first try's answer is lost (the service may have committed the batch), the
    # second is refused (a proxy's 429 asking for more than the timeout): that refusal
    # speaks for the second try only. It said "not stored", and a caller who took it at
    # its word and sent the rows under a new id stored them twice.
    answers = [_drop, _send(429, b'{"detail": "slow down"}', extra={"Retry-After": "3600"})] * 2
    fake.reply = lambda h: answers.pop(0)(h)
    refused = _both(fake, "post_transitions", [T], "b-7")
    assert fake.requests == 4
    for e in refused:
        assert isinstance(e, ServiceError) and e.status == 429, e
        notes = " ".join(e.__notes__)
        assert "may have been stored" in notes and "not stored" not in notes, notes
        assert e.batch_id == "b-7" and e.transitions == [T]  # type: ignore[attr-defined]


def test_a_retry_after_given_as_a_date_is_waited_for_until_that_date(fake: Scripted) -> None:
    # RFC 9110 lets Retry-After be an HTTP-date. Before, only delay-seconds were read: a
    # date an hour ahead was taken for no wait at all, and the batch went again at once
    # into a service that had asked for an hour's peace.
    from datetime import UTC, datetime, timedelta
    from email.utils import format_datetime

    ahead = format_datetime(datetime.now(UTC) + timedelta(hours=1), usegmt=True)
    answers = [_send(429, b'{"detail": "slow down"}', extra={"Retry-After": ahead})] * 2
    fake.reply = lambda h: answers.pop(0)(h)
    late = _both(fake, "post_transitions", [T], "b-8")
    # Beyond the call's timeout, as a Retry-After of 3600 s: raised at once, not sent again.
    assert [getattr(e, "status", e) for e in late] == [429, 429] and fake.requests == 2
    for e in late:
        assert e.transitions == [T] and "not stored" in " ".join(e.__notes__)  # type: ignore[attr-defined]
    # A date gone by (and one without a zone, read as GMT) asks for no wait: sent again.
    for past in ("Wed, 21 Oct 2015 07:28:00 GMT", "Sun Nov  6 08:49:37 1994"):
        answers[:] = [_send(429, b'{"detail": "slow down"}', extra={"Retry-After": past}),
                      _send(200, _ack_body(1, "b-8"))] * 2
        acks = _both(fake, "post_transitions", [T], "b-8")
        assert all(getattr(a, "count", None) == 1 for a in acks), acks
    assert fake.requests == 10


class ScriptedStream:
    """A WebSocket server on a free loopback port that answers each message it reads with
    `reply(message)` (a JSON object), keeping the messages."""

    def __init__(self, reply: Callable[[dict[str, object]], dict[str, object]]) -> None:
        from websockets.sync.server import serve

        self.reply, self.messages = reply, []

        def handler(ws: object) -> None:
            for raw in ws:  # type: ignore[attr-defined]
                message = json.loads(raw)
                self.messages.append(message)
                ws.send(json.dumps(self.reply(message)))  # type: ignore[attr-defined]

        self._server = serve(handler, "127.0.0.1", 0)
        self.url = f"ws://127.0.0.1:{self._server.socket.getsockname()[1]}/v1/stream"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._thread.join(10)


def test_a_batch_the_stream_answers_not_now_is_sent_again_under_its_id() -> None:
    # The service replies 503 to a streamed batch its log could not commit, as it answers
    # an HTTP post. Before, the stream client raised at the first such reply, where the
    # HTTP clients send the batch again under its id within the call's timeout.
    from service.client import StreamClient

    busy = {"status": 503, "title": "Service Unavailable", "detail": "the log could not commit"}
    script: list[str] = []

    def reply(m: dict[str, object]) -> dict[str, object]:
        said = script.pop(0)
        if said == "busy":
            return {"type": "error", "id": m["id"], **busy}
        if said == "ok":
            return {"type": "ack", "id": m["id"], "count": 1, "first_seq": 1, "last_seq": 1,
                    "batch_id": m["batch_id"], "duplicate": False}
        return {"type": "error", "id": m["id"], "status": 422, "detail": "refused",
                "errors": [{"loc": ["body"], "msg": "refused", "type": "value_error"}]}

    server = ScriptedStream(reply)
    try:
        with StreamClient(server.url, backoff_s=0.01) as stream:
            script += ["busy", "busy", "ok"]
            ack = stream.post_transitions([T], "s-1")
            assert ack.count == 1 and ack.batch_id == "s-1"
            assert [m["batch_id"] for m in server.messages] == ["s-1"] * 3
            # Busy at every try: the last reply raises, and may have been stored.
            script += ["busy"] * 4
            with pytest.raises(ServiceError) as down:
                stream.post_transitions([T], "s-2")
            assert down.value.status == 503 and len(server.messages) == 7
            assert "may have been stored" in " ".join(down.value.__notes__)
            # A refusal is not sent again; nor is a mask query answered "not now".
            script += ["refuse", "busy"]
            with pytest.raises(ServiceError) as refused:
                stream.post_transitions([T], "s-3")
            assert refused.value.status == 422 and len(server.messages) == 8
            with pytest.raises(ServiceError) as no_mask:
                stream.mask([0.1, 0.0], "Upright")
            assert no_mask.value.status == 503 and len(server.messages) == 9
    finally:
        server.close()


def test_a_shield_keeps_the_rows_of_a_batch_that_the_service_refuses_others_of(
        tmp_path_factory: pytest.TempPathFactory) -> None:
    # A shield whose estimator's domain is wider than the service's (a checkpoint of the
    # pendulum with narrower bounds; a reload meanwhile does the same to batches waiting):
    # its check lets through rows the service refuses, and the service's 422 names them.
    # Before, the whole batch was dropped with them, every good row in it lost.
    import gymnasium as gym

    from trainer import EstimatorSource, SafetyMask, load_estimator
    from trainer.checkpoint import load_checkpoint, save_checkpoint
    from trainer.system import SystemSpec

    root = tmp_path_factory.mktemp("narrow")
    src = load_checkpoint(make_checkpoint(root / "src.safetensors", core_size=0).path)
    doc = src.spec.to_json()
    doc["state"][1].update(low=-0.3, high=0.3)  # omega: the shield's estimator takes +-8
    narrow = SystemSpec.model_validate(doc)
    ck = save_checkpoint(root / "narrow.safetensors", narrow, src.layers, "tanh", -0.8,
                         src.meta.provenance).path
    with ServerProcess(ck, root / "data", env={"SAFETY_ESTIMATOR_WRITE_TOKEN": "tok"},
                       preloaded=True) as server, SafetyClient(server.url, token="tok") as sink:
        env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                         EstimatorSource(load_estimator()), sink=sink, batch_size=10)
        obs, _ = env.reset(seed=0)
        rows, said = [], []
        for _ in range(20):  # two full batches, posted at their 10th step each
            nxt, _, terminated, truncated, info = env.step(int(obs[0] + 0.3 * obs[1] < 0))
            rows.append((obs, nxt))
            said.append(info.get("stream_error", ""))
            obs = nxt
            assert not (terminated or truncated)
        env.close()
        states, nexts = (np.array([r[k] for r in rows], np.float64) for k in (0, 1))
        at = np.zeros(len(rows), np.int64)
        refused = narrow.domain.outside(states, at) | narrow.domain.outside(nexts, at)
        assert 0 < refused.sum() < len(rows)  # the case: some rows refused, not all
        assert _logged(server.url) == len(rows) - refused.sum()  # every other row taken
        assert env.tracker.dropped == refused.sum() and not env.tracker.unsent
        assert [s for s in said if s] == [said[9]] and "omega" in said[9], said  # and said
        # Every client names the rows alike (NDJSON's lines counted from 1, as the service
        # counts them); a refusal of the batch itself names none.
        three = [T, {**T, "next_state": [0.1, 0.9]}, T]
        for ndjson in (False, True):
            with pytest.raises(ServiceError) as e:
                sink.post_transitions(three, ndjson=ndjson)
            assert e.value.refused_rows == (1,), e.value.errors  # type: ignore[attr-defined]
            assert "rows [1]" in " ".join(e.value.__notes__)
        with sink.stream() as stream, pytest.raises(ServiceError) as e:
            stream.post_transitions(three)
        assert e.value.refused_rows == (1,)  # type: ignore[attr-defined]
        with pytest.raises(ServiceError) as e:
            sink.post_transitions([])
        assert e.value.status == 422 and e.value.refused_rows is None  # type: ignore[attr-defined]


def test_a_flush_that_fails_keeps_no_more_batches_than_a_try_does() -> None:
    # The bound on what waits is one rule: before, a flush that found no service kept one
    # batch more than MAX_UNSENT (the short one it cut), and a try then dropped it again.
    from trainer.outbox import MAX_UNSENT, Outbox

    class Down:
        def post_transitions(self, items: list, batch_id: str) -> object:
            raise ServiceUnreachable("no answer from the service")

    outbox = Outbox(Down(), 2)
    outbox.add([T] * (2 * MAX_UNSENT + 1))  # MAX_UNSENT full batches and one short one
    assert isinstance(outbox.try_post(), ServiceUnreachable)
    assert len(outbox.unsent) == MAX_UNSENT and len(outbox.pending) == 1
    oldest, newest = outbox.unsent[0][0], outbox.unsent[-1][0]
    with pytest.raises(ServiceUnreachable):
        outbox.flush()
    assert len(outbox.unsent) == MAX_UNSENT and outbox.dropped == 2, len(outbox.unsent)
    ids = [batch_id for batch_id, _ in outbox.unsent]
    assert oldest not in ids and ids[-2] == newest and outbox.unsent[-1][1] == [T]


class Relay:
    """A TCP relay on a free loopback port to the service's `port`: a network between a
    client and the service. After `hold()`, the next bytes the service sends on a
    connection open then are lost and the service's side of it is cut (`lost` is set),
    while the client's side stays open and silent until `cut()` closes it: an answer
    lost on the way. Connections opened later are relayed as before (`opened` counts them)."""

    def __init__(self, port: int) -> None:
        self.port, self.opened, self.lost = port, 0, threading.Event()
        self._open: list[dict[str, object]] = []  # a connection's sockets and whether held
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self._listener.getsockname()[1]}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return  # closed
            self.opened += 1
            try:
                service = socket.create_connection(("127.0.0.1", self.port))
            except OSError:  # the service is not there: the client's handshake gets nothing
                client.close()
                continue
            pair: dict[str, object] = {"client": client, "service": service, "held": False}
            self._open.append(pair)
            for src, dst, back in ((client, service, False), (service, client, True)):
                threading.Thread(target=self._pump, args=(pair, src, dst, back),
                                 daemon=True).start()

    def _pump(self, pair: dict[str, object], src: socket.socket, dst: socket.socket,
              back: bool) -> None:
        while True:
            try:
                data = src.recv(1 << 16)
            except OSError:
                data = b""
            if back and data and pair["held"]:  # the service's answer, lost on the way
                self._shut(src)
                self.lost.set()
                return
            if not data:
                if not pair["held"]:
                    self._shut(dst)
                return
            try:
                dst.sendall(data)
            except OSError:
                return

    @staticmethod
    def _shut(sock: socket.socket) -> None:
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_RDWR)
        sock.close()

    def hold(self) -> None:
        for pair in self._open:
            pair["held"] = True

    def cut(self) -> None:
        """Close the client's side of every held connection (the client sees it lost)."""
        for pair in self._open:
            if pair["held"]:
                self._shut(pair["client"])  # type: ignore[arg-type]

    def close(self) -> None:
        self._shut(self._listener)
        for pair in self._open:
            for key in ("client", "service"):
                self._shut(pair[key])  # type: ignore[arg-type]


def test_a_batch_in_flight_when_the_stream_is_lost_is_sent_again_over_a_fresh_one(
        tmp_path: Path) -> None:
    # The service restarts while a streamed batch waits for its ack: it was committed, and
    # its ack lost with the connection. Before, the stream client raised that batch as
    # unreachable (only the next call opened the stream again), where the HTTP clients
    # send a batch again under its id after a lost connection; sent again under its id, it
    # is stored once.
    from concurrent.futures import ThreadPoolExecutor

    from service.client import StreamClient
    from service.testing import pendulum_wire, wait_until

    ck = make_checkpoint(tmp_path / "ck.safetensors").path
    server = ServerProcess(ck, tmp_path / "data", env={"SAFETY_ESTIMATOR_WRITE_TOKEN": "tok"},
                           preloaded=True)
    relay = Relay(server.port)
    rows = pendulum_wire(5, seed=7)
    try:
        server.start()
        ws = relay.url.replace("http", "ws") + "/v1/stream"
        with StreamClient(ws, "tok", timeout=120, backoff_s=0.01) as stream, \
                ThreadPoolExecutor(1) as pool:
            assert stream.mask([0.1, 0.0], "Upright").model_version >= 1
            relay.hold()
            posted = pool.submit(stream.post_transitions, rows, "lost-ack")
            wait_until(relay.lost.is_set)  # the ack left the service and was lost
            wait_until(lambda: _logged(server.url) == 5)
            server.stop()
            server.start()
            relay.cut()
            ack = posted.result()
            assert (ack.batch_id, ack.count, ack.duplicate) == ("lost-ack", 5, True), ack
            assert _logged(server.url) == 5  # stored once
            assert relay.opened == 2  # one fresh stream, the batch sent once more on it
            # Bounded: a service that does not come back costs `retries` tries to open the
            # stream again, and the batch raises, saying it may have been stored.
            relay.lost.clear()
            relay.hold()
            posted = pool.submit(stream.post_transitions, rows[:2], "lost-again")
            wait_until(relay.lost.is_set)
            server.stop()
            relay.cut()
            with pytest.raises(ServiceUnreachable) as gone:
                posted.result()
            assert gone.value.batch_id == "lost-again"  # type: ignore[attr-defined]
            assert "may have been stored" in " ".join(gone.value.__notes__)
            assert relay.opened == 2 + 3
    finally:
        relay.close()
        server.stop()


@pytest.mark.parametrize("bad", ["wrong shape", "out of domain", "both"])
def test_a_batch_with_many_bad_rows_costs_one_refusal_whatever_their_number(
        service: ServerProcess, bad: str) -> None:
    # More bad rows than the 20 a 422's `errors` names. Before, a shield posted such a
    # batch again for every 20 rows out of domain, and once per row of the wrong shape (the
    # service named only the first), all within one control step; the problem's
    # `refused_rows` names every one now, and the batch less them goes at the next post.
    import urllib.request

    from trainer.outbox import Outbox

    shape, far = {**T, "state": [0.1, 0.0, 0.0]}, {**T, "state": [0.1, 50.0]}
    kinds = {"wrong shape": [shape], "out of domain": [far], "both": [shape, far]}[bad]
    rows = [T if i % 5 == 0 else kinds[i % len(kinds)] for i in range(60)]
    refused = [i for i, r in enumerate(rows) if r is not T]
    request = urllib.request.Request(
        service.url + "/v1/transitions", json.dumps(rows).encode(),
        {"Authorization": "Bearer tok", "Content-Type": "application/json"})
    with pytest.raises(urllib.error.HTTPError) as answer:
        urllib.request.urlopen(request, timeout=30)
    doc = json.loads(answer.value.read())
    assert answer.value.code == 422 and len(doc["errors"]) == 20  # the bound on `errors`
    assert doc["refused_rows"] == refused, doc  # and every row, by its place in `loc`
    assert {"type", "title", "status", "detail"} <= set(doc)  # the problem as documented
    for how in ("json", "ndjson", "stream"):
        e = _post_by(how, service.url, "tok", rows)
        assert isinstance(e, ServiceError) and e.status == 422, e
        assert e.refused_rows == tuple(refused), (how, e.errors)  # type: ignore[attr-defined]
    posts: list[int] = []
    with SafetyClient(service.url, token="tok") as c:
        class Counting:
            def post_transitions(self, items: list, batch_id: str) -> object:
                posts.append(len(items))
                return c.post_transitions(items, batch_id=batch_id)

        before = _logged(service.url)
        outbox = Outbox(Counting(), 60)
        outbox.add(rows)
        said = outbox.try_post()
    assert posts == [60, 60 - len(refused)], posts  # one refusal, then the good rows
    assert isinstance(said, ServiceError) and said.status == 422
    assert outbox.dropped == len(refused) and not outbox.unsent
    assert _logged(service.url) == before + 60 - len(refused)


def test_the_clients_know_every_bearer_error_the_service_sends() -> None:
    # trainer/ does not import service/: the outbox's codes and the service's are two lists
    # of the same contract, held together here.
    from typing import get_args

    from service.schemas import BearerError
    from trainer.outbox import _CODES

    assert set(get_args(BearerError)) == _CODES
