"""Answer mask queries from one snapshot, shared by the HTTP mask routes and the WebSocket.

Payloads are plain dicts of numpy values, serialised by orjson (which
writes numpy arrays and float32 scalars natively and in their shortest
form): at batch 1024 building per-item Python objects would cost more than
the network's forward pass.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import orjson

from service.model_store import Snapshot
from service.validation import MaskInput

if TYPE_CHECKING:
    from service.state import Service

JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def dumps(payload: Any) -> bytes:
    return orjson.dumps(payload, option=JSON_OPTIONS)


def _threshold(snap: Snapshot, query: MaskInput) -> float:
    return snap.threshold if query.threshold is None else float(query.threshold)


def mask_payload(snap: Snapshot, query: MaskInput) -> dict[str, Any]:
    """The MaskResult fields for a single state."""
    assert isinstance(query.locations, int)
    payload = snap.engine.one(query.states, query.locations, _threshold(snap, query))
    payload["model_version"] = snap.version
    return payload


def masks_payload(snap: Snapshot, query: MaskInput) -> dict[str, Any]:
    """The MasksResult fields, column by column."""
    payload = snap.engine.many(query.states, query.locations, _threshold(snap, query))
    payload["model_version"] = snap.version
    return payload


def answer_mask(svc: Service, body: bytes) -> tuple[bytes, int]:
    """POST /v1/mask: the response body for a request body, and the states answered (1)."""
    return dumps(mask_payload(svc.snapshot(), svc.validator.mask(body))), 1


def answer_masks(svc: Service, body: bytes) -> tuple[bytes, int]:
    """POST /v1/masks: the response body and the number of states answered."""
    payload = masks_payload(svc.snapshot(), svc.validator.masks(body))
    return dumps(payload), payload["count"]

