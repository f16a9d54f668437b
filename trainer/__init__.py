"""Offline trainer of the bounded-Q safety estimator (Algorithm 1 of the paper).

The Python API for users who load a checkpoint without the service:

    from trainer import load_estimator
    est = load_estimator("model.safetensors")   # or load_estimator() for the bundled one
    est.safety_values(states, "Upright")        # (n, n_actions) in [-1, 1]
    est.mask(states, "Upright")                 # (n, n_actions) 0/1, 1 = allowed
    est.spec                                    # the system spec

Importing `trainer` registers its Gymnasium envs (`safety_estimator/InversePendulum-v0`,
`safety_estimator/Tank-v0`); `trainer.SafetyMask` puts the mask on any of them.
"""

import trainer.envs  # noqa: F401  (registers the envs with Gymnasium on `import trainer`)
from trainer.checkpoint import (
    Checkpoint,
    CheckpointError,
    default_checkpoint_path,
    load_checkpoint,
    load_estimator,
    save_checkpoint,
)
from trainer.estimator import Estimator, MaskResult
from trainer.system import SystemSpec
from trainer.wrappers import EstimatorSource, SafetyMask, SafetyMaskVector

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "Estimator",
    "EstimatorSource",
    "MaskResult",
    "SafetyMask",
    "SafetyMaskVector",
    "SystemSpec",
    "default_checkpoint_path",
    "load_checkpoint",
    "load_estimator",
    "save_checkpoint",
]
