"""Prometheus metrics of one application instance.

Each app gets its own :class:`prometheus_client.CollectorRegistry` (never the process-global
default), so several apps in one test process do not collide. Exposed at ``GET /metrics``:

* ``hpinn_http_requests_total{method, route, status}`` — requests by route *template*
  (``/v1/predictions/{prediction_id}``), ``<unmatched>`` for unknown paths.
* ``hpinn_http_request_duration_seconds{method, route}`` — latency histogram.
* ``hpinn_predictions_total{model_name, model_version, endpoint}`` — prediction requests served.
* ``hpinn_predicted_windows_total{model_name, model_version}`` — windows predicted.
* ``hpinn_prediction_model_seconds{endpoint}`` — time in the model call alone.
* ``hpinn_prediction_warnings_total{model_name, model_version}`` — guard warnings returned in
  prediction responses (:func:`observe_warnings`; ``hpinn.guards``).
* ``hpinn_batch_windows`` — histogram of the windows per forward pass of the execution
  queues (``app.execution``): concurrent requests merged into one pass show as sizes > 1.
* ``hpinn_queue_wait_seconds`` — histogram of the time from a prediction's submission to the
  execution queue to the start of its first forward pass.
* ``hpinn_commit_runs`` — histogram of the prediction runs stored per transaction by the group
  commits of ``app.predictions.writer`` (concurrent requests written together show as > 1).
* ``hpinn_shed_requests_total{reason}`` — predictions refused by admission control
  (``queue_full``: 429; ``deadline``: 503).
* ``hpinn_jobs_total{status}`` — training-job status transitions observed by this process
  (:func:`observe_job_status`).
* ``hpinn_training_jobs{status}`` — gauge: training jobs now in each status (queued, running,
  succeeded, failed, cancelled), counted in the database at each scrape, so it is right
  whichever process (API or worker) moved them.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    multiprocess,
)
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = [
    "Metrics",
    "MetricsMiddleware",
    "make_metrics",
    "observe_http",
    "observe_job_status",
    "observe_prediction",
    "observe_warnings",
    "render",
]

_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
_WAIT_BUCKETS = (0.0001, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0, 5.0)
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


@dataclass(frozen=True)
class Metrics:
    """The collectors of one app, registered in ``registry``."""

    registry: CollectorRegistry
    http_requests: Counter
    http_latency: Histogram
    predictions: Counter
    predicted_windows: Counter
    model_seconds: Histogram
    batch_windows: Histogram
    queue_wait: Histogram
    commit_runs: Histogram
    shed_requests: Counter
    jobs: Counter
    jobs_by_status: Gauge
    prediction_warnings: Counter
    children: dict[tuple[int, tuple[str, ...]], Any] = field(
        default_factory=dict, compare=False, repr=False
    )
    """The labelled children handed out by :meth:`child` (by collector and label values)."""

    def child(self, collector: Any, *values: str) -> Any:
        """``collector.labels(*values)``, remembered: prometheus-client's ``labels`` checks
        the names and values and takes the collector's lock on every call (~6 µs; a
        prediction request counts itself in five labelled collectors). The labels of the
        hot paths are few (route templates, status codes, model versions, endpoints)."""
        key = (id(collector), values)
        found = self.children.get(key)
        if found is None:
            found = self.children[key] = collector.labels(*values)
        return found


def make_metrics() -> Metrics:
    """Create a fresh registry and its collectors."""
    registry = CollectorRegistry(auto_describe=True)
    return Metrics(
        registry=registry,
        http_requests=Counter(
            "hpinn_http_requests",
            "HTTP requests by method, route template and status code.",
            ["method", "route", "status"],
            registry=registry,
        ),
        http_latency=Histogram(
            "hpinn_http_request_duration_seconds",
            "HTTP request latency by method and route template.",
            ["method", "route"],
            buckets=_LATENCY_BUCKETS,
            registry=registry,
        ),
        predictions=Counter(
            "hpinn_predictions",
            "Prediction requests served, by model version and endpoint (single|batch).",
            ["model_name", "model_version", "endpoint"],
            registry=registry,
        ),
        predicted_windows=Counter(
            "hpinn_predicted_windows",
            "Windows predicted, by model version.",
            ["model_name", "model_version"],
            registry=registry,
        ),
        model_seconds=Histogram(
            "hpinn_prediction_model_seconds",
            "Seconds spent in the model call of a prediction request.",
            ["endpoint"],
            buckets=_LATENCY_BUCKETS,
            registry=registry,
        ),
        batch_windows=Histogram(
            "hpinn_batch_windows",
            "Windows per forward pass of the execution queues (merged requests and chunks).",
            buckets=_BATCH_BUCKETS,
            registry=registry,
        ),
        queue_wait=Histogram(
            "hpinn_queue_wait_seconds",
            "Seconds from a prediction's submission to the start of its first forward pass.",
            buckets=_WAIT_BUCKETS,
            registry=registry,
        ),
        commit_runs=Histogram(
            "hpinn_commit_runs",
            "Prediction runs stored per transaction (group commits of the run writer).",
            buckets=_BATCH_BUCKETS,
            registry=registry,
        ),
        shed_requests=Counter(
            "hpinn_shed_requests",
            "Predictions refused by admission control (queue_full: 429, deadline: 503).",
            ["reason"],
            registry=registry,
        ),
        jobs=Counter(
            "hpinn_jobs",
            "Training-job status transitions observed by this process, by new status.",
            ["status"],
            registry=registry,
        ),
        jobs_by_status=Gauge(
            "hpinn_training_jobs",
            "Training jobs in each status now (counted in the database at scrape time).",
            ["status"],
            registry=registry,
            multiprocess_mode="mostrecent",  # every worker counts the same database
        ),
        prediction_warnings=Counter(
            "hpinn_prediction_warnings",
            "Guard warnings returned in prediction responses, by model version.",
            ["model_name", "model_version"],
            registry=registry,
        ),
    )


def observe_warnings(metrics: Metrics, model_name: str, model_version: str, count: int) -> None:
    """Count ``count`` guard warnings returned for a model version (0: nothing counted)."""
    if count > 0:
        metrics.prediction_warnings.labels(model_name=model_name, model_version=model_version).inc(
            count
        )


def observe_job_status(metrics: Metrics, status: str) -> None:
    """Count one training job entering ``status`` (queued, running, succeeded, ...)."""
    metrics.jobs.labels(status=status).inc()


def render(metrics: Metrics) -> bytes:
    """The registry in the Prometheus text exposition format.

    With ``PROMETHEUS_MULTIPROC_DIR`` set (``hpinn serve --workers N``), the values of every
    worker process of this server, aggregated from that directory (prometheus-client's
    multiprocess mode: counters and histograms summed, the job gauge the most recent)."""
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)  # type: ignore[no-untyped-call]
        return generate_latest(registry)
    return generate_latest(metrics.registry)


class MetricsMiddleware:
    """Pure ASGI middleware counting requests and timing them by route template."""

    def __init__(self, app: ASGIApp, *, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "<unmatched>"
            observe_http(
                self.metrics,
                str(scope.get("method", "GET")),
                template,
                status,
                time.perf_counter() - start,
            )


def observe_http(metrics: Metrics, method: str, route: str, status: int, seconds: float) -> None:
    """Count one HTTP request by route template and time it (:class:`MetricsMiddleware`, and
    the paths served outside the middleware stack: ``app.predictions.fast``)."""
    metrics.child(metrics.http_requests, method, route, str(status)).inc()
    metrics.child(metrics.http_latency, method, route).observe(seconds)


def observe_prediction(
    metrics: Metrics,
    model_name: str,
    model_version: str,
    endpoint: str,
    *,
    windows: int,
    model_seconds: float,
    warnings: int,
) -> None:
    """Count one served prediction request of ``windows`` windows (``endpoint``: single or
    batch), its model time and the guard warnings it returned."""
    metrics.child(metrics.predictions, model_name, model_version, endpoint).inc()
    metrics.child(metrics.predicted_windows, model_name, model_version).inc(windows)
    metrics.child(metrics.model_seconds, endpoint).observe(model_seconds)
    if warnings > 0:
        metrics.child(metrics.prediction_warnings, model_name, model_version).inc(warnings)
