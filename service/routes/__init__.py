"""One router per resource; `ROUTERS` is what create_app includes, in this order."""

from service.routes import (
    checkpoints,
    health,
    learner,
    metrics,
    model,
    stream,
    transitions,
)

# The mask routes are not among them: `service.routes.mask` answers them ahead of the router.
ROUTERS = [
    health.router,
    transitions.router,
    stream.router,
    model.router,
    checkpoints.router,
    learner.router,
    metrics.router,
]

__all__ = ["ROUTERS"]
