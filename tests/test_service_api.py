"""The HTTP API through FastAPI's TestClient: every route, bad input, auth, idempotency."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.schemas import LearnerStatus, MaskResult, MasksResult, ModelInfo, TransitionAck
from service.settings import Settings
from service.testing import WRITE_TOKEN, make_checkpoint, wait_until
from service.testing import pendulum_wire as transitions
from service.validation import BadInput
from trainer.checkpoint import load_checkpoint

TOKEN = WRITE_TOKEN  # what the shared `make_client` fixture (conftest) configures
AUTH = {"Authorization": f"Bearer {TOKEN}"}




@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client()


# --------------------------------------------------------------------------- health, model


def test_health_and_model(client: TestClient, checkpoint: Path) -> None:
    assert client.get("/health/live").json() == {"status": "live"}
    assert client.get("/health/ready").json() == {"status": "ready", "model_version": 1}
    for probe in ("/health/live", "/health/ready"):  # HEAD, as some balancers probe
        r = client.head(probe)
        assert r.status_code == 200 and r.content == b"", probe
    info = ModelInfo.model_validate(client.get("/v1/model").json())
    ck = load_checkpoint(checkpoint)
    assert info.version == 1 and info.base_sha256 == ck.sha256
    assert info.state_names == ["theta", "omega"]
    assert info.actions == ["push_left", "push_right"]
    assert [(loc.name, loc.output) for loc in info.locations] == [("Upright", 1), ("Fallen", -1)]
    assert info.threshold == pytest.approx(-0.8) and info.provenance["variant"] == "double"


def test_openapi_documents_every_route(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    paths = doc["paths"]
    for path in ("/v1/mask", "/v1/masks", "/v1/transitions", "/v1/transitions/forget",
                 "/v1/model", "/v1/model/reload", "/v1/checkpoints", "/v1/learner",
                 "/health/live", "/health/ready", "/metrics"):
        assert path in paths, path
    assert "MaskQuery" in doc["components"]["schemas"]
    assert doc["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    assert "security" not in paths["/v1/mask"]["post"]  # reads are open in this app
    assert paths["/v1/transitions"]["post"]["security"] == [{"HTTPBearer": []}]
    assert "TransitionIn" in doc["components"]["schemas"]
    body = paths["/v1/transitions"]["post"]["requestBody"]["content"]
    assert {"application/json", "application/x-ndjson"} <= set(body)
    assert paths["/v1/mask"]["post"]["responses"]["200"]["content"]["application/json"][
        "schema"] == {"$ref": "#/components/schemas/MaskResult"}
    for probe in ("/health/live", "/health/ready"):  # HEAD answers carry no body
        head = paths[probe]["head"]["responses"]
        assert "200" in head and all("content" not in doc for doc in head.values()), head
        assert client.head(probe).content == b""
    assert "503" in paths["/health/ready"]["head"]["responses"]


# --------------------------------------------------------------------------- masks


def test_mask_matches_the_checkpoint(client: TestClient, checkpoint: Path) -> None:
    est = load_checkpoint(checkpoint).estimator()
    r = client.post("/v1/mask", json={"state": [0.1, -0.3], "location": "Upright"})
    assert r.status_code == 200
    m = MaskResult.model_validate(r.json())
    ref = est.query([[0.1, -0.3]], "Upright")
    # float32 values, written shortest: read back as float32, the same bits
    assert np.array_equal(np.float32(m.safety).view(np.uint32), ref.safety[0].view(np.uint32))
    assert m.mask == ref.mask[0].tolist() and m.model_version == 1
    assert m.fallback == int(ref.fallback[0]) and m.all_blocked == bool(ref.all_blocked[0])
    assert np.float32(m.state_value) == ref.state_value[0]
    assert m.threshold == pytest.approx(-0.8)
    assert m.vouched is load_checkpoint(checkpoint).vouches


def test_single_queries_of_one_loop_turn_share_one_forward_pass(
        make_client: Callable[..., TestClient], checkpoint: Path) -> None:
    # The queries that reach the loop together are answered by one pass (service.coalesce),
    # each as its state is answered alone, at its own threshold; a state refused as out of
    # domain is refused alone, and a request that gave up does not hold up the others.
    client = make_client(out_of_domain="reject")
    svc = client.app.state.svc
    est = load_checkpoint(checkpoint).estimator()
    rng = np.random.default_rng(4)
    states = rng.uniform([-0.3, -2.0], [0.3, 2.0], (40, 2))
    states[5, 0] = 0.5  # |theta| >= 0.35 at Upright: out of domain, as Fallen is
    taus = [None if i % 3 else 0.1 * (i % 7) - 0.3 for i in range(40)]
    queries = [svc.validator.mask(json.dumps(
        {"state": s.tolist(), "location": "Fallen" if i % 4 == 1 else "Upright",
         **({} if t is None else {"threshold": t})}).encode())
        for i, (s, t) in enumerate(zip(states, taus, strict=True))]

    async def together() -> tuple[list[Any], tuple[int, int]]:
        # Queries in one turn: company, so the first query of a turn waits for more.
        await asyncio.gather(*(svc.coalescer.answer(queries[0]) for _ in range(3)))
        before = svc.coalescer.passes, svc.coalescer.queries
        tasks = [asyncio.ensure_future(svc.coalescer.answer(q)) for q in queries]
        await asyncio.sleep(0)  # every task has joined the pass, which has not run yet
        tasks[7].cancel()
        answers = await asyncio.gather(*tasks, return_exceptions=True)
        return answers, (svc.coalescer.passes - before[0], svc.coalescer.queries - before[1])

    answers, (passes, answered) = client.portal.call(together)
    assert (passes, answered) == (1, 39)
    assert isinstance(answers[7], asyncio.CancelledError)
    refused = {5} | {i for i in range(40) if i % 4 == 1}  # Fallen is unsafe: out of domain
    for i, got in enumerate(answers):
        if i in refused:
            assert isinstance(got, BadInput)
            assert got.errors[0]["loc"] == ["body", "state"]
            assert got.errors[0]["type"] == "out_of_domain"
        if i in refused or i == 7:
            continue
        q = queries[i]
        ref = est.query(q.states, q.locations, q.threshold)
        assert got["safety"].view(np.uint32).tolist() == ref.safety[0].view(np.uint32).tolist()
        assert got["mask"] == ref.mask[0].tolist()
        assert got["threshold"] == (est.threshold if q.threshold is None else q.threshold)
        assert (got["fallback"], got["all_blocked"]) == (int(ref.fallback[0]),
                                                         bool(ref.all_blocked[0]))
        assert got["state_value"] == ref.state_value[0] and got["out_of_domain"] is False


def test_a_lone_client_pays_no_wait_for_company(make_client: Callable[..., TestClient]
                                                ) -> None:
    # Queries that come one per turn of the loop (a control loop) are answered at once;
    # several in one turn make the first query of the next turn wait one turn for more,
    # until a pass answers one query alone (QUIET_AFTER).
    from service.coalesce import QUIET_AFTER

    client = make_client()
    svc = client.app.state.svc
    query = svc.validator.mask(b'{"state": [0.1, 0.2], "location": "Upright"}')

    async def waited() -> bool:  # whether answering took a turn of the loop
        turned: list[bool] = []
        asyncio.get_running_loop().call_soon(turned.append, True)
        await svc.coalescer.answer(query)
        waited = bool(turned)
        await asyncio.sleep(0)  # the next query comes in a later turn
        await asyncio.sleep(0)
        return waited

    async def lone_then_company_then_lone() -> list[bool]:
        out = [await waited() for _ in range(3)]
        # The first of three is answered at once; the second sees company and waits,
        # and the third joins its pass: a pass with company.
        await asyncio.gather(*(svc.coalescer.answer(query) for _ in range(3)))
        out += [await waited() for _ in range(QUIET_AFTER + 2)]
        return out

    seen = client.portal.call(lone_then_company_then_lone)
    assert seen[:3] == [False] * 3  # a lone client from the start
    assert seen[3:3 + QUIET_AFTER] == [True] * QUIET_AFTER  # company was seen
    assert seen[-2:] == [False, False]  # and forgotten after QUIET_AFTER lone passes


def test_where_batches_change_answers_each_query_gets_its_own_pass(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    from trainer.estimator import Estimator

    monkeypatch.setattr(Estimator, "batch_invariant", lambda self: False)
    client = make_client()
    svc = client.app.state.svc
    assert not svc.snapshot().engine.batch_invariant
    queries = [svc.validator.mask(json.dumps({"state": [0.01 * i, 0.0],
                                              "location": "Upright"}).encode())
               for i in range(6)]

    async def together() -> list[Any]:
        return await asyncio.gather(*(svc.coalescer.answer(q) for q in queries))

    before = svc.coalescer.passes
    answers = client.portal.call(together)
    assert svc.coalescer.passes == before + 6 and len(answers) == 6


def test_threshold_override(client: TestClient) -> None:
    doc = {"state": [0.1, -0.3], "location": "Upright"}
    low = client.post("/v1/mask", json={**doc, "threshold": -1.0}).json()
    high = client.post("/v1/mask", json={**doc, "threshold": 1.0}).json()
    assert low["mask"] == [1, 1] and low["threshold"] == -1.0
    assert high["mask"] == [0, 0] and high["all_blocked"] is True
    assert high["fallback"] == max(range(2), key=lambda a: high["safety"][a])


@pytest.mark.parametrize("vouched", [True, False])
def test_an_answer_below_the_served_threshold_is_never_vouched_for(
        make_client: Callable[..., TestClient], tmp_path: Path, vouched: bool) -> None:
    # The calibration judged the served threshold (-0.8 here). A query's own lower one
    # allows actions nothing judged: never vouched, on every mask route, whether or not
    # the snapshot is (an uncalibrated one serves every action blocked, and a client's -1
    # opens them all). A higher one blocks more: vouched where it leaves an action allowed
    # at each state; where it blocks every action at a state the served one allows some at,
    # the answer hands out the fallback (the highest Q there), which the served mask may
    # block, so it is not.
    make_checkpoint(tmp_path / "ck.safetensors", vouched=vouched)
    client = make_client(checkpoint=tmp_path / "ck.safetensors")
    served = client.get("/v1/model").json()
    assert served["vouched"] is vouched and served["threshold"] == (-0.8 if vouched else 1.0)
    states = [[0.1, -0.3], [0.0, 0.2]]
    doc, many = {"state": states[0], "location": "Upright"}, {"states": states,
                                                              "location": "Upright"}
    safety = np.asarray(client.post("/v1/masks", json={**many, "threshold": -1.0}).json()[
        "safety"], dtype=np.float32)
    keeps = float(safety.max(axis=1).min()) - 1e-3  # both states keep their best action
    empties = float(safety.max()) + 1e-3  # every action blocked at both
    assert -0.8 < keeps < empties < 1.0 and (safety > -0.8).any(axis=1).all()
    for tau, says in ((None, vouched), (served["threshold"], vouched), (keeps, vouched),
                      (empties, False), (-0.8 - 1e-3, False), (-1.0, False)):
        extra = {} if tau is None else {"threshold": tau}
        one = client.post("/v1/mask", json={**doc, **extra}).json()
        both = client.post("/v1/masks", json={**many, **extra}).json()
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"type": "mask", "id": 1, **doc, **extra})
            streamed = ws.receive_json()
        assert (one["vouched"], both["vouched"], streamed["vouched"]) == (says,) * 3, tau
    # Single-state queries at other thresholds answered in one forward pass: each its own.
    svc = client.app.state.svc
    queries = [svc.validator.mask(json.dumps({**doc, **extra}).encode())
               for extra in ({}, {"threshold": -1.0}, {"threshold": keeps},
                             {"threshold": empties})]

    async def together() -> list[Any]:
        return await asyncio.gather(*(svc.coalescer.answer(q) for q in queries))

    before = svc.coalescer.passes
    answers = client.portal.call(together)
    assert svc.coalescer.passes - before < len(queries)  # some shared a pass
    assert [a["vouched"] for a in answers] == [vouched, False, vouched, False]


@pytest.mark.parametrize("record", ["failed", "none"])
def test_a_checkpoint_nothing_vouches_for_blocks_every_action(
        make_client: Callable[..., TestClient], tmp_path: Path, record: str,
        caplog: pytest.LogCaptureFixture) -> None:
    # Stored as files did before the rule: the training threshold beside a failed record;
    # or a threshold and no record at all (hand-written, untrained): nothing judged it.
    failed = make_checkpoint(tmp_path / "failed.safetensors", threshold=-0.8,
                             failed=record == "failed")
    state = [[0.1, -0.3]]
    open_mask = failed.estimator().with_margin(0.0, -0.8).query(state, "Upright").mask
    assert open_mask.any()  # what the stored threshold would allow
    assert failed.estimator().threshold == 1.0
    client = make_client(checkpoint=failed.path)
    model = client.get("/v1/model").json()
    assert model["threshold"] == 1.0 and model["vouched"] is False
    assert (model["calibration"] or {}).get("passed") is (False if record == "failed" else None)
    said = {"failed": "its calibration failed", "none": "it has no calibration record"}[record]
    assert f"nothing vouches for this checkpoint's mask ({said})" in caplog.text
    r = client.post("/v1/mask", json={"state": state[0], "location": "Upright"}).json()
    assert r["mask"] == [0, 0] and r["all_blocked"] is True and r["threshold"] == 1.0
    assert r["vouched"] is False  # the answer itself says why everything is blocked
    many = client.post("/v1/masks", json={"states": state, "location": "Upright"}).json()
    assert many["vouched"] is False and many["all_blocked"] == [True]
    # What the service writes of it serves what the service served: blocked.
    w = client.post("/v1/checkpoints", json={"name": "from-failed"}, headers=AUTH)
    assert w.status_code == 201, w.text
    assert load_checkpoint(tmp_path / "data" / w.json()["path"]).estimator().threshold == 1.0
    # Reloaded into a service that answers at -0.8, it is served blocked too.
    other = make_client(data_dir=tmp_path / "other")
    assert other.post("/v1/mask", json={"state": state[0], "location": "Upright"}
                      ).json()["threshold"] == pytest.approx(-0.8)
    (tmp_path / "other" / "checkpoints").mkdir(exist_ok=True)
    (tmp_path / "other" / "checkpoints" / "failed.safetensors").write_bytes(
        failed.path.read_bytes())
    r = other.post("/v1/model/reload", json={"name": "failed"}, headers=AUTH)
    assert r.status_code == 200, r.text
    r = other.post("/v1/mask", json={"state": state[0], "location": "Upright"}).json()
    assert r["mask"] == [0, 0] and r["threshold"] == 1.0


def test_masks_batch(client: TestClient) -> None:
    states = [[0.01 * i, 0.1 * i] for i in range(20)]
    r = client.post("/v1/masks", json={"states": states, "location": "Upright"})
    assert r.status_code == 200
    out = MasksResult.model_validate(r.json())
    assert out.count == 20 and len(out.mask) == 20 and len(out.safety[0]) == 2
    single = client.post("/v1/mask", json={"state": states[7], "location": "Upright"}).json()
    assert out.safety[7] == single["safety"]  # batch-invariant: bit for bit
    mixed = client.post("/v1/masks", json={"states": states[:2],
                                           "location": ["Upright", "Fallen"]}).json()
    fallen = client.post("/v1/mask", json={"state": states[1], "location": "Fallen"}).json()
    assert mixed["safety"][1] == fallen["safety"]


MASK_CASES: list[tuple[str, bytes, dict[str, str], int]] = [
    ("/v1/mask", b'{"state": [0.05, 0.1], "location": "Upright"}', {}, 200),
    ("/v1/mask", b'{"state": [0.05, 0.1], "location": "Upright", "threshold": 0.9}', {}, 200),
    ("/v1/masks", json.dumps({"states": [[0.1, 0.2], [0.3, -1.0]], "location": ["Upright",
                                                                             "Fallen"]}).encode(),
     {}, 200),
    ("/v1/mask", b'{"state": [0.05], "location": "Upright"}', {}, 422),
    ("/v1/masks", b'{"states": [[true, 0]], "location": "Upright"}', {}, 422),
    ("/v1/mask", b"not json", {}, 422),
    ("/v1/mask", b'{"state": [0.05, 0.1], "location": "Upright"}', {"authorization": "Bearer x"},
     200),
    ("/v1/masks", b'{"states": [[0.1, 0.2]], "location": "Upright"}' + b" " * 5000, {}, 413),
]


def test_mask_routes_have_one_implementation(make_client: Callable[..., TestClient],
                                             tmp_path: Path) -> None:
    # The mask app answers every request to its paths, errors included; the router has no
    # route there, the OpenAPI document has them, and the request metrics count them.
    from service.routes.mask import ENDPOINTS

    for read_token in (None, "reader"):
        c = make_client(read_token=read_token, max_body_bytes=4096,
                        data_dir=tmp_path / f"d-{read_token}")
        assert not {getattr(r, "path", None) for r in c.app.routes} & set(ENDPOINTS)
        assert set(ENDPOINTS) <= set(c.get("/openapi.json", headers={
            "authorization": "Bearer reader"}).json()["paths"])
        answered = 0
        for path, body, headers, status in MASK_CASES:
            for auth in ({}, {"authorization": "Bearer reader"}):
                r = c.post(path, content=body, headers={"content-type": "application/json",
                                                        **headers, **auth})
                refused = read_token is not None and not auth and status != 413
                assert r.status_code == (401 if refused else status), (path, body, r.text)
                assert r.headers["content-type"] == (
                    "application/json" if r.status_code == 200 else "application/problem+json")
                if r.status_code == 401:  # an unknown token is said as such (RFC 6750)
                    assert r.headers["www-authenticate"] == (
                        'Bearer error="invalid_token"' if "authorization" in headers
                        else "Bearer")
                if r.status_code == 200:
                    answered += 1 if path == "/v1/mask" else r.json()["count"]
        r = c.get("/v1/mask")
        assert r.status_code == 405 and r.headers["allow"] == "OPTIONS, POST"
        metrics = c.get("/metrics", headers={"authorization": "Bearer reader"}).text
        assert f"safety_estimator_mask_states_total {float(answered)}" in metrics
        assert 'method="POST",route="unmatched",status="413"' in metrics  # before routing
        assert 'method="GET",route="/v1/mask",status="405"' in metrics


def test_masks_batch_limit(make_client: Callable[..., TestClient]) -> None:
    c = make_client(max_batch=4)
    r = c.post("/v1/masks", json={"states": [[0, 0]] * 5, "location": "Upright"})
    assert r.status_code == 422
    assert r.json()["errors"][0]["loc"] == ["body", "states"]
    assert "at most 4" in r.json()["errors"][0]["msg"]
    assert "(setting SAFETY_ESTIMATOR_MAX_BATCH)" in r.json()["errors"][0]["msg"]


@pytest.mark.parametrize(
    ("raw", "loc"),
    [
        (b'{"state": [0.1, NaN], "location": "Upright"}', ["body", "state", 1]),
        (b'{"state": [0.1], "location": "Upright"}', ["body", "state"]),
        (b'{"state": [0.1, 0.2], "location": "Sideways"}', ["body", "location"]),
        (b'not json', ["body"]),
    ],
)
def test_mask_bad_input(client: TestClient, raw: bytes, loc: list[Any]) -> None:
    r = client.post("/v1/mask", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert r.json()["errors"][0]["loc"] == loc


# --------------------------------------------------------------------------- auth


def test_writes_refused_without_a_configured_token(make_client: Callable[..., TestClient]
                                                   ) -> None:
    c = make_client(write_token=None)
    for method, path, doc in (("post", "/v1/transitions", transitions(1)),
                              ("post", "/v1/checkpoints", {}),
                              ("post", "/v1/model/reload", {}),
                              ("post", "/v1/learner", {"enabled": False})):
        r = getattr(c, method)(path, json=doc, headers=AUTH)
        assert r.status_code == 403, path
        assert "SAFETY_ESTIMATOR_WRITE_TOKEN" in r.json()["detail"]
    assert c.post("/v1/mask", json={"state": [0, 0], "location": "Upright"}).status_code == 200


def test_write_token_checked(client: TestClient) -> None:
    r = client.post("/v1/transitions", json=transitions(1))
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    r = client.post("/v1/transitions", json=transitions(1),
                    headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401 and "invalid" in r.json()["detail"]
    r = client.post("/v1/transitions", json=transitions(1),
                    headers={"Authorization": f"Basic {TOKEN}"})
    assert r.status_code == 401
    assert client.post("/v1/transitions", json=transitions(1), headers=AUTH).status_code == 200


def test_every_post_route_says_the_token_it_needs(make_client: Callable[..., TestClient]
                                                   ) -> None:
    # A POST with a query parameter its route does not take is judged by that route's
    # token before its 422 (`service.query_params`); one whose access is not known is
    # judged as a write (fail closed), which would refuse a reader's 422: every POST route
    # of the document declares its own.
    from service.query_params import access_of, post_access, taken_parameters

    c = make_client()
    access = post_access()
    assert set(access) == set(taken_parameters(c.app))
    assert {path for path, kind in access.items() if kind == "read"} == {"/v1/mask",
                                                                         "/v1/masks"}
    assert access_of(access, "/v1/a-route-added-later") == "write"


@pytest.mark.parametrize("path", ["/v1/transitions", "/v1/learner", "/v1/model/reload",
                                  "/v1/checkpoints"])
def test_a_write_without_the_token_is_refused_before_its_body_is_read(
        client: TestClient, path: str) -> None:
    # Whatever the body: broken JSON, another media type, one that nests too deeply. Its
    # diagnostics are for a caller who may write.
    for body, kind in ((b"{", "application/json"), (b"x", "text/plain"),
                       (b"[" * 5000, "application/json"), (b'{"enabled": 1}', None)):
        headers = {"content-type": kind} if kind else {}
        r = client.post(path, content=body, headers=headers)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", (
            path, body[:10], r.text)
    # With the token the same bodies get what they are.
    for body, kind, status in ((b"{", "application/json", 422), (b"x", "text/plain", 415)):
        r = client.post(path, content=body, headers={"content-type": kind, **AUTH})
        assert r.status_code == status, (path, body, r.text)
        assert r.json()["errors"][0]["loc"] == ["body"] if status == 422 else True


@pytest.mark.parametrize("path", ["/v1/learner", "/v1/model/reload", "/v1/checkpoints"])
def test_the_json_document_routes_refuse_what_they_cannot_vouch_for(
        client: TestClient, path: str) -> None:
    json_headers = {"content-type": "application/json", **AUTH}
    # A repeated key: which of the two counts is open.
    r = client.post(path, content=b'{"name": "a", "name": "b"}', headers=json_headers)
    assert r.status_code == 422 and r.json()["errors"][0]["type"] == "duplicate_key", r.text
    # Nesting that one parser follows and another would not: a 422, never a 500.
    for depth in (300, 1000, 5000):
        r = client.post(path, content=b"[" * depth + b"]" * depth, headers=json_headers)
        assert r.status_code == 422, (depth, r.status_code, r.text)


def test_an_optional_body_may_be_left_out_however_it_is_sent(client: TestClient) -> None:
    # curl -d '' sends a form type with nothing in it; null is JSON's "nothing" too.
    for content, kind in ((b"", "application/x-www-form-urlencoded"), (b"  ", None),
                          (b"null", "application/json")):
        headers = {**AUTH, **({"content-type": kind} if kind else {})}
        r = client.post("/v1/checkpoints", content=content, headers=headers)
        assert r.status_code == 201 and r.json()["name"].startswith("online-"), r.text
    r = client.post("/v1/learner", content=b"", headers=AUTH)  # required there
    assert r.status_code == 422 and r.json()["errors"][0]["type"] == "missing"


def test_read_token(make_client: Callable[..., TestClient]) -> None:
    c = make_client(read_token="reader")
    doc = {"state": [0, 0], "location": "Upright"}
    assert c.post("/v1/mask", json=doc).status_code == 401
    assert c.get("/v1/model").status_code == 401
    assert c.get("/metrics").status_code == 401
    assert c.post("/v1/mask", json=doc, headers={"Authorization": "Bearer x"}).status_code == 401
    ok = {"Authorization": "Bearer reader"}
    assert c.post("/v1/mask", json=doc, headers=ok).status_code == 200
    assert c.post("/v1/masks", json={"states": [[0, 0]], "location": "Upright"},
                  headers=ok).status_code == 200
    assert c.get("/v1/learner", headers=AUTH).status_code == 200  # the write token reads too
    assert c.get("/health/ready").status_code == 200  # probes stay open
    # the read token does not grant writes: a valid token without the scope (RFC 6750)
    r = c.post("/v1/transitions", json=transitions(1), headers=ok)
    assert r.status_code == 403 and r.json()["bearer_error"] == "insufficient_scope"
    assert r.headers["www-authenticate"] == 'Bearer error="insufficient_scope"'


# --------------------------------------------------------------------------- transitions


def test_transitions_committed_with_sequence_numbers(client: TestClient, tmp_path: Path
                                                     ) -> None:
    r = client.post("/v1/transitions", json=transitions(30), headers=AUTH)
    assert r.status_code == 200
    ack = TransitionAck.model_validate(r.json())
    assert (ack.count, ack.first_seq, ack.last_seq, ack.duplicate) == (30, 1, 30, False)
    r = client.post("/v1/transitions", json={"transitions": transitions(5, seed=1)},
                    headers=AUTH)
    assert (r.json()["first_seq"], r.json()["last_seq"]) == (31, 35)
    with sqlite3.connect(tmp_path / "data" / "transitions.sqlite3") as db:
        assert db.execute("SELECT count(*), min(seq), max(seq) FROM transitions"
                          ).fetchone() == (35, 1, 35)
    status = client.get("/v1/learner").json()
    assert status["transitions_logged"] == 35 and status["last_seq"] == 35


def test_batch_id_is_idempotent(client: TestClient, tmp_path: Path) -> None:
    batch = {"batch_id": "ctrl-1-0001", "transitions": transitions(10)}
    first = client.post("/v1/transitions", json=batch, headers=AUTH).json()
    again = client.post("/v1/transitions", json=batch, headers=AUTH).json()
    assert first["duplicate"] is False and again["duplicate"] is True
    assert (again["first_seq"], again["last_seq"]) == (first["first_seq"], first["last_seq"])
    query = client.post("/v1/transitions?batch_id=ctrl-1-0001", json=batch["transitions"],
                        headers=AUTH).json()
    assert query["duplicate"] is True
    # Two ids for one batch: refused, as a repeated JSON key is (either could be read).
    twice = client.post("/v1/transitions?batch_id=ctrl-1-0001&batch_id=ctrl-1-0002",
                        json=batch["transitions"], headers=AUTH)
    assert twice.status_code == 422, twice.text
    assert twice.json()["errors"][0]["loc"] == ["query", "batch_id"]
    assert twice.json()["errors"][0]["type"] == "duplicate_key"
    other = client.post("/v1/transitions", json={"batch_id": "ctrl-1-0001",
                                                 "transitions": transitions(10, seed=5)},
                        headers=AUTH)
    assert other.status_code == 409 and "ctrl-1-0001" in other.json()["detail"]
    with sqlite3.connect(tmp_path / "data" / "transitions.sqlite3") as db:
        assert db.execute("SELECT count(*) FROM transitions").fetchone()[0] == 10
    metrics = client.get("/metrics").text
    assert "safety_estimator_transitions_accepted_total 10.0" in metrics
    assert "safety_estimator_transitions_duplicate_total 20.0" in metrics


def test_ndjson(client: TestClient) -> None:
    lines = "\n".join(json.dumps(t) for t in transitions(12)) + "\n\n"
    r = client.post("/v1/transitions?batch_id=nd-1", content=lines.encode(),
                    headers={**AUTH, "Content-Type": "application/x-ndjson"})
    assert r.status_code == 200, r.text
    assert r.json()["count"] == 12 and r.json()["batch_id"] == "nd-1"

    def chunks() -> Iterator[bytes]:  # a streamed body, split mid-line
        data = "\n".join(json.dumps(t) for t in transitions(7, seed=2)).encode()
        for i in range(0, len(data), 50):
            yield data[i:i + 50]

    r = client.post("/v1/transitions", content=chunks(),
                    headers={**AUTH, "Content-Type": "application/x-ndjson"})
    assert r.status_code == 200 and r.json()["count"] == 7
    bad = json.dumps(transitions(1)[0]) + "\n" + json.dumps({**transitions(1)[0], "action": 5})
    r = client.post("/v1/transitions", content=bad.encode(),
                    headers={**AUTH, "Content-Type": "application/x-ndjson"})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "line", 2, "action"]


def test_transitions_bad_input_reaches_nothing(client: TestClient, tmp_path: Path) -> None:
    good = transitions(3)
    cases = [
        ([*good, {**good[0], "state": [0.1]}], ["body", 3, "state"]),
        ([{**good[0], "next_location": "Mars"}], ["body", 0, "next_location"]),
        ([{**good[0], "action": 9}], ["body", 0, "action"]),
    ]
    for doc, loc in cases:
        r = client.post("/v1/transitions", json=doc, headers=AUTH)
        assert r.status_code == 422 and r.json()["errors"][0]["loc"] == loc
    raw = (b'[{"state": [NaN, 0], "location": "Upright", "action": 0, "next_state": [0, 0], '
           b'"next_location": "Upright"}]')
    r = client.post("/v1/transitions", content=raw, headers={**AUTH,
                                                             "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", 0, "state", 0]
    r = client.post("/v1/transitions", content=b"a,b", headers={**AUTH,
                                                                "Content-Type": "text/csv"})
    assert r.status_code == 415
    r = client.post("/v1/transitions?batch_id=no%20spaces", json=good, headers=AUTH)
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["query", "batch_id"]
    assert client.get("/v1/learner").json()["transitions_logged"] == 0


def test_transition_batch_limit(make_client: Callable[..., TestClient]) -> None:
    c = make_client(max_transitions_per_batch=3)
    r = c.post("/v1/transitions", json=transitions(4), headers=AUTH)
    assert r.status_code == 422 and "at most 3" in r.json()["errors"][0]["msg"]
    lines = "\n".join(json.dumps(t) for t in transitions(4))
    r = c.post("/v1/transitions", content=lines.encode(),
               headers={**AUTH, "Content-Type": "application/x-ndjson"})
    assert r.status_code == 422 and "at most 3" in r.json()["errors"][0]["msg"]


def test_an_ndjson_batch_read_past_the_limit_is_refused_as_a_json_one_is(
        make_client: Callable[..., TestClient]) -> None:
    # NDJSON stops reading once more lines than the limit have come: that refusal was
    # spelled apart ("at most 3 transitions per batch", a value_error naming no setting),
    # so `too_large` took it for a bad transition and a sink dropped the batch unsplit.
    from service.client import ServiceError
    from trainer.outbox import too_large

    c = make_client(max_transitions_per_batch=3)
    lines = "".join(json.dumps(t) + "\n" for t in transitions(5))
    r = c.post("/v1/transitions", content=lines.encode(),
               headers={**AUTH, "Content-Type": "application/x-ndjson"})
    assert r.status_code == 422, r.text
    [error] = r.json()["errors"]
    assert error["type"] == "too_long" and error["loc"] == ["body"]
    assert error["msg"] == ("at most 3 transitions per batch, got more than 3 (setting "
                            "SAFETY_ESTIMATOR_MAX_TRANSITIONS_PER_BATCH)")
    assert too_large(ServiceError(422, r.json()["detail"], errors=r.json()["errors"]))


def test_body_limit(make_client: Callable[..., TestClient]) -> None:
    c = make_client(max_body_bytes=2048)
    big = transitions(40)
    r = c.post("/v1/transitions", json=big, headers=AUTH)
    assert r.status_code == 413
    assert "2048 bytes" in r.json()["detail"] and "MAX_BODY_BYTES" in r.json()["detail"]

    def stream() -> Iterator[bytes]:  # no Content-Length: counted while received
        data = json.dumps(big).encode()
        for i in range(0, len(data), 512):
            yield data[i:i + 512]

    r = c.post("/v1/transitions", content=stream(),
               headers={**AUTH, "Content-Type": "application/json"})
    # Raised in the route and answered by its handler; the unread rest of the body means
    # the connection cannot carry another request, whichever layer answers.
    assert r.status_code == 413 and r.headers["connection"] == "close"
    r = c.post("/v1/masks", content=stream(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and r.headers["connection"] == "close"  # the mask app
    r = c.post("/v1/masks", json={"states": [[0.1, 0.2]] * 300, "location": "Upright"})
    assert r.status_code == 413 and r.headers["connection"] == "close"  # before reading
    assert c.get("/v1/learner").json()["transitions_logged"] == 0


# --------------------------------------------------------------------------- learner


def test_learner_trains_publishes_and_pauses(client: TestClient) -> None:
    client.post("/v1/transitions", json=transitions(40), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["updates"] >= 40)
    status = LearnerStatus.model_validate(client.get("/v1/learner").json())
    assert status.state == "running" and status.learner_seq == 40
    assert status.model_version >= 1 + 40 // 5  # a version every publish_every=5 updates
    assert client.get("/v1/model").json()["version"] == status.model_version
    assert client.post("/v1/mask", json={"state": [0, 0], "location": "Upright"}
                       ).json()["model_version"] == status.model_version

    learner = client.app.state.svc.learner
    paused = client.post("/v1/learner", json={"enabled": False}, headers=AUTH).json()
    assert paused["state"] == "paused" and paused["learning_enabled"] is False
    before = client.get("/v1/learner").json()["updates"]
    client.post("/v1/transitions", json=transitions(20, seed=3), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["learner_seq"] == 60)
    assert learner.wait_idle(60)  # settled after taking them in
    assert client.get("/v1/learner").json()["updates"] == before  # fed, not trained

    resumed = client.post("/v1/learner", json={"enabled": True, "updates_per_transition": 0.5,
                                               "publish_every": 2}, headers=AUTH).json()
    assert resumed["state"] == "running" and resumed["updates_per_transition"] == 0.5
    client.post("/v1/transitions", json=transitions(20, seed=4), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["updates"] >= before + 10)
    assert learner.wait_idle(60)  # nothing owed any more: no update beyond the 10
    assert client.get("/v1/learner").json()["updates"] == before + 10
    bad = client.post("/v1/learner", json={"updates_per_transition": -1}, headers=AUTH)
    assert bad.status_code == 422


@pytest.mark.parametrize("mode", ["tighten", "replace", "uncalibrated"])
def test_online_versions_never_allow_what_the_base_blocks(
        make_client: Callable[..., TestClient], tmp_path: Path, mode: str) -> None:
    """The calibrated base bounds what online learning may serve (ONLINE_PUBLISH=tighten):
    every served safety value is at most the base's, so every allowed action is one the
    base allows. With `replace` the online network alone is published, and it does not
    hold; nor for a base that vouches for nothing (no passed calibration: an `init` one).
    Nothing vouches for those versions, so they serve every action blocked."""
    checkpoint = tmp_path / "base.safetensors"
    make_checkpoint(checkpoint, seed=1, vouched=mode != "uncalibrated")
    client = make_client(checkpoint=checkpoint, publish_every=10,
                         online_publish="replace" if mode == "replace" else "tighten")
    client.post("/v1/transitions", json=transitions(300, seed=7), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["updates"] >= 300)
    client.post("/v1/learner", json={"enabled": False}, headers=AUTH)  # hold this version
    info = client.get("/v1/model").json()
    assert info["version"] > 1 and info["floor"] == ("base" if mode == "tighten" else None)
    assert info["floors"] == (1 if mode == "tighten" else 0)
    base_ck = load_checkpoint(checkpoint)
    base = base_ck.estimator()
    rng = np.random.default_rng(0)
    states = np.c_[rng.uniform(-0.35, 0.35, 2000), rng.uniform(-2.0, 2.0, 2000)]
    doc = client.post("/v1/masks", json={"states": states.tolist(), "location": "Upright",
                                         "threshold": 0.0}).json()
    served = np.array(doc["safety"], dtype=np.float32)
    mask = np.array(doc["mask"], dtype=bool)
    ref = base.safety_values(states, "Upright")
    if mode == "tighten":
        assert (served <= ref).all()
        assert not (mask & ~(ref > 0.0)).any()  # nothing the base blocks is allowed
        assert (served < ref).any()  # and online learning did change the answers
        # Nor handed out where every action is blocked: the fallback is one the base
        # permits (allows, or its own fallback where it allows none).
        base_permits = base.query(states, "Upright", 0.0).permitted
        rows = np.flatnonzero(doc["all_blocked"])
        assert rows.size and base_permits[rows, np.array(doc["fallback"])[rows]].all()
    else:
        assert (served > ref).any()  # the online network alone: no bound
    # A checkpoint written now serves exactly what this version serves: the file keeps
    # the base as its floor where the version has one.
    r = client.post("/v1/checkpoints", json={"name": f"online-{mode}"}, headers=AUTH)
    assert r.status_code == 201, r.text
    assert r.json()["model_version"] == info["version"]
    written = load_checkpoint(tmp_path / "data" / r.json()["path"])
    assert [f.source_sha256 for f in written.meta.floors] == (
        [base_ck.sha256] if mode == "tighten" else [])
    np.testing.assert_array_equal(written.estimator().safety_values(states, "Upright"), served)
    # At the served default, live and from the file alike: the base's threshold under its
    # floor; every action blocked where nothing vouches for the online network alone.
    default = client.post("/v1/masks", json={"states": states.tolist(),
                                             "location": "Upright"}).json()
    want = base.threshold if mode == "tighten" else 1.0
    assert info["threshold"] == default["threshold"] == written.estimator().threshold == want
    assert info["vouched"] is (mode == "tighten") is written.vouches
    if mode != "tighten":
        assert not np.array(default["mask"]).any() and all(default["all_blocked"])


def test_diverged_learner_goes_back_to_good_weights(client: TestClient) -> None:
    version = client.get("/v1/model").json()["version"]
    learner = client.app.state.svc.learner
    learner._oe.net.flat.data.fill_(float("nan"))  # simulate a diverged network
    client.post("/v1/transitions", json=transitions(10), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["updates"] >= 10)
    status = client.get("/v1/learner").json()
    assert status["state"] == "running" and status["quarantined"] == 0  # the data is fine
    assert status["model_version"] > version
    m = client.post("/v1/mask", json={"state": [0.0, 0.0], "location": "Upright"}).json()
    assert all(np.isfinite(m["safety"]))


def test_replay_core_keeps_the_unsafe_buffer(client: TestClient, checkpoint: Path) -> None:
    core = load_checkpoint(checkpoint).replay_core
    assert core is not None
    n_unsafe = len(core.unsafe)
    safe_only = [t for t in transitions(400, seed=9) if t["next_location"] == "Upright"]
    client.post("/v1/transitions", json=safe_only, headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["learner_seq"] == len(safe_only))
    status = client.get("/v1/learner").json()
    assert status["buffer_unsafe"] == n_unsafe
    assert status["buffer_safe"] == len(core.safe) + len(safe_only)


def test_a_restart_of_a_learner_that_runs_says_nothing_was_done(
        make_client: Callable[..., TestClient]) -> None:
    # Before, a 200 with the status: a client took it for a fresh start that never came.
    client = make_client()
    before = client.get("/v1/learner").json()
    assert before["state"] != "failed" and before["learning_enabled"] is True
    r = client.post("/v1/learner", json={"restart": True, "enabled": False}, headers=AUTH)
    assert r.status_code == 409 and "nothing restarted" in r.json()["detail"], r.text
    # Nothing done: the other field did not take effect either.
    assert client.get("/v1/learner").json()["learning_enabled"] is True


def test_restart_replays_the_log(make_client: Callable[..., TestClient]) -> None:
    c = make_client(learning_enabled=False)
    c.post("/v1/transitions", json=transitions(50), headers=AUTH)
    wait_until(lambda: c.get("/v1/learner").json()["learner_seq"] == 50)
    before = c.get("/v1/learner").json()
    c.__exit__(None, None, None)
    c2 = make_client(learning_enabled=False)
    wait_until(lambda: c2.get("/v1/learner").json()["state"] == "paused")
    after = c2.get("/v1/learner").json()
    assert after["transitions_logged"] == 50 and after["learner_seq"] == 50
    assert (after["buffer_safe"], after["buffer_unsafe"]) == (before["buffer_safe"],
                                                              before["buffer_unsafe"])
    ack = c2.post("/v1/transitions", json=transitions(2), headers=AUTH).json()
    assert ack["first_seq"] == 51


def test_a_restart_learns_back_from_the_logged_transitions(
        make_client: Callable[..., TestClient]) -> None:
    # The online weights die with the process; what they had learned (a logged fall's
    # block, say) must not wait for new transitions: the replayed rows owe their updates.
    c = make_client(publish_every=10, updates_per_transition=1)
    c.post("/v1/transitions", json=transitions(40), headers=AUTH)
    wait_until(lambda: c.get("/v1/learner").json()["updates"] >= 40)
    c.__exit__(None, None, None)
    c2 = make_client(publish_every=10, updates_per_transition=1)
    wait_until(lambda: c2.get("/v1/learner").json()["updates"] >= 40,
               show=lambda: c2.get("/v1/learner").json())
    status = c2.get("/v1/learner").json()
    assert status["transitions_logged"] == 40 and status["pending_updates"] == 0
    assert c2.get("/v1/model").json()["version"] > 1  # learned back and published


# --------------------------------------------------------------------------- checkpoints


def test_checkpoint_write_then_reload(client: TestClient, tmp_path: Path, checkpoint: Path
                                      ) -> None:
    client.post("/v1/transitions", json=transitions(30), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["updates"] >= 30,
               show=lambda: client.get("/v1/learner").json())
    r = client.post("/v1/checkpoints", json={"name": "online-a"}, headers=AUTH)
    assert r.status_code == 201, r.text
    written = r.json()
    assert written["path"] == "checkpoints/online-a.safetensors"  # relative to the data dir
    path = tmp_path / "data" / written["path"]
    assert written["name"] == "online-a.safetensors"
    ck = load_checkpoint(path)
    base = load_checkpoint(checkpoint)
    prov = ck.meta.provenance
    assert prov.base_sha256 == base.sha256 and prov.base_checkpoint == f"start:{checkpoint.name}"
    assert prov.updates == written["updates"] >= 30 and prov.transitions_seen == 30
    assert ck.replay_core is not None and len(ck.replay_core) > 0
    assert ck.sha256 == written["sha256"]
    # Tighten-only: the calibrated base is the written file's floor, so the file vouches
    # and serves the base's threshold (no record of its own: `Checkpoint.vouches`).
    assert [f.source_sha256 for f in ck.meta.floors] == [base.sha256]
    assert ck.vouches and ck.estimator().threshold == base.served_threshold == -0.8
    again = client.post("/v1/checkpoints", json={"name": "online-a"}, headers=AUTH)
    assert again.status_code == 409
    (path.parent / "a-folder.safetensors").mkdir()  # a name taken by no checkpoint file
    taken = client.post("/v1/checkpoints", json={"name": "a-folder", "overwrite": True},
                        headers=AUTH)
    assert taken.status_code == 409 and "not a checkpoint file" in taken.json()["detail"]
    assert client.post("/v1/checkpoints", json={"name": "../escape"}, headers=AUTH
                       ).status_code == 422
    # Unnamed writes get names of their own, however quickly they follow each other.
    unnamed = [client.post("/v1/checkpoints", json={}, headers=AUTH) for _ in range(3)]
    assert [r.status_code for r in unnamed] == [201] * 3
    names = [r.json()["name"] for r in unnamed]
    assert len(set(names)) == 3 and all(n.startswith("online-") for n in names)

    version = client.get("/v1/model").json()["version"]
    r = client.post("/v1/model/reload", json={"name": "online-a.safetensors"}, headers=AUTH)
    assert r.status_code == 200, r.text
    info = r.json()
    assert info["version"] == version + 1 and info["base_sha256"] == ck.sha256
    assert info["floors"] == 1  # the file serves under its base, as the version did
    assert info["updates"] == 0
    est = ck.estimator()
    m = client.post("/v1/mask", json={"state": [0.05, 0.1], "location": "Upright"}).json()
    assert m["safety"] == pytest.approx(est.query([[0.05, 0.1]], 0).safety[0].tolist(),
                                        abs=2e-6)
    status = client.get("/v1/learner").json()
    assert status["updates"] == 0 and status["learner_seq"] == 30
    assert status["transitions_seen"] == 0  # this round, on top of a file that has all 30
    # The written core already holds the 30 logged transitions: none is replayed twice.
    core = (len(ck.replay_core.safe), len(ck.replay_core.unsafe))
    assert (status["buffer_safe"], status["buffer_unsafe"]) == core
    assert prov.model_extra["last_seq"] == 30 and prov.model_extra["log_id"]
    assert prov.model_extra["replay_core_complete"] is True
    back = client.post("/v1/model/reload", json={}, headers=AUTH).json()
    assert back["base_sha256"] == base.sha256
    # The base checkpoint's core does not cover this log: its 30 rows are replayed on top.
    status = client.get("/v1/learner").json()
    base_core = (len(base.replay_core.safe), len(base.replay_core.unsafe))
    assert status["buffer_safe"] + status["buffer_unsafe"] == sum(base_core) + 30
    assert status["transitions_seen"] == 30


def test_a_checkpoint_of_the_longest_name_reloads_by_the_file_name_its_write_answered(
        client: TestClient) -> None:
    # A reload takes the name with or without its .safetensors; the write's answer names
    # the file with it. The longest name a write takes must reload by that file name too.
    longest = "n" * 101
    assert client.post("/v1/checkpoints", json={"name": longest + "x"}, headers=AUTH
                       ).status_code == 422  # one more is no name
    written = client.post("/v1/checkpoints", json={"name": longest}, headers=AUTH)
    assert written.status_code == 201, written.text
    assert written.json()["name"] == longest + ".safetensors"
    for name in (written.json()["name"], longest):
        r = client.post("/v1/model/reload", json={"name": name}, headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["base_sha256"] == written.json()["sha256"]


def test_a_write_takes_a_name_with_its_suffix_as_the_same_file_however_long(
        client: TestClient) -> None:
    # A reload names a file with or without its .safetensors; so does a write. A name
    # that already ends with the suffix gets none appended, and is judged without it:
    # the longest name plus its suffix is the longest name's file, not "too long".
    longest = "m" * 101
    for name in (longest + ".safetensors", "short.safetensors"):
        written = client.post("/v1/checkpoints", json={"name": name}, headers=AUTH)
        assert written.status_code == 201, written.text
        assert written.json()["name"] == name  # not name + ".safetensors"
    again = client.post("/v1/checkpoints", json={"name": longest}, headers=AUTH)
    assert again.status_code == 409, again.text  # the same file as the suffixed name
    assert client.post("/v1/checkpoints", json={"name": longest + "m.safetensors"},
                       headers=AUTH).status_code == 422  # one more is no name


def test_a_checkpoint_name_another_write_takes_meanwhile_is_a_409(
        client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    # The early existence checks pass for two writes of one name at once; the write
    # itself must refuse the second, not replace the first's file under its 201.
    import service.routes.checkpoints as route

    monkeypatch.setattr(route, "_writable", lambda path, overwrite: None)  # both passed it
    first = client.post("/v1/checkpoints", json={"name": "race"}, headers=AUTH)
    assert first.status_code == 201, first.text
    path = client.app.state.settings.data_dir / first.json()["path"]
    before = path.read_bytes()
    second = client.post("/v1/checkpoints", json={"name": "race"}, headers=AUTH)
    assert second.status_code == 409 and "exists" in second.json()["detail"], second.text
    assert path.read_bytes() == before


def test_reload_with_a_truncated_core_replays_the_log(make_client: Callable[..., TestClient]
                                                     ) -> None:
    # A core cut by REPLAY_CORE_SIZE stands for only part of the buffers: the newest log
    # rows are replayed on top of it rather than lost.
    client = make_client(replay_core_size=3)
    client.post("/v1/transitions", json=transitions(30), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["learner_seq"] == 30)
    written = client.post("/v1/checkpoints", json={"name": "cut"}, headers=AUTH).json()
    ck = load_checkpoint(client.app.state.settings.data_dir / written["path"])
    assert ck.meta.provenance.model_extra["replay_core_complete"] is False
    assert len(ck.replay_core) <= 6
    client.post("/v1/model/reload", json={"name": "cut"}, headers=AUTH)
    status = client.get("/v1/learner").json()
    assert status["buffer_safe"] + status["buffer_unsafe"] == len(ck.replay_core) + 30


def test_reload_failure_keeps_the_model(client: TestClient, tmp_path: Path, checkpoint: Path
                                        ) -> None:
    folder = tmp_path / "data" / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    corrupt = folder / "corrupt.safetensors"
    data = bytearray(checkpoint.read_bytes())
    data[-10] ^= 0xFF
    corrupt.write_bytes(bytes(data))
    before = client.get("/v1/model").json()
    r = client.post("/v1/model/reload", json={"name": corrupt.name}, headers=AUTH)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert "still serving model version 1" in detail and "checksum" in detail
    r = client.post("/v1/model/reload", json={"name": "missing.safetensors"},
                    headers=AUTH)
    assert r.status_code == 422 and "cannot read" in r.json()["detail"]
    truncated = folder / "truncated.safetensors"
    truncated.write_bytes(checkpoint.read_bytes()[:100])
    r = client.post("/v1/model/reload", json={"name": truncated.name}, headers=AUTH)
    assert r.status_code == 422 and "truncated" in r.json()["detail"]
    assert client.get("/v1/model").json() == before
    assert client.post("/v1/mask", json={"state": [0, 0], "location": "Upright"}
                       ).status_code == 200


def test_reload_other_system_refused(client: TestClient, tmp_path: Path) -> None:
    from service.testing import random_layers
    from trainer.checkpoint import Provenance, save_checkpoint
    from trainer.monitor import Monitor
    from trainer.system import StateDim, SystemSpec

    monitor = Monitor(["Ok", "Bad"], "Ok", {"Ok": 1, "Bad": -1}, [], ["x"])
    spec = SystemSpec.from_monitor("other", [StateDim(name="x", scale=1.0)], ["a", "b", "c"],
                                   monitor)
    path = tmp_path / "data" / "checkpoints" / "other.safetensors"
    save_checkpoint(path, spec, random_layers(spec, (8,)), "tanh", -0.8, Provenance())
    r = client.post("/v1/model/reload", json={"name": "other"}, headers=AUTH)
    assert r.status_code == 409
    assert "'other'" in r.json()["detail"] and "still serving" in r.json()["detail"]
    assert client.get("/v1/model").json()["system"] == "inverse_pendulum"


def test_reload_of_the_same_names_with_another_monitor_output_is_refused(
        client: TestClient, tmp_path: Path) -> None:
    # Same state names, actions and locations, but Fallen is no longer unsafe: the log's
    # falls would be replayed as safe transitions.
    from service.testing import random_layers
    from trainer.checkpoint import Provenance, save_checkpoint
    from trainer.system import SystemSpec, pendulum_spec

    doc = pendulum_spec().to_json()
    doc["name"], doc["monitor"]["outputs"]["Fallen"] = "lenient", 1
    spec = SystemSpec.model_validate(doc)
    path = tmp_path / "data" / "checkpoints" / "lenient.safetensors"
    save_checkpoint(path, spec, random_layers(spec, (8,)), "tanh", -0.8, Provenance())
    r = client.post("/v1/model/reload", json={"name": "lenient"}, headers=AUTH)
    assert r.status_code == 409, r.text
    assert "Fallen (G +1)" in r.json()["detail"] and "Fallen (G -1)" in r.json()["detail"]
    assert client.get("/v1/model").json()["system"] == "inverse_pendulum"


def test_after_a_reload_ingest_checks_transitions_against_the_model_it_loaded(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    # The same layout with a narrower domain and a stricter monitor: what ingest refuses
    # and accepts must be the loaded model's, or it would acknowledge rows the learner
    # then quarantines, and refuse rows the served model vouches for.
    from service.testing import random_layers
    from trainer.checkpoint import Provenance, save_checkpoint
    from trainer.system import SystemSpec, pendulum_spec

    doc = pendulum_spec().to_json()
    doc["name"] = "narrow"
    doc["state"][1]["low"], doc["state"][1]["high"] = -4.0, 4.0
    doc["monitor"]["transitions"][0]["guard"] = "abs(theta) >= 0.3"
    spec = SystemSpec.model_validate(doc)
    path = tmp_path / "data" / "checkpoints" / "narrow.safetensors"
    save_checkpoint(path, spec, random_layers(spec, (8,)), "tanh", -0.8, Provenance())
    client = make_client()

    def post(omega: float, theta_next: float, loc_next: str) -> Any:
        row = {"state": [0.0, omega], "location": "Upright", "action": 0,
               "next_state": [theta_next, omega], "next_location": loc_next}
        return client.post("/v1/transitions", json=[row], headers=AUTH)

    assert post(6.0, 0.32, "Upright").status_code == 200  # the start model's domain, monitor
    r = client.post("/v1/model/reload", json={"name": "narrow"}, headers=AUTH)
    assert r.status_code == 200, r.text
    outside = post(6.0, 0.0, "Upright")
    assert outside.status_code == 422, outside.text
    assert outside.json()["errors"][0]["type"] == "out_of_domain"
    mislabelled = post(1.0, 0.32, "Upright")  # |theta| 0.32 >= 0.3 is a fall now
    assert mislabelled.status_code == 422, mislabelled.text
    assert post(1.0, 0.32, "Fallen").status_code == 200
    # Of the rows acknowledged, only the one from before the reload lies outside the loaded
    # domain: replayed into the new learner, it is quarantined (and only it).
    wait_until(lambda: client.get("/v1/learner").json()["learner_seq"] == 2)
    narrow = client.get("/v1/learner").json()
    assert narrow["quarantined"] == 1
    # For that domain only: back on the start model, the first row is trained on again,
    # and the fall the narrow monitor saw at 0.32 is refused (the start monitor's is 0.35).
    back = client.post("/v1/model/reload", json={}, headers=AUTH)
    assert back.status_code == 200
    wide = client.get("/v1/learner").json()
    core = load_checkpoint(client.app.state.svc.started_with).replay_core
    assert wide["buffer_safe"] + wide["buffer_unsafe"] == len(core) + 1, (narrow, wide)
    assert wide["quarantined"] == 2
    assert post(6.0, 0.0, "Upright").status_code == 200
    # And a restart on that model replays rows 1 and 3 (row 1's record is the narrow one's).
    client.__exit__(None, None, None)
    again = make_client()
    status = again.get("/v1/learner").json()
    assert status["buffer_safe"] + status["buffer_unsafe"] == len(core) + 2, status
    assert status["quarantined"] == 2 and status["last_quarantine"] is None


def test_forgotten_transitions_stop_serving_at_once_and_are_never_trained_on_again(
        make_client: Callable[..., TestClient], checkpoint: Path) -> None:
    # A stream the monitor's labels cannot tell from real falls (from the upright centre
    # straight to |theta| 0.5): online learning blocks more wherever it trains on it. The
    # operator forgets that range: the base serves again at once (not the weights that
    # learned from it), the buffers hold everything but it, and a restart does not
    # replay it.
    from trainer.estimator import Estimator

    client = make_client(updates_per_transition=4.0)
    honest = client.post("/v1/transitions", json=transitions(40, seed=1), headers=AUTH).json()
    poison = client.post("/v1/transitions", json=FALSE_FALLS, headers=AUTH).json()
    after = client.post("/v1/transitions", json=transitions(10, seed=2), headers=AUTH).json()
    wait_until(lambda: client.get("/v1/learner").json()["pending_updates"] == 0
               and client.get("/v1/model").json()["updates"] > 0)
    learned = client.get("/v1/learner").json()
    assert learned["buffer_unsafe"] >= 30  # the false falls are in U_v
    assert learned["transitions_seen"] == 80
    client.post("/v1/learner", json={"enabled": False}, headers=AUTH)  # so the base serves
    states = np.random.default_rng(3).uniform([-0.3, -2.0], [0.3, 2.0], (64, 2)).tolist()
    base = load_checkpoint(checkpoint).estimator()
    assert isinstance(base, Estimator)
    before = client.post("/v1/masks", json={"states": states, "location": "Upright"}).json()
    base_values = base.safety_values(np.asarray(states), "Upright")
    assert before["model_version"] > 1  # the online weights serve, below the base somewhere
    assert (np.asarray(before["safety"], dtype=np.float32) < base_values).any()

    r = client.post("/v1/transitions/forget", headers=AUTH, json={
        "first_seq": poison["first_seq"], "last_seq": poison["last_seq"],
        "reason": "sensor fault 12:04-12:05"})
    assert r.status_code == 200, r.text
    done = r.json()
    assert done == {"forgotten": 30, "first_seq": poison["first_seq"],
                    "last_seq": poison["last_seq"], "quarantined": 30,
                    "model_version": before["model_version"] + 1}
    served = client.post("/v1/masks", json={"states": states, "location": "Upright"}).json()
    assert served["model_version"] == done["model_version"]
    np.testing.assert_array_equal(np.asarray(served["safety"], dtype=np.float32), base_values)
    status = client.get("/v1/learner").json()
    core = load_checkpoint(checkpoint).replay_core
    kept = honest["count"] + after["count"]
    assert status["buffer_safe"] + status["buffer_unsafe"] == len(core) + kept, status
    assert status["quarantined"] == 30 and status["last_seq"] == after["last_seq"]
    assert status["transitions_seen"] == kept  # the relearn took in all but the range
    assert "forgotten by the operator: sensor fault" in status["last_quarantine"]
    assert f"seq {poison['first_seq']}..{poison['last_seq']}" in status["last_quarantine"]
    # Forgetting it again changes nothing but the version; a range holding no row is fine.
    again = client.post("/v1/transitions/forget", headers=AUTH, json={
        "first_seq": poison["first_seq"], "last_seq": poison["last_seq"], "reason": "again"})
    assert again.status_code == 200 and again.json()["quarantined"] == 30, again.text

    client.__exit__(None, None, None)
    restarted = make_client(learning_enabled=False)
    status = restarted.get("/v1/learner").json()
    assert status["buffer_safe"] + status["buffer_unsafe"] == len(core) + kept, status
    assert status["quarantined"] == 30 and status["transitions_seen"] == kept


def test_a_forget_that_cannot_hold_is_refused_and_records_nothing(
        make_client: Callable[..., TestClient]) -> None:
    client = make_client(learning_enabled=False)
    ack = client.post("/v1/transitions", json=transitions(20), headers=AUTH).json()

    def forget(first: Any, last: Any, headers: dict[str, str] = AUTH, **extra: Any) -> Any:
        return client.post("/v1/transitions/forget", headers=headers,
                           json={"first_seq": first, "last_seq": last, "reason": "r", **extra})

    assert forget(1, 5, headers={}).status_code == 401
    backwards = forget(5, 1)
    assert backwards.status_code == 422 and "before first_seq" in backwards.text
    for bad in ((0, 3), ("1", 3), (1.5, 3)):
        assert forget(*bad).status_code == 422, bad
    assert forget(1, 3, extra_field=1).status_code == 422
    beyond = forget(1, ack["last_seq"] + 1)
    assert beyond.status_code == 409, beyond.text
    assert f"last sequence number is {ack['last_seq']}" in beyond.json()["detail"]
    assert "nothing forgotten, still serving model version 1" in beyond.json()["detail"]
    # A checkpoint this service wrote from the log holds rows 1..20 in its replay core: no
    # replay on it can leave them out, so forgetting them is refused while it is the base.
    written = client.post("/v1/checkpoints", json={"name": "online"}, headers=AUTH)
    assert written.status_code == 201, written.text
    assert client.post("/v1/model/reload", json={"name": "online"}, headers=AUTH
                       ).status_code == 200
    held = forget(3, 4)
    assert held.status_code == 409 and "its weights learned from rows" in held.json()["detail"]
    assert client.get("/v1/learner").json()["quarantined"] == 0
    later = client.post("/v1/transitions", json=transitions(5, seed=4), headers=AUTH).json()
    assert forget(later["first_seq"], later["last_seq"]).status_code == 200  # after its core


FALSE_FALLS = [{"state": [0.0, 0.0], "location": "Upright", "action": a % 2,
                "next_state": [0.5, 0.0], "next_location": "Fallen"} for a in range(30)]
"""From the upright centre straight to a fall: what the monitor's labels cannot tell from
real falls, and an operator forgets."""


def test_a_checkpoint_that_learned_from_rows_forgotten_since_is_never_loaded(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    # Before, reloading (or starting from) a checkpoint written before a forget put the
    # forgotten rows back into the buffers, and its weights had learned from them.
    client = make_client(learning_enabled=False)
    client.post("/v1/transitions", json=transitions(20, seed=1), headers=AUTH)
    poison = client.post("/v1/transitions", json=FALSE_FALLS, headers=AUTH).json()
    wait_until(lambda: client.get("/v1/learner").json()["learner_seq"] == poison["last_seq"])
    assert client.post("/v1/checkpoints", json={"name": "before"}, headers=AUTH
                       ).status_code == 201
    forget = {"first_seq": poison["first_seq"], "last_seq": poison["last_seq"],
              "reason": "false falls"}
    assert client.post("/v1/transitions/forget", json=forget, headers=AUTH).status_code == 200
    unsafe = client.get("/v1/learner").json()["buffer_unsafe"]
    r = client.post("/v1/model/reload", json={"name": "before"}, headers=AUTH)
    assert r.status_code == 409, r.text
    assert (f"before 30 of the rows it learned from (seq {poison['first_seq']}.."
            f"{poison['last_seq']}) were forgotten") in r.json()["detail"]
    assert client.get("/v1/learner").json()["buffer_unsafe"] == unsafe  # nothing came back
    # One written after the forget left them out, and says so: it loads.
    assert client.post("/v1/checkpoints", json={"name": "after"}, headers=AUTH
                       ).status_code == 201
    assert client.post("/v1/model/reload", json={"name": "after"}, headers=AUTH
                       ).status_code == 200
    assert client.get("/v1/learner").json()["buffer_unsafe"] == unsafe
    # Its base learned from every row up to its last_seq: forgetting more of them is
    # refused, whether or not its replay core kept them all.
    r = client.post("/v1/transitions/forget", headers=AUTH,
                    json={"first_seq": 1, "last_seq": 5, "reason": "r"})
    assert r.status_code == 409 and "its weights learned from rows of the range" in r.text
    # A failed learner refuses the one written before the same way (before, a 503).
    client.app.state.svc.learner._oe.update = lambda k: float("nan")
    client.post("/v1/learner", json={"enabled": True}, headers=AUTH)
    client.post("/v1/transitions", json=transitions(10, seed=3), headers=AUTH)
    wait_until(lambda: client.get("/v1/learner").json()["state"] == "failed")
    r = client.post("/v1/model/reload", json={"name": "before"}, headers=AUTH)
    assert r.status_code == 409 and "were forgotten" in r.text, r.text
    # Started from the one written before, the service does not vouch for anything.
    data = client.app.state.svc.settings.data_dir
    client.__exit__(None, None, None)
    started = make_client(checkpoint=data / "checkpoints" / "before.safetensors")
    ready = started.get("/health/ready")
    assert ready.status_code == 503 and "were forgotten" in ready.json()["reason"], ready.text
    # The way out: not the start checkpoint again (it is the refused one), not a restart.
    assert "one not written from this log, such as bundled:default" in ready.json()["reason"]
    r = started.post("/v1/learner", json={"restart": True}, headers=AUTH)  # was a 500
    assert r.status_code == 409 and "its base checkpoint before.safetensors was written" in (
        r.text) and "such as bundled:default" in r.text, r.text
    assert started.post("/v1/mask", json={"state": [0.1, 0.1], "location": "Upright"}
                        ).status_code == 503


def test_a_start_whose_learner_fails_its_load_is_not_ready_when_the_start_returns(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    # The learner thread said "loaded" (the start goes on) before it said "failed": a
    # query in between was answered, from a checkpoint its learner had refused (a base
    # that learned from rows forgotten since, say). Its way out is held here until the
    # start has been asked, so the window is as wide as a busy machine makes it.
    import threading

    from service.learner import Learner

    def refused(self: Learner, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError("the base checkpoint cannot be learned from")

    leave, release = Learner._leave, threading.Event()

    def slow_leave(self: Learner, outcome: str) -> None:
        release.wait(10.0)
        leave(self, outcome)

    monkeypatch.setattr(Learner, "_load", refused)
    monkeypatch.setattr(Learner, "_leave", slow_leave)
    try:
        client = make_client()
        ready = client.get("/health/ready")
        mask = client.post("/v1/mask", json={"state": [0.1, 0.1], "location": "Upright"})
    finally:
        release.set()
    assert ready.status_code == 503, ready.text
    assert "cannot be learned from" in ready.json()["reason"], ready.text
    assert mask.status_code == 503 and "cannot be learned from" in mask.text, mask.text


def _with_floor(base: Path, out: Path, calibrated: bool, shift: float) -> Path:
    """`base` with a floor of its own network, its last bias lowered by `shift` (a floor
    that blocks much more), with or without the base's calibration record."""
    from trainer.checkpoint import save_checkpoint

    ck = load_checkpoint(base)
    floor = [(w.copy(), b.copy()) for w, b in ck.layers]
    floor[-1] = (floor[-1][0], floor[-1][1] - shift)
    save_checkpoint(out, ck.spec, ck.layers, ck.meta.network.activation, ck.meta.mask_threshold,
                    ck.meta.provenance, {}, ck.replay_core,
                    calibration=ck.meta.calibration if calibrated else None,
                    mask_margin=ck.meta.mask_margin,
                    floors=[(floor, ck.meta.network.activation, ck.meta.mask_margin)],
                    floor_sources=[ck.sha256], trained_range=ck.meta.trained_range)
    return out


