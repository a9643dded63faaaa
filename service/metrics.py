"""Prometheus metrics on a per-app ``CollectorRegistry`` (so tests that build many apps never collide)."""

from __future__ import annotations

import time
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from starlette.types import ASGIApp, Message, Receive, Scope, Send

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)

# The *_created series double the exposition for no use here (process-wide switch, harmless to others).
disable_created_metrics()

__all__ = ["CONTENT_TYPE_LATEST", "Metrics", "MetricsMiddleware"]


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("posebank_http_requests_total", "HTTP requests by route template and status",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("posebank_http_request_duration_seconds", "HTTP request latency",
                                 ["method", "route"], buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.pose_stage = Histogram("posebank_pose_stage_seconds", "Time per /pose stage",
                                    ["stage"], buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.pose_shed = Counter("posebank_pose_shed_total", "/pose requests refused with 503 (overload)",
                                 registry=self.registry)
        self.pose_in_flight = Gauge("posebank_pose_in_flight", "/pose requests admitted and not finished",
                                    registry=self.registry)
        self.job_queue_depth = Gauge("posebank_job_queue_depth", "Build jobs waiting for the worker",
                                     registry=self.registry)
        self.jobs_finished = Counter("posebank_jobs_finished_total", "Build jobs by outcome", ["outcome"],
                                     registry=self.registry)
        self.objects = Gauge("posebank_objects", "Registered objects by status", ["status"],
                             registry=self.registry)
        self.templates = Gauge("posebank_templates_served", "Templates of all served objects",
                               registry=self.registry)
        self.ready = Gauge("posebank_ready", "1 once the model and all banks are loaded", registry=self.registry)
        self.ort_provider = Gauge("posebank_ort_provider", "1 for each ONNX Runtime execution provider the feature "
                                  "model runs on", ["provider"], registry=self.registry)

    def set_object_counts(self, counts: dict[str, int], statuses: tuple[str, ...]) -> None:
        for status in statuses:
            self.objects.labels(status=status).set(counts.get(status, 0))

    def render(self, refresh: Callable[[], None] | None = None) -> bytes:
        if refresh is not None:
            refresh()
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Counts every HTTP request by its route *template* (``/objects/{object_id}``), never the raw path,
    so label cardinality stays bounded whatever clients send."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status_holder = {"status": 500}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status_holder["status"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.labels(method=method, route=template, status=str(status_holder["status"])).inc()
            self.metrics.latency.labels(method=method, route=template).observe(time.perf_counter() - start)
