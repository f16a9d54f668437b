"""The service as a mask source for `trainer.wrappers.SafetyMask` (one POST /v1/masks a call).

    from service.client import SafetyClient
    from service.shield import ServiceMaskSource
    from trainer.wrappers import SafetyMask

    client = SafetyClient("http://127.0.0.1:8000", token="...")
    env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                     ServiceMaskSource(client), sink=client)   # sink: post transitions too

Over the WebSocket instead (one message a query on an open stream; the model is still
read over HTTP, where an answer says another checkpoint serves):

    ServiceMaskSource(client, stream=client.stream())   # /v1/stream, the same token

The answer is rebuilt as the trainer's `MaskResult`, so `permitted` (allowed
actions, or the fallback alone) is the one rule on both sides.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from functools import partial
from typing import Any

import numpy as np

from service.client import MASKS_COLUMNS, SafetyClient, ServiceError, StreamClient
from service.settings import Settings
from trainer.estimator import MaskResult
from trainer.limits import checked_threshold
from trainer.outbox import too_large
from trainer.registry import spec_differences
from trainer.system import SystemSpec
from trainer.wrappers import say_if_nothing_is_allowed

log = logging.getLogger(__name__)

MAX_STATES: int = Settings.model_fields["max_batch"].default
"""States per POST /v1/masks: the service's default MAX_BATCH. A larger query (a vector env
of more sub-envs) goes as several requests."""


ASKS = 3
"""How often a query is asked while the service keeps changing checkpoints under it."""


def mask_result(doc: dict[str, Any], vouched: bool | None) -> MaskResult:
    """A masks answer (`SafetyClient.masks`: its columns as numpy arrays, and `reason`) as
    the trainer's `MaskResult`, in the dtypes `Estimator.query` answers in and saying what
    it says of states out of domain (None: all inside); `vouched` as the service said it
    (None: a service from before answers carried it)."""
    outside = np.asarray(doc["out_of_domain"], dtype=bool)
    return MaskResult(safety=doc["safety"].astype(np.float32),
                      mask=doc["mask"].astype(np.int8),
                      all_blocked=doc["all_blocked"].astype(bool),
                      fallback=doc["fallback"].astype(np.int64),
                      state_value=doc["state_value"].astype(np.float32),
                      out_of_domain=outside if outside.any() else None,
                      explain=partial(list, doc["reason"]) if outside.any() else None,
                      vouched=vouched)


class ModelChanged(RuntimeError):
    """The service now serves a checkpoint of another system or monitor than the one this
    source (and a shield over it) tracks: its locations would be the old monitor's."""