def _written_serves_what_serves(client: TestClient) -> None:
    written = client.post("/v1/checkpoints", json={"name": "now"}, headers=AUTH).json()
    states = np.random.default_rng(4).uniform([-0.3, -2.0], [0.3, 2.0], (64, 2))
    served = client.post("/v1/masks", json={"states": states.tolist(),
                                            "location": "Upright"}).json()
    assert served["model_version"] == written["model_version"]
    ck = load_checkpoint(client.app.state.svc.settings.data_dir / written["path"])
    np.testing.assert_array_equal(np.asarray(served["mask"]),
                                  ck.estimator().query(states, "Upright").mask)


@pytest.mark.parametrize("base", ["calibrated", "floored and calibrated", "floors only"])
@pytest.mark.parametrize("publish", ["tighten", "replace"])
def test_a_checkpoint_written_right_after_a_load_serves_what_its_version_serves(
        make_client: Callable[..., TestClient], checkpoint: Path, tmp_path: Path,
        publish: str, base: str) -> None:
    # Before the session's mends, under replace, a write right after a (re)load named the
    # loaded checkpoint's version (which served the base's mask) for a file that serves
    # every action blocked; then one carried the base's calibration without its floors
    # (allowing what the version blocks). The loaded checkpoint serves itself until the
    # first publication, and that is what is written: weights, floors and calibration.
    start = checkpoint if base == "calibrated" else _with_floor(
        checkpoint, tmp_path / "floored.safetensors", calibrated=base != "floors only",
        shift=50.0 if base != "floors only" else 0.0)
    _written_serves_what_serves(make_client(checkpoint=start, learning_enabled=False,
                                            online_publish=publish))


