"""The service as a mask source for `trainer.wrappers.SafetyMask` (one POST /v1/masks a call).

    from service.client import SafetyClient
    from service.shield import ServiceMaskSource
    from trainer.wrappers import SafetyMask

    client = SafetyClient("http://127.0.0.1:8000", token="...")
    env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                     ServiceMaskSource(client), sink=client)   # sink: post transitions too

The answer is rebuilt as the trainer's `MaskResult`, so `permitted` (allowed
actions, or the fallback alone) is the one rule on both sides.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import Any

import numpy as np

from service.client import SafetyClient
from trainer.estimator import MaskResult
from trainer.limits import checked_threshold
from trainer.system import SystemSpec
from trainer.wrappers import say_if_nothing_is_allowed


class ServiceMaskSource:
    """Masks from a running service, at its served threshold (or `threshold`)."""

    def __init__(self, client: SafetyClient, threshold: float | None = None) -> None:
        self.client = client
        # Refused here, as the service refuses it, not at the first step.
        self.threshold = None if threshold is None else checked_threshold(threshold, "threshold")
        model = client.model()
        self.spec = SystemSpec.model_validate(model["spec"])
        self._served: tuple[Any, ...] = ()
        self._read(model)

    def _read(self, model: dict[str, Any]) -> None:
        """Take the model's version, and warn where what it serves now allows nothing (once
        per change of its served threshold or `vouched`: a version the learner publishes in
        `replace` mode vouches for nothing, while a controller is running)."""
        self._version = model.get("version")
        served = (float(model["threshold"]), model.get("vouched"))
        if served != self._served:
            say_if_nothing_is_allowed(f"the service at {self.client.base_url}", self.threshold,
                                      *served)
        self._served = served

    def query(self, states: np.ndarray, locations: str | Sequence[str]) -> MaskResult:
        locs = [locations] if isinstance(locations, str) else list(locations)
        where: str | list[str] = locs[0] if len(set(locs)) == 1 else locs
        doc = self.client.masks(np.asarray(states, np.float64), where, self.threshold)
        if doc.get("model_version") != self._version:  # a new version: does it vouch?
            self._read(self.client.model())
        outside = np.asarray(doc["out_of_domain"], dtype=bool)
        return MaskResult(safety=doc["safety"].astype(np.float32),
                          mask=doc["mask"].astype(np.int8),
                          all_blocked=doc["all_blocked"].astype(bool),
                          fallback=doc["fallback"].astype(np.int64),
                          state_value=doc["state_value"].astype(np.float32),
                          # What `Estimator.query` says of them too (None: all inside).
                          out_of_domain=outside if outside.any() else None,
                          explain=partial(tuple, doc["reason"]) if outside.any() else None)
