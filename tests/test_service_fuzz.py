"""A bounded schemathesis run against the real app: no 5xx, every answer as documented.

Every HTTP operation of the OpenAPI document is fuzzed with generated
(valid and invalid) requests through the app in process, with its lifespan
and a write token, so write routes are exercised too; then, fewer per
operation, through an app whose reads need a token too, sending the read
token, none, or a wrong one, so that the refusals (401, and 403
insufficient_scope on the writes) are held to the document as well. Checks:
no server error, status codes, content types, headers and bodies conforming
to the document. The examples per operation are few, so the run stays well
inside a minute on the 2-core machine (issue 10 asks for <= 60 s).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

schemathesis = pytest.importorskip("schemathesis")

from fastapi.testclient import TestClient  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import (  # noqa: E402
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.testing import make_checkpoint  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
TOKEN = "fuzz-secret"
READ_TOKEN = "fuzz-reader"
EXAMPLES = 100
"""Generated requests per operation."""
GUARDED_EXAMPLES = 24
"""Generated requests per operation where reads need a token: the refusals need few (each
of `GUARDED_TOKENS` gets a third), and the run stays a few seconds longer, not twice as
long."""
GUARDED_TOKENS = (READ_TOKEN, None, "not-a-token")
"""Sent in turn where reads need a token: the read token (read routes answer, write routes
refuse it 403 insufficient_scope), none (401, the bare challenge), a wrong one (401
invalid_token)."""
CHECKS = (not_a_server_error, status_code_conformance, content_type_conformance,
          response_headers_conformance, response_schema_conformance)


def _client(root: Any, read_token: str | None) -> TestClient:
    make_checkpoint(root / "base.safetensors")
    return TestClient(create_app(Settings(
        checkpoint=root / "base.safetensors", data_dir=root / "data", write_token=TOKEN,
        read_token=read_token, publish_every=50, max_batch=64, max_transitions_per_batch=64,
        gc_freeze=False)))


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    with _client(tmp_path_factory.mktemp("fuzz"), None) as c:
        yield c


@pytest.fixture(scope="module")
def guarded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The app with a read token beside its write token: every route needs a token."""
    with _client(tmp_path_factory.mktemp("fuzz-guarded"), READ_TOKEN) as c:
        yield c


def fuzz(client: TestClient, examples: int, tokens: tuple[str | None, ...]) -> dict[str, Any]:
    """Every operation of the running app's document, `examples` generated requests each,
    sent with each of `tokens` in turn; the tally, after asserting no check failed."""
    # The document of the running app; each generated request goes through the module's
    # TestClient (the service started once by its lifespan, not once per request).
    schema = schemathesis.openapi.from_dict(client.get("/openapi.json").json())
    tally: dict[str, Any] = {"cases": 0, "server_errors": 0, "violations": 0, "statuses": {}}
    problems: list[str] = []
    for result in schema.get_all_operations():
        run_operation(client, result.ok(), tally, problems, examples, tokens)
    assert problems == [], "\n".join(problems[:10])
    assert tally["server_errors"] == 0 and tally["violations"] == 0, tally
    print(f"schemathesis: {tally}")
    return tally


def test_fuzz_every_operation(client: TestClient) -> None:
    tally = fuzz(client, EXAMPLES, (TOKEN,))
    assert tally["cases"] > 100, tally


def test_fuzz_every_operation_with_the_read_token_none_or_a_wrong_one(
        guarded: TestClient) -> None:
    # Before, only the write token was sent, to an app whose reads are open: no 401 and no
    # 403 insufficient_scope was ever held to the document (its statuses, its problem
    # body, its WWW-Authenticate).
    tally = fuzz(guarded, GUARDED_EXAMPLES, GUARDED_TOKENS)
    statuses = tally["statuses"]
    assert tally["cases"] > 100, tally
    # Each refusal was met and checked, and the read token was taken where it may read.
    assert statuses.get(401, 0) > 50 and statuses.get(403, 0) > 20, statuses
    assert statuses.get(200, 0) > 10, statuses


def run_operation(client: TestClient, operation: Any, tally: dict[str, Any],
                  problems: list[str], examples: int, tokens: tuple[str | None, ...]) -> None:
    from hypothesis import given

    @given(case=operation.as_strategy())
    @settings(max_examples=examples, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    def one(case: Any) -> None:
        token = tokens[tally["cases"] % len(tokens)]  # in turn: the same on every run
        headers = {} if token is None else {"Authorization": f"Bearer {token}"}
        kwargs = case.as_transport_kwargs(base_url="http://testserver", headers=headers)
        response = client.request(**{k: v for k, v in kwargs.items()
                                     if k in ("method", "url", "headers", "params", "json",
                                              "content", "data", "cookies", "files")})
        tally["cases"] += 1
        status = response.status_code
        tally["statuses"][status] = tally["statuses"].get(status, 0) + 1
        if status >= 500:
            tally["server_errors"] += 1
        try:
            case.validate_response(response, checks=list(CHECKS), headers=headers,
                                   transport_kwargs=kwargs)
        except Exception as e:  # a failed check: count it and say which
            tally["violations"] += 1
            problems.append(f"{operation.label}: {str(e)[:400]}")

    one()
