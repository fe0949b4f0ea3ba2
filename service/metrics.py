"""Prometheus metrics, one registry per server (so several servers can share a process)."""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)

from .batching import BatcherHooks

disable_created_metrics()  # no *_created series: they double the output for nothing

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015, 0.025, 0.05, 0.075, 0.1, 0.25,
                   0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class Metrics(BatcherHooks):
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        self.requests = Counter(
            "ragdp_requests", "Act requests by policy, sampler, transport and outcome.",
            ["policy", "sampler", "transport", "status"], registry=r)
        self.latency = Histogram(
            "ragdp_request_latency_seconds",
            "Act latency inside the server, arrival to reply, by policy, sampler and transport.",
            ["policy", "sampler", "transport"], buckets=LATENCY_BUCKETS, registry=r)
        self.queue_wait = Histogram(
            "ragdp_queue_wait_seconds", "Time an act request waited for its batch to start.",
            ["policy"], buckets=LATENCY_BUCKETS, registry=r)
        self.inference = Histogram(
            "ragdp_batch_inference_seconds", "Policy.act time of one batch.", ["policy"],
            buckets=LATENCY_BUCKETS, registry=r)
        self.batch_size = Histogram(
            "ragdp_batch_size", "Requests per inference batch.", ["policy"],
            buckets=BATCH_BUCKETS, registry=r)
        self.depth = Gauge("ragdp_queue_depth", "Act requests waiting for a worker.", registry=r)
        self.drops = Counter("ragdp_dropped", "Queued requests dropped without computing them "
                             "(deadline, cancelled, shutdown).", ["policy", "reason"], registry=r)
        self.failures = Counter("ragdp_failed", "Computed requests answered with an error "
                                "(non_finite actions, exception).", ["policy", "reason"],
                                registry=r)
        self.ready = Gauge("ragdp_ready", "1 once every policy is loaded and warmed up.",
                           registry=r)
        self.policies = Gauge("ragdp_policies_loaded", "Policies being served.", registry=r)
        self.connection_events = Counter(
            "ragdp_http_connection_events", "HTTP connections closed or refused by the "
            "connection guard (evicted, refused, header_timeout, headers_too_large, "
            "bad_request, resource_exhausted, unauthenticated (mutual TLS without a client "
            "certificate), tls_timeout, tls_failed, plain_http_on_tls).", ["event"], registry=r)
        self.connections = Gauge("ragdp_http_connections", "Open HTTP connections.",
                                 registry=r)

    # BatcherHooks
    def queue_depth(self, depth: int) -> None:
        self.depth.set(depth)

    def batch(self, policy: str, size: int, seconds: float) -> None:
        self.batch_size.labels(policy).observe(size)
        self.inference.labels(policy).observe(seconds)

    def dropped(self, policy: str, reason: str) -> None:
        self.drops.labels(policy, reason).inc()

    def failed(self, policy: str, reason: str) -> None:
        self.failures.labels(policy, reason).inc()

    # per request
    def request(self, policy: str, sampler: str, transport: str, status: str,
                seconds: float | None = None, queue_s: float | None = None) -> None:
        self.requests.labels(policy, sampler, transport, status).inc()
        if seconds is not None:
            self.latency.labels(policy, sampler, transport).observe(seconds)
        if queue_s is not None:
            self.queue_wait.labels(policy).observe(queue_s)

    def render(self) -> bytes:
        return generate_latest(self.registry)
