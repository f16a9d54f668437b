"""Prometheus metrics: one registry per app, request metrics from a pure ASGI middleware.

Request counts and latency are labelled by the route's path template (not
the raw path, which would let clients create unbounded label sets). Learner
and log figures are read at scrape time by a collector instead of being
updated on every event: the hot paths pay nothing for them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.problems import CLIENT_CLOSED

LATENCY_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1,
                   0.25, 0.5, 1.0, 2.5, 10.0)


class Metrics:
    """The app's registry and the counters that request handlers update."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("safety_estimator_http_requests", "HTTP requests",
                                ["route", "method", "status"], registry=self.registry)
        self.latency = Histogram("safety_estimator_http_request_duration_seconds",
                                 "HTTP request latency", ["route"], buckets=LATENCY_BUCKETS,
                                 registry=self.registry)
        self.transitions = Counter("safety_estimator_transitions_accepted",
                                   "transitions committed to the log", registry=self.registry)
        self.duplicates = Counter("safety_estimator_transitions_duplicate",
                                  "transitions in retried batches, not stored again",
                                  registry=self.registry)
        self.mask_states = Counter("safety_estimator_mask_states",
                                   "states answered by mask queries", registry=self.registry)
        self.out_of_domain = Counter("safety_estimator_mask_out_of_domain",
                                     "states answered all blocked because they are out of "
                                     "the model's domain (refused ones, by the setting "
                                     "OUT_OF_DOMAIN=reject, are counted as 422 requests)",
                                     registry=self.registry)
        self.ws_messages = Counter("safety_estimator_stream_messages",
                                   "WebSocket messages received", ["type"],
                                   registry=self.registry)
        self._children: dict[tuple[str, str, int], Any] = {}
        self._latency_children: dict[str, Any] = {}

    def answered(self, states: int, outside: int) -> None:
        """A mask answer (HTTP or WebSocket): the states it answered, those out of domain."""
        self.mask_states.inc(states)
        if outside:
            self.out_of_domain.inc(outside)

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        key = (route, method, status)
        child = self._children.get(key)
        if child is None:
            child = self._children[key] = self.requests.labels(route, method, str(status))
        child.inc()
        lat = self._latency_children.get(route)
        if lat is None:
            lat = self._latency_children[route] = self.latency.labels(route)
        lat.observe(seconds)

    def watch(self, read_state: Callable[[], dict[str, float] | None]) -> None:
        """Expose service figures (model version, updates, log) read at scrape time."""
        self.registry.register(_StateCollector(read_state))

    def exposition(self) -> bytes:
        return generate_latest(self.registry)


_GAUGES = {
    "model_version": "version of the model answering queries",
    "log_transitions": "transitions in the durable log",
    "log_last_seq": "highest sequence number in the log",
    "learner_seq": "highest sequence number the learner has consumed",
    "learner_pending_updates": "updates owed to logged transitions",
    "learner_buffer_safe": "transitions in U_s",
    "learner_buffer_unsafe": "transitions in U_v",
    "learner_enabled": "1 while online learning is on",
    "learner_base_updates": "online updates on top of the current base checkpoint",
    "learner_failed": "1 while the online learner has failed (POST /v1/learner restarts it)",
    "log_write_failing": "1 while writes to the transition log fail",
    "learner_quarantined": "log rows quarantined: never trained on, skipped on replay",
}


class _StateCollector:
    def __init__(self, read_state: Callable[[], dict[str, float] | None]) -> None:
        self._read = read_state

    def collect(self) -> Iterator[Metric]:
        state = self._read()
        if state is None:
            return
        for key, doc in _GAUGES.items():
            if key in state:
                yield GaugeMetricFamily(f"safety_estimator_{key}", doc, value=state[key])
        if "log_write_failures_total" in state:
            yield CounterMetricFamily("safety_estimator_log_write_failures",
                                      "failed writes to the transition log",
                                      value=state["log_write_failures_total"])
        if "mask_passes_total" in state:
            yield CounterMetricFamily("safety_estimator_mask_forward_passes",
                                      "forward passes that answered single-state mask "
                                      "queries (one answers those of a loop turn together)",
                                      value=state["mask_passes_total"])
            yield CounterMetricFamily("safety_estimator_mask_pass_queries",
                                      "single-state mask queries those passes answered or "
                                      "refused", value=state["mask_pass_queries_total"])
        if "learner_updates_total" in state:
            yield CounterMetricFamily("safety_estimator_learner_updates",
                                      "gradient updates made by the online learner",
                                      value=state["learner_updates_total"])


class MetricsMiddleware:
    """Counts and times every HTTP request by route template, method and status."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500
        started = disconnected = False

        async def send_status(message: Message) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                status, started = message["status"], True
            await send(message)

        async def watch_receive() -> Message:
            nonlocal disconnected
            message = await receive()
            disconnected = disconnected or message["type"] == "http.disconnect"
            return message

        try:
            await self.app(scope, watch_receive, send_status)
        finally:
            if disconnected and not started:
                status = CLIENT_CLOSED  # the client hung up: no answer, and no server error
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            self.metrics.observe_request(path, scope["method"], status,
                                         time.perf_counter() - start)
