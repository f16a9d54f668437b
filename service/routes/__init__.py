"""One router per resource; `ROUTERS` is what create_app includes, in this order."""

from service.routes import (
    checkpoints,
    health,
    learner,
    mask,
    metrics,
    model,
    stream,
    transitions,
)

# The mask router first: routes are matched in order, and it takes most requests.
ROUTERS = [
    mask.router,
    health.router,
    transitions.router,
    stream.router,
    model.router,
    checkpoints.router,
    learner.router,
    metrics.router,
]

__all__ = ["ROUTERS"]
