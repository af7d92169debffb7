"""Prometheus metrics of one app: request latency, frames committed (from the graph), worker lag (spool)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class _StateCollector(Collector):
    """Read at scrape time: frames committed per map (Neo4j) and frames spooled but not yet committed."""

    def __init__(self, app: Any) -> None:
        self.app = app

    def collect(self) -> Iterator[GaugeMetricFamily]:
        lag = GaugeMetricFamily(
            "ssg_worker_lag_frames",
            "Frames accepted into the spool and not yet committed by the worker",
            labels=["map_id"],
        )
        status = self.app.state.spool.status()
        for map_id, n in status.pending:
            lag.add_metric([map_id], n)
        yield lag
        dead = GaugeMetricFamily(
            "ssg_dead_letter_frames",
            "Frames the worker could not map, moved to the spool's dead-letter folder",
            labels=["map_id"],
        )
        for map_id, n in status.dead_letter:
            dead.add_metric([map_id], n)
        yield dead
        committed = GaugeMetricFamily(
            "ssg_frames_committed", "Frames committed to the graph", labels=["map_id"]
        )
        runtime = getattr(self.app.state, "runtime", None)
        if runtime is not None:
            # A scrape must not fail because the store is down; /ready reports that.
            with contextlib.suppress(Exception), runtime.reader() as reader:
                for map_id, n in reader.frames_committed():
                    committed.add_metric([map_id], n)
        yield committed


class Metrics:
    """A registry per app (so that several apps in one test process do not collide)."""

    def __init__(self, app: Any) -> None:
        self.registry = CollectorRegistry()
        self.latency = Histogram(
            "ssg_http_request_duration_seconds",
            "HTTP request latency",
            labelnames=["method", "route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.registry.register(_StateCollector(app))

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        self.latency.labels(method, route, str(status)).observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)
