"""Answer mask queries from one snapshot, shared by the HTTP mask routes and the WebSocket.

Single-state queries come here through `service.coalesce`, several to a forward pass.

Payloads are plain dicts of numpy values, serialised by orjson (which
writes numpy arrays and float32 scalars natively and in their shortest
form): at batch 1024 building per-item Python objects would cost more than
the network's forward pass.
"""

from __future__ import annotations

from collections.abc import Awaitable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from service.engine import OutOfDomain
from service.model_store import Snapshot
from service.validation import BadInput, MaskInput, errors_from
from trainer.estimator import answer_vouched

if TYPE_CHECKING:
    from service.state import Service

JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def dumps(payload: Any) -> bytes:
    return orjson.dumps(payload, option=JSON_OPTIONS)


def _threshold(snap: Snapshot, query: MaskInput) -> float:
    return snap.threshold if query.threshold is None else float(query.threshold)


def _refused(e: OutOfDomain, loc: tuple[str | int, ...] | None) -> BadInput:
    """Out-of-domain queries as a 422 (setting OUT_OF_DOMAIN=reject), naming each state."""
    items = ({"loc": () if loc is None else (row,), "msg": reason, "type": "out_of_domain"}
             for row, reason in zip(e.rows, e.reasons, strict=True))
    return BadInput(errors_from(items, ("body", "state") if loc is None else loc))


def mask_payloads(snap: Snapshot, queries: Sequence[MaskInput], refuse: bool = False
                  ) -> list[dict[str, Any] | BadInput]:
    """The MaskResult fields of each single-state query, all answered in one forward pass
    (`service.coalesce`), or, with `refuse`, BadInput for a state out of domain."""
    states = np.concatenate([q.states for q in queries])
    where = [q.locations for q in queries]
    # One location for all is the common case, and the cheaper domain check.
    locations = where[0] if all(w == where[0] for w in where) else np.array(where, np.int64)
    thresholds = [_threshold(snap, q) for q in queries]
    out: list[dict[str, Any] | BadInput] = []
    for payload, tau in zip(snap.engine.rows(states, locations, thresholds), thresholds,
                            strict=True):
        if refuse and payload["out_of_domain"]:
            out.append(_refused(OutOfDomain([0], [payload["reason"]]), None))
        else:
            payload["model_version"] = snap.version
            payload["vouched"] = answer_vouched(snap.vouched, snap.threshold, tau,
                                                payload["safety"], payload["all_blocked"])
            out.append(payload)
    return out


def masks_payload(snap: Snapshot, query: MaskInput, refuse: bool = False) -> dict[str, Any]:
    """The MasksResult fields, column by column."""
    tau = _threshold(snap, query)
    try:
        payload = snap.engine.many(query.states, query.locations, tau, refuse)
    except OutOfDomain as e:
        raise _refused(e, ("body", "states")) from None
    payload["model_version"] = snap.version
    # The trainer's rule, which `Estimator.query` applies too: the same answer in process.
    payload["vouched"] = answer_vouched(snap.vouched, snap.threshold, tau, payload["safety"],
                                        payload["all_blocked"])
    payload["base_sha256"] = snap.base_sha256
    return payload


def out_of_domain_count(payload: dict[str, Any]) -> int:
    """States of a mask or masks payload answered out of domain (for the metric)."""
    ood = payload["out_of_domain"]
    return int(ood) if isinstance(ood, bool) else int(ood.sum())


def mask_answer(svc: Service, body: bytes) -> Awaitable[dict[str, Any]]:
    """The MaskResult fields for a mask query's bytes (POST /v1/mask, the WebSocket's
    `mask`): checked, then answered with the loop turn's other single queries. Returns the
    coalescer's awaitable itself, so the hot path awaits no extra coroutine."""
    return svc.coalescer.answer(svc.validator.mask(body))


def masks_answer(svc: Service, body: bytes) -> dict[str, Any]:
    """The MasksResult fields for a masks query's bytes (POST /v1/masks, the WebSocket's
    `masks`): checked, then answered from the current snapshot under the service's
    out-of-domain setting."""
    return masks_payload(svc.snapshot(), svc.validator.masks(body), svc.refuse_out_of_domain)


async def answer_mask(svc: Service, body: bytes) -> tuple[bytes, int, int]:
    """POST /v1/mask: the response body, the states answered (1) and those out of domain."""
    payload = await mask_answer(svc, body)
    return dumps(payload), 1, out_of_domain_count(payload)


async def answer_masks(svc: Service, body: bytes) -> tuple[bytes, int, int]:
    """POST /v1/masks: the response body, the states answered and those out of domain."""
    payload = masks_answer(svc, body)
    return dumps(payload), payload["count"], out_of_domain_count(payload)
