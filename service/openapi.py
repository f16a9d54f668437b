"""OpenAPI for routes that parse their own bodies (for speed, or for NDJSON).

Those routes declare their body with `openapi_extra` (`transitions_body`), and
the schemas of their TypedDict request types are added to the components
here, so that /docs shows exactly what the validators accept. The mask app
(`service.routes.mask`) is no route of the router: `create_app` hands its
path items in (built with `request_body` and `ref`), and they get the same
security, 401 and problem+json treatment as every route.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import TypeAdapter

from service.problems import MEDIA_TYPE
from service.schemas import (
    REQUESTS,
    ErrorItem,
    MaskResult,
    MasksResult,
    Problem,
    ValidationProblem,
)
from service.security import CHALLENGE, CHALLENGES
from trainer.system import SystemSpec
from trainer.transitions import LOCATION_KEYS, STATE_KEYS

# The last four are read by the routes themselves after auth
# (`service.routes.common.json_body`), so FastAPI does not document them.
REQUEST_SCHEMAS: dict[str, TypeAdapter[Any]] = {t.__name__: TypeAdapter(t) for t in REQUESTS}


RESPONSE_SCHEMAS: dict[str, TypeAdapter[Any]] = {
    model.__name__: TypeAdapter(model)
    for model in (MaskResult, MasksResult, Problem, ValidationProblem, ErrorItem)
}
"""What the mask app answers (`service.routes.mask`): no route declares these models."""


def ref(name: str) -> dict[str, str]:
    """A JSON reference to the named component schema."""
    return {"$ref": f"#/components/schemas/{name}"}


def request_body(name: str, required: bool = True) -> dict[str, Any]:
    """openapi_extra for a JSON body of the named request schema."""
    return {"requestBody": {"required": required, "content": {"application/json": {
        "schema": ref(name)}}}}


def transitions_body() -> dict[str, Any]:
    """POST /v1/transitions: an array, an object with a batch id, or NDJSON lines."""
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"oneOf": [
            {"type": "array", "items": ref("TransitionIn")}, ref("TransitionBatchIn")]}},
        "application/x-ndjson": {"schema": ref("TransitionIn"),
                                 "description": "one TransitionIn object per line"},
    }}}


def _problem_content(responses: dict[str, Any]) -> None:
    """Error responses are application/problem+json, 422s the ValidationProblem."""
    for status, doc in responses.items():
        if status[:1] not in "45":
            continue
        content = doc.get("content", {})
        schema = content.pop("application/json", {}).get("schema") or content.get(
            MEDIA_TYPE, {}).get("schema") or ref("Problem")
        if status == "422":
            schema = ref("ValidationProblem")
        doc["content"] = {MEDIA_TYPE: {"schema": schema}}


def _challenge_headers(responses: dict[str, Any]) -> None:
    """The `WWW-Authenticate` header on each auth refusal's status an operation lists
    (`service.security.CHALLENGES`: required on a 401, which always has it)."""
    for status, (required, pattern, when) in CHALLENGES.items():
        if str(status) in responses:
            responses[str(status)].setdefault("headers", {})[CHALLENGE] = {
                "description": f"the RFC 6750 challenge: {when}", "required": required,
                "schema": {"type": "string", "pattern": f"^{pattern}$"}}


def _fix_operations(schema: dict[str, Any], reads_open: bool) -> None:
    """Each operation says exactly what it returns and whether it needs a token.

    Write routes declare the bearer scheme (their dependency does); read
    routes need it only when a read token is set; the health probes never.
    A HEAD operation declares its statuses without a body.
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
            if method == "head":  # a HEAD answer is its headers: it has no body to declare
                for doc in op["responses"].values():
                    doc.pop("content", None)
            elif not path.startswith("/health/"):  # probes answer with their own document
                _problem_content(op["responses"])
            if not path.startswith("/health/"):  # every other route judges a token
                _challenge_headers(op["responses"])


def example_state(spec: SystemSpec) -> list[float]:
    """A state valid on `spec` for examples: the middle of each dimension's domain (0 where
    a side is unbounded, clipped into the other side)."""
    out = []
    for d in spec.state:
        if d.low is not None and d.high is not None:
            out.append((d.low + d.high) / 2.0)
        else:
            out.append(min(max(0.0, d.low if d.low is not None else 0.0),
                           d.high if d.high is not None else 0.0))
    return out


