"""Prometheus text exposition, written by hand (format 0.0.4): request latencies measured in
this process, and the queue's state read from the database, where every process writes it."""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from collections.abc import Iterable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from workers.store import JobStore

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
JOB_BUCKETS = (0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 3600.0)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class _Histogram:
    __slots__ = ("buckets", "counts", "sum", "count")

    def __init__(self, buckets: tuple[float, ...]) -> None:
        self.buckets = buckets
        self.counts = [0] * len(buckets)
        self.sum = 0.0
        self.count = 0

    def observe(self, value: float) -> None:
        for i, bound in enumerate(self.buckets):
            if value <= bound:
                self.counts[i] += 1
        self.sum += value
        self.count += 1


class RequestMetrics:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_key: dict[tuple[str, str, str], _Histogram] = defaultdict(lambda: _Histogram(LATENCY_BUCKETS))

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        with self._lock:
            self._by_key[(method, route, str(status))].observe(seconds)

    def lines(self) -> Iterable[str]:
        name = "harvest_http_request_duration_seconds"
        yield f"# HELP {name} HTTP request latency, by route template and status."
        yield f"# TYPE {name} histogram"
        with self._lock:
            items = sorted((k, (list(h.counts), h.sum, h.count)) for k, h in self._by_key.items())
        for (method, route, status), (counts, total, count) in items:
            labels = f'method="{method}",route="{_esc(route)}",status="{status}"'
            yield from _histogram_lines(name, labels, LATENCY_BUCKETS, counts, total, count)


class MetricsMiddleware:
    """Times every HTTP request; labels by the matched route's template, never the raw path,
    so ids do not blow up the label space."""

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
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.observe(scope["method"], template, status, time.perf_counter() - start)


def render(requests: RequestMetrics, store: JobStore, live_workers: int) -> str:
    lines = ["# HELP harvest_jobs Evaluation jobs by status.", "# TYPE harvest_jobs gauge"]
    lines += [f'harvest_jobs{{status="{s}"}} {n}' for s, n in sorted(store.counts_by_status().items())]
    name = "harvest_job_duration_seconds"
    lines += [f"# HELP {name} Run time of finished jobs (last attempt), by final status.", f"# TYPE {name} histogram"]
    for status, (counts, total, count) in sorted(store.duration_histogram(JOB_BUCKETS).items()):
        lines += _histogram_lines(name, f'status="{status}"', JOB_BUCKETS, counts, total, count)
    lines += ["# HELP harvest_workers_live Workers with a recent heartbeat.", "# TYPE harvest_workers_live gauge"]
    lines.append(f"harvest_workers_live {live_workers}")
    lines += requests.lines()
    return "\n".join(lines) + "\n"


def _histogram_lines(name: str, labels: str, buckets: tuple[float, ...], counts: list[int], total: float, count: int) -> list[str]:
    out = [f'{name}_bucket{{{labels},le="{b}"}} {c}' for b, c in zip(buckets, counts, strict=True)]
    out.append(f'{name}_bucket{{{labels},le="+Inf"}} {count}')
    out.append(f"{name}_sum{{{labels}}} {total}")
    out.append(f"{name}_count{{{labels}}} {count}")
    return out


def _esc(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