def test_a_checkpoint_written_after_an_undone_divergence_serves_what_its_version_serves(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    # Updates were made (and undone) before any publication: the base still serves.
    from trainer.online import OnlineEstimator

    client = make_client(online_publish="replace")
    learner = client.app.state.svc.learner
    diverged = []

    def diverge(self: OnlineEstimator, n_steps: int = 1,
                stop: Callable[[], bool] | None = None) -> float:
        diverged.append(n_steps)
        self.updates += n_steps
        learner.enabled = False  # pause at once: nothing more is trained
        return float("nan")

    monkeypatch.setattr(OnlineEstimator, "update", diverge)
    client.post("/v1/transitions", json=transitions(20, seed=1), headers=AUTH)
    wait_until(lambda: bool(diverged) and learner.wait_idle(0.1))
    _written_serves_what_serves(client)


def test_a_truncated_core_of_this_log_refuses_a_forget_of_what_it_learned_from(
        make_client: Callable[..., TestClient]) -> None:
    client = make_client(learning_enabled=False, replay_core_size=100, learner_buffer=1000)
    client.post("/v1/transitions", json=transitions(20, seed=1), headers=AUTH)
    poison = client.post("/v1/transitions", json=FALSE_FALLS, headers=AUTH).json()
    wait_until(lambda: client.get("/v1/learner").json()["learner_seq"] == poison["last_seq"])
    assert client.post("/v1/checkpoints", json={"name": "trunc"}, headers=AUTH
                       ).status_code == 201
    assert client.post("/v1/model/reload", json={"name": "trunc"}, headers=AUTH
                       ).status_code == 200
    r = client.post("/v1/transitions/forget", headers=AUTH, json={
        "first_seq": poison["first_seq"], "last_seq": poison["last_seq"], "reason": "r"})
    assert r.status_code == 409 and "nothing forgotten" in r.text, r.text
    assert client.get("/v1/learner").json()["quarantined"] == 0


def test_a_forget_that_cannot_relearn_stops_the_learner_and_one_the_log_did_not_record_says_so(
        make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch) -> None:
    import concurrent.futures

    client = make_client()
    svc = client.app.state.svc
    poison = client.post("/v1/transitions", json=FALSE_FALLS, headers=AUTH).json()
    forget = {"first_seq": poison["first_seq"], "last_seq": poison["last_seq"], "reason": "r"}
    # The log does not record it in time: a 503 saying so (before, the route took the
    # log's timeout for its own wait's, and answered 500).
    stalled: concurrent.futures.Future[None] = concurrent.futures.Future()
    stalled.set_exception(TimeoutError())
    real_forget = svc.log.forget
    monkeypatch.setattr(svc.log, "forget", lambda *a: stalled)
    r = client.post("/v1/transitions/forget", json=forget, headers=AUTH)
    assert r.status_code == 503 and "did not record the forget within 60 s" in r.text, r.text
    assert "nothing forgotten" not in r.text and "forget it again" in r.text
    monkeypatch.setattr(svc.log, "forget", real_forget)
    # Recorded, but the relearn fails: before, the learner trained on on what it held
    # (the forgotten rows among it) and said ready; now it stops, and masks are refused.
    real = svc.store.publish_checkpoint

    def fails_once(checkpoint: Any) -> Any:
        monkeypatch.setattr(svc.store, "publish_checkpoint", real)
        raise MemoryError("no room for the new snapshot")

    monkeypatch.setattr(svc.store, "publish_checkpoint", fails_once)
    r = client.post("/v1/transitions/forget", json=forget, headers=AUTH)
    assert r.status_code == 503 and "The learner stops" in r.text, r.text
    # Failed by the time the answer came (before, a moment later: masks were still served).
    assert client.get("/v1/learner").json()["state"] == "failed"
    assert client.get("/health/ready").status_code == 503
    assert client.post("/v1/mask", json={"state": [0.1, 0.1], "location": "Upright"}
                       ).status_code == 503
    r = client.post("/v1/learner", json={"restart": True}, headers=AUTH)
    assert r.status_code == 200 and r.json()["quarantined"] == 30, r.text
    core = load_checkpoint(svc.started_with).replay_core
    status = client.get("/v1/learner").json()
    assert status["buffer_safe"] + status["buffer_unsafe"] == len(core), status


# --------------------------------------------------------------------------- metrics, stream


def test_metrics(client: TestClient) -> None:
    client.post("/v1/mask", json={"state": [0, 0], "location": "Upright"})
    client.post("/v1/mask", json={"state": [0], "location": "Upright"})
    client.post("/v1/transitions", json=transitions(3), headers=AUTH)
    text = client.get("/metrics").text
    assert ('safety_estimator_http_requests_total{method="POST",route="/v1/mask",status="200"}'
            ' 1.0') in text
    assert ('safety_estimator_http_requests_total{method="POST",route="/v1/mask",status="422"}'
            ' 1.0') in text
    assert 'safety_estimator_http_request_duration_seconds_bucket{le="0.001",route="/v1/mask"}' \
        in text
    for name in ("safety_estimator_model_version", "safety_estimator_learner_updates_total",
                 "safety_estimator_transitions_accepted_total 3.0",
                 "safety_estimator_log_last_seq 3.0", "safety_estimator_mask_states_total 1.0"):
        assert name in text, name


def test_a_streamed_batch_that_fails_unexpectedly_is_answered_by_its_id(
        client: TestClient) -> None:
    # Before, an unexpected error (here: the ingest checks already shut down, as when the
    # service closes) was swallowed with the disconnects, and the client waited for an
    # answer that never came.
    client.app.state.svc._checks.shutdown()
    with client.websocket_connect("/v1/stream", headers=AUTH) as ws:
        ws.send_text(json.dumps({"type": "transitions", "id": "t1", "batch_id": "ws-9",
                                 "transitions": transitions(3)}))
        err = ws.receive_json()
        assert (err["type"], err["id"], err["status"]) == ("error", "t1", 503), err
        assert "send it again under its batch_id" in err["detail"]
        ws.send_text(json.dumps({"type": "mask", "id": 2, "state": [0.1, 0.1],
                                 "location": "Upright"}))
        assert ws.receive_json()["id"] == 2  # and the stream goes on
    assert client.get("/v1/learner").json()["transitions_logged"] == 0


def test_stream(client: TestClient) -> None:
    with client.websocket_connect("/v1/stream", headers=AUTH) as ws:
        ws.send_text(json.dumps({"type": "mask", "id": 1, "state": [0.1, 0.1],
                                 "location": "Upright"}))
        reply = ws.receive_json()
        assert reply["type"] == "mask" and reply["id"] == 1 and len(reply["mask"]) == 2
        ws.send_text(json.dumps({"type": "transitions", "id": "t1", "batch_id": "ws-1",
                                 "transitions": transitions(4)}))
        ack = ws.receive_json()
        assert ack["type"] == "ack" and ack["id"] == "t1" and ack["count"] == 4
        ws.send_text(json.dumps({"type": "masks", "id": 2, "states": [[0, 0], [0.1, 0]],
                                 "location": "Upright"}))
        assert ws.receive_json()["count"] == 2
        ws.send_text('{"type": "mask", "id": 3, "state": [0.1, NaN], "location": "Upright"}')
        err = ws.receive_json()
        assert err["type"] == "error" and err["id"] == 3 and err["status"] == 422
        assert err["errors"][0]["loc"] == ["body", "state", 1]
        ws.send_text(json.dumps({"type": "dance", "id": 4}))
        assert ws.receive_json()["status"] == 422
        ws.send_text("[1, 2")
        assert ws.receive_json()["type"] == "error"
        # An id the reply could not echo as sent (too large for a float: it would come back
        # as null) or that is no string, number or null (true) is refused, not answered.
        for raw_id in ("1e400", "true"):
            ws.send_text('{"type": "mask", "id": ' + raw_id
                         + ', "state": [0.1, 0.1], "location": "Upright"}')
            err = ws.receive_json()
            assert err["type"] == "error" and err["status"] == 422 and err["id"] is None
            assert err["errors"][0]["loc"] == ["message", "id"]
        ws.send_text(json.dumps({"type": "mask", "id": 2.5, "state": [0.1, 0.1],
                                 "location": "Upright"}))
        assert ws.receive_json()["id"] == 2.5
    assert client.get("/v1/learner").json()["transitions_logged"] == 4
    with client.websocket_connect("/v1/stream") as ws:  # no token: queries yes, writes no
        ws.send_text(json.dumps({"type": "transitions", "id": 9, "transitions": transitions(1)}))
        err = ws.receive_json()
        assert err["status"] == 401 and err["id"] == 9


def test_refused_stream_writes_do_not_grow_the_servers_memory(client: TestClient) -> None:
    # Before: the connection's one auth refusal was raised again for every transitions
    # message, and an exception raised again keeps every earlier raise in its traceback:
    # a client without the write token (reads are open by default: anyone) grew the
    # server's memory by one traceback per message for as long as it stayed connected.
    import gc
    import types

    def tracebacks() -> int:  # the live ones: garbage waiting for the collector is no leak
        gc.collect()
        return sum(type(o) is types.TracebackType for o in gc.get_objects())

    message = json.dumps({"type": "transitions", "id": 1, "transitions": transitions(1)})
    with client.websocket_connect("/v1/stream") as ws:
        def refused(n: int) -> None:
            for _ in range(n):
                ws.send_text(message)
                reply = ws.receive_json()
                assert reply["status"] == 401 and reply["id"] == 1, reply

        refused(20)
        before = tracebacks()
        refused(500)
        assert tracebacks() - before < 100, "a traceback kept per refused message"


def test_stream_read_token(make_client: Callable[..., TestClient]) -> None:
    from starlette.testclient import WebSocketDenialResponse

    c = make_client(read_token="reader")
    # Refused as the HTTP routes refuse it: a 401 asking for Bearer, its problem saying why.
    with pytest.raises(WebSocketDenialResponse) as info, c.websocket_connect("/v1/stream"):
        pass
    assert info.value.status_code == 401 and info.value.headers["www-authenticate"] == "Bearer"
    assert "missing bearer token" in info.value.json()["detail"]
    with c.websocket_connect("/v1/stream", headers={"Authorization": "Bearer reader"}) as ws:
        ws.send_text(json.dumps({"type": "mask", "state": [0, 0], "location": "Upright"}))
        assert ws.receive_json()["type"] == "mask"


@contextlib.contextmanager
def _stream_to(handler: Callable[[Any], None], timeout: float) -> Iterator[Any]:
    """A StreamClient to a websockets server of `handler` on a free loopback port (one
    handler per connection, on the server's threads); both closed after."""
    import threading

    from websockets.sync.server import serve

    from service.client import StreamClient

    with serve(handler, "127.0.0.1", 0) as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        stream = StreamClient(f"ws://127.0.0.1:{server.socket.getsockname()[1]}",
                              timeout=timeout)
        try:
            yield stream
        finally:
            stream.close()
            server.shutdown()


def test_a_stream_that_timed_out_is_opened_afresh_and_takes_no_late_reply() -> None:
    # A reply that comes after its call timed out must not be taken for the next call's:
    # the next call runs on a new connection (before, the stream refused every call).
    import threading

    from service.client import ServiceTimeout

    late_sent, timed_out = threading.Event(), threading.Event()

    def answer(ws: Any) -> None:  # the first message of all is answered late, the rest at once
        for raw in ws:
            mid = json.loads(raw)["id"]
            if mid == 1:  # once its call has timed out (was: after a fixed 0.5 s)
                timed_out.wait(10)
            try:
                ws.send(json.dumps({"type": "mask", "id": mid, "mask": [1, 1],
                                    "safety": [0, 0], "all_blocked": False, "fallback": 0,
                                    "state_value": 0.0, "threshold": 0.0,
                                    "model_version": mid, "out_of_domain": False,
                                    "reason": None}))
            finally:
                if mid == 1:
                    late_sent.set()

    with _stream_to(answer, timeout=0.2) as stream:
        with pytest.raises(ServiceTimeout):
            stream.mask([0.0, 0.0], "Upright")
        timed_out.set()  # the late reply goes out now, as the next call does
        assert stream.mask([0.0, 0.0], "Upright").model_version == 2  # its own reply
        # The late one has been sent by now, to the old connection.
        assert late_sent.wait(10)
        assert stream.mask([0.0, 0.0], "Upright").model_version == 3


def _silent_websocket_server() -> tuple[socket.socket, int]:
    """A server that completes every WebSocket handshake and then never says a thing (a
    hung service): (its listening socket, its port). Served on a daemon thread."""
    import base64
    import hashlib
    import threading

    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    held: list[socket.socket] = []

    def serve() -> None:
        while True:
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            request = conn.recv(65536).decode()
            key = next(line.split(":", 1)[1].strip() for line in request.split("\r\n")
                       if line.lower().startswith("sec-websocket-key"))
            accept = base64.b64encode(hashlib.sha1(
                (key + "258EAFA5-E914-47DA-95CA-C5AB0DC85B11").encode()).digest()).decode()
            conn.sendall(("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n"
                          "Connection: Upgrade\r\nSec-WebSocket-Accept: "
                          f"{accept}\r\n\r\n").encode())
            held.append(conn)  # and silence

    threading.Thread(target=serve, daemon=True).start()
    return listener, listener.getsockname()[1]


def test_a_stream_to_a_hung_service_times_out_each_call_within_its_timeout() -> None:
    # Before, opening the stream afresh after a timeout first waited out the old one's
    # closing handshake for websockets' default 10 s, holding a shield's step that long.
    import time

    from service.client import ServiceTimeout, StreamClient

    listener, port = _silent_websocket_server()
    stream = StreamClient(f"ws://127.0.0.1:{port}", timeout=0.1)
    try:
        for _ in range(2):
            t0 = time.monotonic()
            with pytest.raises(ServiceTimeout):
                stream.mask([0.0, 0.0], "Upright")
            assert time.monotonic() - t0 < 3.0  # a bound on the wait, not a timing figure
    finally:
        stream.close()
        listener.close()


def test_a_stream_whose_peer_answers_only_other_ids_times_out_within_the_timeout() -> None:
    # Before, each message the peer sent restarted the wait, and every reply with another
    # id was kept: a peer sending such replies held the call (and memory) without end.
    import time

    from service.client import ServiceTimeout

    def chatter(ws: Any) -> None:
        for raw in ws:
            mid = json.loads(raw)["id"]
            for other in range(1000, 1400):  # never the call's own id
                ws.send(json.dumps({"type": "ack", "id": other + mid}))
                time.sleep(0.01)

    with _stream_to(chatter, timeout=0.3) as stream:
        t0 = time.monotonic()
        with pytest.raises(ServiceTimeout):
            stream.mask([0.0, 0.0], "Upright")
        assert time.monotonic() - t0 < 2.0  # a bound on the wait, not a timing figure


def test_a_stream_the_service_closed_while_idle_sends_the_next_call_on_a_fresh_one() -> None:
    # A restart while the stream sat idle: the next message finds it closed before it left,
    # so it goes once on a fresh stream (before, a shield's close() gave up on its batch).
    import threading

    opened = []
    closed = threading.Event()

    def handler(ws: Any) -> None:
        opened.append(1)
        if len(opened) == 1:
            ws.close(1012, "service restart")  # returns once the client echoed the close
            closed.set()
            return
        for raw in ws:
            mid = json.loads(raw)["id"]
            ws.send(json.dumps({"type": "ack", "id": mid, "count": 1, "first_seq": 7,
                                "last_seq": 7, "batch_id": "b", "duplicate": False}))

    with _stream_to(handler, timeout=2) as stream:
        assert closed.wait(10)  # the close has come (was: a 0.3 s sleep)
        ack = stream.post_transitions([{"state": [0.0, 0.0], "location": "Upright",
                                        "action": 0, "next_state": [0.0, 0.0],
                                        "next_location": "Upright"}], batch_id="b")
        assert ack.first_seq == 7 and len(opened) == 2


def test_startup_heap_is_frozen_out_of_the_collector(
        make_client: Callable[..., TestClient]) -> None:
    import gc

    from service.gc_policy import GEN0_THRESHOLD

    client = make_client(gc_freeze=True)  # the setting's default, which `make_client` turns off
    assert Settings.model_fields["gc_freeze"].default is True
    assert client.get("/health/ready").status_code == 200
    assert gc.get_freeze_count() > 10_000  # torch, numpy, FastAPI, the model...
    assert gc.get_threshold()[0] == GEN0_THRESHOLD


def test_shutdown_gives_the_collector_back(checkpoint: Path, tmp_path: Path) -> None:
    # Two apps in one process share the freeze; the last one to stop undoes it.
    import gc

    before = gc.get_threshold()
    assert gc.get_freeze_count() == 0  # conftest: no earlier test left the heap frozen
    first, second = (TestClient(create_app(Settings(checkpoint=checkpoint,
                                                    data_dir=tmp_path / name)))
                     for name in ("a", "b"))
    first.__enter__()
    try:
        second.__enter__()
        assert gc.get_freeze_count() > 0
    finally:
        first.__exit__(None, None, None)  # the first to start stops first
    try:
        assert gc.get_freeze_count() > 0 and gc.get_threshold() != before
    finally:
        second.__exit__(None, None, None)
    assert gc.get_freeze_count() == 0 and gc.get_threshold() == before


@pytest.mark.parametrize(("path", "doc", "field"), [
    ("/v1/learner", {"enabled": "no"}, "enabled"),
    ("/v1/learner", {"enabled": 0}, "enabled"),
    ("/v1/learner", {"restart": "yes"}, "restart"),
    ("/v1/learner", {"publish_every": "5"}, "publish_every"),
    ("/v1/learner", {"publish_every": 5.5}, "publish_every"),  # 5.0 is 5: JSON's integer
    ("/v1/learner", {"publish_every": 10**20}, "publish_every"),
    ("/v1/learner", {"updates_per_transition": True}, "updates_per_transition"),
    ("/v1/checkpoints", {"overwrite": "yes"}, "overwrite"),
    ("/v1/checkpoints", {"overwrite": 1}, "overwrite"),
    ("/v1/model/reload", {"name": 7}, "name"),
])
def test_write_routes_take_json_types_as_they_are(client: TestClient, path: str, doc: dict,
                                                  field: str) -> None:
    # As on the mask routes: a string or a number is not a boolean, a float not a count.
    before = client.get("/v1/learner").json()
    r = client.post(path, json=doc, headers=AUTH)
    assert r.status_code == 422, r.text
    assert field in json.dumps(r.json()["errors"])
    after = client.get("/v1/learner").json()
    keys = ("learning_enabled", "publish_every", "updates_per_transition", "model_version")
    assert [after[k] for k in keys] == [before[k] for k in keys]


def test_a_reload_whose_training_records_no_rule_keeps_the_model(
        client: TestClient, make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    # The learner goes on with the rule the checkpoint was trained with: a recorded rule
    # this trainer does not have is no checkpoint it can go on from.
    from service.testing import random_layers
    from trainer.checkpoint import Provenance, save_checkpoint
    from trainer.system import pendulum_spec

    spec = pendulum_spec()
    path = tmp_path / "data" / "checkpoints" / "hinge.safetensors"
    save_checkpoint(path, spec, random_layers(spec), "tanh", -0.8,
                    Provenance(config={"est_loss": "hinge"}))
    before = client.get("/v1/model").json()
    r = client.post("/v1/model/reload", json={"name": "hinge"}, headers=AUTH)
    assert r.status_code == 422, r.text
    assert "est_loss" in r.json()["detail"] and "still serving" in r.json()["detail"], r.text
    assert client.get("/v1/model").json() == before
    assert client.get("/v1/learner").json()["state"] == "running"
    # Nor does a service start on it: refused, naming the file and the field.
    from service.state import StartupError

    with pytest.raises(StartupError, match="hinge.safetensors: .*est_loss must be one of"):
        make_client(checkpoint=path)
