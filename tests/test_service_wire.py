"""What a client written in another language meets on the wire: raw HTTP/1.1 and raw
WebSocket handshakes against the real server on a loopback port, no Python client.

Every error is the documented problem document (`application/problem+json`, a status the
OpenAPI lists, a detail that says what is wrong), whatever part of the stack answers it.
"""

from __future__ import annotations

import base64
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.testing import WRITE_TOKEN, ServerProcess

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def server(checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    root = tmp_path_factory.mktemp("wire")
    proc = ServerProcess(checkpoint, root / "data",
                         env={"SAFETY_ESTIMATOR_WRITE_TOKEN": WRITE_TOKEN},
                         preloaded=True).start()
    yield proc
    proc.stop()


def exchange(server: ServerProcess, request: bytes) -> tuple[int, dict[str, str], bytes]:
    """Send raw bytes on a fresh connection; the status, headers (lower-cased names) and
    body of the first answer (the server closes the connection after it, or the request
    asked it to)."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(request)
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        headers = {k.strip().lower(): v.strip()
                   for k, v in (line.split(":", 1) for line in lines[1:])}
        length = int(headers.get("content-length", "0"))
        while len(body) < length:
            chunk = s.recv(65536)
            if not chunk:
                break
            body += chunk
        return status, headers, body


def handshake(path: str, extra: str = "") -> bytes:
    key = base64.b64encode(os.urandom(16)).decode()
    return (f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            f"Sec-WebSocket-Version: 13\r\n{extra}\r\n").encode()


def problem(status: int, headers: dict[str, str], body: bytes) -> dict[str, Any]:
    assert headers.get("content-type") == PROBLEM, (status, headers, body)
    doc = json.loads(body)
    assert doc["status"] == status and isinstance(doc["detail"], str), doc
    return dict(doc)


@pytest.mark.parametrize("path", ["/v1/stream/", "/stream", "/v1/mask", "/v1/model"])
def test_a_websocket_opened_where_no_websocket_is_is_a_404_naming_the_stream(
        server: ServerProcess, path: str) -> None:
    # Before: a bare 403 with an empty body, which reads as a token refused, for a URL
    # that is wrong (a trailing slash, a route that is no WebSocket).
    status, headers, body = exchange(server, handshake(path))
    assert status == 404, (status, headers, body)
    doc = problem(status, headers, body)
    assert repr(path) in doc["detail"] and "/v1/stream" in doc["detail"], doc


def test_the_stream_itself_still_opens(server: ServerProcess) -> None:
    status, headers, _ = exchange(server, handshake("/v1/stream"))
    assert status == 101 and headers["upgrade"].lower() == "websocket", headers


@pytest.mark.parametrize("method,path", [("GET", "/v1/model/"), ("GET", "/v1/learner/"),
                                         ("POST", "/v1/transitions/"),
                                         ("POST", "/v1/mask/")])
def test_a_path_with_a_trailing_slash_is_a_404_naming_the_route_not_a_redirect(
        server: ServerProcess, method: str, path: str) -> None:
    # Before: FastAPI's routes answered a 307 with an empty body (a status the OpenAPI
    # does not list) and an absolute http:// Location built from the Host header, which a
    # client behind a TLS proxy would follow in clear text with its token; the mask routes
    # answered 404. Now every route answers the 404.
    body = b"[]"
    request = (f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
               f"Authorization: Bearer {WRITE_TOKEN}\r\nContent-Type: application/json\r\n"
               f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n").encode() + body
    status, headers, raw = exchange(server, request)
    assert status == 404, (status, headers, raw)
    assert "location" not in headers
    doc = problem(status, headers, raw)
    assert repr(path) in doc["detail"] and repr(path.rstrip("/")) in doc["detail"], doc


MASK = b'{"state": [0.05, -0.2], "location": "Upright"}'


@pytest.mark.parametrize("request_bytes", [
    # Content-Length beside Transfer-Encoding (request smuggling's shape: RFC 9112 6.1)
    b"POST /v1/mask HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
    b"Content-Length: 3\r\nTransfer-Encoding: chunked\r\n\r\n2f\r\n" + MASK + b"\r\n0\r\n\r\n",
    b"GET /health/live HTTP/1.1\r\nHost: x\r\nBad Header: y\r\n\r\n",  # a space in a name
    b"GET /health/live HTTP/9.9\r\nHost: x\r\n\r\n",
    b"POST /v1/mask HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
    b"Transfer-Encoding: chunked\r\n\r\nzz\r\n",  # a chunk size that is no number
], ids=["cl-and-te", "header-name", "version", "chunk-size"])
def test_a_request_http_cannot_parse_is_a_400_problem_that_closes(
        server: ServerProcess, request_bytes: bytes) -> None:
    # Before: uvicorn's own text/plain "Invalid HTTP request received.", the one error of
    # the service that a client parsing every error as problem+json could not read.
    status, headers, body = exchange(server, request_bytes)
    assert status == 400 and headers.get("connection") == "close", (status, headers, body)
    doc = problem(status, headers, body)
    assert "not valid HTTP/1.1" in doc["detail"], doc


@pytest.mark.parametrize("request_bytes,status", [
    (handshake("/v1/stream").replace(b"Version: 13", b"Version: 8"), 400),
    (b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
     b"Sec-WebSocket-Version: 13\r\n\r\n", 400),  # no Sec-WebSocket-Key
], ids=["version", "no-key"])
def test_a_websocket_handshake_the_protocol_refuses_is_a_problem_too(
        server: ServerProcess, request_bytes: bytes, status: int) -> None:
    # Before: the websockets library's text/plain "Failed to open a WebSocket connection:
    # ...". The reason it names stays in the detail.
    got, headers, body = exchange(server, request_bytes)
    assert got == status, (got, headers, body)
    doc = problem(got, headers, body)
    assert "WebSocket" in doc["detail"] and "Sec-WebSocket-" in doc["detail"], doc
    assert headers.get("content-length") == str(len(body))


@pytest.mark.parametrize("request_bytes,status", [
    (handshake("/v1/stream?x=" + "a" * 9000), 414),  # a line over the library's 8192 bytes
    (handshake("/v1/stream", "X-Long: " + "b" * 9000 + "\r\n"), 431),
    (handshake("/v1/stream", "".join(f"X-H{i}: 1\r\n" for i in range(130))), 431),  # > 128
], ids=["long-line", "long-header", "many-headers"])
def test_a_websocket_handshake_over_the_protocols_limits_is_a_problem_too(
        server: ServerProcess, request_bytes: bytes, status: int) -> None:
    # The HTTP parser takes these, and the websockets library refuses them before any
    # accept: before, in its text/plain ("Failed to open a WebSocket connection: ...").
    got, headers, body = exchange(server, request_bytes)
    assert got == status, (got, headers, body)
    doc = problem(got, headers, body)
    assert "expected no more than" in doc["detail"], doc
    assert headers.get("content-length") == str(len(body))


@pytest.mark.parametrize("status,text,detail", [
    (500, "Internal Server Error", "internal error"),  # uvicorn's, the app raised before accept
    (403, "", "Forbidden"),  # uvicorn's to a close before accept: no text at all
    (405, "Failed to open a WebSocket connection: unsupported HTTP method: POST.\n", "POST"),
])
def test_every_refusal_the_websocket_library_writes_is_a_problem(
        status: int, text: str, detail: str) -> None:
    # The refusals no request here reaches (uvicorn's 500 and 403) go through the same
    # `reject` as those above; a 500 says what every 500 says (`problems.INTERNAL_ERROR`).
    from websockets.server import ServerProtocol

    from service.main import _problem_reject

    response = _problem_reject(ServerProtocol().reject)(status, text)
    headers = {k.lower(): v for k, v in response.headers.raw_items()}
    doc = problem(status, headers, response.body)
    assert detail in doc["detail"] and headers["content-length"] == str(len(response.body))
    assert response.headers.get_all("Content-Type") == [PROBLEM]


def post(server: ServerProcess, path: str, body: bytes) -> tuple[int, dict[str, Any]]:
    request = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
               f"Authorization: Bearer {WRITE_TOKEN}\r\nContent-Type: application/json\r\n"
               f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n").encode() + body
    status, _, raw = exchange(server, request)
    return status, json.loads(raw)


ROW = ('{"state": [0.05, -0.2], "location": "Upright", "action": %s, '
       '"next_state": [0.03, -0.1], "next_location": "Upright"}')


@pytest.mark.parametrize("number,hundred", [("1.0", "100.0"), ("1e0", "1e2"),
                                            ("1E+0", "1E+2"), ("0.1e1", "0.1e3")])
def test_an_integer_written_as_a_float_is_the_integer_the_openapi_admits(
        server: ServerProcess, number: str, hundred: str) -> None:
    # JSON has one number type, and the OpenAPI's "integer" (JSON Schema 2020-12) admits
    # any number with a zero fractional part: encoders that hold numbers as doubles write
    # an action index 1 as 1.0. Before, each was a 422 "Input should be a valid integer".
    status, ack = post(server, "/v1/transitions", f"[{ROW % number}]".encode())
    assert status == 200 and ack["count"] == 1, ack
    status, learner = post(server, "/v1/learner", b'{"publish_every": %s}' % hundred.encode())
    assert status == 200 and learner["publish_every"] == 100, learner
    status, doc = post(server, "/v1/transitions/forget",
                       b'{"first_seq": %s, "last_seq": 1e9, "reason": "x"}' % number.encode())
    assert status == 409 and "beyond the log" in doc["detail"], doc  # parsed: judged


@pytest.mark.parametrize("number", ["1.5", "true", '"1"', "1e300", "9007199254740993.0"])
def test_a_number_that_is_no_integer_is_still_refused_as_one(
        server: ServerProcess, number: str) -> None:
    status, doc = post(server, "/v1/transitions", f"[{ROW % number}]".encode())
    assert status == 422 and doc["errors"][0]["loc"][:3] == ["body", 0, "action"], doc
    status, doc = post(server, "/v1/learner", b'{"publish_every": %s}' % number.encode())
    assert status == 422 and doc["errors"][0]["loc"] == ["body", "publish_every"], doc


@pytest.mark.parametrize("path,query,body", [
    ("/v1/transitions", "BATCH_ID=b-7", f"[{ROW % 1}]"),  # the id misspelt: stored twice
    ("/v1/transitions", "batchId=b-7", f"[{ROW % 1}]"),
    ("/v1/mask", "threshold=0.99", MASK.decode()),  # a threshold that would not apply
    ("/v1/masks", "location=Fallen", '{"states": [[0.05, -0.2]], "location": "Upright"}'),
    ("/v1/learner", "enabled=false", "{}"),
])
def test_a_query_parameter_no_route_takes_is_refused_naming_it(
        server: ServerProcess, path: str, query: str, body: str) -> None:
    # Before: ignored. A batch id misspelt in the query (?BATCH_ID=) was stored without
    # one, so the client's retry stored the batch twice; a threshold put in the query
    # answered at the served one, which may block less than the client asked for.
    before = post(server, "/v1/learner", b"{}")[1]["transitions_logged"]
    status, doc = post(server, f"{path}?{query}", body.encode())
    assert status == 422, doc
    name = query.split("=")[0]
    assert doc["errors"][0]["loc"] == ["query", name] and repr(name) in doc["detail"], doc
    assert post(server, "/v1/learner", b"{}")[1]["transitions_logged"] == before


def test_the_batch_id_parameter_is_still_taken(server: ServerProcess) -> None:
    status, ack = post(server, "/v1/transitions?batch_id=wire-q-1", f"[{ROW % 1}]".encode())
    assert status == 200 and ack["batch_id"] == "wire-q-1", ack


def test_an_answer_to_unknown_query_parameters_does_not_grow_with_them(
        server: ServerProcess) -> None:
    # As a body's errors: at most MAX_ERRORS of them, and a value quoted cut short in a
    # message. Before, every parameter had its error and its repr in full (500 names: 65
    # KB of answer to a 4 KB line; one name of 5000 characters, three copies of it).
    from service.validation import MAX_ERRORS

    query = "&".join(f"p{i}=1" for i in range(500))
    status, doc = post(server, f"/v1/mask?{query}", MASK)
    assert status == 422 and len(doc["errors"]) == MAX_ERRORS, len(doc["errors"])
    assert [e["loc"] for e in doc["errors"]] == [["query", f"p{i}"] for i in range(MAX_ERRORS)]
    name = "n" * 5000
    status, doc = post(server, f"/v1/mask?{name}=1", MASK)
    assert status == 422 and doc["errors"][0]["loc"] == ["query", name], doc["detail"][:200]
    assert len(doc["errors"][0]["msg"]) < 300 and "5000 characters" in doc["errors"][0]["msg"]


# --------------------------------------------------------------------------- bearer tokens

READ_TOKEN = "read-secret"


@pytest.fixture(scope="module")
def guarded(checkpoint: Path, tmp_path_factory: pytest.TempPathFactory
            ) -> Iterator[ServerProcess]:
    """A server whose reads need a token too: the read token (reads only) or the write
    token (reads and writes)."""
    root = tmp_path_factory.mktemp("wire-guarded")
    proc = ServerProcess(checkpoint, root / "data",
                         env={"SAFETY_ESTIMATOR_WRITE_TOKEN": WRITE_TOKEN,
                              "SAFETY_ESTIMATOR_READ_TOKEN": READ_TOKEN},
                         preloaded=True).start()
    yield proc
    proc.stop()


def send(server: ServerProcess, method: str, path: str, body: bytes = b"",
         token: str | None = None) -> tuple[int, dict[str, str], bytes]:
    """One request as a client in another language writes it, with `token` (none: no
    Authorization header)."""
    auth = f"Authorization: Bearer {token}\r\n" if token is not None else ""
    request = (f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{auth}"
               f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
               "Connection: close\r\n\r\n").encode() + body
    return exchange(server, request)


WRITES = [("/v1/transitions", f"[{ROW % 1}]"),
          ("/v1/transitions/forget", '{"first_seq": 1, "last_seq": 1, "reason": "x"}'),
          ("/v1/checkpoints", "{}"), ("/v1/model/reload", "{}"),
          ("/v1/learner", '{"enabled": true}')]
INSUFFICIENT = 'Bearer error="insufficient_scope"'
INVALID = 'Bearer error="invalid_token"'


@pytest.mark.parametrize("path,body", WRITES)
def test_a_read_token_on_a_write_route_is_a_403_insufficient_scope(
        guarded: ServerProcess, path: str, body: str) -> None:
    # RFC 6750 3.1: a valid token without the scope asked for is 403 insufficient_scope;
    # 401 says the token itself is missing or unknown. Before, the read token got a 401
    # "invalid bearer token", which a controller reads as "wrong token, send it again".
    status, headers, raw = send(guarded, "POST", path, body.encode(), READ_TOKEN)
    assert status == 403, (status, headers, raw)
    assert headers.get("www-authenticate") == INSUFFICIENT, headers
    doc = problem(status, headers, raw)
    assert doc["bearer_error"] == "insufficient_scope", doc
    assert "read" in doc["detail"] and "SAFETY_ESTIMATOR_WRITE_TOKEN" in doc["detail"], doc


@pytest.mark.parametrize("method,path,body", [
    ("POST", "/v1/transitions", f"[{ROW % 1}]"), ("POST", "/v1/mask", MASK.decode()),
    ("GET", "/v1/model", ""), ("GET", "/metrics", "")])
def test_an_unknown_token_is_a_401_invalid_token_and_none_a_bare_challenge(
        guarded: ServerProcess, method: str, path: str, body: str) -> None:
    status, headers, raw = send(guarded, method, path, body.encode(), "not-a-token")
    assert status == 401 and headers.get("www-authenticate") == INVALID, (status, headers)
    assert problem(status, headers, raw)["bearer_error"] == "invalid_token"
    # No credentials at all: the challenge alone, without an error code (RFC 6750 3.1).
    status, headers, raw = send(guarded, method, path, body.encode())
    assert status == 401 and headers.get("www-authenticate") == "Bearer", (status, headers)
    assert "bearer_error" not in problem(status, headers, raw)
    # The write token may do both; the read token reads.
    status, _, raw = send(guarded, method, path, body.encode(), WRITE_TOKEN)
    assert status == 200, raw
    if method == "GET" or path == "/v1/mask":
        assert send(guarded, method, path, body.encode(), READ_TOKEN)[0] == 200


def test_the_stream_handshake_and_its_writes_answer_as_the_http_routes_do(
        guarded: ServerProcess) -> None:
    from websockets.sync.client import connect

    for extra, challenge in (("Authorization: Bearer not-a-token\r\n", INVALID),
                             ("", "Bearer")):
        status, headers, raw = exchange(guarded, handshake("/v1/stream", extra))
        assert status == 401 and headers.get("www-authenticate") == challenge, (status, raw)
    url = f"ws://127.0.0.1:{guarded.port}/v1/stream"
    transitions = json.dumps({"type": "transitions", "id": 5,
                              "transitions": [json.loads(ROW % 1)]})
    # A stream opened with the read token: queries yes, transitions refused as over HTTP,
    # with the RFC 6750 code in the reply (a message has no WWW-Authenticate header).
    # Before: a 401 "invalid bearer token for a write route".
    with connect(url, additional_headers={"Authorization": f"Bearer {READ_TOKEN}"}) as ws:
        ws.send(transitions)
        reply = json.loads(ws.recv(timeout=10))
        assert reply["type"] == "error" and reply["id"] == 5, reply
        assert reply["status"] == 403 and reply["bearer_error"] == "insufficient_scope", reply
        assert "SAFETY_ESTIMATOR_WRITE_TOKEN" in reply["detail"], reply
        ws.send(json.dumps({"type": "mask", "id": 6, **json.loads(MASK)}))
        assert json.loads(ws.recv(timeout=10))["type"] == "mask"  # the session goes on
    with connect(url, additional_headers={"Authorization": f"Bearer {WRITE_TOKEN}"}) as ws:
        ws.send(transitions)
        reply = json.loads(ws.recv(timeout=10))
        assert reply["type"] == "ack" and reply["count"] == 1, reply


EMPTY_BEARER = ("the Authorization header names the Bearer scheme but carries no token: "
                "send 'Authorization: Bearer <token>'")


def test_a_bearer_credential_is_one_token_after_the_scheme_and_any_blanks(
        guarded: ServerProcess) -> None:
    # The scheme and the token apart by a tab are the Bearer scheme and its token; a
    # credential with blanks inside (no token of a service has any: service.token_problem)
    # is malformed, a 400 invalid_request naming why. Before, "Bearer<TAB>tok" was read as
    # another scheme (401 "missing bearer token": the client had sent one) and "Bearer tok
    # x" as a wrong token (401 invalid_token).
    def model(credential: str) -> tuple[int, dict[str, str], bytes]:
        return exchange(guarded, (f"GET /v1/model HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                                  f"Authorization: {credential}\r\nConnection: close\r\n"
                                  "\r\n").encode())

    status, _, raw = model(f"Bearer\t{WRITE_TOKEN}")
    assert status == 200, raw
    for credential in (f"Bearer {WRITE_TOKEN} x", f"Bearer {WRITE_TOKEN}\tx"):
        status, headers, raw = model(credential)
        assert status == 400, (credential, status, raw)
        assert headers.get("www-authenticate") == 'Bearer error="invalid_request"', headers
        doc = problem(status, headers, raw)
        assert doc["bearer_error"] == "invalid_request", doc
        assert "blanks inside" in doc["detail"] and WRITE_TOKEN not in doc["detail"], doc


@pytest.mark.parametrize("credential", ["Bearer", "Bearer    ", "bearer \t "])
def test_the_bearer_scheme_with_no_token_is_a_400_invalid_request_on_every_route(
        server: ServerProcess, guarded: ServerProcess, credential: str) -> None:
    # RFC 6750 3.1: a malformed request is 400 invalid_request. Before, `Bearer` with
    # nothing after it (a client whose token variable is empty) was taken for no token at
    # all: a 401 "missing bearer token" with the bare challenge on a guarded route, and
    # nothing at all where reads are open. As two Authorization headers, it is refused
    # wherever a token is read, the stream's handshake too, also where reads are open.
    routes = [("POST", path, body) for path, body in WRITES] + [
        ("POST", "/v1/mask", MASK.decode()), ("GET", "/v1/model", ""), ("GET", "/metrics", "")]
    for proc in (server, guarded):
        for method, path, body in routes:
            request = (f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                       f"Authorization: {credential}\r\nContent-Type: application/json\r\n"
                       f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n{body}")
            status, headers, raw = exchange(proc, request.encode())
            assert status == 400, (path, status, raw)
            assert headers.get("www-authenticate") == 'Bearer error="invalid_request"', headers
            doc = problem(status, headers, raw)
            assert (doc["bearer_error"], doc["detail"]) == ("invalid_request", EMPTY_BEARER)
        status, headers, raw = exchange(proc, handshake("/v1/stream",
                                                        f"Authorization: {credential}\r\n"))
        assert status == 400, (status, raw)
        assert headers.get("www-authenticate") == 'Bearer error="invalid_request"', headers
        doc = problem(status, headers, raw)
        assert (doc["bearer_error"], doc["detail"]) == ("invalid_request", EMPTY_BEARER)
    # A token after the scheme is judged as before: no token of the service's is a 401.
    status, headers, _ = send(guarded, "GET", "/v1/model", token="  not-a-token")
    assert status == 401 and headers.get("www-authenticate") == INVALID, headers


def test_the_challenge_header_is_documented_where_it_is_sent_and_as_it_is_sent(
        guarded: ServerProcess) -> None:
    # Before: no response of the OpenAPI listed WWW-Authenticate, so a client generated from
    # it (or a check against it) knew nothing of the RFC 6750 code the 401s and 403s carry.
    # Every operation's 400, 401 and 403 now declare it (required on a 401, which always
    # has it), with the values it takes, and every answer sent here agrees with that.
    import re

    status, _, raw = send(guarded, "GET", "/openapi.json")
    assert status == 200, raw
    declared: dict[tuple[str, str, int], dict[str, Any]] = {}
    for path, item in json.loads(raw)["paths"].items():
        for method, op in item.items():
            for code in ("400", "401", "403"):
                if code in op["responses"] and not path.startswith("/health/"):
                    header = op["responses"][code].get("headers", {}).get("WWW-Authenticate")
                    assert header is not None, (method, path, code)
                    assert header["required"] is (code == "401"), (method, path, code, header)
                    declared[(method.upper(), path, int(code))] = header
    assert {code for _, _, code in declared} == {400, 401, 403}, declared

    seen: set[int] = set()
    for method, path in sorted({(m, p) for m, p, _ in declared}):
        answers = [send(guarded, method, path, b"{}", token)
                   for token in (None, "not-a-token", READ_TOKEN)]
        twice = (f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                 f"Authorization: Bearer {READ_TOKEN}\r\nAuthorization: Bearer {READ_TOKEN}"
                 "\r\nContent-Length: 0\r\nConnection: close\r\n\r\n").encode()
        answers.append(exchange(guarded, twice))
        for got, headers, body in answers:
            if got not in (400, 401, 403):
                continue
            header = declared.get((method, path, got))
            assert header is not None, (method, path, got, body)  # a status it lists
            value = headers.get("www-authenticate")
            if value is None:
                assert not header["required"], (method, path, got, headers)
                continue
            assert re.fullmatch(header["schema"]["pattern"], value), (method, path, value)
            seen.add(got)
    assert seen == {400, 401, 403}, seen  # each kind of challenge was sent and checked


def test_a_stream_judges_the_write_token_before_a_transitions_message_s_content(
        server: ServerProcess, guarded: ServerProcess) -> None:
    # As over HTTP (51ae55a): a caller who may not write learns nothing of what the
    # transitions validate. Before, a message with a key said twice (in a row, or in the
    # message itself) was answered 422 naming it, ahead of the 401 or 403 its token gets.
    from websockets.sync.client import connect

    row = ROW % 1
    repeated = (f'{{"type": "transitions", "id": 7, "transitions": [{row[:-1]}, '
                f'"action": 0}}]}}',
                f'{{"type": "transitions", "id": 7, "batch_id": "b-1", "batch_id": "b-2", '
                f'"transitions": [{row}]}}')
    for proc, token, status, code in ((guarded, READ_TOKEN, 403, "insufficient_scope"),
                                      (server, None, 401, None),
                                      (server, WRITE_TOKEN, 422, None)):
        headers = {} if token is None else {"Authorization": f"Bearer {token}"}
        with connect(f"ws://127.0.0.1:{proc.port}/v1/stream",
                     additional_headers=headers) as ws:
            for message in repeated:
                ws.send(message)
                reply = json.loads(ws.recv(timeout=10))
                assert reply["type"] == "error" and reply["id"] == 7, reply
                assert (reply["status"], reply.get("bearer_error")) == (status, code), reply
                if status == 422:  # the write token: the content is judged, and named
                    assert reply["errors"][0]["loc"][0] == "message", reply
            # A message whose own type is said twice is no kind's (a reader may keep the
            # "mask"): its repeated key is said to every caller, as a request to no route
            # is a 404 before any token is asked for.
            ws.send(f'{{"type": "mask", "id": 8, "type": "transitions", '
                    f'"transitions": [{row}]}}')
            reply = json.loads(ws.recv(timeout=10))
            assert (reply["status"], reply["errors"][0]["type"]) == (422, "duplicate_key"), reply


@pytest.mark.parametrize("path,query,body", [
    ("/v1/transitions", "BATCH_ID=b-9", f"[{ROW % 1}]"),
    ("/v1/learner", "enabled=false", "{}"),
    ("/v1/checkpoints", "name=x", "{}"),
    ("/v1/mask", "threshold=0.99", MASK.decode()),
    ("/v1/masks", "location=Fallen", '{"states": [[0.05, -0.2]], "location": "Upright"}'),
])
def test_a_stray_query_parameter_is_judged_after_the_token(
        guarded: ServerProcess, path: str, query: str, body: str) -> None:
    # Before: the 422 naming the parameter came ahead of auth, so a caller without a token
    # learnt what the route validates (and a controller read "fix the request" where the
    # fix was its token). The token is judged first, as without the parameter.
    def logged() -> int:
        status, _, raw = send(guarded, "GET", "/v1/learner", token=READ_TOKEN)
        assert status == 200, raw
        return int(json.loads(raw)["transitions_logged"])

    before = logged()
    write = path not in ("/v1/mask", "/v1/masks")
    expected = [(None, 401, "Bearer"), ("not-a-token", 401, INVALID),
                (READ_TOKEN, 403 if write else 422, INSUFFICIENT if write else None),
                (WRITE_TOKEN, 422, None)]
    for token, status, challenge in expected:
        got, headers, raw = send(guarded, "POST", f"{path}?{query}", body.encode(), token)
        assert (got, headers.get("www-authenticate")) == (status, challenge), (token, raw)
        doc = problem(got, headers, raw)
        if got == 422:
            name = query.split("=")[0]
            assert doc["errors"][0]["loc"] == ["query", name], doc
    assert logged() == before  # nothing was done


def test_a_stray_query_parameter_of_an_open_read_is_still_refused_without_a_token(
        server: ServerProcess) -> None:
    # Where reads are open no token is asked for, and the parameter gets its 422.
    status, headers, raw = send(server, "POST", "/v1/mask?threshold=0.99", MASK)
    assert status == 422 and problem(status, headers, raw)["errors"][0]["loc"] == [
        "query", "threshold"], raw
    status, headers, _ = send(server, "POST", "/v1/transitions?BATCH_ID=b", f"[{ROW % 1}]"
                              .encode())
    assert status == 401 and headers.get("www-authenticate") == "Bearer", status


# --------------------------------------------------------------------------- union fields


@pytest.mark.parametrize("action", ["true", "null", "1.5", "[1]", '{"a": 1}'])
def test_an_action_of_neither_form_is_named_by_its_field_not_by_a_union_member(
        server: ServerProcess, action: str) -> None:
    # Before: two errors, at body.0.action.int and body.0.action.str (pydantic's tags for
    # the members of `int | str`), neither of them a field a client can find in the
    # schema, each saying half of what is accepted.
    forms = [("/v1/transitions", f"[{ROW % action}]", "application/json", ["body", 0]),
             ("/v1/transitions", f'{{"transitions": [{ROW % action}]}}', "application/json",
              ["body", "transitions", 0]),
             ("/v1/transitions?batch_id=nd-1", ROW % action, "application/x-ndjson",
              ["body", "line", 1])]
    for path, body, kind, at in forms:
        request = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                   f"Authorization: Bearer {WRITE_TOKEN}\r\nContent-Type: {kind}\r\n"
                   f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n{body}").encode()
        status, headers, raw = exchange(server, request)
        doc = problem(status, headers, raw)
        assert status == 422 and [e["loc"] for e in doc["errors"]] == [[*at, "action"]], doc
        msg = doc["errors"][0]["msg"]
        assert "action index" in msg and "action name" in msg, msg


def test_a_location_of_neither_form_is_named_by_its_field_or_by_the_item_at_fault(
        server: ServerProcess) -> None:
    def errors(location: str) -> list[dict[str, Any]]:
        status, doc = post(server, "/v1/masks",
                           f'{{"states": [[0.05, -0.2], [0.1, 0.0]], "location": {location}}}'
                           .encode())
        assert status == 422, doc
        return list(doc["errors"])

    # Neither a name nor a list: one error at the field, saying both forms.
    (err,) = errors("3")
    assert err["loc"] == ["body", "location"], err
    assert "one location name for all states, or one name per state" in err["msg"], err
    # A list with an item that is no name: the item, not "location should be a string".
    (err,) = errors('["Upright", 3]')
    assert err["loc"] == ["body", "location", 1] and "string" in err["msg"], err


def test_a_stream_message_names_the_union_field_as_the_http_route_does(
        server: ServerProcess) -> None:
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{server.port}/v1/stream",
                 additional_headers={"Authorization": f"Bearer {WRITE_TOKEN}"}) as ws:
        ws.send(f'{{"type": "transitions", "id": 1, "transitions": [{ROW % "true"}]}}')
        reply = json.loads(ws.recv(timeout=10))
        assert reply["status"] == 422, reply
        assert [e["loc"] for e in reply["errors"]] == [["body", "transitions", 0, "action"]], reply
