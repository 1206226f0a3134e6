"""Prometheus metrics with prometheus_client, one registry per app.

- measured in this process: HTTP request latencies (by route template, never the raw path, so
  ids do not blow up the label space), the process's CPU, memory and file descriptors, and the
  build;
- read from the database at each scrape, where every API process and worker writes them: jobs
  by status, run times of finished jobs, gate verdicts, attempts, reclaimed attempts, and
  workers with a recent heartbeat.

/metrics shows job counts and latencies across every owner, so it needs its own bearer token
(HARVEST_METRICS_TOKEN); without one configured it is off (404).
"""

from __future__ import annotations

import platform
import time
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram, Info, ProcessCollector, generate_latest
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from harvest_core import __version__
from workers.store import JobStore

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
JOB_BUCKETS = (0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 3600.0)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class RequestMetrics:
    """This app's registry, and what the request middleware observes into it."""

    def __init__(self, api_version: str = "") -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Histogram(
            "harvest_http_request_duration_seconds",
            "HTTP request latency, by route template and status.",
            ["method", "route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        ProcessCollector(registry=self.registry)
        Info("harvest_build", "The running harvest.", registry=self.registry).info(
            {"version": __version__, "api_version": api_version, "python": platform.python_version()}
        )
        self._jobs: JobCollector | None = None
        # The histogram's child per label set, kept: labels() takes a lock and builds its key on
        # every call. The label values come from fixed sets (method_label, route templates).
        self._children: dict[tuple[str, str, int], Any] = {}

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        key = (method, route, status)
        child = self._children.get(key)
        if child is None:
            child = self._children[key] = self.requests.labels(method, route, str(status))
        child.observe(seconds)

    def watch_jobs(self, store: JobStore, lease_seconds: float) -> None:
        """From now on, each scrape also reads the queue's state from `store`."""
        if self._jobs is None:
            self._jobs = JobCollector(store, lease_seconds)
            self.registry.register(self._jobs)
        else:  # the app started again (a second lifespan): read through its new store
            self._jobs.store, self._jobs.lease_seconds = store, lease_seconds

    def render(self) -> bytes:
        return generate_latest(self.registry)


class JobCollector(Collector):
    def __init__(self, store: JobStore, lease_seconds: float) -> None:
        self.store = store
        self.lease_seconds = lease_seconds

    def describe(self) -> list[Metric]:
        return []  # read at scrape time only (and never at registration)

    def collect(self) -> Iterator[Metric]:
        jobs = GaugeMetricFamily("harvest_jobs", "Evaluation jobs by status.", labels=["status"])
        for status, n in sorted(self.store.metrics.counts_by_status().items()):
            jobs.add_metric([status], n)
        yield jobs
        durations = HistogramMetricFamily(
            "harvest_job_duration_seconds",
            "Run time of finished jobs (last attempt), by final status.",
            labels=["status"],
        )
        for status, (counts, total, count) in sorted(self.store.metrics.duration_histogram(JOB_BUCKETS).items()):
            buckets = [(str(b), c) for b, c in zip(JOB_BUCKETS, counts, strict=True)] + [("+Inf", count)]
            durations.add_metric([status], buckets, total)
        yield durations
        totals = self.store.metrics.totals()
        gate = CounterMetricFamily(
            "harvest_gate_verdicts", "Succeeded evaluations by gate verdict (none: no gate asked).", labels=["verdict"]
        )
        for verdict, n in sorted(totals.gate_verdicts.items()):
            gate.add_metric([verdict], n)
        yield gate
        yield CounterMetricFamily("harvest_job_attempts", "Attempts started, over all jobs.", value=totals.attempts)
        yield CounterMetricFamily(
            "harvest_job_reclaims",
            "Attempts taken back from a worker that died (supervisor) or stalled (lease).",
            value=totals.reclaims,
        )
        yield GaugeMetricFamily(
            "harvest_workers_live",
            "Workers with a recent heartbeat.",
            value=self.store.registry.live(within_seconds=self.lease_seconds),
        )


# Every label value comes from a fixed set, so that no request can add series: a method
# outside the standard ones is "other", a path no route matches is "unmatched".
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
OTHER_METHOD = "other"
UNMATCHED_ROUTE = "unmatched"


def method_label(method: str) -> str:
    return method if method in KNOWN_METHODS else OTHER_METHOD


class MetricsMiddleware:
    """Times every HTTP request, labelled by the matched route's template."""

    def __init__(self, app: ASGIApp, metrics: RequestMetrics) -> None:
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
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or UNMATCHED_ROUTE
            self.metrics.observe(method_label(scope["method"]), template, status, time.perf_counter() - start)
