"""Prometheus metrics of the service: request latencies by route, and the catalogue's runs and shapes.

The catalogue's figures (:class:`CatalogueCollector`) are computed from the rows at each scrape.
Each app has its own registry (several apps in one process, as in tests, do not collide). Latencies are
labelled by the route template (``/api/shapes/{shape_id}``), never the raw path, so that the label set
stays bounded; requests that match no route share ``unmatched``. The method label is one of
:data:`HTTP_METHODS`, any other method a client sends is counted as ``other``. The catalogue gauges are read from the
database at each scrape; when it does not answer they are left out and ``shapeminer_catalogue_up`` is 0.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy.orm import Session, sessionmaker

from miner_core.catalogue import monitoring
from miner_core.catalogue.lifecycle import RUN_STATUSES
from miner_core.catalogue.queries import catalogue_gauges

# the method label's values (RFC 9110 and PATCH); anything else a client sends is "other"
HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT"})
LATENCY_BUCKETS = (0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


STAGE_BUCKETS = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0, 14400.0)
CLUSTER_BUCKETS = (1.0, 2.5, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0)
RUN_BUCKETS = (30.0, 60.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0, 14400.0, 28800.0, 86400.0)


def histogram_family(
    name: str, doc: str, label: str, samples: dict[str, list[float]], buckets: tuple[float, ...]
) -> HistogramMetricFamily:
    """A Prometheus histogram of ``samples`` (label value -> observed seconds) with cumulative ``buckets``."""
    fam = HistogramMetricFamily(name, doc, labels=[label])
    for value, xs in sorted(samples.items()):
        cum = [(f"{b:g}", float(sum(1 for x in xs if x <= b))) for b in buckets] + [("+Inf", float(len(xs)))]
        fam.add_metric([value], cum, sum_value=float(sum(xs)))
    return fam


class CatalogueCollector(Collector):
    """The catalogue's state, queried at scrape time (so the figures equal the rows): runs by status and in
    flight, per prompt label (bounded: :mod:`miner_core.catalogue.monitoring`) its runs, latest run, acceptance
    ratio and baseline, images, shapes and acquired images per source, and histograms of stage seconds,
    per-cluster reconstruction seconds and run durations over the runs of the last 30 days (counts can go down
    as runs age out: read them with ``histogram_quantile`` over the buckets, not ``rate``). ``before`` runs
    first (the crash sweep)."""

    def __init__(
        self,
        factory: sessionmaker[Session],
        scheduled: list[str] | None = None,
        before: Callable[[], None] | None = None,
    ) -> None:
        self.factory, self.scheduled, self.before = factory, list(scheduled or []), before

    def collect(self) -> Iterator[Metric]:
        up = GaugeMetricFamily("shapeminer_catalogue_up", "1 when the catalogue answered this scrape")
        try:
            if self.before is not None:
                self.before()
            g = catalogue_gauges(self.factory)
            health = monitoring.prompt_health(self.factory, self.scheduled)
            samples = monitoring.timing_samples(self.factory)
        except Exception:
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        runs = GaugeMetricFamily("shapeminer_runs", "mining runs in the catalogue by status", labels=["status"])
        for status in sorted(set(g["runs"]) | set(RUN_STATUSES)):
            runs.add_metric([status], g["runs"].get(status, 0))
        yield runs
        in_flight = g["runs"].get("queued", 0) + g["runs"].get("running", 0)
        yield GaugeMetricFamily("shapeminer_runs_in_flight", "runs queued or running", value=in_flight)
        yield GaugeMetricFamily("shapeminer_shapes", "shapes in the catalogue", value=g["shapes"])
        yield GaugeMetricFamily("shapeminer_shapes_accepted", "accepted shapes in the catalogue", value=g["accepted"])
        yield from self._per_prompt(health)
        yield histogram_family("shapeminer_stage_duration_seconds", "seconds per run stage, runs of the last 30 days",
                               "stage", samples.stages, STAGE_BUCKETS)  # fmt: skip
        yield histogram_family("shapeminer_reconstruction_seconds", "seconds per cluster reconstruction by device, "
                               "runs of the last 30 days", "device", samples.reconstruction,
                               CLUSTER_BUCKETS)  # fmt: skip
        yield histogram_family("shapeminer_run_duration_seconds", "run duration by final status, runs of the last "
                               "30 days", "status", samples.runs, RUN_BUCKETS)  # fmt: skip

    def _per_prompt(self, health: list[monitoring.PromptHealth]) -> Iterator[Metric]:
        p = ["prompt"]
        runs = GaugeMetricFamily("shapeminer_prompt_runs", "runs per prompt label and status", labels=[*p, "status"])
        last = GaugeMetricFamily("shapeminer_prompt_last_run", "1 for the status of the prompt's latest run",
                                 labels=[*p, "status"])  # fmt: skip
        started = GaugeMetricFamily("shapeminer_prompt_last_run_start_timestamp_seconds",
                                    "unix time the prompt's latest run started", labels=p)  # fmt: skip
        sched = GaugeMetricFamily("shapeminer_prompt_scheduled", "1 for a prompt a schedule mines", labels=p)
        ratio = GaugeMetricFamily(
            "shapeminer_prompt_acceptance_ratio", "accepted / shapes of the latest succeeded run with shapes", labels=p
        )
        base = GaugeMetricFamily(
            "shapeminer_prompt_acceptance_ratio_baseline", "median ratio of the previous succeeded runs", labels=p
        )
        images = GaugeMetricFamily("shapeminer_prompt_images", "image rows per prompt label and status",
                                   labels=[*p, "status"])  # fmt: skip
        shapes = GaugeMetricFamily("shapeminer_prompt_shapes", "shapes per prompt label", labels=p)
        accepted = GaugeMetricFamily("shapeminer_prompt_shapes_accepted", "accepted shapes per prompt label", labels=p)
        acquired = GaugeMetricFamily("shapeminer_acquired_images", "usable images per prompt label and source",
                                     labels=[*p, "source"])  # fmt: skip
        for h in health:
            for status in RUN_STATUSES:
                runs.add_metric([h.prompt, status], h.runs.get(status, 0))
                if h.last_status is not None:
                    last.add_metric([h.prompt, status], float(h.last_status == status))
            if h.last_started_at is not None:
                started.add_metric([h.prompt], h.last_started_at.timestamp())
            if h.scheduled:
                sched.add_metric([h.prompt], 1)
            if h.acceptance_ratio is not None:
                ratio.add_metric([h.prompt], h.acceptance_ratio)
            if h.baseline is not None:
                base.add_metric([h.prompt], h.baseline)
            for status in ("ok", "skipped", "failed"):
                images.add_metric([h.prompt, status], h.images.get(status, 0))
            shapes.add_metric([h.prompt], h.shapes)
            accepted.add_metric([h.prompt], h.accepted)
            for src, n in sorted(h.acquired.items()):
                acquired.add_metric([h.prompt, src], n)
        yield from (runs, last, started, sched, ratio, base, images, shapes, accepted, acquired)


class Metrics:
    """The registry of one app and its request-latency histogram (seconds); the catalogue collector gets the
    scheduled prompts and the crash sweep."""

    def __init__(
        self,
        factory: sessionmaker[Session],
        scheduled: list[str] | None = None,
        before: Callable[[], None] | None = None,
    ) -> None:
        self.registry = CollectorRegistry()
        self.latency = Histogram(
            "shapeminer_http_request_duration_seconds",
            "HTTP request latency in seconds by method, route template and status code",
            ["method", "route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.registry.register(CatalogueCollector(factory, scheduled, before))

    def render(self) -> bytes:
        """The registry in the Prometheus text exposition format (version 0.0.4)."""
        return generate_latest(self.registry)


Scope = dict[str, Any]
ASGIApp = Callable[[Scope, Callable[[], Awaitable[Any]], Callable[[Any], Awaitable[None]]], Awaitable[None]]


class LatencyMiddleware:
    """Pure ASGI middleware timing every HTTP request into :attr:`Metrics.latency`."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(
        self, scope: Scope, receive: Callable[[], Awaitable[Any]], send: Callable[[Any], Awaitable[None]]
    ) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = [500]

        async def send_status(message: Any) -> None:
            if message["type"] == "http.response.start":
                status[0] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            self.metrics.latency.labels(method_label(scope.get("method")), path, str(status[0])).observe(
                time.perf_counter() - t0
            )


def method_label(method: object) -> str:
    """The ``method`` label of a request: its method when one of :data:`HTTP_METHODS`, else ``other`` (the
    label set stays bounded whatever a client sends)."""
    return method if isinstance(method, str) and method in HTTP_METHODS else "other"
