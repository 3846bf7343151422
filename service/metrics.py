"""Prometheus metrics, in a registry of the app's own (so tests can build many apps)."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

_STAGE_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600)
_HTTP_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60)
#: Methods counted under their own name; any other (made-up) method counts as "other", so a
#: client cannot grow the number of series.
HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


def method_label(method: str) -> str:
    """The ``method`` label of a request: its method if standard, else ``"other"``."""
    return method if method in HTTP_METHODS else "other"


def status_label(status: int) -> str:
    """The ``status`` label: the code when it is a valid HTTP status, else ``"other"``."""
    return str(status) if 100 <= status <= 599 else "other"


class Metrics:
    """Every metric the service exports, registered in :attr:`registry`."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "scanclean_http_requests",
            "HTTP requests by method, route template and status.",
            ["method", "route", "status"],
            registry=r,
        )
        self.request_seconds = Histogram(
            "scanclean_http_request_duration_seconds",
            "HTTP request duration by route template.",
            ["route"],
            buckets=_HTTP_BUCKETS,
            registry=r,
        )
        self.jobs_submitted = Counter(
            "scanclean_jobs_submitted", "Jobs admitted into the queue.", registry=r
        )
        self.jobs_finished = Counter(
            "scanclean_jobs",
            "Finished jobs by outcome (succeeded, failed, cancelled, timed_out, crashed).",
            ["outcome"],
            registry=r,
        )
        self.jobs_rejected = Counter(
            "scanclean_jobs_rejected", "Jobs refused by back-pressure, by reason.", ["reason"],
            registry=r,
        )  # fmt: skip
        self.queue_depth = Gauge("scanclean_queue_depth", "Jobs waiting for a worker.", registry=r)
        self.running = Gauge("scanclean_jobs_running", "Jobs being processed.", registry=r)
        self.stage_seconds = Histogram(
            "scanclean_stage_duration_seconds",
            "Duration of each pipeline stage of succeeded jobs.",
            ["stage"],
            buckets=_STAGE_BUCKETS,
            registry=r,
        )
        self.points = Counter(
            "scanclean_points_processed", "Input points of succeeded jobs.", registry=r
        )
        self.jobs_quarantined = Counter(
            "scanclean_jobs_quarantined",
            "Job folders moved to quarantine because their state file was unreadable.",
            registry=r,
        )
        self.background_errors = Counter(
            "scanclean_background_errors",
            "Errors caught in background tasks (which carry on), by task.",
            ["task"],
            registry=r,
        )
        self.connections_closed = Counter(
            "scanclean_connections_closed",
            "Client connections closed by the server's limits, by reason (header-timeout, "
            "body-timeout, idle-evicted, over-limit).",
            ["reason"],
            registry=r,
        )
        self.pool_restarts = Counter(
            "scanclean_pool_restarts",
            "Worker processes replaced, by reason (crashed, timed-out, cancelled).",
            ["reason"],
            registry=r,
        )

        for outcome in ("succeeded", "failed", "cancelled", "timed_out", "crashed"):
            self.jobs_finished.labels(outcome)
        for reason in ("crashed", "timed-out", "cancelled"):
            self.pool_restarts.labels(reason)
        rejected = ("queue-full", "disk-full", "disk-unwritable", "memory-budget")
        for reason in (*rejected, "too-many-points", "cluster-unavailable"):
            self.jobs_rejected.labels(reason)
        self.background_errors.labels("sweeper")
        for reason in ("header-timeout", "body-timeout", "idle-evicted", "over-limit"):
            self.connections_closed.labels(reason)

    def bind_pool(self, queued: Callable[[], float], running: Callable[[], float]) -> None:
        """Read the queue depth and running count from the pool at scrape time."""
        self.queue_depth.set_function(queued)
        self.running.set_function(running)

    def render(self) -> bytes:
        """The exposition text."""
        return generate_latest(self.registry)
