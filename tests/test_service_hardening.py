"""Issue 10's defects, one test (or a few) each: every one failed before its fix.

Fail closed, quarantine, the log's identity, bounded reload, no absolute paths,
WebSocket robustness, no false 5xx, readiness, content type, one error shape,
slow clients, checkpoint versions.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.testing import WRITE_TOKEN, make_checkpoint, wait_until
from service.testing import pendulum_wire as transitions
from trainer.checkpoint import default_checkpoint_path, load_estimator

TOKEN = WRITE_TOKEN  # what the shared `make_client` fixture (conftest) configures
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GLITCHES = [[100.0, 0.0], [1e6, 0.0], [3.4e38, -3.4e38], [0.5, 0.0], [0.0, 9.0]]
"""States a sensor glitch may send as "Upright": each is out of the bundled model's domain."""




def metric(client: TestClient, name: str) -> float:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{"):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"metric {name} not exposed")


# ------------------------------------------------------------------ 1. fail-open mask


def test_1_glitched_states_are_all_blocked_out_of_domain(make_client: Callable[..., TestClient]
                                                         ) -> None:
    client = make_client(checkpoint=default_checkpoint_path())
    est = load_estimator()
    for state in GLITCHES:
        r = client.post("/v1/mask", json={"state": state, "location": "Upright"})
        assert r.status_code == 200, r.text
        doc = r.json()
        assert doc["mask"] == [0, 0] and doc["all_blocked"] is True, (state, doc)
        assert doc["out_of_domain"] is True and doc["reason"], doc
        assert doc["safety"] == [-1.0, -1.0] and doc["state_value"] == -1.0
        # The Python API answers the same, from the same rule.
        local = est.query([state], "Upright")
        assert local.out_of_domain is not None and bool(local.out_of_domain[0])
        assert local.reasons == (doc["reason"],)
        assert local.mask.tolist() == [doc["mask"]] and int(local.fallback[0]) == doc["fallback"]
    # A bound names the dimension; the monitor's guard names the location.
    assert "theta" in client.post("/v1/mask", json={"state": [100.0, 0.0],
                                                    "location": "Upright"}).json()["reason"]
    # Just past a bound, the value is shown with the digits that put it there (one more
    # query out of domain, counted below).
    assert "omega = 8.0000001 is outside the domain [-8.0, 8.0]" in client.post(
        "/v1/mask", json={"state": [0.0, 8.0000001], "location": "Upright"}).json()["reason"]
    assert "Upright" in client.post("/v1/mask", json={"state": [0.5, 0.0],
                                                      "location": "Upright"}).json()["reason"]
    # At the unsafe location the system has already failed: whatever the network says
    # there (it is never trained at Fallen), every action is blocked, with the reason.
    fallen = client.post("/v1/mask", json={"state": [0.5, 0.0], "location": "Fallen"}).json()
    assert fallen["out_of_domain"] is True and fallen["mask"] == [0, 0]
    assert fallen["reason"].startswith("location_unsafe") and "'Fallen'" in fallen["reason"]
    assert est.query([[0.5, 0.0]], "Fallen").reasons == (fallen["reason"],)
    # A batch: only the glitched rows are blocked, and they are counted.
    states = [[0.05, -0.2], *GLITCHES]
    many = client.post("/v1/masks", json={"states": states, "location": "Upright"}).json()
    assert many["out_of_domain"] == [False] + [True] * len(GLITCHES)
    assert all(many["mask"][i] == [0, 0] for i in range(1, len(states)))
    local = est.query(np.array(states), "Upright")
    np.testing.assert_array_equal(np.array(many["safety"], dtype=np.float32), local.safety)
    assert list(local.reasons or ()) == many["reason"]
    assert metric(client, "safety_estimator_mask_out_of_domain_total") == 2 * len(GLITCHES) + 4


def test_1_out_of_domain_can_be_refused_and_never_enters_the_log(
        make_client: Callable[..., TestClient]) -> None:
    client = make_client(out_of_domain="reject")
    r = client.post("/v1/mask", json={"state": [100.0, 0.0], "location": "Upright"})
    assert r.status_code == 422
    assert r.json()["errors"][0]["loc"] == ["body", "state"]
    r = client.post("/v1/masks", json={"states": [[0.0, 0.0], [0.5, 0.0]],
                                       "location": "Upright"})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "states", 1]
    r = client.post("/v1/masks", json={"states": [[0.0, 0.0]] + [[100.0, 0.0]] * 30,
                                       "location": "Upright"})
    errors = r.json()["errors"]  # each refused state named, at most MAX_ERRORS of them
    assert [e["loc"] for e in errors] == [["body", "states", i] for i in range(1, 21)]
    assert {e["type"] for e in errors} == {"out_of_domain"} and "theta" in errors[0]["msg"]
    # Transitions out of the domain are refused at ingest, naming the field.
    batch = transitions(3)
    batch[2] = {**batch[2], "next_state": [3.4e38, -3.4e38]}
    r = client.post("/v1/transitions", json=batch, headers=AUTH)
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["loc"] == ["body", 2, "next_state"]
    batch[2] = {**batch[2], "state": [0.9, 0.0], "location": "Upright",
                "next_state": [0.9, 0.0], "next_location": "Fallen"}
    r = client.post("/v1/transitions", json=batch, headers=AUTH)
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", 2, "state"]
    assert client.get("/v1/learner").json()["transitions_logged"] == 0


def test_1_a_spec_without_bounds_still_loads_and_is_judged_by_its_guards(tmp_path: Path) -> None:
    from trainer.checkpoint import load_checkpoint, save_checkpoint
    from trainer.system import SystemSpec, pendulum_spec

    doc = pendulum_spec().to_json()
    for dim in doc["state"]:
        del dim["low"], dim["high"]
    old = SystemSpec.model_validate(doc)
    assert old.to_json() == doc  # serialised exactly as before domains
    ck = load_checkpoint(make_checkpoint(tmp_path / "a.safetensors").path)  # type: ignore[arg-type]
    path = tmp_path / "old.safetensors"
    save_checkpoint(path, old, ck.layers, "tanh", -0.8, ck.meta.provenance)
    est = load_estimator(path)
    res = est.query(np.array([[0.5, 0.0], [50.0, 0.0], [0.1, 50.0]]), "Upright")
    # No bound is given, so only the monitor's guard refuses: theta beyond the strip.
    assert res.out_of_domain is not None
    assert res.out_of_domain.tolist() == [True, True, False]


# ------------------------------------------------------------------ 6. WebSocket drops