def specialise(schema: dict[str, Any], spec: SystemSpec) -> None:
    """Fit the request and answer schemas to the loaded system: state lengths, location and
    action names as enums, and examples that are valid on it."""
    comps = schema.get("components", {}).get("schemas", {})
    n, n_act = spec.n_state, spec.n_actions
    locations = list(spec.monitor.locations)
    start = spec.monitor.locations[spec.monitor.initial_index]
    state = example_state(spec)
    names = ", ".join(spec.state_names)

    def vector(prop: dict[str, Any], length: int, example: list[Any] | None = None) -> None:
        prop.update(minItems=length, maxItems=length)
        if example is not None:
            prop["examples"] = [example]

    def location(prop: dict[str, Any]) -> None:
        prop.update(enum=locations, examples=[start])

    if "MaskQuery" in comps:
        p = comps["MaskQuery"]["properties"]
        vector(p["state"], n, state)
        p["state"]["description"] = f"the state: {names}"
        location(p["location"])
    if "MasksQuery" in comps:
        p = comps["MasksQuery"]["properties"]
        p["states"]["items"].update(minItems=n, maxItems=n)
        p["states"]["examples"] = [[state, state]]
        p["location"] = {"anyOf": [{"type": "string", "enum": locations},
                                   {"type": "array", "items": {"type": "string",
                                                               "enum": locations}}],
                         "description": "one location name for all states, or one per state",
                         "examples": [start]}
    if "TransitionIn" in comps:
        p = comps["TransitionIn"]["properties"]
        for key in STATE_KEYS:
            vector(p[key], n, state)
        for key in LOCATION_KEYS:
            location(p[key])
        p["action"] = {"anyOf": [{"type": "integer", "minimum": 0, "maximum": n_act - 1},
                                 {"type": "string", "enum": list(spec.actions)}],
                       "description": f"action index or name: {', '.join(spec.actions)}",
                       "examples": [0]}
    for name in ("MaskResult",):
        if name in comps:
            for key in ("mask", "safety"):
                if key in comps[name].get("properties", {}):
                    comps[name]["properties"][key].update(minItems=n_act, maxItems=n_act)
    info = schema.setdefault("info", {})
    info["description"] = (info.get("description") or "") + (
        f"\n\nLoaded system: **{spec.name}**; state ({names}); actions "
        f"({', '.join(spec.actions)}); monitor locations ({', '.join(locations)}).")


def batch_limits(schema: dict[str, Any], max_batch: int, max_transitions: int) -> None:
    """The batch sizes the validators accept (settings MAX_BATCH and
    MAX_TRANSITIONS_PER_BATCH), declared where the document has the arrays."""
    comps = schema.get("components", {}).get("schemas", {})
    if "MasksQuery" in comps:
        comps["MasksQuery"]["properties"]["states"].update(minItems=1, maxItems=max_batch)
    if "TransitionBatchIn" in comps:
        comps["TransitionBatchIn"]["properties"]["transitions"].update(
            minItems=1, maxItems=max_transitions)
    body = schema.get("paths", {}).get("/v1/transitions", {}).get("post", {}).get(
        "requestBody", {}).get("content", {}).get("application/json", {}).get("schema", {})
    for form in body.get("oneOf", []):
        if form.get("type") == "array":
            form.update(minItems=1, maxItems=max_transitions)


def install(app: FastAPI, extra_paths: dict[str, dict[str, Any]], reads_open: bool = True,
            spec: Callable[[], SystemSpec | None] | None = None,
            limits: tuple[int, int] | None = None) -> None:
    """Replace app.openapi with one that also carries REQUEST_SCHEMAS and `extra_paths`,
    fitted to the loaded system (`spec()`) once one is loaded, where reads are open.

    With reads behind a token the document stays generic: it is served to anyone (a
    browser's /docs cannot send a token), and the system's state, action and location
    names are what `GET /v1/model` keeps from a caller without one. `limits`: the
    (MAX_BATCH, MAX_TRANSITIONS_PER_BATCH) settings (`batch_limits`)."""

    def openapi() -> dict[str, Any]:
        loaded = spec() if spec is not None and reads_open else None
        if app.openapi_schema and (loaded is None or app.openapi_schema.get(
                "x-system") == loaded.name):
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
        if limits is not None:
            batch_limits(schema, *limits)
        for unused in ("HTTPValidationError", "ValidationError"):
            components.pop(unused, None)
        if loaded is not None:
            specialise(schema, loaded)
            schema["x-system"] = loaded.name
        if loaded is not None or not reads_open:
            app.openapi_schema = schema  # cached per system; before a model loads, not at all
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
