"""GET /v1/learner (status) and POST /v1/learner (pause, resume, rate, publish interval)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from service.learner import LearnedFromForgotten, LearnerNotRunning
from service.openapi import request_body
from service.routes.common import BODY_ERRORS, READ_ERRORS, WRITE_ERRORS, json_body, service
from service.schemas import ErrorBody, LearnerControl, LearnerStatus
from service.security import require_read, require_write

router = APIRouter(prefix="/v1/learner", tags=["learner"])


@router.get("", response_model=LearnerStatus, dependencies=[Depends(require_read)],
            responses=READ_ERRORS)
async def get_learner(request: Request) -> LearnerStatus:
    """Transitions logged, last sequence number, updates, learning on/off, model version."""
    return LearnerStatus(**service(request).learner.status())


@router.post("", response_model=LearnerStatus, dependencies=[Depends(require_write)],
             responses={**WRITE_ERRORS, **BODY_ERRORS,
                        409: {"model": ErrorBody, "description": "a restart of a learner "
                                                                 "that runs (nothing done), "
                                                                 "or on a base that learned "
                                                                 "from rows forgotten since"},
                        503: {"model": ErrorBody, "description": "a restart that did not "
                                                                 "load, or still replays"}},
             openapi_extra=request_body("LearnerControl"))
async def control_learner(request: Request) -> LearnerStatus:
    """Pause (`enabled: false`), resume, set the rate or publish interval, restart a failed one.
    """
    body = await json_body(request, LearnerControl)
    svc = service(request)
    learner = svc.learner
    # Before, a restart of a learner that runs answered 200 and did nothing: a client took
    # it for a fresh start. Refused before any other field takes effect: nothing is done.
    if body.restart and learner.alive and learner.state != "failed":
        raise HTTPException(409, f"nothing restarted: the learner runs (state "
                                 f"{learner.state}, model version {svc.store.version}); "
                                 "a restart is for a failed learner (GET /v1/learner says "
                                 "its state); to relearn from a checkpoint, reload it (POST "
                                 "/v1/model/reload)")
    learner.control(body.enabled, body.updates_per_transition, body.publish_every)
    if body.restart:
        try:
            await run_in_threadpool(learner.restart)
        except LearnedFromForgotten as e:  # its base: a restart cannot help, a reload can
            raise HTTPException(409, f"the learner did not start again, still serving model "
                                     f"version {svc.store.version}: its base {e}; "
                                     f"{e.WAY_OUT}") from None
        except LearnerNotRunning as e:
            raise HTTPException(503, f"the learner did not start again, still serving model "
                                     f"version {svc.store.version}: {e}") from None
        except TimeoutError as e:
            raise HTTPException(503, str(e)) from None
    return LearnerStatus(**learner.status())