class ServiceMaskSource:
    """Masks from a running service, at its served threshold (or `threshold`).

    Every answer is checked against what the source holds: a new version is judged again
    (does it still vouch for its mask?), and so is a change of `vouched` or of the served
    threshold within one version number (a restarted service counts from 1 again). Where
    another checkpoint serves (the answer's `base_sha256`: a reload, a restart), its spec
    is read again (`GET /v1/model`): the same system with other bounds is taken (the
    shield then judges transitions by them), another system or monitor raises
    `ModelChanged`. `stream`: ask the masks over this open WebSocket (`StreamClient`,
    the same answers) rather than one POST each; `client` still reads the model."""

    def __init__(self, client: SafetyClient, threshold: float | None = None,
                 max_states: int = MAX_STATES, stream: StreamClient | None = None) -> None:
        if type(max_states) is not int or max_states < 1:
            raise ValueError(f"max_states must be an integer >= 1, got {max_states!r}")
        self.client = client
        self._asked: SafetyClient | StreamClient = client if stream is None else stream
        self.max_states = max_states
        # Refused here, as the service refuses it, not at the first step.
        self.threshold = None if threshold is None else checked_threshold(threshold, "threshold")
        self._served: tuple[float, bool | None] | None = None
        self._base: str | None = None
        self._model(first=True)

    def _model(self, first: bool = False) -> None:
        """Read GET /v1/model: the spec (another system or monitor than before raises) and
        what it serves."""
        model = self.client.model()
        spec = SystemSpec.model_validate(model["spec"])
        if not first:
            # Its name and env id may differ (a renamed spec); what the shield tracks may not.
            differ = [d for d in spec_differences(spec, self.spec)
                      if d not in ("name", "env_id")]
            if differ:
                raise ModelChanged(
                    f"the service at {self.client.base_url} now serves a checkpoint of "
                    f"another system (it differs in: {', '.join(differ)}; base "
                    f"{model.get('base_sha256')}): the shield tracks the old one's monitor. "
                    "Build a new ServiceMaskSource and shield for it")
        self.spec = spec
        self._base = model.get("base_sha256")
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

    def _check(self, doc: dict[str, Any]) -> bool:
        """What an answer says of the model that gave it, against what this source holds;
        False where the answer came from a checkpoint whose spec this source has not read
        (another reload came between the answer and GET /v1/model): it must be asked again."""
        if "vouched" not in doc:  # a service from before answers carried `vouched`
            if doc.get("model_version") != self._version:
                self._model()
            return True
        base = doc.get("base_sha256")
        if base is not None and base != self._base:  # another checkpoint: its spec again
            self._model()
            return base == self._base
        served = None if self.threshold is not None else float(doc["threshold"])
        held = self._served
        if doc.get("model_version") != self._version or held is None or held[1] != doc[
                "vouched"] or (served is not None and served != held[0]):
            self._take(doc["model_version"], served, doc["vouched"])
        return True

    def query(self, states: np.ndarray, locations: str | Sequence[str]) -> MaskResult:
        states = np.asarray(states, np.float64)
        locs = [locations] if isinstance(locations, str) else list(locations)
        parts = self._parts(states, locs)
        doc = parts[0] if len(parts) == 1 else {
            key: np.concatenate([p[key] for p in parts]) if key in MASKS_COLUMNS else
            [r for p in parts for r in p[key]] for key in (*MASKS_COLUMNS, "reason")}
        # Vouched for where every part is: at the served threshold one value for all
        # (`_parts`), at a higher one each part's own (`answer_vouched`: a part may shut a
        # state the served threshold opens).
        vouched = [p.get("vouched") for p in parts]
        return mask_result(doc, None if None in vouched else all(vouched))

    def _parts(self, states: np.ndarray, locs: list[str]) -> list[dict[str, Any]]:
        """The answers for `states`, `max_states` at a time, all from one checkpoint served
        one way: where a reload or restart came between two of them (one query's masks
        would be of two checkpoints, judged by the last one's bounds), or what vouches for
        the mask changed (a version that vouches for nothing beside one that does; at a
        threshold of the caller's each part's `vouched` is its own, and a part that is
        not vouched for leaves the whole answer not vouched for), the whole query is asked
        again."""
        for _ in range(ASKS):
            parts = self._in_parts(states, locs)
            # At a threshold of the caller's, `vouched` is each part's own answer, not the
            # model's (`query` takes all of them); at the served one it is the model's.
            if len({(p.get("base_sha256"), p.get("threshold"),
                     p.get("vouched") if self.threshold is None else None)
                    for p in parts}) == 1:
                return parts
        raise ModelChanged(f"the service at {self.client.base_url} changed checkpoints "
                           f"{ASKS} times while a query of {states.shape[0]} states was "
                           "asked in parts: no answer came from one checkpoint served one "
                           "way; ask again once it is settled")

    def _in_parts(self, states: np.ndarray, locs: list[str]) -> list[dict[str, Any]]:
        """The answers for `states`, at most `max_states` per request. A part the service
        refuses for its size alone (`too_large`: its MAX_BATCH or body limit below this
        source's `max_states`) is asked again in halves, and `max_states` stays halved: a
        service configured smaller answers, where every step's query was refused."""
        parts: list[dict[str, Any]] = []
        start, n = 0, max(1, states.shape[0])
        while start < n:
            stop = min(start + self.max_states, n)
            try:
                parts.append(self._ask(states[start:stop],
                                       locs if len(locs) == 1 else locs[start:stop]))
            except ServiceError as e:
                if stop - start == 1 or not too_large(e):
                    raise
                self.max_states = (stop - start) // 2
                log.warning("the service at %s refused %d states in one query for their "
                            "size (%s): they are asked %d at a time from now on",
                            self.client.base_url, stop - start, e, self.max_states)
                continue
            start = stop
        return parts

    def _ask(self, states: np.ndarray, locs: list[str]) -> dict[str, Any]:
        where: str | list[str] = locs[0] if len(set(locs)) == 1 else locs
        for _ in range(ASKS):
            try:
                doc = self._asked.masks(states, where, self.threshold)
            except ServiceError as e:
                # A question the old checkpoint took: a 422 may say that another system
                # serves now (a restart onto it: unknown location, another state width),
                # which the model tells apart from a bad question (raising ModelChanged).
                # One refused for its size alone says nothing of the model (its halves are
                # asked next, `_in_parts`).
                if e.status == 422 and not too_large(e):
                    self._model()
                raise
            if self._check(doc):
                width = np.shape(doc["mask"])[1:]
                if width != (self.spec.n_actions,):
                    raise ServiceError(200, f"the answer of {self.client.base_url} has masks "
                                            f"of {width} actions; its model has "
                                            f"{self.spec.n_actions}")
                return doc
        raise ModelChanged(f"the service at {self.client.base_url} changed checkpoints "
                           f"{ASKS} times while it was asked: no answer came from one whose "
                           "spec was read; ask again once it is settled")

