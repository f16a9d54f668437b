"""Python client for controllers: mask queries, transitions, the stream, the admin routes.

Plain `http.client` on one keep-alive connection (no extra dependency, and
cheaper per call than a general HTTP library), JSON by orjson (numpy arrays
may be passed as they are). Every transition batch gets a batch id (a
random one unless given), so a batch whose answer was lost is simply sent
again: the service stores it once. Reads and such batches are retried on
connection errors; checkpoint writes and reloads are not.

    from service.client import SafetyClient, transition
    with SafetyClient("http://127.0.0.1:8000", token="...") as c:
        m = c.mask([0.05, -0.2], "Upright")
        action = m.choose(preferred=1)
        c.post_transitions([transition(s, "Upright", action, s2, "Upright")])
"""

from __future__ import annotations

import http.client
import time
import urllib.parse
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from service.schemas import TransitionAck as Ack  # the API's one ack type, by its short name
from trainer.transitions import wire_record as transition  # one transition in the API's shape

__all__ = ["Ack", "Mask", "SafetyClient", "ServiceError", "StreamClient", "transition"]

_JSON = orjson.OPT_SERIALIZE_NUMPY


def _query(threshold: float | None, **fields: Any) -> dict[str, Any]:
    """A mask query document; the threshold only when one is given (else the model's)."""
    return fields if threshold is None else {**fields, "threshold": threshold}


class ServiceError(Exception):
    """The service answered with an error status; `detail` is its explanation."""

    def __init__(self, status: int, detail: Any) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


@dataclass(frozen=True)
class Mask:
    """The answer to one mask query (see MaskResult in the API docs)."""

    mask: list[int]
    safety: list[float]
    all_blocked: bool
    fallback: int
    state_value: float
    threshold: float
    model_version: int
    out_of_domain: bool
    """The model cannot vouch for the state (beyond what it learned from, a location the
    monitor calls unsafe, ...): every action is blocked and `reason` says why."""
    reason: str | None
    """Why the state is out of domain; None inside it."""

    @property
    def allowed(self) -> list[int]:
        return [a for a, ok in enumerate(self.mask) if ok]

    def choose(self, preferred: int) -> int:
        """`preferred` if allowed, else the safest allowed action, else the fallback (the
        network's least unsafe action: from a model that is not `vouched`, a guess)."""
        if self.mask[preferred]:
            return preferred
        allowed = self.allowed
        if not allowed:
            return self.fallback
        return max(allowed, key=lambda a: self.safety[a])


def _mask(doc: Mapping[str, Any]) -> Mask:
    return Mask(**{k: doc[k] for k in Mask.__dataclass_fields__})


def _masks(doc: dict[str, Any]) -> dict[str, Any]:
    """A masks answer with its columns as numpy arrays."""
    for key in ("mask", "safety", "all_blocked", "fallback", "state_value", "out_of_domain"):
        doc[key] = np.asarray(doc[key])
    return doc


def _decoded(status: int, data: bytes) -> Any:
    """An answer's JSON; ServiceError with the problem's detail for a 4xx or 5xx."""
    doc = orjson.loads(data) if data else None
    if status >= 400:
        raise ServiceError(status, doc.get("detail", doc) if isinstance(doc, dict) else doc)
    return doc


def _ack(doc: Mapping[str, Any]) -> Ack:
    return Ack.model_validate({k: doc[k] for k in Ack.model_fields})


