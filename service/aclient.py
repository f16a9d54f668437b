"""Asyncio client for controllers: the sync client's queries, transitions, model, learner
and readiness calls as coroutines, on httpx (the stream, the admin writes and NDJSON are
the sync client's alone).

    from service.aclient import AsyncSafetyClient
    async with AsyncSafetyClient("http://127.0.0.1:8000", token="...") as c:
        m = await c.mask([0.05, -0.2], "Upright")
        ack = await c.post_transitions([transition(s, "Upright", 1, s2, "Upright")])

Same documents, same errors (`ServiceError`), same timeout (it bounds a whole
call) and same batch-id rule as `service.client.SafetyClient`: a transition
batch always carries an id, so a batch whose answer was lost is retried under
it and stored once, and what a failed post raises names it (`e.batch_id`). One
connection pool per client; safe to share between tasks of one event loop.
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from service import DEFAULT_URL
from service.client import (
    Ack,
    Mask,
    ServiceError,
    ServiceTimeout,
    _ack,
    _auth_headers,
    _batch,
    _checked_retries,
    _checked_timeout,
    _decoded_try,
    _encoded,
    _mask,
    _masks,
    _not_now_pause,
    _posting,
    _query,
    _retry_pause,
    _says_ready,
    _unreachable,
)


class AsyncSafetyClient:
    """Coroutine twin of `SafetyClient` (reads and id-carrying batches are retried)."""

    def __init__(self, base_url: str = DEFAULT_URL, token: str | None = None,
                 timeout: float = 10.0, retries: int = 3, backoff_s: float = 0.2) -> None:
        import httpx  # the service's test extra and the Docker image carry it

        timeout = _checked_timeout(timeout)

        headers = {"Accept": "application/json", **_auth_headers(token)}
        self._http = httpx.AsyncClient(base_url=base_url.rstrip("/"), headers=headers,
                                       timeout=timeout)
        self._errors = (httpx.TransportError,)
        self._timeouts = (httpx.TimeoutException,)
        self._undecodable = (httpx.DecodingError,)
        self.base_url = base_url.rstrip("/")
        self.timeout = timeout
        self.retries, self.backoff_s = _checked_retries(retries, backoff_s)

    async def __aenter__(self) -> AsyncSafetyClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def request(self, method: str, path: str, body: bytes | None = None,
                      content_type: str = "application/json", retry: bool = True,
                      retry_not_now: bool = False) -> Any:
        """One call; returns the decoded JSON, raises ServiceError for an error status,
        ServiceUnreachable where no answer came and ServiceTimeout past `timeout`.

        As the sync client's: connection errors are retried within `timeout`, which bounds
        the whole call; a timeout is not retried; with `retry_not_now`, an answer in
        `NOT_NOW` is retried too."""
        headers = {"Content-Type": content_type} if body is not None else {}
        attempts = 1 + (self.retries if retry else 0)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout
        for attempt in range(attempts):
            try:
                async with asyncio.timeout_at(deadline):
                    resp = await self._http.request(method, path, content=body,
                                                    headers=headers)
            except (TimeoutError, *self._timeouts) as e:
                raise ServiceTimeout(f"no whole answer from {self.base_url} within the "
                                     f"client's timeout of {self.timeout:g} s") from e
            except self._undecodable as e:  # a body its Content-Encoding does not decode
                raise ServiceError(200, f"the answer is not JSON: its body could not be "
                                        f"decoded ({type(e).__name__}: {e})") from e
            except self._errors as e:
                pause = _retry_pause(self.backoff_s, attempt, attempts, loop.time(), deadline)
                if pause is None:
                    raise _unreachable(self.base_url, attempt, e) from e
                await asyncio.sleep(pause)
                continue
            pause = _not_now_pause(resp.status_code, resp.headers.get("Retry-After"),
                                   self.backoff_s, attempt, attempts, loop.time(), deadline
                                   ) if retry and retry_not_now else None
            if pause is not None:
                await asyncio.sleep(pause)
                continue
            return _decoded_try(resp.status_code, resp.content, attempt)
        raise AssertionError("unreachable")  # pragma: no cover

    async def _post(self, path: str, doc: Any, retry: bool = True, retry_not_now: bool = False
                    ) -> Any:
        return await self.request("POST", path, _encoded(doc), retry=retry,
                                  retry_not_now=retry_not_now)

    async def mask(self, state: Sequence[float], location: str,
                   threshold: float | None = None) -> Mask:
        return _mask(await self._post("/v1/mask", _query(threshold, state=state,
                                                         location=location)))

    async def masks(self, states: Any, location: str | Sequence[str],
                    threshold: float | None = None) -> dict[str, Any]:
        """Column-wise answer; mask/safety/... as numpy arrays."""
        return _masks(await self._post("/v1/masks", _query(threshold, states=states,
                                                           location=location)), len(states))

    async def post_transitions(self, transitions: Iterable[Mapping[str, Any]],
                               batch_id: str | None = None) -> Ack:
        """Commit a batch, as `SafetyClient.post_transitions` (retried under the same batch
        id on connection errors and on a "not now"; what it raises carries the batch id
        and its transitions)."""
        batch_id, items = _batch(transitions, batch_id)
        with _posting(batch_id, items):  # a cancelled post too: it may have been committed
            return _ack(await self._post("/v1/transitions", {
                "batch_id": batch_id, "transitions": items}, retry_not_now=True))

    async def model(self) -> dict[str, Any]:
        return await self.request("GET", "/v1/model")

    async def learner(self) -> dict[str, Any]:
        return await self.request("GET", "/v1/learner")

    async def ready(self) -> bool:
        """Whether the service says it is ready (`/health/ready`: 200 and status "ready")."""
        try:
            doc = await self.request("GET", "/health/ready", retry=False)
        except (ServiceError, TimeoutError, *self._errors):
            return False
        return _says_ready(doc)
