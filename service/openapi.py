"""OpenAPI for routes that parse their own bodies (for speed, or for NDJSON).

Those routes declare `openapi_extra=request_body(...)` and the schemas of
their TypedDict request types are added to the components here, so that
/docs shows exactly what the validators accept. The mask app
(`service.routes.mask`) is no route of the router: `create_app` hands its
path items in.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import TypeAdapter

from service.problems import MEDIA_TYPE
from service.schemas import (
    ErrorItem,
    MaskQuery,
    MaskResult,
    MasksQuery,
    MasksResult,
    Problem,
    TransitionBatchIn,
    TransitionIn,
    ValidationProblem,
)

REQUEST_SCHEMAS: dict[str, TypeAdapter[Any]] = {
    "MaskQuery": TypeAdapter(MaskQuery),
    "MasksQuery": TypeAdapter(MasksQuery),
    "TransitionIn": TypeAdapter(TransitionIn),
    "TransitionBatchIn": TypeAdapter(TransitionBatchIn),
}


RESPONSE_SCHEMAS: dict[str, TypeAdapter[Any]] = {
    model.__name__: TypeAdapter(model)
    for model in (MaskResult, MasksResult, Problem, ValidationProblem, ErrorItem)
}
"""What the mask app answers (`service.routes.mask`): no route declares these models."""


def _ref(name: str) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{name}"}


def request_body(name: str) -> dict[str, Any]:
    """openapi_extra for a JSON body of the named request schema."""
    return {"requestBody": {"required": True, "content": {"application/json": {
        "schema": _ref(name)}}}}


def transitions_body() -> dict[str, Any]:
    """POST /v1/transitions: an array, an object with a batch id, or NDJSON lines."""
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"oneOf": [
            {"type": "array", "items": _ref("TransitionIn")}, _ref("TransitionBatchIn")]}},
        "application/x-ndjson": {"schema": _ref("TransitionIn"),
                                 "description": "one TransitionIn object per line"},
    }}}


def _problem_content(responses: dict[str, Any]) -> None:
    """Error responses are application/problem+json, 422s the ValidationProblem."""
    for status, doc in responses.items():
        if status[:1] not in "45":
            continue
        content = doc.get("content", {})
        schema = content.pop("application/json", {}).get("schema") or content.get(
            MEDIA_TYPE, {}).get("schema") or _ref("Problem")
        if status == "422":
            schema = _ref("ValidationProblem")
        doc["content"] = {MEDIA_TYPE: {"schema": schema}}


def _fix_operations(schema: dict[str, Any], reads_open: bool) -> None:
    """Each operation says exactly what it returns and whether it needs a token.

    Write routes declare the bearer scheme (their dependency does); read
    routes need it only when a read token is set; the health probes never.
    """
    for path, item in schema.get("paths", {}).items():
        for method, op in item.items():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            if path.startswith("/health/"):
                op.pop("security", None)
            elif not op.get("security"):
                op.pop("security", None)
                if not reads_open:
                    op["security"] = [{"HTTPBearer": []}]
            if not op.get("security"):
                op["responses"].pop("401", None)
            if method == "get" or "requestBody" not in op and not op.get("parameters"):
                for status in ("408", "413", "415", "422"):
                    op["responses"].pop(status, None)
            if not path.startswith("/health/"):  # probes answer with their own document
                _problem_content(op["responses"])


def install(app: FastAPI, extra_paths: dict[str, dict[str, Any]], reads_open: bool = True
            ) -> None:
    """Replace app.openapi with one that also carries REQUEST_SCHEMAS and `extra_paths`."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version,
                             description=app.description, routes=app.routes)
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        schema.setdefault("paths", {}).update(extra_paths)
        for name, adapter in {**REQUEST_SCHEMAS, **RESPONSE_SCHEMAS}.items():
            doc = adapter.json_schema(ref_template="#/components/schemas/{model}")
            for sub, sub_doc in doc.pop("$defs", {}).items():
                components.setdefault(sub, sub_doc)
            components[name] = doc
        _fix_operations(schema, reads_open)
        for unused in ("HTTPValidationError", "ValidationError"):
            components.pop(unused, None)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
