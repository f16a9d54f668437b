"""A bounded schemathesis run against the real app: no 5xx, every answer as documented.

Every HTTP operation of the OpenAPI document is fuzzed with generated
(valid and invalid) requests through the app in process, with its lifespan
and a write token, so write routes are exercised too. Checks: no server
error, status codes, content types and bodies conforming to the document.
The examples per operation are few, so the run stays well inside a minute
on the 2-core machine (issue 10 asks for <= 60 s).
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
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.testing import make_checkpoint  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
TOKEN = "fuzz-secret"
EXAMPLES = 100
"""Generated requests per operation."""
CHECKS = (not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance)


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    root = tmp_path_factory.mktemp("fuzz")
    make_checkpoint(root / "base.safetensors")
    app = create_app(Settings(checkpoint=root / "base.safetensors", data_dir=root / "data",
                              write_token=TOKEN, publish_every=50, max_batch=64,
                              max_transitions_per_batch=64, gc_freeze=False))
    with TestClient(app) as c:
        yield c


def test_fuzz_every_operation(client: TestClient) -> None:
    # The document of the running app; each generated request goes through the module's
    # TestClient (the service started once by its lifespan, not once per request).
    schema = schemathesis.openapi.from_dict(client.get("/openapi.json").json())
    tally = {"cases": 0, "server_errors": 0, "violations": 0}
    problems: list[str] = []
    for result in schema.get_all_operations():
        run_operation(client, result.ok(), tally, problems)
    assert problems == [], "\n".join(problems[:10])
    assert tally["server_errors"] == 0 and tally["violations"] == 0, tally
    assert tally["cases"] > 100, tally
    print(f"schemathesis: {tally}")


def run_operation(client: TestClient, operation: Any, tally: dict[str, int],
                  problems: list[str]) -> None:
    from hypothesis import given

    @given(case=operation.as_strategy())
    @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    def one(case: Any) -> None:
        headers = {"Authorization": f"Bearer {TOKEN}"}
        kwargs = case.as_transport_kwargs(base_url="http://testserver", headers=headers)
        response = client.request(**{k: v for k, v in kwargs.items()
                                     if k in ("method", "url", "headers", "params", "json",
                                              "content", "data", "cookies", "files")})
        tally["cases"] += 1
        if response.status_code >= 500:
            tally["server_errors"] += 1
        try:
            case.validate_response(response, checks=list(CHECKS), headers=headers,
                                   transport_kwargs=kwargs)
        except Exception as e:  # a failed check: count it and say which
            tally["violations"] += 1
            problems.append(f"{operation.label}: {str(e)[:400]}")

    one()
