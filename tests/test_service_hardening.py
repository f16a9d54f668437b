"""Issue 10's defects, one test (or a few) each: every one failed before its fix.

Fail closed, quarantine, the log's identity, bounded reload, no absolute paths,
WebSocket robustness, no false 5xx, readiness, content type, one error shape,
slow clients, checkpoint versions.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.testing import make_checkpoint, pendulum_transitions
from trainer.checkpoint import default_checkpoint_path, load_estimator

TOKEN = "write-secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GLITCHES = [[100.0, 0.0], [1e6, 0.0], [3.4e38, -3.4e38], [0.5, 0.0], [0.0, 9.0]]
"""States a sensor glitch may send as "Upright": each is out of the bundled model's domain."""


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ck") / "base.safetensors"
    make_checkpoint(path, seed=0)
    return path


@pytest.fixture
def make_client(checkpoint: Path, tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    clients: list[TestClient] = []

    def make(**overrides: Any) -> TestClient:
        values: dict[str, Any] = {"checkpoint": checkpoint, "data_dir": tmp_path / "data",
                                  "write_token": TOKEN, "publish_every": 5}
        values.update(overrides)
        client = TestClient(create_app(Settings(**values)))
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for c in clients:
        c.__exit__(None, None, None)


def transitions(n: int, seed: int = 0) -> list[dict[str, Any]]:
    t = pendulum_transitions(n, seed)
    names = ["Upright", "Fallen"]
    return [{"state": t["states"][i].tolist(), "location": names[t["locations"][i]],
             "action": int(t["actions"][i]), "next_state": t["next_states"][i].tolist(),
             "next_location": names[t["next_locations"][i]]} for i in range(n)]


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
    assert "Upright" in client.post("/v1/mask", json={"state": [0.5, 0.0],
                                                      "location": "Upright"}).json()["reason"]
    # In the domain nothing changes: [0.5, 0] is a fine Fallen state.
    fallen = client.post("/v1/mask", json={"state": [0.5, 0.0], "location": "Fallen"}).json()
    assert fallen["out_of_domain"] is False and fallen["reason"] is None
    # A batch: only the glitched rows are blocked, and they are counted.
    states = [[0.05, -0.2], *GLITCHES]
    many = client.post("/v1/masks", json={"states": states, "location": "Upright"}).json()
    assert many["out_of_domain"] == [False] + [True] * len(GLITCHES)
    assert all(many["mask"][i] == [0, 0] for i in range(1, len(states)))
    local = est.query(np.array(states), "Upright")
    np.testing.assert_array_equal(np.array(many["safety"], dtype=np.float32), local.safety)
    assert list(local.reasons or ()) == many["reason"]
    assert metric(client, "safety_estimator_mask_out_of_domain_total") == 2 * len(GLITCHES) + 2


def test_1_out_of_domain_can_be_refused_and_never_enters_the_log(
        make_client: Callable[..., TestClient]) -> None:
    client = make_client(out_of_domain="reject")
    r = client.post("/v1/mask", json={"state": [100.0, 0.0], "location": "Upright"})
    assert r.status_code == 422
    assert r.json()["errors"][0]["loc"] == ["body", "state"]
    r = client.post("/v1/masks", json={"states": [[0.0, 0.0], [0.5, 0.0]],
                                       "location": "Upright"})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "states", 1]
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
           '{"a": ' * 2000 + "1" + "}" * 2000, "not json", "3"]
    with client.websocket_connect("/v1/stream") as ws:
        for i, text in enumerate(bad):
            ws.send_text(text)
            reply = ws.receive_json()
            assert reply["type"] == "error" and reply["status"] == 422, (i, reply)
            assert isinstance(reply["detail"], str) and reply["errors"][0]["loc"][0] == "message"
            ws.send_text('{"type": "mask", "id": 7, "state": [0, 0], "location": "Upright"}')
            assert ws.receive_json()["id"] == 7  # still open


# ------------------------------------------------------------------ 9. content type


def test_9_mask_routes_require_json(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    body = b'{"state": [0.0, 0.0], "location": "Upright"}'
    for kind in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data"):
        for path in ("/v1/mask", "/v1/masks"):
            r = client.post(path, content=body, headers={"content-type": kind})
            assert r.status_code == 415, (path, kind, r.text)
            assert r.headers["content-type"] == "application/problem+json"
    for kind in ("application/json", "application/json; charset=utf-8"):
        assert client.post("/v1/mask", content=body, headers={"content-type": kind}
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
    # 404 and 405 too.
    r = client.get("/v1/nothing")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    # OPTIONS and 405 list every method of the path.
    r = client.options("/v1/learner")
    assert r.status_code == 204 and r.headers["allow"] == "GET, OPTIONS, POST"
    assert client.delete("/v1/learner").headers["allow"] == "GET, OPTIONS, POST"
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
    for item in spec["paths"].values():
        for op in item.values():
            for status, resp in op["responses"].items():
                if status[0] in "45":
                    assert list(resp["content"]) == ["application/problem+json"], (op, status)
    assert spec["paths"]["/v1/mask"]["post"]["responses"]["415"]
    # With a read token the reads declare it.
    guarded = make_client(read_token="reader", data_dir=client.app.state.settings.data_dir.parent
                          / "d2").get("/openapi.json", headers={"authorization": "Bearer reader"})
    op = guarded.json()["paths"]["/v1/model"]["get"]
    assert op["security"] == [{"HTTPBearer": []}] and "401" in op["responses"]


# ------------------------------------------------------------------ 11. slow clients


def test_11_half_sent_headers_are_closed(checkpoint: Path, tmp_path: Path) -> None:
    import socket
    import time

    from service.testing import ServerProcess

    with ServerProcess(checkpoint, tmp_path / "data",
                       env={"SAFETY_ESTIMATOR_HEADER_TIMEOUT_S": "1"}) as server:
        socks = []
        for i in range(40):
            s = socket.create_connection(("127.0.0.1", server.port), timeout=30)
            if i % 2:
                s.sendall(b"POST /v1/mask HTTP/1.1\r\nHost: x\r\nContent-Le")
            socks.append(s)
        deadline = time.monotonic() + 60  # a bound on waiting, not a timing assertion
        open_ = set(range(len(socks)))
        while open_ and time.monotonic() < deadline:
            for i in list(open_):
                socks[i].settimeout(0.2)
                try:
                    if socks[i].recv(1) == b"":
                        open_.discard(i)  # closed by the server
                except TimeoutError:
                    pass
        for s in socks:
            s.close()
        assert not open_, f"{len(open_)} half-open connections still held"
        # A normal client is unaffected.
        import urllib.request
        with urllib.request.urlopen(server.url + "/health/ready") as r:
            assert r.status == 200
