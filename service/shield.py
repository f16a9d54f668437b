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
        self._served: tuple[float, bool | None] | None = None
        self._take(model.get("version"), float(model["threshold"]), model.get("vouched"))

    def _take(self, version: Any, served: float | None, vouched: bool | None) -> None:
        """Take the model's version, and warn where what it serves now allows nothing (once
        per change of its served threshold or `vouched`: a version the learner publishes in
        `replace` mode vouches for nothing, while a controller is running). `served` None:
        not said (an answer at this source's own threshold), as before."""
        self._version = version
        now = (self._served[0] if served is None and self._served else served, vouched)
        if now != self._served and now[0] is not None:
            say_if_nothing_is_allowed(f"the service at {self.client.base_url}", self.threshold,
                                      *now)
        self._served = now  # type: ignore[assignment]

    def query(self, states: np.ndarray, locations: str | Sequence[str]) -> MaskResult:
        locs = [locations] if isinstance(locations, str) else list(locations)
        where: str | list[str] = locs[0] if len(set(locs)) == 1 else locs
        doc = self.client.masks(np.asarray(states, np.float64), where, self.threshold)
        if doc.get("model_version") != self._version:  # a new version: does it still vouch?
            if "vouched" in doc:  # the answer says so itself; its threshold is the served one
                self._take(doc["model_version"], None if self.threshold is not None
                           else float(doc["threshold"]), doc["vouched"])
            else:  # a service from before answers carried `vouched`
                model = self.client.model()
                self._take(model.get("version"), float(model["threshold"]),
                           model.get("vouched"))
        outside = np.asarray(doc["out_of_domain"], dtype=bool)
        return MaskResult(safety=doc["safety"].astype(np.float32),
                          mask=doc["mask"].astype(np.int8),
                          all_blocked=doc["all_blocked"].astype(bool),
                          fallback=doc["fallback"].astype(np.int64),
                          state_value=doc["state_value"].astype(np.float32),
                          # What `Estimator.query` says of them too (None: all inside).
                          out_of_domain=outside if outside.any() else None,
                          explain=partial(tuple, doc["reason"]) if outside.any() else None)
