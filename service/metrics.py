"""Prometheus metrics, labelled by route template (never by raw path). No ``*_created`` series: the
same names whichever process serves them (Ray turns them off in its processes when it is
imported, so a single-process server and the Ray ingress would otherwise differ)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, disable_created_metrics

disable_created_metrics()

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.25, 0.5, 0.75, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.requests = Counter("dwam_requests_total", "HTTP requests", ["route", "method", "status"], registry=r)
        self.request_seconds = Histogram(
            "dwam_request_duration_seconds", "HTTP request duration", ["route"], buckets=LATENCY_BUCKETS, registry=r
        )
        self.queue_seconds = Histogram(
            "dwam_queue_wait_seconds",
            "time a scene waited for its batch",
            ["kind"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.compute_seconds = Histogram(
            "dwam_compute_duration_seconds", "model time of one batch", ["kind"], buckets=LATENCY_BUCKETS, registry=r
        )
        self.batch_size = Histogram(
            "dwam_batch_size", "scenes per batch", ["kind"], buckets=(1, 2, 4, 8, 16, 32, 64, 128), registry=r
        )
        self.queue_depth = Gauge("dwam_queue_depth", "scenes waiting", ["kind"], registry=r)
        self.in_flight = Gauge("dwam_in_flight_requests", "HTTP requests being handled", registry=r)
        self.rejections = Counter("dwam_rejections_total", "requests refused", ["reason"], registry=r)
        self.rounds = Histogram(
            "dwam_edit_rounds",
            "editing rounds used per sample",
            ["kind"],
            buckets=(1, 2, 3, 4, 5, 6, 8, 10, 15, 20, 30),
            registry=r,
        )
        self.accept_ratio = Histogram(
            "dwam_accept_ratio",
            "accept ratio of editing rounds after the first",
            ["kind"],
            buckets=(0.0, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0),
            registry=r,
        )
        self.model_info = Info("dwam_model", "the loaded model", registry=r)
        self.weights_bytes = Gauge(
            "dwam_model_weights_bytes",
            "bytes of model weights this process holds (0: the model runs elsewhere)",
            registry=r,
        )

    def observe_batch(self, kind: str, size: int, compute_s: float, queue_waits: list[float]) -> None:
        self.batch_size.labels(kind).observe(size)
        self.compute_seconds.labels(kind).observe(compute_s)
        for w in queue_waits:
            self.queue_seconds.labels(kind).observe(w)

    def observe_rounds(self, kind: str, stats: list) -> None:
        self.rounds.labels(kind).observe(len(stats))
        for st in stats[1:]:
            self.accept_ratio.labels(kind).observe(st.accept_ratio)
