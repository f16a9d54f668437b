"""Answer mask queries from one snapshot, shared by the HTTP routes and the WebSocket.

Payloads are plain dicts of numpy values, serialised by orjson (which
writes numpy arrays and float32 scalars natively and in their shortest
form): at batch 1024 building per-item Python objects would cost more than
the network's forward pass.
"""

from __future__ import annotations

from typing import Any

import orjson

from service.model_store import Snapshot
from service.validation import MaskInput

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