def test_6_every_malformed_message_gets_an_error_and_the_session_goes_on(
        make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    bad = ['{"type": ["mask"]}', '{"type": {"a": 1}}', "[" * 2000 + "]" * 2000,
           '{"type": "mask", "id": "\\ud800", "state": [0, 0], "location": "Upright"}',
           '{"type": "mask", "id": {"x": 1}, "state": [0, 0], "location": "Upright"}',
           '{"a": ' * 2000 + "1" + "}" * 2000, "not json", "3",
           # A repeated key: which one a reader keeps is open (the type, or the location).
           '{"type": "mask", "type": "transitions", "state": [0, 0], "location": "Upright"}',
           '{"type": "mask", "state": [0, 0], "location": "Fallen", "location": "Upright"}']
    with client.websocket_connect("/v1/stream") as ws:
        for i, text in enumerate(bad):
            ws.send_text(text)
            reply = ws.receive_json()
            assert reply["type"] == "error" and reply["status"] == 422, (i, reply)
            assert isinstance(reply["detail"], str) and reply["errors"][0]["loc"][0] == "message"
            ws.send_text('{"type": "mask", "id": 7, "state": [0, 0], "location": "Upright"}')
            assert ws.receive_json()["id"] == 7  # still open
        # A repeated key's error still echoes the id, unless the id is what is repeated.
        ws.send_text('{"type": "mask", "id": 42, "state": [0, 0], "location": "Fallen", '
                     '"location": "Upright"}')
        reply = ws.receive_json()
        assert reply["errors"][0]["type"] == "duplicate_key" and reply["id"] == 42, reply
        for text in ('{"type": "mask", "id": 1, "id": 2, "state": [0, 0], '
                     '"location": "Upright"}',
                     # however the second id is spelled
                     '{"type": "mask", "id": "a", "i\\u0064": "b", "state": [0, 0], '
                     '"location": "Upright"}'):
            ws.send_text(text)
            reply = ws.receive_json()
            assert reply["errors"][0]["type"] == "duplicate_key" and reply["id"] is None, reply
        # A type that is a list or an object (strings inside) is refused by name, not
        # taken for a repeated key; its id is echoed.
        for kind in ('["mask"]', '{"k": "v"}', '[["mask", "masks"]]'):
            ws.send_text(f'{{"type": {kind}, "id": 5, "state": [0, 0], '
                         '"location": "Upright"}')
            reply = ws.receive_json()
            assert reply["errors"][0]["loc"] == ["message", "type"], reply
            assert "type must be" in reply["detail"] and reply["id"] == 5, reply
        ws.send_text('{"id": 6, "state": [0, 0], "location": "Upright"}')  # none at all
        reply = ws.receive_json()
        assert "and the message has none" in reply["detail"] and reply["id"] == 6, reply
        # Nesting orjson reads but cannot write back: a 422 like any other, not a 500.
        ws.send_text('{"type": "mask", "x": ' + "[" * 1000 + "]" * 1000 + "}")
        reply = ws.receive_json()
        assert reply["status"] == 422 and "nested too deeply" in reply["detail"], reply
        # What the error says is about the message, not about this process's parser.
        for send, frame, says in ((ws.send_bytes, b'\xff\xfe{"type": "mask"}', "not UTF-8"),
                                  (ws.send_text, '{"type": "mask", "id": 1' + "1" * 5000 + "}",
                                   "more digits")):
            send(frame)
            reply = ws.receive_json()
            assert reply["status"] == 422 and says in reply["detail"], reply
            assert "utf-16" not in reply["detail"] and "sys." not in reply["detail"], reply


# ------------------------------------------------------------------ 9. content type


def test_9_mask_routes_require_json(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    body = b'{"state": [0.0, 0.0], "location": "Upright"}'
    for kind in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data"):
        for path in ("/v1/mask", "/v1/masks"):
            r = client.post(path, content=body, headers={"content-type": kind})
            assert r.status_code == 415, (path, kind, r.text)
            assert r.headers["content-type"] == "application/problem+json"
            # The media type sent (parameters aside) and what to send instead.
            assert r.json()["detail"] == (f"Content-Type {kind!r} is not accepted: send "
                                          "application/json")
    r = client.post("/v1/mask", content=body, headers={"content-type": "Text/Plain; charset=x"})
    assert r.status_code == 415 and "'text/plain'" in r.json()["detail"]
    for kind in ("application/json", "application/json; charset=utf-8"):
        assert client.post("/v1/mask", content=body, headers={"content-type": kind}
                           ).status_code == 200


def test_6_stream_batches_sent_before_the_client_leaves_are_stored(
        make_client: Callable[..., TestClient]) -> None:
    # A client that sends and hangs up without waiting for its acks: every batch the
    # service received is checked and committed; only the replies are dropped.
    client = make_client(learning_enabled=False)
    sizes = [300, 1, 200, 5, 400]
    with client.websocket_connect("/v1/stream", headers=AUTH) as ws:
        for i, n in enumerate(sizes):
            ws.send_text(json.dumps({"type": "transitions", "id": i,
                                     "transitions": transitions(n, seed=i)}))
    logged = lambda: client.get("/v1/learner").json()["transitions_logged"]  # noqa: E731
    wait_until(lambda: logged() == sum(sizes), 30, show=logged)


def test_9_a_header_given_twice_is_refused_and_so_is_a_body_that_is_not_utf8(
        make_client: Callable[..., TestClient]) -> None:
    # Two Authorization or Content-Type headers: a proxy may have read the other one.
    client = make_client()
    body = b'{"state": [0.0, 0.0], "location": "Upright"}'
    bearer = f"Bearer {TOKEN}"
    twice = [("authorization", bearer), ("authorization", "Bearer someone-else")]
    for method, path, content in (("POST", "/v1/mask", body), ("GET", "/v1/model", None),
                                  ("POST", "/v1/transitions",
                                   json.dumps(transitions(2)).encode())):
        r = client.request(method, path, content=content,
                           headers=[*twice, ("content-type", "application/json")])
        assert r.status_code == 400, (path, r.text)
        assert r.json()["detail"].startswith("the Authorization header is given 2 times")
    r = client.post("/v1/transitions", content=json.dumps(transitions(2)).encode(),
                    headers=[("authorization", bearer), ("content-type", "application/json"),
                             ("content-type", "application/x-ndjson")])
    assert r.status_code == 400 and "Content-Type header is given 2 times" in r.json()["detail"]
    assert client.get("/v1/learner").json()["transitions_logged"] == 0  # nothing stored
    # The stream too (the app itself: the test client joins repeated headers into one).
    async def connect() -> list[dict[str, Any]]:
        sent: list[dict[str, Any]] = []
        incoming = [{"type": "websocket.connect"}]

        async def receive() -> dict[str, Any]:
            return incoming.pop() if incoming else {"type": "websocket.disconnect"}

        async def send(message: dict[str, Any]) -> None:
            sent.append(message)

        scope = {"type": "websocket", "asgi": {"version": "3.0"}, "path": "/v1/stream",
                 "raw_path": b"/v1/stream", "query_string": b"", "root_path": "",
                 "scheme": "ws", "server": ("testserver", 80), "client": ("c", 1),
                 "subprotocols": [], "state": {},
                 "headers": [(k.encode(), v.encode()) for k, v in twice]}
        await client.app(scope, receive, send)
        return sent

    assert client.portal is not None
    (closed,) = client.portal.call(connect)
    assert closed["type"] == "websocket.close" and closed["code"] == 1008
    assert closed["reason"].startswith("the Authorization header is given 2 times")

    # JSON is UTF-8 (RFC 8259): another charset would be read as other characters.
    for path, kind, content in (
            ("/v1/mask", "application/json; charset=latin-1", body),
            ("/v1/transitions", "application/x-ndjson; charset=ISO-8859-1",
             b"\n".join(json.dumps(t).encode() for t in transitions(2)))):
        r = client.post(path, content=content, headers={**AUTH, "content-type": kind})
        assert r.status_code == 415, (path, r.text)
        assert "must be UTF-8" in r.json()["detail"] and "charset" in r.json()["detail"]
    for kind in ('application/json; charset="utf-8', "application/json; charset=",
                 "application/json; charset=utf-8; charset=latin-1"):
        assert client.post("/v1/mask", content=body, headers={"content-type": kind}
                           ).status_code == 415, kind
    for kind in ("application/json; charset=UTF-8", 'application/json; charset="utf-8"',
                 'application/json; profile="a;charset=latin-1"'):  # quoted: no charset
        assert client.post("/v1/mask", content=body, headers={"content-type": kind}
                           ).status_code == 200, kind


def test_9_a_body_with_a_content_coding_is_refused_and_nothing_is_stored(
        make_client: Callable[..., TestClient]) -> None:
    # No route decodes a content coding: a gzip body read as JSON is not the body a
    # decoding proxy reads, and a plain body labelled gzip is not what it says (RFC 9110).
    import gzip

    client = make_client()
    mask = b'{"state": [0.0, 0.0], "location": "Upright"}'
    batch = json.dumps(transitions(3)).encode()
    for path, body in (("/v1/mask", mask), ("/v1/masks", b'{"states": [[0.0, 0.0]], '
                                                         b'"location": "Upright"}'),
                       ("/v1/transitions", batch), ("/v1/model/reload", b'{"name": "x"}')):
        for coding, content in (("gzip", gzip.compress(body)), ("gzip", body),
                                ("br, identity", body)):
            r = client.post(path, content=content, headers={
                **AUTH, "content-type": "application/json", "content-encoding": coding})
            assert r.status_code == 415, (path, coding, r.text)
            assert r.json()["detail"] == (f"Content-Encoding {coding!r}: the body must be "
                                          "sent without a content coding (identity)")
            assert r.headers["accept-encoding"] == "identity"
    assert client.get("/v1/learner").json()["transitions_logged"] == 0
    for coding in ("identity", "Identity "):
        assert client.post("/v1/mask", content=mask, headers={"content-encoding": coding}
                           ).status_code == 200


# ------------------------------------------------------------------ 10. error shapes


def test_10_one_error_shape_and_an_exact_openapi(make_client: Callable[..., TestClient]
                                                 ) -> None:
    client = make_client()
    # A failed reload: problem+json with `detail` a string, as the schema says.
    r = client.post("/v1/model/reload", json={"name": "missing"}, headers=AUTH)
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    doc = r.json()
    assert isinstance(doc["detail"], str) and doc["status"] == 422 and doc["title"]
    # Non-UTF-8 bodies are a documented 422, on every kind of route.
    for path, headers in (("/v1/learner", AUTH), ("/v1/mask", {}), ("/v1/transitions", AUTH)):
        r = client.post(path, content=b"\xff\xfe{", headers={**headers,
                                                            "content-type": "application/json"})
        assert r.status_code == 422, (path, r.status_code, r.text)
        assert r.json()["errors"][0]["loc"][0] == "body"
    # JSON nested past what the parser follows is valid UTF-8: the answer says what it is.
    for path in ("/v1/learner", "/v1/mask"):
        r = client.post(path, content=b"[" * 5000, headers={**AUTH,
                                                             "content-type": "application/json"})
        assert r.status_code == 422, (path, r.status_code, r.text)
        text = r.text.lower()
        assert "utf-8" not in text and ("nest" in text or "recursion" in text), (path, text)
    # 404 and 405 too.
    r = client.get("/v1/nothing")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["detail"] == "no route '/v1/nothing' (GET /openapi.json lists the routes)"
    # The WebSocket's path asked without the upgrade: a 404 (Starlette's), but not "no
    # route": OPTIONS says the path takes GET, so the detail says what that GET must be.
    for method in ("GET", "POST"):
        r = client.request(method, "/v1/stream")
        assert r.status_code == 404, (method, r.status_code)
        detail = r.json()["detail"]
        assert "no route" not in detail and "WebSocket" in detail and \
            "Upgrade: websocket" in detail, (method, detail)
    # OPTIONS and 405 list every method of the path, and the 405 says what was asked.
    r = client.options("/v1/learner")
    assert r.status_code == 204 and r.headers["allow"] == "GET, OPTIONS, POST"
    r = client.delete("/v1/learner")
    assert r.headers["allow"] == "GET, OPTIONS, POST"
    assert r.json()["detail"] == ("DELETE is not a method of '/v1/learner'; it takes GET, "
                                  "OPTIONS, POST")
    # The OpenAPI: reads open here, so no security and no 401 on reads; writes need the token.
    spec = client.get("/openapi.json").json()
    for path, method in (("/v1/mask", "post"), ("/v1/model", "get"), ("/v1/learner", "get"),
                         ("/metrics", "get"), ("/health/ready", "get")):
        op = spec["paths"][path][method]
        assert "security" not in op and "401" not in op["responses"], (path, method)
    for path, method in (("/v1/transitions", "post"), ("/v1/model/reload", "post"),
                         ("/v1/checkpoints", "post"), ("/v1/learner", "post")):
        op = spec["paths"][path][method]
        assert op["security"] == [{"HTTPBearer": []}] and "401" in op["responses"]
    for path, item in spec["paths"].items():
        for op in item.values():
            for status, resp in op["responses"].items():
                if status[0] in "45" and not path.startswith("/health/"):
                    assert list(resp["content"]) == ["application/problem+json"], (op, status)
    assert spec["paths"]["/v1/mask"]["post"]["responses"]["415"]
    # With a read token the reads declare it.
    guarded = make_client(read_token="reader", data_dir=client.app.state.settings.data_dir.parent
                          / "d2").get("/openapi.json", headers={"authorization": "Bearer reader"})
    op = guarded.json()["paths"]["/v1/model"]["get"]
    assert op["security"] == [{"HTTPBearer": []}] and "401" in op["responses"]


# ------------------------------------------------------------------ 11. slow clients


def test_11_half_sent_headers_are_closed(checkpoint: Path, tmp_path: Path) -> None:
    import selectors
    import socket
    import time

    from service.testing import ServerProcess

    with ServerProcess(checkpoint, tmp_path / "data",
                       env={"SAFETY_ESTIMATOR_HEADER_TIMEOUT_S": "1"}, preloaded=True) as server:
        socks = []
        for i in range(40):
            s = socket.create_connection(("127.0.0.1", server.port), timeout=30)
            if i % 2:
                s.sendall(b"POST /v1/mask HTTP/1.1\r\nHost: x\r\nContent-Le")
            socks.append(s)
        deadline = time.monotonic() + 60  # a bound on waiting, not a timing assertion
        open_ = set(range(len(socks)))
        with selectors.DefaultSelector() as waiting:  # all of them at once
            for i, s in enumerate(socks):
                waiting.register(s, selectors.EVENT_READ, i)
            while open_ and time.monotonic() < deadline:
                for key, _ in waiting.select(timeout=1.0):
                    if key.fileobj.recv(1) == b"":  # type: ignore[union-attr]
                        open_.discard(key.data)  # closed by the server
                        waiting.unregister(key.fileobj)
        for s in socks:
            s.close()
        assert not open_, f"{len(open_)} half-open connections still held"
        # A normal client is unaffected.
        import urllib.request
        with urllib.request.urlopen(server.url + "/health/ready") as r:
            assert r.status == 200


def test_11_a_request_head_past_the_limit_is_a_431_and_its_connection_closed(
        checkpoint: Path, tmp_path: Path) -> None:
    # Before, the httptools path read a URL or headers of any size (only the header
    # timeout ended them): a client could grow the server's memory by sending one header
    # without end. A head within the limit is answered as before.
    import socket

    from service.testing import ServerProcess

    def exchange(port: int, head: bytes, chunks: int = 1) -> tuple[bytes, bool]:
        """Send `head` in `chunks` parts; (what came back, whether the server closed)."""
        with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
            step = -(-len(head) // chunks)
            try:
                for i in range(0, len(head), step):
                    s.sendall(head[i:i + step])
            except (BrokenPipeError, ConnectionResetError):
                pass  # closed on us mid-head: what it answered is still to be read
            got = b""
            while b"\r\n\r\n" not in got or b"}" not in got:
                part = s.recv(65536)
                if not part:
                    return got, True
                got += part
            s.settimeout(10)
            try:
                return got, s.recv(1) == b""
            except TimeoutError:
                return got, False

    pad = 40 * 1024  # past the default 32 KiB
    with ServerProcess(checkpoint, tmp_path / "data", preloaded=True) as server:
        cases = {
            "a header, whole": (b"GET /v1/model HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"a" * pad
                                + b"\r\n\r\n", 1),
            "a header, sent in parts": (b"GET /v1/model HTTP/1.1\r\nHost: x\r\nX-Pad: "
                                        + b"a" * pad, 20),
            "a URL": (b"GET /v1/model?" + b"a" * pad + b" HTTP/1.1\r\nHost: x\r\n\r\n", 1),
            "many headers": (b"GET /v1/model HTTP/1.1\r\nHost: x\r\n"
                             + b"".join(b"X-%d: %s\r\n" % (i, b"b" * 60)
                                        for i in range(700)) + b"\r\n", 1),
        }
        for name, (head, chunks) in cases.items():
            got, closed = exchange(server.port, head, chunks)
            assert got.startswith(b"HTTP/1.1 431 "), (name, got[:200])
            assert b"application/problem+json" in got and b"32768 bytes" in got, (name, got)
            assert closed, name
        # Within the limit: answered.
        got, _ = exchange(server.port, b"GET /v1/model HTTP/1.1\r\nHost: x\r\nX-Pad: "
                          + b"a" * (16 * 1024) + b"\r\nConnection: close\r\n\r\n")
        assert got.startswith(b"HTTP/1.1 200 "), got[:200]


def test_11_a_websocket_peer_that_pings_and_reads_nothing_is_dropped(checkpoint: Path,
                                                                     tmp_path: Path) -> None:
    # Before, each ping's pong was written at once whatever was still unsent: a peer that
    # pinged and never read grew the server by a gigabyte in 40 s. Compression is not
    # offered either (an 8 KB frame inflated to 8 MB before reading paused).
    import os
    import socket

    from service.testing import ServerProcess

    with ServerProcess(checkpoint, tmp_path / "data", preloaded=True) as server:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # it reads nothing anyway
        s.settimeout(30)
        s.connect(("127.0.0.1", server.port))
        s.sendall(b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n"
                  b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                  b"Sec-WebSocket-Version: 13\r\n"
                  b"Sec-WebSocket-Extensions: permessage-deflate\r\n\r\n")
        head = b""
        while b"\r\n\r\n" not in head:
            head += s.recv(1)
        assert head.startswith(b"HTTP/1.1 101") and b"deflate" not in head.lower(), head
        key = os.urandom(4)
        payload = bytes(125)
        ping = b"\x89\xfd" + key + bytes(b ^ key[i % 4] for i, b in enumerate(payload))
        sent, dropped = 0, False
        while sent < 200 * 2**20:  # pongs of 127 bytes each: 4 MiB unsent comes far sooner
            try:
                s.sendall(ping * 1000)
            except (ConnectionResetError, BrokenPipeError):
                dropped = True
                break
            sent += len(ping) * 1000
        s.close()
        assert dropped, f"still connected after {sent} bytes of pings"
    assert "reads none of the pongs" in server.log_path.read_text()


# ------------------------------------------------------------------ 4, 5. bounded reload, paths


def test_4_reload_reads_only_named_regular_files_and_never_echoes_them(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    import os

    client = make_client(max_checkpoint_bytes=1 << 20)
    folder = tmp_path / "data" / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    secret = tmp_path / "secret"
    secret.write_bytes(b"root:$6$saltsalt$hash:19000:0:99999:7:::\n")
    os.symlink(secret, folder / "link.safetensors")
    os.symlink("/dev/zero", folder / "zero.safetensors")
    os.symlink(default_checkpoint_path(), folder / "to-bundled.safetensors")
    os.mkfifo(folder / "fifo.safetensors")
    (folder / "shadow.safetensors").write_bytes(secret.read_bytes())
    (folder / "big.safetensors").write_bytes(b"\0" * ((1 << 20) + 1))
    for name, words in (("/dev/zero", "not a checkpoint name"),
                        ("/etc/shadow", "not a checkpoint name"),
                        ("../secret", "not a checkpoint name"),
                        ("a\0b", "not a checkpoint name"),
                        ("zero", "symbolic link"), ("link", "symbolic link"),
                        # Named as asked for, not as what it points at (a file that loads).
                        ("to-bundled", "checkpoints/to-bundled.safetensors: is a symbolic"),
                        ("fifo", "not a regular file"), ("big", "over the limit"),
                        ("shadow", "not a safetensors file")):
        r = client.post("/v1/model/reload", json={"name": name}, headers=AUTH)
        assert r.status_code == 422, (name, r.status_code, r.text)
        detail = r.json()["detail"]
        assert words in detail, (name, detail)
        assert "root" not in detail and "salt" not in detail and str(tmp_path) not in detail
        # The first 8 bytes read as a size must not show either.
        assert str(int.from_bytes(secret.read_bytes()[:8], "little")) not in detail
    assert client.get("/v1/model").json()["version"] == 1
    r = client.post("/v1/model/reload", json={"name": "bundled:default"}, headers=AUTH)
    assert r.status_code == 200 and r.json()["base_checkpoint"] == "bundled:default"

def test_5_no_response_carries_an_absolute_path(make_client: Callable[..., TestClient],
                                                tmp_path: Path, checkpoint: Path) -> None:
    client = make_client()
    client.post("/v1/transitions", json=transitions(20), headers=AUTH)
    texts = [client.get("/v1/model").text]
    r = client.post("/v1/checkpoints", json={"name": "w"}, headers=AUTH)
    assert r.status_code == 201 and r.json()["path"] == "checkpoints/w.safetensors"
    texts.append(r.text)
    r = client.post("/v1/model/reload", json={"name": "w"}, headers=AUTH)
    assert r.status_code == 200 and r.json()["base_checkpoint"] == "checkpoints/w.safetensors"
    texts.append(r.text)
    texts.append(client.post("/v1/model/reload", json={"name": "nope"}, headers=AUTH).text)
    texts.append(client.get("/v1/learner").text)
    texts.append(client.post("/v1/model/reload", json={}, headers=AUTH).text)
    for text in texts:
        assert str(tmp_path) not in text and str(checkpoint.parent) not in text, text
        root = str(Path(__file__).resolve().parent.parent)
        assert root not in text and '"/' not in text, text


def test_5_a_recorded_command_line_keeps_its_file_names_only(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    # The trainer records the command that wrote a file (absolute paths and all); what the
    # service shows of it names the files, not where they lie on the machine that ran it.
    from service.testing import random_layers
    from trainer.checkpoint import Provenance, save_checkpoint
    from trainer.system import pendulum_spec

    spec = pendulum_spec()
    where = tmp_path / "runs"
    command = (f"safety-estimator calibrate {where}/a.safetensors --out={where}/b.safetensors "
               r"--png C:\Users\alice\c.png; see http://host/docs, POST /v1/checkpoints")
    save_checkpoint(tmp_path / "data" / "checkpoints" / "cmd.safetensors", spec,
                    random_layers(spec, (8,), 0), "tanh", -0.8,
                    Provenance(variant="double", seed=0, command=command),
                    {"written_from": f"{where}/a.safetensors"})
    client = make_client()
    r = client.post("/v1/model/reload", json={"name": "cmd"}, headers=AUTH)
    assert r.status_code == 200, r.text
    for doc in (r.json(), client.get("/v1/model").json()):
        assert doc["provenance"]["command"] == (
            "safety-estimator calibrate a.safetensors --out=b.safetensors --png c.png; see "
            "http://host/docs, POST /v1/checkpoints")
        assert doc["metrics"]["written_from"] == "a.safetensors"
        assert str(tmp_path) not in json.dumps(doc) and "alice" not in json.dumps(doc)


@pytest.mark.parametrize(("text", "shown"), [
    ("/home/alice smith/runs/x.safetensors", "x.safetensors"),  # a whole value, spaces too
    ("calibrate '/home/alice smith/x.st' --out=/tmp/y.st", "calibrate 'x.st' --out=y.st"),
    ("file:///home/alice/x.st", "x.st"), ("C:/Users/alice/c.png", "c.png"),
    (r"\\server\alice\x.st", "x.st"), ("start:/home/alice/x.st", "start:x.st"),
    ("(/home/alice/x.st)", "(x.st)"), ("a|/home/alice/x.st", "a|x.st"),
    ("/v1/../../home/alice/x.st", "x.st"),
    # Not paths of a machine: kept as they are.
    ("GET /metrics and /docs, POST /v1/checkpoints", "GET /metrics and /docs, POST "
                                                     "/v1/checkpoints"),
    ("see http://host/a/b", "see http://host/a/b"), ("ratio 1/2 of a/b", "ratio 1/2 of a/b"),
    ("runs/rel.safetensors", "runs/rel.safetensors"), ("/", "/"),
])
def test_5_an_absolute_path_is_found_wherever_a_record_holds_it(text: str, shown: str) -> None:
    from service.routes.model import _no_paths

    assert _no_paths(text) == shown
    assert _no_paths({text: [text]}) == {shown: [shown]}  # keys and lists too


# ------------------------------------------------------------------ 2, 8. quarantine, readiness


def _poison_log(data_dir: Path, n: int) -> None:
    """Rows an older service (before the ingest domain check) could have logged."""
    import sqlite3
    import struct
    import time

    conn = sqlite3.connect(data_dir / "transitions.sqlite3")
    start = conn.execute("SELECT coalesce(max(seq), 0) FROM transitions").fetchone()[0]
    big = struct.pack("<2d", 3.4e38, -3.4e38)
    conn.executemany("INSERT INTO transitions VALUES (?, NULL, ?, 0, 0, ?, 0, ?)",
                     [(start + i + 1, big, big, time.time()) for i in range(n)])
    conn.commit()
    conn.close()


def test_2_poisoned_rows_are_quarantined_and_skipped_on_replay(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    client = make_client()
    assert client.post("/v1/transitions", json=transitions(30), headers=AUTH).status_code == 200
    client.__exit__(None, None, None)
    _poison_log(tmp_path / "data", 500)
    for restart in range(2):
        client = make_client()
        status = client.get("/v1/learner").json()
        assert status["state"] == "running", status
        assert status["quarantined"] == 500
        assert status["transitions_logged"] == 530 + 20 * restart
        if restart == 0:
            assert "seq 31..530" in status["last_quarantine"]
        else:  # skipped on replay: nothing new to quarantine
            assert status["last_quarantine"] is None
        r = client.post("/v1/transitions", json=transitions(20, seed=1), headers=AUTH)
        assert r.status_code == 200 and r.json()["first_seq"] == 531 + 20 * restart
        wait_until(lambda c=client: c.get("/v1/learner").json()["last_loss"] is not None)
        status = client.get("/v1/learner").json()
        assert status["state"] == "running" and status["last_loss"] is not None
        assert np.isfinite(status["last_loss"])
        assert client.get("/health/ready").status_code == 200
        assert metric(client, "safety_estimator_learner_quarantined") == 500
        client.__exit__(None, None, None)


def test_2_an_update_that_turns_the_weights_nan_is_undone_not_published(
        make_client: Callable[..., TestClient]) -> None:
    # The loss an update reports is its last step's before the step: the step may still
    # leave the weights NaN. Such weights must never serve (nor be written, nor be what
    # a later divergence goes back to).
    client = make_client(publish_every=1)
    learner = client.app.state.svc.learner
    oe = learner._oe
    update, broken = oe.update, []

    def update_then_break(k: int, stop: Callable[[], bool] | None = None) -> float:
        loss = update(k, stop)
        if not broken:
            broken.append(k)
            oe.net.flat.data.fill_(float("nan"))
        return loss

    oe.update = update_then_break
    client.post("/v1/transitions", json=transitions(20), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["updates"] >= 20,
               show=lambda: client.get("/v1/learner").json())
    assert broken and client.get("/v1/learner").json()["state"] == "running"
    snap = client.app.state.svc.store.current
    assert all(np.isfinite(w).all() and np.isfinite(b).all() for w, b in snap.estimator.layers)
    m = client.post("/v1/mask", json={"state": [0.0, 0.0], "location": "Upright"}).json()
    assert all(np.isfinite(m["safety"])) and client.get("/v1/learner").json()["quarantined"] == 0
    assert client.post("/v1/checkpoints", json={"name": "after"}, headers=AUTH
                       ).status_code == 201


def test_2_a_reload_starts_a_failed_learner_on_the_new_base(
        make_client: Callable[..., TestClient], checkpoint: Path) -> None:
    # The 503 of a failed learner's export says "restart ... or reload": both must work.
    client = make_client()
    learner = client.app.state.svc.learner
    learner._oe.update = lambda k: float("nan")  # diverges at every step
    client.post("/v1/transitions", json=transitions(10), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["state"] == "failed", timeout=60)
    version = client.get("/v1/model").json()["version"]
    folder = client.app.state.svc.settings.data_dir / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "again.safetensors").write_bytes(checkpoint.read_bytes())
    # A reload whose replay fails says why, and the old model keeps serving.
    feed, replay = learner._feed, learner._feed.replay

    def broken_replay(*args: Any) -> Any:
        raise RuntimeError("the replay broke")

    feed.replay = broken_replay
    r = client.post("/v1/model/reload", json={"name": "again"}, headers=AUTH)
    assert r.status_code == 503 and "the replay broke" in r.json()["detail"], r.text
    assert client.get("/v1/model").json()["version"] == version
    feed.replay = replay
    r = client.post("/v1/model/reload", json={"name": "again"}, headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["version"] == version + 1
    status = client.get("/v1/learner").json()
    assert status["state"] == "running" and status["last_error"] is None
    assert status["learner_seq"] == 10 and client.get("/health/ready").status_code == 200
    client.post("/v1/transitions", json=transitions(10, seed=2), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["updates"] >= 10)
    assert client.get("/v1/learner").json()["state"] == "running"


def test_2_a_spec_without_bounds_refuses_values_far_beyond_its_scales(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    # A checkpoint from before domains: its open sides reach OPEN_SIDE scales. A row at
    # 3e38 (within float32) passed every check, and one update on it made the weights NaN.
    from trainer.checkpoint import Provenance, load_checkpoint, save_checkpoint
    from trainer.limits import OPEN_SIDE
    from trainer.system import SystemSpec, pendulum_spec

    doc = pendulum_spec().to_json()
    for dim in doc["state"]:
        dim.pop("low"), dim.pop("high")
    base = load_checkpoint(default_checkpoint_path())
    path = tmp_path / "unbounded.safetensors"
    save_checkpoint(path, SystemSpec.model_validate(doc), base.layers,
                    base.meta.network.activation, base.served_threshold, Provenance(),
                    calibration=base.meta.calibration, mask_margin=base.meta.mask_margin)
    client = make_client(checkpoint=path, publish_every=1)
    row = {"state": [3e38, 3e38], "location": "Upright", "action": 0,
           "next_state": [3e38, -3e38], "next_location": "Fallen"}
    r = client.post("/v1/transitions", json=[row], headers=AUTH)
    assert r.status_code == 422 and r.json()["errors"][0]["type"] == "out_of_domain", r.text
    assert f"[{-0.35 * OPEN_SIDE!r}, {0.35 * OPEN_SIDE!r}]" in r.json()["errors"][0]["msg"]
    far = client.post("/v1/mask", json={"state": [0.0, 2.0 * OPEN_SIDE + 1.0],
                                        "location": "Upright"}).json()
    assert far["out_of_domain"] and not any(far["mask"]), far
    near = client.post("/v1/mask", json={"state": [0.0, 1000.0], "location": "Upright"})
    assert near.json()["out_of_domain"] is False  # an open side still reaches far


MASK_QUERY = {"state": [0.05, -0.2], "location": "Upright"}


def assert_masks_refused(client: TestClient, why: str) -> None:
    """Every mask route answers 503 naming `why` (fail closed: no mask is given)."""
    for path, body in (("/v1/mask", MASK_QUERY),
                       ("/v1/masks", {"states": [MASK_QUERY["state"]], "location": "Upright"})):
        r = client.post(path, json=body)
        assert r.status_code == 503 and why in r.json()["detail"], (path, r.text)
        assert "mask" not in r.json()
    with client.websocket_connect("/v1/stream") as ws:
        for kind in ("mask", "masks"):
            ws.send_text(json.dumps({"type": "mask", "id": kind, **MASK_QUERY} if kind == "mask"
                                    else {"type": "masks", "id": kind, "states": [
                                        MASK_QUERY["state"]], "location": "Upright"}))
            err = ws.receive_json()
            assert (err["type"], err["id"], err["status"]) == ("error", kind, 503), err
            assert why in json.dumps(err), err


def test_2_8_a_failed_learner_is_not_ready_and_can_be_restarted(
        make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    learner = client.app.state.svc.learner
    learner._oe.update = lambda k: float("nan")  # diverges at every step, whatever it restores
    client.post("/v1/transitions", json=transitions(10), headers=AUTH)

    def failed() -> bool:
        return bool(client.get("/v1/learner").json()["state"] == "failed")

    import time
    deadline = time.monotonic() + 60
    while not failed() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert failed()
    r = client.get("/health/ready")
    assert r.status_code == 503 and "learner failed" in r.json()["reason"]
    assert_masks_refused(client, "the online learner failed")
    assert metric(client, "safety_estimator_learner_failed") == 1
    assert metric(client, "safety_estimator_learner_enabled") == 0
    # Nothing to export: a checkpoint of a failed learner's weights is refused, and says why.
    r = client.post("/v1/checkpoints", json={"name": "of-the-failed"}, headers=AUTH)
    assert r.status_code == 503 and "the learner is not running" in r.json()["detail"], r.text
    assert not (client.app.state.svc.settings.data_dir / "checkpoints"
                / "of-the-failed.safetensors").exists()
    r = client.post("/v1/learner", json={"restart": True}, headers=AUTH)
    assert r.status_code == 200 and r.json()["state"] == "running", r.text
    assert client.get("/health/ready").status_code == 200
    assert client.post("/v1/mask", json=MASK_QUERY).status_code == 200
    assert metric(client, "safety_estimator_learner_failed") == 0
    client.post("/v1/transitions", json=transitions(10, seed=2), headers=AUTH)
    learner.wait_idle(60)
    assert client.get("/v1/learner").json()["state"] == "running"


def _fail(client: TestClient) -> None:
    """Make the learner fail: every update diverges, whatever it restores."""
    client.app.state.svc.learner._oe.update = lambda k: float("nan")
    client.post("/v1/transitions", json=transitions(10, seed=9), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["state"] == "failed")


def test_2_8_a_learner_that_dies_as_it_starts_says_so_and_is_not_ready(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    # Before, a thread that died before its first load (the log's reader would not open)
    # stayed "starting": ready, answering masks, acknowledging falls it never learned.
    import sqlite3

    client = make_client()
    svc = client.app.state.svc
    _fail(client)
    real_reader = svc.log.reader

    def no_reader() -> Any:
        raise sqlite3.OperationalError("unable to open database file")

    monkeypatch.setattr(svc.log, "reader", no_reader)
    r = client.post("/v1/learner", json={"restart": True}, headers=AUTH)
    assert r.status_code == 503 and "unable to open database file" in r.json()["detail"], r.text
    assert "still serving model version" in r.json()["detail"]
    status = client.get("/v1/learner").json()
    assert status["state"] == "failed" and "OperationalError" in status["last_error"]
    ready = client.get("/health/ready")
    assert ready.status_code == 503 and "unable to open database file" in ready.json()["reason"]
    assert_masks_refused(client, "the online learner failed")
    monkeypatch.setattr(svc.log, "reader", real_reader)
    assert client.post("/v1/learner", json={"restart": True}, headers=AUTH).status_code == 200
    assert client.get("/health/ready").status_code == 200


def test_2_8_a_failure_while_a_query_body_arrives_refuses_its_answer(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    # Before, the service said it could vouch before it read the body: a slow upload that
    # outlived a log or learner failure was answered.
    import service.routes.mask as mask_routes

    client = make_client()
    learner = client.app.state.svc.learner
    real_body = mask_routes._body

    async def failing_meanwhile(receive: Any) -> bytes:
        body = await real_body(receive)
        learner.state, learner.last_error = "failed", "RuntimeError: failed meanwhile"
        return body

    monkeypatch.setattr(mask_routes, "_body", failing_meanwhile)
    for path, body in (("/v1/mask", MASK_QUERY),
                       ("/v1/masks", {"states": [MASK_QUERY["state"]], "location": "Upright"})):
        learner.state, learner.last_error = "running", None
        r = client.post(path, json=body)
        assert r.status_code == 503 and "failed meanwhile" in r.json()["detail"], (path, r.text)
    learner.state = "running"


def test_2_8_while_a_failed_learner_replays_again_its_last_weights_do_not_serve(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    # Before, a restart set the state to "starting" and the failed run's last version
    # answered every mask query for the whole replay (after a forget whose relearn failed:
    # a version that learned from the forgotten rows).
    import threading

    client = make_client()
    svc = client.app.state.svc
    _fail(client)
    failed_version = client.get("/v1/model").json()["version"]
    # Paused, the fresh learner publishes the base and nothing after it before the restart's
    # answer is read (it learned from the replayed rows, and the answer said version + 2).
    client.post("/v1/learner", json={"enabled": False}, headers=AUTH)
    replaying, go_on = threading.Event(), threading.Event()
    real_replay = svc.learner._feed.replay

    def slow_replay(*args: Any) -> Any:
        replaying.set()
        assert go_on.wait(60)
        return real_replay(*args)

    monkeypatch.setattr(svc.learner._feed, "replay", slow_replay)
    answers: list[Any] = []
    restart = threading.Thread(target=lambda: answers.append(
        client.post("/v1/learner", json={"restart": True}, headers=AUTH)))
    restart.start()
    try:
        assert replaying.wait(60)
        assert client.get("/v1/model").json()["version"] == failed_version
        why = "starting again after a failure and replays the log"
        assert_masks_refused(client, why)
        ready = client.get("/health/ready")
        assert ready.status_code == 503 and why in ready.json()["reason"]
    finally:
        go_on.set()
        restart.join(60)
    assert answers[0].status_code == 200, answers[0].text
    assert answers[0].json()["model_version"] == failed_version + 1  # the base, published
    assert client.post("/v1/mask", json=MASK_QUERY).status_code == 200
    assert client.get("/health/ready").status_code == 200


def test_2_8_after_a_restart_the_base_serves_and_a_checkpoint_holds_what_serves(
        make_client: Callable[..., TestClient]) -> None:
    # The fresh learner holds the base's weights: before, the failed run's last version
    # kept serving, and a checkpoint written next held the base's weights under its number.
    from trainer.checkpoint import load_checkpoint

    client = make_client(updates_per_transition=2.0)
    client.post("/v1/transitions", json=transitions(40), headers=AUTH)
    wait_until(lambda: client.get("/v1/model").json()["updates"] > 0)
    _fail(client)
    failed_version = client.get("/v1/model").json()["version"]
    client.post("/v1/learner", json={"enabled": False}, headers=AUTH)  # nothing moves now
    r = client.post("/v1/learner", json={"restart": True}, headers=AUTH)
    assert r.status_code == 200 and r.json()["model_version"] == failed_version + 1, r.text
    model = client.get("/v1/model").json()
    assert (model["version"], model["updates"]) == (failed_version + 1, 0)
    written = client.post("/v1/checkpoints", json={"name": "after-restart"}, headers=AUTH)
    assert written.status_code == 201
    assert written.json()["model_version"] == client.get("/v1/model").json()["version"]
    states = np.random.default_rng(5).uniform([-0.3, -2.0], [0.3, 2.0], (32, 2))
    served = client.post("/v1/masks", json={"states": states.tolist(),
                                            "location": "Upright"}).json()
    est = load_checkpoint(client.app.state.svc.settings.data_dir / written.json()["path"]
                          ).estimator()
    np.testing.assert_array_equal(np.asarray(served["safety"], dtype=np.float32),
                                  est.safety_values(states, "Upright"))


def test_2_9_a_reload_that_fails_to_publish_never_takes_effect(
        make_client: Callable[..., TestClient], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Before, the learner took the new base before publishing it: a reload answered "not
    # loaded" served the new checkpoint's online versions at its next publish.
    client = make_client()
    svc = client.app.state.svc
    make_checkpoint(svc.settings.data_dir / "checkpoints" / "other.safetensors", seed=7)
    start = client.get("/v1/model").json()
    real = svc.store.publish_checkpoint

    def fails_once(checkpoint: Any) -> Any:
        monkeypatch.setattr(svc.store, "publish_checkpoint", real)
        raise MemoryError("no room for the new snapshot")

    monkeypatch.setattr(svc.store, "publish_checkpoint", fails_once)
    r = client.post("/v1/model/reload", json={"name": "other"}, headers=AUTH)
    assert r.status_code == 503 and "still serving model version 1" in r.json()["detail"], r.text
    client.post("/v1/transitions", json=transitions(30), headers=AUTH)
    wait_until(lambda: client.get("/v1/model").json()["updates"] > 0)
    model = client.get("/v1/model").json()
    assert (model["base_sha256"], model["threshold"], model["vouched"]) == (
        start["base_sha256"], start["threshold"], True)
    assert client.get("/v1/learner").json()["state"] == "running"


def test_2_9_a_reload_the_learner_did_not_answer_in_time_is_withdrawn_or_said_to_go_on(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    # A 503 must say what became of the reload: one the learner never took is withdrawn
    # (the old model serves on, and nothing publishes later), one it was carrying out goes
    # on and publishes when done. Either way the learner keeps running.
    import threading

    from service.routes import common

    client = make_client()
    learner = client.app.state.svc.learner
    client.post("/v1/transitions", json=transitions(10), headers=AUTH)
    assert client.post("/v1/checkpoints", json={"name": "next"}, headers=AUTH).status_code == 201
    assert learner.wait_idle(60)
    version = client.get("/v1/model").json()["version"]
    monkeypatch.setattr(common, "LEARNER_TIMEOUT_S", 0.3)

    # 1. The learner is busy (held in a training step): the reload is never taken.
    hold, held, release = threading.Event(), threading.Event(), threading.Event()
    real_train = learner._train

    def busy_train() -> bool:
        if hold.is_set():
            held.set()
            release.wait(30)
        return real_train()

    learner._train = busy_train
    hold.set()
    client.post("/v1/transitions", json=transitions(5, seed=1), headers=AUTH)
    assert held.wait(30)
    r = client.post("/v1/model/reload", json={"name": "next"}, headers=AUTH)
    assert r.status_code == 503, r.text
    said = r.json()["detail"]
    assert f"checkpoint not loaded, still serving model version {version}" in said, said
    assert "did not take the reload" in said, said
    hold.clear()
    release.set()
    assert learner.wait_idle(60)
    status = client.get("/v1/learner").json()
    assert status["state"] == "running" and status["last_error"] is None, status
    model = client.get("/v1/model").json()
    assert model["base_checkpoint"] != "checkpoints/next.safetensors"  # never loaded

    # 2. The learner takes the reload and is slow to load it: it goes on, and says so.
    loading, release_load = threading.Event(), threading.Event()
    real_load = learner._load

    def slow_load(checkpoint: Any, reader: Any, publish: bool) -> Any:
        if publish:
            loading.set()
            release_load.wait(30)
        return real_load(checkpoint, reader, publish)

    learner._load = slow_load
    # The (nice) learner may not take the command within a short wait on a busy machine;
    # such an attempt is withdrawn (part 1: it leaves nothing behind), so ask again until
    # one is taken. The load itself is held until released, so that wait runs out.
    monkeypatch.setattr(common, "LEARNER_TIMEOUT_S", 0.5)
    before = client.get("/v1/model").json()["version"]
    for _ in range(40):
        r = client.post("/v1/model/reload", json={"name": "next"}, headers=AUTH)
        assert r.status_code == 503, r.text
        if "did not take the reload" not in r.json()["detail"]:
            break
        assert not loading.is_set()  # withdrawn: it never ran
    assert loading.is_set(), r.text
    said = r.json()["detail"]
    assert "did not finish the reload" in said and "goes on" in said, said
    release_load.set()
    wait_until(lambda: client.get("/v1/model").json()["version"] > before, 60)
    model = client.get("/v1/model").json()
    assert model["base_checkpoint"] == "checkpoints/next.safetensors"
    assert learner.wait_idle(60)
    status = client.get("/v1/learner").json()
    assert status["state"] == "running" and status["last_error"] is None, status


def test_2_9_a_command_handed_to_a_learner_on_its_way_out_is_refused_at_once(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch,
        tmp_path: Path) -> None:
    # The learner may leave (the service closing, a failure) after a command looked at it
    # and before the command is answered: the command is refused when the learner leaves,
    # not left to its caller's timeout, and one that comes later is refused at once.
    import threading

    from service.learner import LearnerNotRunning

    client = make_client()
    learner = client.app.state.svc.learner
    leaving, go_on = threading.Event(), threading.Event()
    real_leave = learner._leave

    def held_leave(outcome: str) -> None:
        leaving.set()
        assert go_on.wait(30)
        real_leave(outcome)

    monkeypatch.setattr(learner, "_leave", held_leave)
    stopper = threading.Thread(target=learner.stop)
    stopper.start()
    assert leaving.wait(30)  # out of its loop, not yet gone: it still looks alive
    assert learner.alive and learner.state == "running"
    queued = learner.rebase(learner._base)
    go_on.set()
    with pytest.raises(LearnerNotRunning, match="not running"):
        queued.result(timeout=10)
    stopper.join(30)
    assert not learner.alive and learner.state == "stopped"
    later = learner.export()
    assert later.done()
    with pytest.raises(LearnerNotRunning, match="state stopped"):
        later.result(timeout=0)

    # A command between its look at the learner and its place in the queue: the learner's
    # last look at the queue waits for it (it would end first, and the command would hang).
    learner = make_client(data_dir=tmp_path / "second").app.state.svc.learner
    commands, leaving = learner._commands, learner._leaving
    at_last_look = threading.Event()

    class Watched:  # the learner's lock, saying when its thread comes to take it
        def __enter__(self) -> bool:
            if threading.current_thread() is learner._thread:
                at_last_look.set()
            return leaving.__enter__()

        def __exit__(self, *exc: object) -> None:
            leaving.__exit__(*exc)

    class StopDuringPut:  # the queue, with the learner told to stop inside each put
        def put(self, cmd: Any) -> None:
            learner._stop.set()
            learner._wake.set()
            thread = learner._thread
            assert thread is not None
            # The thread ends here unless it waits for the put (was: a fixed 0.5 s join).
            wait_until(lambda: at_last_look.is_set() or not thread.is_alive(), timeout=10)
            commands.put(cmd)

        def __getattr__(self, name: str) -> Any:
            return getattr(commands, name)

    monkeypatch.setattr(learner, "_leaving", Watched())
    monkeypatch.setattr(learner, "_commands", StopDuringPut())
    caught = learner.rebase(learner._base)
    with pytest.raises(LearnerNotRunning, match="not running"):
        caught.result(timeout=10)


@pytest.mark.parametrize("harm", ["delete", "replace", "truncate", "delete-wal"])
def test_7_8_a_log_file_removed_under_the_service_is_no_longer_acknowledged(
        make_client: Callable[..., TestClient], tmp_path: Path, harm: str) -> None:
    # SQLite writes on through its open descriptors: after an operator deletes, replaces
    # or cuts the log's file (or its WAL), rows would be acknowledged into nothing and
    # gone at the next start. The writer notices, refuses every write from then on, and
    # the service is not ready and answers no mask.
    import os

    client = make_client()
    assert client.post("/v1/transitions", json=transitions(5), headers=AUTH).status_code == 200
    db = tmp_path / "data" / "transitions.sqlite3"
    target = db.with_name(db.name + "-wal") if harm == "delete-wal" else db
    if harm == "replace":
        os.replace(tmp_path / "data" / "log-identity.json", db)  # another file at its name
    elif harm == "truncate":
        os.truncate(db, 0)
    else:
        target.unlink()
    if harm == "delete":  # an idle writer looks too: readiness says so before any write
        wait_until(lambda: client.get("/health/ready").status_code == 503, timeout=10)
    r = client.post("/v1/transitions", json=transitions(5, seed=1), headers=AUTH)
    said = {"delete": "was deleted", "delete-wal": "was deleted",
            "replace": "was replaced", "truncate": "was cut to 0 bytes"}[harm]
    assert r.status_code == 503 and said in r.json()["detail"], r.text
    assert target.name in r.json()["detail"]
    ready = client.get("/health/ready")
    assert ready.status_code == 503 and "transition log is broken" in ready.json()["reason"]
    assert_masks_refused(client, said)
    r = client.post("/v1/transitions", json=transitions(5, seed=2), headers=AUTH)
    assert r.status_code == 503 and said in r.json()["detail"]  # for good, until a restart


def test_7_8_sqlite_maintenance_beside_the_service_breaks_nothing(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    # A backup tool's or an operator's checkpoint that truncates the WAL, and a VACUUM:
    # the files shrink, yet every acknowledged row is still read back through them.
    import sqlite3

    client = make_client()
    for k in range(3):
        assert client.post("/v1/transitions", json=transitions(200, seed=k),
                           headers=AUTH).status_code == 200
    other = sqlite3.connect(tmp_path / "data" / "transitions.sqlite3", isolation_level=None)
    other.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    other.execute("VACUUM")
    other.close()
    r = client.post("/v1/transitions", json=transitions(5, seed=9), headers=AUTH)
    assert r.status_code == 200 and r.json()["last_seq"] == 605, r.text
    assert client.get("/health/ready").status_code == 200
    assert client.post("/v1/mask", json=MASK_QUERY).status_code == 200


def test_7_8_a_full_disk_is_507_and_not_ready_until_writes_work(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch,
        tmp_path: Path) -> None:
    import errno
    import os
    import sqlite3

    from service.log_errors import LogError

    client = make_client()
    log = client.app.state.svc.log
    real_insert, real_chore = log._insert, log._chore

    def full(conn: Any, rows: Any) -> None:
        raise sqlite3.OperationalError("database or disk is full")

    def full_probe(chore: Any) -> None:  # the write probes meet the full disk too
        if not chore.probe:
            return real_chore(chore)
        e = sqlite3.OperationalError("database or disk is full")
        log._failed(e, chore.size, probe=True)
        chore.future.set_exception(LogError(str(e), True))

    monkeypatch.setattr(log, "_insert", full)
    monkeypatch.setattr(log, "_chore", full_probe)
    r = client.post("/v1/transitions", json=transitions(5), headers=AUTH)
    assert r.status_code == 507 and "disk is full" in r.json()["detail"], r.text
    ready = client.get("/health/ready")
    assert ready.status_code == 503 and "transition log" in ready.json()["reason"]
    assert metric(client, "safety_estimator_log_write_failing") == 1
    assert metric(client, "safety_estimator_log_write_failures_total") >= 1
    # Falls go unrecorded now: mask queries are refused, on every route, with the reason.
    assert_masks_refused(client, "writes to the transition log fail: no space left")
    monkeypatch.setattr(log, "_insert", real_insert)
    monkeypatch.undo()
    # Room again, and nobody asks: the writer's own probe sees it, and the first mask
    # query after it is answered.
    wait_until(lambda: log.write_error is None, timeout=10)
    assert client.post("/v1/mask", json=MASK_QUERY).status_code == 200
    assert client.get("/health/ready").status_code == 200  # the probe write worked
    # POST /v1/checkpoints on a full disk: 507, and the file written before is intact.
    assert client.post("/v1/checkpoints", json={"name": "c"}, headers=AUTH).status_code == 201
    folder = tmp_path / "data" / "checkpoints"
    before = (folder / "c.safetensors").read_bytes()

    def no_space(fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr("trainer.checkpoint.os.fsync", no_space)
    r = client.post("/v1/checkpoints", json={"name": "c", "overwrite": True}, headers=AUTH)
    assert r.status_code == 507 and r.headers["content-type"] == "application/problem+json"
    assert (folder / "c.safetensors").read_bytes() == before
    assert sorted(p.name for p in folder.iterdir()) == ["c.safetensors"]  # no temporary left


def test_7_8_a_start_on_a_full_disk_is_not_ready_until_writes_work(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    # What failed before a restart is not on disk: before, a start there said ready and
    # vouched for masks until the next batch failed.
    from service.testing import cap_log_pages
    from service.transition_log import TransitionLog

    real_open = TransitionLog.open

    def open_full(self: TransitionLog) -> None:
        real_open(self)
        cap_log_pages(self, 4)  # a batch no longer fits, as on an almost full disk

    monkeypatch.setattr(TransitionLog, "open", open_full)
    client = make_client()
    ready = client.get("/health/ready")
    assert ready.status_code == 503 and "no space left" in ready.json()["reason"], ready.text
    assert_masks_refused(client, "writes to the transition log fail: no space left")
    cap_log_pages(client.app.state.svc.log, None)  # room again: the writer's probes see it
    wait_until(lambda: client.get("/health/ready").status_code == 200, timeout=10)
    assert client.post("/v1/mask", json=MASK_QUERY).status_code == 200


def test_7_a_client_that_hangs_up_mid_body_is_no_server_error(checkpoint: Path,
                                                              tmp_path: Path) -> None:
    import socket
    import time
    import urllib.request

    from service.testing import ServerProcess

    with ServerProcess(checkpoint, tmp_path / "data",
                       env={"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN}, preloaded=True) as server:
        for path in ("/v1/transitions", "/v1/mask", "/v1/model/reload"):
            s = socket.create_connection(("127.0.0.1", server.port))
            s.sendall(f"POST {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                      "Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n[{".encode())
            time.sleep(0.2)
            s.close()
        deadline = time.monotonic() + 30
        text = ""
        while time.monotonic() < deadline:
            with urllib.request.urlopen(server.url + "/metrics") as r:
                text = r.read().decode()
            if text.count('status="499"') >= 3:
                break
            time.sleep(0.1)
        assert text.count('status="499"') >= 3, text
        assert 'status="500"' not in text
        assert "Traceback" not in server.log() and "ERROR" not in server.log()


def test_7_a_body_that_stops_arriving_is_408_and_one_that_trickles_in_is_answered(
        checkpoint: Path, tmp_path: Path) -> None:
    import socket
    import time
    import urllib.request
    from concurrent.futures import ThreadPoolExecutor

    from service.testing import ServerProcess

    def exchange(port: int, path: str, pieces: list[bytes], length: int) -> bytes:
        with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
            s.sendall(f"POST {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                      f"Content-Type: application/json\r\nContent-Length: {length}\r\n"
                      "Connection: close\r\n\r\n".encode())
            for piece in pieces:
                s.sendall(piece)
                time.sleep(0.2)  # separate receives, each well inside the deadline
            out = b""
            while chunk := s.recv(65536):  # the server closes the connection
                out += chunk
            return out

    mask = b'{"state": [0.1, 0.2], "location": "Upright"}'
    with ServerProcess(checkpoint, tmp_path / "data",
                       env={"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN,
                            "SAFETY_ESTIMATOR_BODY_TIMEOUT_S": "1.5"}, preloaded=True) as server:
        # The mask app and a router route: a body a third sent, then nothing (both at once:
        # each waits out the deadline).
        with ThreadPoolExecutor(2) as pool:
            replies = list(pool.map(lambda path: exchange(server.port, path, [b'{"state": [0.'],
                                                          1000), ("/v1/mask", "/v1/transitions")))
        for reply in replies:
            head, _, body = reply.partition(b"\r\n\r\n")
            assert head.startswith(b"HTTP/1.1 408"), reply
            assert b"application/problem+json" in head
            assert b"SAFETY_ESTIMATOR_BODY_TIMEOUT_S" in body and b"1.5 s" in body
        # The same deadline does not cut a body that arrives in pieces in time.
        reply = exchange(server.port, "/v1/mask", [mask[:10], mask[10:30], mask[30:]], len(mask))
        assert reply.startswith(b"HTTP/1.1 200"), reply
        assert b'"out_of_domain":false' in reply
        with urllib.request.urlopen(server.url + "/metrics") as r:
            text = r.read().decode()
        timed_out = {line.split("{")[1].split("}")[0]: float(line.rsplit(" ", 1)[1])
                     for line in text.splitlines()
                     if line.startswith("safety_estimator_http_requests_total{")
                     and 'status="408"' in line}
        assert sorted(timed_out.values()) == [1.0, 1.0], timed_out  # one per route
        assert 'status="500"' not in text
        assert "Traceback" not in server.log() and "ERROR" not in server.log()


# ------------------------------------------------------------------ 3. the log's identity


def test_3_an_emptied_or_replaced_log_refuses_to_start(make_client: Callable[..., TestClient],
                                                       tmp_path: Path) -> None:
    from service.state import StartupError

    data = tmp_path / "data"
    client = make_client()
    assert client.post("/v1/transitions", json=transitions(7), headers=AUTH).json()["last_seq"] == 7
    log_id = client.app.state.svc.log.log_id
    client.__exit__(None, None, None)
    db = data / "transitions.sqlite3"
    saved = db.read_bytes()
    for damage in ("truncate", "delete"):
        if damage == "truncate":
            db.write_bytes(b"")
        else:
            db.unlink()
        for suffix in ("-wal", "-shm"):
            (data / f"transitions.sqlite3{suffix}").unlink(missing_ok=True)
        with pytest.raises(StartupError, match=f"ACCEPT_LOST_LOG={log_id}") as e:
            make_client()
        assert "up to sequence number 7" in str(e.value)
        # Refused, the data dir is as it was found: no new log beside the operator's restore.
        assert sorted(p.name for p in data.glob("transitions.sqlite3*")) == (
            ["transitions.sqlite3"] if damage == "truncate" else [])
        assert damage == "delete" or db.stat().st_size == 0
        with pytest.raises(StartupError):  # still refused: the record did not move
            make_client()
    # Restored, it starts as before.
    db.unlink(missing_ok=True)
    db.write_bytes(saved)
    client = make_client()
    assert client.get("/v1/learner").json()["transitions_logged"] == 7
    client.__exit__(None, None, None)
    # Accepting the loss by name: a new log whose numbers continue above the lost ones.
    db.write_bytes(b"")
    with pytest.raises(StartupError):
        make_client(accept_lost_log="some-other-log")
    client = make_client(accept_lost_log=log_id)
    ack = client.post("/v1/transitions", json=transitions(2), headers=AUTH).json()
    assert ack["first_seq"] > 7
    client.__exit__(None, None, None)
    client = make_client()  # and the new log is its own record from now on
    assert client.post("/v1/transitions", json=transitions(1, 5), headers=AUTH
                       ).json()["first_seq"] == ack["last_seq"] + 1


@pytest.mark.parametrize("damage", [{"reserved_seq": "x"}, {"lost": 5}, {"lost": [5]},
                                    {"last_seq": True}, {"last_seq": -1}, {"log_id": 3}])
def test_3_a_damaged_identity_record_is_refused_by_name(
        make_client: Callable[..., TestClient], tmp_path: Path, damage: dict) -> None:
    from service.state import StartupError

    client = make_client()
    client.post("/v1/transitions", json=transitions(3), headers=AUTH)
    client.__exit__(None, None, None)
    record = tmp_path / "data" / "log-identity.json"
    record.write_text(json.dumps({**json.loads(record.read_text()), **damage}))
    with pytest.raises(StartupError, match="not a log identity record"):
        make_client()


# ------------------------------------------------------------------ 12. versions


def test_12_a_written_checkpoint_is_the_version_it_reports(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    client = make_client(publish_every=100_000)  # updates stay unpublished
    client.post("/v1/transitions", json=transitions(60), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["updates"] >= 60)
    written = client.post("/v1/checkpoints", json={"name": "v"}, headers=AUTH).json()
    served = client.get("/v1/model").json()["version"]
    assert written["model_version"] == served > 1
    states = [[0.05, -0.2], [0.2, 1.0], [-0.3, -1.5], [0.0, 0.0]]
    answer = client.post("/v1/masks", json={"states": states, "location": "Upright"}).json()
    assert answer["model_version"] == written["model_version"]
    local = load_estimator(tmp_path / "data" / written["path"]).query(np.array(states),
                                                                      "Upright")
    np.testing.assert_array_equal(np.array(answer["safety"], dtype=np.float32), local.safety)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_12_weights_that_make_no_checkpoint_are_a_409_that_says_why(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    # Online weights whose float32 sums overflow (finite each): the written file would
    # serve NaN and learn nothing. Refused before the disk is touched, named as the API
    # names files (no path of the machine), and the service goes on.
    from service.testing import overflowing_layers, random_layers
    from trainer.checkpoint import Provenance, save_checkpoint
    from trainer.system import pendulum_spec

    spec = pendulum_spec()
    layers = random_layers(spec)
    base = tmp_path / "relu.safetensors"
    save_checkpoint(base, spec, layers, "relu", -0.8, Provenance(command="test"))
    import concurrent.futures
    import dataclasses

    client = make_client(checkpoint=base)
    learner = client.app.state.svc.learner
    # What the learner hands the route, with such weights (the export of a version that
    # serves them; the route's check, not the learner's, is what this test is about).
    bad = dataclasses.replace(learner.export().result(10),
                              layers=overflowing_layers(spec, layers), calibration=None)
    handed: concurrent.futures.Future[Any] = concurrent.futures.Future()
    handed.set_result(bad)
    learner.export = lambda: handed
    r = client.post("/v1/checkpoints", json={"name": "bad"}, headers=AUTH)
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert detail.startswith("checkpoint not written: checkpoints/bad.safetensors: the "
                             "network's output is not finite"), detail
    assert str(tmp_path) not in detail and "earlier files are intact" in detail
    assert not (tmp_path / "data" / "checkpoints" / "bad.safetensors").exists()
    assert client.get("/health/ready").status_code == 200


def test_a_link_in_the_data_dir_is_named_where_it_is(tmp_path: Path) -> None:
    from service.checkpoint_files import display_name
    from service.settings import Settings

    data = tmp_path / "data"
    (data / "checkpoints").mkdir(parents=True)
    outside = tmp_path / "elsewhere.safetensors"
    outside.write_bytes(b"")
    link = data / "checkpoints" / "link.safetensors"
    link.symlink_to(outside)
    settings = Settings(data_dir=data)
    assert display_name(link, settings) == "checkpoints/link.safetensors"
    assert display_name(outside, settings) == "start:elsewhere.safetensors"
    assert display_name(data / "checkpoints" / "x.safetensors", settings) == \
        "checkpoints/x.safetensors"
    loop = data / "checkpoints" / "loop.safetensors"
    loop.symlink_to(loop)  # resolving it fails: named where it is all the same
    assert display_name(loop, settings) == "checkpoints/loop.safetensors"
    # The bundled checkpoint keeps its reload name, even inside the data dir.
    from trainer.checkpoint import default_checkpoint_path

    bundled = default_checkpoint_path()
    assert display_name(bundled, Settings(data_dir=bundled.parent.parent)) == "bundled:default"


def test_4_the_start_checkpoint_reloads_as_it_started_also_through_a_link(
        make_client: Callable[..., TestClient], checkpoint: Path, tmp_path: Path) -> None:
    # The operator names the start checkpoint (a Kubernetes ConfigMap or Secret mount is a
    # link; so is `ln -sfn model-v3.safetensors current.safetensors`): a reload of it with
    # no name reads what the link points at now, as the start did, under the same size limit.
    import os
    import shutil

    v1, v2 = tmp_path / "v1.safetensors", tmp_path / "v2.safetensors"
    shutil.copyfile(checkpoint, v1)
    make_checkpoint(v2, seed=1, vouched=True)
    link = tmp_path / "current.safetensors"
    link.symlink_to(v1)
    client = make_client(checkpoint=link)
    before = client.get("/v1/model").json()["base_sha256"]
    tmp = tmp_path / "next.safetensors"
    tmp.symlink_to(v2)
    os.replace(tmp, link)  # the link swapped at once, as `ln -sfn` and ConfigMaps do
    r = client.post("/v1/model/reload", json={}, headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["base_sha256"] not in (None, before)


def test_4_a_start_checkpoint_over_the_size_limit_refuses_the_start(
        checkpoint: Path, tmp_path: Path) -> None:
    # Served at the start but refused by every reload of the same file, it could never be
    # reloaded after a learner restart or a reload of another: one limit, said at the start.
    from service.app import create_app
    from service.settings import Settings
    from service.state import StartupError

    size = checkpoint.stat().st_size
    settings = Settings(checkpoint=checkpoint, data_dir=tmp_path / "data",
                        max_checkpoint_bytes=max(1024, size - 1), gc_freeze=False)
    with pytest.raises(StartupError, match=f"{size} bytes, over the limit .*"
                                           "MAX_CHECKPOINT_BYTES"), \
            TestClient(create_app(settings)):
        pass


def test_a_checkpoints_folder_that_is_a_file_is_a_503_saying_so_not_a_name_taken(
        checkpoint: Path, tmp_path: Path) -> None:
    # mkdir's FileExistsError for the folder was read as the file's name taken: 409
    # "checkpoint 'mine.safetensors' exists" for a name nothing had, with overwrite too.
    from service.client import SafetyClient, ServiceError
    from service.testing import ServerProcess

    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "checkpoints").write_text("not a folder")
    with ServerProcess(checkpoint, tmp_path / "data", preloaded=True,
                       env={"SAFETY_ESTIMATOR_WRITE_TOKEN": "t0ken"}) as server, \
            SafetyClient(server.url, token="t0ken", retries=0) as client:
        for overwrite in (False, True):
            with pytest.raises(ServiceError) as info:
                client.write_checkpoint("mine", overwrite=overwrite)
            assert info.value.status == 503, (info.value.status, info.value.detail)
            assert "checkpoints/ is a file, not a folder" in str(info.value.detail)
        assert (tmp_path / "data" / "checkpoints").read_text() == "not a folder"


def test_a_reload_not_read_in_time_is_a_503_to_send_again_and_the_model_keeps_serving(
        checkpoint: Path, tmp_path: Path) -> None:
    # A slow or hung disk is no fault of the request: it was a 422 on body.name, which says
    # "this name holds no checkpoint", and no client sends such a request again.
    from service.client import SafetyClient, ServiceError
    from service.testing import ServerProcess

    with ServerProcess(checkpoint, tmp_path / "data", preloaded=True,
                       env={"SAFETY_ESTIMATOR_WRITE_TOKEN": "t0ken",
                            "SAFETY_ESTIMATOR_RELOAD_TIMEOUT_S": "0.000001"}) as server, \
            SafetyClient(server.url, token="t0ken", retries=0) as client:
        with pytest.raises(ServiceError) as info:
            client.reload("bundled:default")
        assert info.value.status == 503, (info.value.status, info.value.detail)
        assert "not read within 1e-06 s (SAFETY_ESTIMATOR_RELOAD_TIMEOUT_S)" in str(
            info.value.detail) and "still serving model version 1" in str(info.value.detail)
        assert client.model()["version"] == 1


def test_a_learner_whose_buffers_do_not_fit_is_not_advised_a_restart(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    # LEARNER_BUFFER=10**12 had torch refuse 64 TB, and readiness advised POST /v1/learner
    # {"restart": true}, which allocates the same again.
    import service.learner

    def no_room(*args: Any) -> Any:
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: "
                           "can't allocate memory: you tried to allocate 64000000000000 bytes")

    monkeypatch.setattr(service.learner, "OnlineEstimator", no_room)
    client = make_client(learner_buffer=12_345)
    wait_until(lambda: client.get("/v1/learner").json()["state"] == "failed")
    ready = client.get("/health/ready")
    reason = ready.json()["reason"]
    assert ready.status_code == 503 and "can't allocate memory" in reason, reason
    assert "SAFETY_ESTIMATOR_LEARNER_BUFFER=12345" in reason
    # The minibatch too: allocated at each update, it may be what did not fit.
    assert "SAFETY_ESTIMATOR_LEARNER_BATCH=" in reason, reason
    assert "POST /v1/learner" not in reason and "start the service again" in reason


@pytest.mark.parametrize("code", ["EIO", "EACCES"])
def test_a_reload_the_server_cannot_read_is_its_503_and_the_model_keeps_serving(
        code: str, make_client: Callable[..., TestClient], checkpoint: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Before, a disk error or a file the service may not read was a 422 on body.name ("this
    # name holds no checkpoint"), though no other name would mend it. The module's `os`
    # stands in (as root no mode makes EACCES, and no test disk makes EIO).
    import errno
    import os
    import types

    import service.checkpoint_files as files

    client = make_client()
    folder = client.app.state.svc.settings.data_dir / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "good.safetensors").write_bytes(checkpoint.read_bytes())
    number = getattr(errno, code)

    def refused(*args: Any) -> Any:
        raise OSError(number, os.strerror(number))

    stand_in = types.SimpleNamespace(**{k: getattr(os, k) for k in dir(os)
                                        if not k.startswith("__")})
    setattr(stand_in, "read" if code == "EIO" else "open", refused)
    monkeypatch.setattr(files, "os", stand_in)
    r = client.post("/v1/model/reload", json={"name": "good"}, headers=AUTH)
    detail = r.json()["detail"]
    assert r.status_code == 503 and os.strerror(number) in detail, r.text
    assert "still serving model version 1" in detail and "the server's" in detail
    monkeypatch.undo()
    assert client.post("/v1/mask", json=MASK_QUERY).status_code == 200
    # A name that holds no file is still the request's.
    r = client.post("/v1/model/reload", json={"name": "missing"}, headers=AUTH)
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "name"], r.text


def test_a_linked_checkpoints_folder_is_followed_and_said_at_the_start(
        make_client: Callable[..., TestClient], tmp_path: Path,
        caplog: pytest.LogCaptureFixture) -> None:
    # Writes follow such a link out of the data dir; before, nothing said so, and a backup
    # or wipe of the data dir missed what it held.
    elsewhere = tmp_path / "volume"
    elsewhere.mkdir()
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "checkpoints").symlink_to(elsewhere)
    with caplog.at_level("WARNING", logger="service.state"):
        client = make_client()
    said = [r.getMessage() for r in caplog.records if "symbolic link" in r.getMessage()]
    assert said and "outside the data dir" in said[0] and str(elsewhere.resolve()) in said[0], said
    r = client.post("/v1/checkpoints", json={"name": "linked"}, headers=AUTH)
    assert r.status_code == 201 and r.json()["path"] == "checkpoints/linked.safetensors"
    assert (elsewhere / "linked.safetensors").is_file()


@pytest.mark.parametrize(("error", "advised", "not_advised"), [
    # A fresh start of the learner may mend an error of its own.
    (RuntimeError("the learner broke"), 'POST /v1/learner {"restart": true}', None),
    # It allocates the same buffers again: the start's settings must change.
    (RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate "
                  "64000000000000 bytes"), "SAFETY_ESTIMATOR_LEARNER_BUFFER=12345",
     "POST /v1/learner"),
])
def test_a_checkpoint_refused_by_a_failed_learner_names_what_mends_it(
        error: Exception, advised: str, not_advised: str | None,
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    # POST /v1/checkpoints said "restart the learner (POST /v1/learner)" whatever failed,
    # where readiness (`service.learner.way_out`) said a restart could not help.
    import service.learner

    def failing(*args: Any) -> Any:
        raise error

    monkeypatch.setattr(service.learner, "OnlineEstimator", failing)
    client = make_client(learner_buffer=12_345)
    wait_until(lambda: client.get("/v1/learner").json()["state"] == "failed")
    r = client.post("/v1/checkpoints", json={"name": "after-failure"}, headers=AUTH)
    detail = r.json()["detail"]
    assert r.status_code == 503 and detail.startswith("checkpoint not written: "), r.text
    assert advised in detail, detail
    assert not_advised is None or not_advised not in detail, detail
    # The same way out as readiness says.
    assert client.get("/health/ready").json()["reason"].endswith(
        f"({detail.rsplit('; ', 1)[1]})")
