"""POST /v1/transitions: validate everything, then commit to the log, then acknowledge.

Bodies: a JSON array of transitions, an object {"batch_id", "transitions"},
or NDJSON (`application/x-ndjson`, one transition per line, read as it
streams in). The batch id may also come as the `batch_id` query parameter
(the only way with NDJSON).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request

from service.learner import ForgetUnconfirmed, LearnerNotRunning, NotForgotten, RelearnFailed
from service.log_errors import BatchConflict, LogError
from service.metrics import Metrics
from service.openapi import request_body, transitions_body
from service.routes.common import (
    BODY_ERRORS,
    WRITE_ERRORS,
    is_json,
    json_body,
    media_type,
    service,
    wait_for,
)
from service.schemas import (
    BATCH_ID_PATTERN,
    ErrorBody,
    ForgetRequest,
    TransitionAck,
    TransitionsForgotten,
)
from service.security import require_write
from service.state import Service
from service.validation import TransitionBatch, Validator, bad

router = APIRouter(prefix="/v1", tags=["transitions"])

NDJSON_TYPES = frozenset({"application/x-ndjson", "application/ndjson", "application/jsonl",
                          "application/x-jsonlines"})


async def commit(svc: Service, batch: TransitionBatch, metrics: Metrics) -> TransitionAck:
    """Append to the durable log and wait for the commit (shared with the WebSocket)."""
    try:
        ack = await svc.log.append(batch)
    except BatchConflict as e:
        raise HTTPException(409, str(e)) from None
    except LogError as e:
        raise HTTPException(507 if e.no_space else 503, str(e)) from None
    counter = metrics.duplicates if ack.duplicate else metrics.transitions
    counter.inc(ack.count)
    return ack


async def store_json(svc: Service, body: bytes, batch_id: str | None, metrics: Metrics
                     ) -> TransitionAck:
    """A JSON batch checked off the event loop (`Service.checked`), then committed
    (shared with the WebSocket)."""
    batch = await svc.checked(svc.validator.transitions_json, body, batch_id)
    return await commit(svc, batch, metrics)


async def _ndjson(request: Request, svc: Service, batch_id: str | None) -> TransitionBatch:
    lines: list[tuple[int, bytes]] = []
    pending = b""
    number = 0
    validator = svc.validator
    limit = validator.max_transitions
    async for chunk in request.stream():
        pending += chunk
        *complete, pending = pending.split(b"\n")
        for line in complete:
            number += 1
            if line.strip():
                lines.append((number, line))
        if len(lines) > limit:  # stop reading: the batch is refused anyway
            raise validator.too_many_transitions(("body",), f"more than {limit}")
    if pending.strip():
        lines.append((number + 1, pending))
    return await svc.checked(_checked_lines, validator, lines, batch_id)


def _checked_lines(validator: Validator, lines: list[tuple[int, bytes]],
                   batch_id: str | None) -> TransitionBatch:
    items = validator.transition_lines(lines)
    return validator.transitions(items, ("body", "line"), batch_id,
                                 numbers=[n for n, _ in lines])


@router.post(
    "/transitions",
    response_model=TransitionAck,
    dependencies=[Depends(require_write)],
    responses={**WRITE_ERRORS, **BODY_ERRORS,
               409: {"model": ErrorBody, "description": "batch id reused for other content"},
               415: {"model": ErrorBody, "description": "neither JSON nor NDJSON"},
               503: {"model": ErrorBody, "description": "the log could not commit"},
               507: {"model": ErrorBody, "description": "no space left: nothing was stored"}},
    openapi_extra=transitions_body(),
)
async def post_transitions(
    request: Request,
    batch_id: Annotated[str | None, Query(pattern=BATCH_ID_PATTERN,
                                          description="idempotency id of this batch")] = None,
) -> TransitionAck:
    """Store a batch of transitions durably; the answer gives their sequence numbers."""
    if len(request.query_params.getlist("batch_id")) > 1:
        # As with a repeated JSON key: a proxy or audit log could take the other one.
        raise bad(("query", "batch_id"), "batch_id is given more than once: a batch has one "
                                         "idempotency id", "duplicate_key")
    svc = service(request)
    kind = media_type(request.headers, lambda k: k in NDJSON_TYPES or is_json(k),
                      "application/json or application/x-ndjson")
    metrics = request.app.state.metrics
    if kind in NDJSON_TYPES:
        return await commit(svc, await _ndjson(request, svc, batch_id), metrics)
    return await store_json(svc, await request.body(), batch_id, metrics)


@router.post(
    "/transitions/forget",
    response_model=TransitionsForgotten,
    dependencies=[Depends(require_write)],
    responses={**WRITE_ERRORS, **BODY_ERRORS,
               409: {"model": ErrorBody, "description": "a range beyond the log, or of rows "
                                                        "the base checkpoint learned from"},
               503: {"model": ErrorBody, "description": "the learner is not running, or could "
                                                        "not relearn"},
               507: {"model": ErrorBody, "description": "the disk is full: nothing forgotten"}},
    openapi_extra=request_body("ForgetRequest"),
)
async def forget_transitions(request: Request) -> TransitionsForgotten:
    """Forget logged transitions (a sensor fault, a poisoned stream): they are quarantined
    for every model, for good, and the learner relearns from its base without them, so the
    weights that learned from them stop serving at once."""
    body = await json_body(request, ForgetRequest)
    svc = service(request)
    keep = f"nothing forgotten, still serving model version {svc.store.version}"
    try:
        done = await wait_for(
            svc.learner.forget(body.first_seq, body.last_seq, body.reason), "forget",
            withdrawn=lambda: keep,
            going_on="the rows are forgotten, and the base serves relearned without them "
                     "when it is done (GET /v1/learner's last_quarantine says so)")
    except HTTPException:
        raise
    except NotForgotten as e:
        raise HTTPException(409, f"{keep}: {e}") from None
    except LogError as e:
        raise HTTPException(507 if e.no_space else 503, f"{keep}: {e}") from None
    except LearnerNotRunning as e:
        raise HTTPException(503, f"{keep}: {e}; restart it (POST /v1/learner "
                                 f'{{"restart": true}}), then forget') from None
    except (RelearnFailed, ForgetUnconfirmed) as e:  # it may be recorded: no "nothing"
        raise HTTPException(503, str(e)) from None
    snap = done.snapshot
    return TransitionsForgotten(forgotten=done.rows, first_seq=body.first_seq,
                                last_seq=body.last_seq, quarantined=svc.log.quarantined,
                                model_version=snap.version)