class SafetyClient:
    """Synchronous client on one keep-alive connection (not thread-safe: one per thread)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None,
                 timeout: float = 10.0, retries: int = 3, backoff_s: float = 0.2) -> None:
        url = urllib.parse.urlsplit(base_url)
        if url.scheme not in ("http", "https"):
            raise ValueError(f"base_url must be http(s)://host:port, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self._https = url.scheme == "https"
        self._host = url.hostname or "127.0.0.1"
        self._port = url.port or (443 if self._https else 80)
        self._prefix = url.path.rstrip("/")
        self.token = token
        self.timeout = timeout
        self.retries = retries
        self.backoff_s = backoff_s
        self._conn: http.client.HTTPConnection | None = None

    def __enter__(self) -> SafetyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
            self._conn = cls(self._host, self._port, timeout=self.timeout)
        return self._conn

    def request(self, method: str, path: str, body: bytes | None = None,
                content_type: str = "application/json", retry: bool = True) -> Any:
        """One call; returns the decoded JSON, raises ServiceError for 4xx/5xx."""
        headers = {"Accept": "application/json"}
        if body is not None:
            headers["Content-Type"] = content_type
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        attempts = 1 + (self.retries if retry else 0)
        for attempt in range(attempts):
            try:
                conn = self._connection()
                conn.request(method, self._prefix + path, body=body, headers=headers)
                resp = conn.getresponse()
                data = resp.read()
                if resp.getheader("connection", "").lower() == "close":
                    self.close()
            except (OSError, http.client.HTTPException):
                self.close()
                if attempt + 1 >= attempts:
                    raise
                time.sleep(self.backoff_s * (2**attempt))
                continue
            return _decoded(resp.status, data)
        raise AssertionError("unreachable")  # pragma: no cover

    def _post(self, path: str, doc: Any, retry: bool = True) -> Any:
        return self.request("POST", path, orjson.dumps(doc, option=_JSON), retry=retry)

    # -- queries
    def mask(self, state: Sequence[float], location: str, threshold: float | None = None
             ) -> Mask:
        return _mask(self._post("/v1/mask", _query(threshold, state=state,
                                                   location=location)))

    def masks(self, states: Any, location: str | Sequence[str],
              threshold: float | None = None) -> dict[str, Any]:
        """Column-wise answer; mask/safety/... as numpy arrays."""
        return _masks(self._post("/v1/masks", _query(threshold, states=states,
                                                     location=location)))

    # -- transitions
    def post_transitions(self, transitions: Iterable[Mapping[str, Any]],
                         batch_id: str | None = None, ndjson: bool = False) -> Ack:
        """Commit a batch; retried on connection errors under the same batch id."""
        batch_id = batch_id or uuid.uuid4().hex
        items = list(transitions)
        if ndjson:
            body = b"".join(orjson.dumps(t, option=_JSON) + b"\n" for t in items)
            path = "/v1/transitions?" + urllib.parse.urlencode({"batch_id": batch_id})
            return _ack(self.request("POST", path, body, "application/x-ndjson"))
        return _ack(self._post("/v1/transitions", {"batch_id": batch_id, "transitions": items}))

    # -- model, learner, operations
    def model(self) -> dict[str, Any]:
        return self.request("GET", "/v1/model")

    def learner(self) -> dict[str, Any]:
        return self.request("GET", "/v1/learner")

    def control_learner(self, enabled: bool | None = None,
                        updates_per_transition: float | None = None,
                        publish_every: int | None = None) -> dict[str, Any]:
        doc = {k: v for k, v in {"enabled": enabled,
                                 "updates_per_transition": updates_per_transition,
                                 "publish_every": publish_every}.items() if v is not None}
        return self._post("/v1/learner", doc)

    def write_checkpoint(self, name: str | None = None, overwrite: bool = False
                         ) -> dict[str, Any]:
        return self._post("/v1/checkpoints", {"name": name, "overwrite": overwrite},
                          retry=False)

    def reload(self, name: str | None = None) -> dict[str, Any]:
        """Load a checkpoint by name (data dir's checkpoints/, or 'bundled:default')."""
        return self._post("/v1/model/reload", {"name": name}, retry=False)

    def ready(self) -> bool:
        try:
            self.request("GET", "/health/ready", retry=False)
        except (OSError, http.client.HTTPException, ServiceError):
            return False
        return True

    def stream(self) -> StreamClient:
        """A WebSocket session on /v1/stream with the same token."""
        scheme = "wss" if self._https else "ws"
        return StreamClient(f"{scheme}://{self._host}:{self._port}{self._prefix}/v1/stream",
                            self.token, self.timeout)


class StreamClient:
    """Request/response over WS /v1/stream (synchronous; one caller at a time)."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 10.0) -> None:
        from websockets.sync.client import connect

        headers = {"Authorization": f"Bearer {token}"} if token else None
        # Entered by hand: newer websockets releases want connect() used as a context manager.
        self._connection = connect(url, additional_headers=headers, open_timeout=timeout)
        self._ws = self._connection.__enter__()
        self.timeout = timeout
        self._next_id = 0
        self._early: dict[Any, dict[str, Any]] = {}
        self._timed_out = False

    def __enter__(self) -> StreamClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._connection.__exit__(None, None, None)

    def call(self, kind: str, doc: Mapping[str, Any]) -> dict[str, Any]:
        """Send one message and wait for the reply with its id."""
        if self._timed_out:
            raise RuntimeError("an earlier call on this stream timed out; its reply may "
                               "still come and be taken for another's: open a new stream")
        self._next_id += 1
        mid = self._next_id
        self._ws.send(orjson.dumps({"type": kind, "id": mid, **doc}, option=_JSON).decode())
        while mid not in self._early:
            try:
                raw = self._ws.recv(timeout=self.timeout)
            except TimeoutError:
                self._timed_out = True
                raise
            reply = orjson.loads(raw)
            if reply.get("id") is None and reply.get("type") == "error":
                # The server could not read this message's id (too large, not JSON); with
                # one call in flight the error can only be this call's.
                reply["id"] = mid
            self._early[reply.get("id")] = reply
        reply = self._early.pop(mid)
        if reply.get("type") == "error":
            raise ServiceError(int(reply["status"]), reply["detail"])
        return reply

    def mask(self, state: Sequence[float], location: str, threshold: float | None = None
             ) -> Mask:
        return _mask(self.call("mask", _query(threshold, state=state, location=location)))

    def post_transitions(self, transitions: Iterable[Mapping[str, Any]],
                         batch_id: str | None = None) -> Ack:
        return _ack(self.call("transitions", {"batch_id": batch_id or uuid.uuid4().hex,
                                              "transitions": list(transitions)}))
