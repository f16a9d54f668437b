"""Offline trainer of the bounded-Q safety estimator (Algorithm 1 of the paper).

The Python API for users who load a checkpoint without the service:

    from trainer import load_estimator
    est = load_estimator("model.safetensors")   # or load_estimator() for the bundled one
    est.safety_values(states, "Upright")        # (n, n_actions) in [-1, 1]
    est.mask(states, "Upright")                 # (n, n_actions) 0/1, 1 = allowed
    est.spec                                    # the system spec

Importing `trainer` registers its Gymnasium envs (`safety_estimator/InversePendulum-v0`,
`safety_estimator/Tank-v0`); `trainer.SafetyMask` puts the mask on any of them.

The names below are imported on first use (PEP 562), not with the package: the
transition record (`trainer.transitions`) and the served bounds (`trainer.limits`)
are numpy-only, and the client SDK imports them without loading torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import trainer.envs  # noqa: F401  (registers the envs with Gymnasium on `import trainer`)

if TYPE_CHECKING:  # what `__getattr__` gives, for type checkers
    from trainer.checkpoint import (  # noqa: F401
        Checkpoint,
        CheckpointError,
        default_checkpoint_path,
        load_checkpoint,
        load_estimator,
        save_checkpoint,
    )
    from trainer.estimator import Estimator, MaskResult  # noqa: F401
    from trainer.system import SystemSpec  # noqa: F401
    from trainer.wrappers import EstimatorSource, SafetyMask, SafetyMaskVector  # noqa: F401

_HOMES = {
    "Checkpoint": "trainer.checkpoint",
    "CheckpointError": "trainer.checkpoint",
    "default_checkpoint_path": "trainer.checkpoint",
    "load_checkpoint": "trainer.checkpoint",
    "load_estimator": "trainer.checkpoint",
    "save_checkpoint": "trainer.checkpoint",
    "Estimator": "trainer.estimator",
    "MaskResult": "trainer.estimator",
    "SystemSpec": "trainer.system",
    "EstimatorSource": "trainer.wrappers",
    "SafetyMask": "trainer.wrappers",
    "SafetyMaskVector": "trainer.wrappers",
}
"""Each public name and the module that defines it."""

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'trainer' has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # once: later lookups are plain attribute reads
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
