"""Admission control: what a job must pass before the service accepts it.

In order: not draining, a back end that can run jobs (a Dask cluster in reach), a free slot
(workers + queue, counting uploads still being received), room on the data disk for the
declared upload — all *before* the body is read — then, once the header is on disk, the point
cap, the memory budget (:mod:`service.budget`) and room for the outputs. Formats whose header
declares no count (E57, XYZ) are costed at :data:`BYTES_PER_UNDECLARED_POINT` and capped by
the worker once it has read them. Refusals are problems with the reason counted in
``scanclean_jobs_rejected_total{reason}``; ``overloaded`` carries a ``Retry-After`` computed
from the backlog and the measured job time.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from scanclean.core.params import DenoiseParams
from scanclean.service import jobfiles
from scanclean.service.budget import (
    estimate_job_bytes,
    estimate_output_bytes,
    smallest_k,
    tile_points_for_job,
)
from scanclean.service.errors import ServiceError
from scanclean.service.metrics import Metrics
from scanclean.service.plyheader import ScanHeader
from scanclean.service.settings import Settings

#: Free space kept per byte of a declared upload before its body is read: the upload itself,
#: and a result about as large plus the added properties.
DISK_PER_UPLOAD_BYTE = 2.5
#: Fewest bytes per point of a file that declares no count, for the budget checks: an XYZ row
#: ``x y z`` of short numbers and an E57 point of three float32 take about 12 bytes.
BYTES_PER_UNDECLARED_POINT = 12
#: Refused clients are spread over at least this many slots (or the queue's length).
_MIN_HORIZON_SLOTS = 8
#: Retry-After (s) while the Dask cluster is out of reach (its monitor looks every second).
_CLUSTER_RETRY_S = 10


class Admission:
    """The checks, the slots reserved by uploads in progress and the job-time estimate.

    Parameters
    ----------
    settings : Settings
    metrics : Metrics
    disk : Path
        A folder on the data disk (for the free-space checks).
    in_flight : callable
        Number of jobs submitted and not finished.
    """

    def __init__(
        self, settings: Settings, metrics: Metrics, disk: Path, in_flight: Callable[[], int]
    ) -> None:
        self.settings = settings
        self.metrics = metrics
        self.capacity = settings.workers + settings.queue_size
        self._disk = disk
        self._in_flight = in_flight
        self._lock = threading.Lock()
        self._reserved = 0
        self._avg_job_s = 5.0
        self._next_retry = 0.0

    @contextlib.contextmanager
    def reserve(self, declared_bytes: int | None) -> Iterator[None]:
        """Hold a slot for an upload about to be read; refuse *before* the body is read when
        there is none or when the disk cannot take the declared bytes.

        Raises
        ------
        ServiceError
            ``overloaded`` (with ``Retry-After``), ``insufficient-storage``.
        """
        self.check_disk(int((declared_bytes or 0) * DISK_PER_UPLOAD_BYTE))
        with self._lock:
            full = self._in_flight() + self._reserved >= self.capacity
            if not full:
                self._reserved += 1
        if full:
            raise self.overloaded()
        try:
            yield
        finally:
            with self._lock:
                self._reserved -= 1

    @property
    def uploading(self) -> int:
        """Uploads being received, each holding a slot (shown by ``/readyz``: they fill the
        queue before any job is queued)."""
        with self._lock:
            return self._reserved

    def check_disk(self, needed: int) -> None:
        """Refuse when the data folder cannot be written, or when its disk would keep less than
        ``min_free_bytes`` after ``needed``.

        Raises
        ------
        ServiceError
            ``storage-unavailable`` (the folder cannot be written), ``insufficient-storage``.
        """
        reason = jobfiles.unwritable_reason(self._disk)
        if reason is not None:
            self.metrics.jobs_rejected.labels("disk-unwritable").inc()
            raise ServiceError(
                "storage-unavailable",
                f"the data folder cannot be written ({reason}); nothing was kept",
                headers={"Retry-After": "60"},
            )
        free = shutil.disk_usage(self._disk).free
        floor = self.settings.min_free_bytes
        if free < floor + needed:
            self.metrics.jobs_rejected.labels("disk-full").inc()
            raise ServiceError(
                "insufficient-storage",
                f"the data disk has {free} bytes free; this upload and its outputs need about "
                f"{needed} and the service keeps {floor} free",
                free_bytes=free,
                needed_bytes=needed,
                headers={"Retry-After": "60"},
            )

    def check_job(self, header: ScanHeader, params: DenoiseParams, input_bytes: int) -> None:
        """The checks that need the header: point cap, memory budget, room for outputs.

        Raises
        ------
        ServiceError
            ``too-many-points``, ``over-memory-budget``, ``insufficient-storage``.
        """
        if header.points is not None and header.points > self.settings.max_points:
            self.metrics.jobs_rejected.labels("too-many-points").inc()
            raise ServiceError(
                "too-many-points",
                f"the {header.format.upper()} file declares {header.points} points; the limit "
                f"is {self.settings.max_points}",
                points=header.points,
                limit=self.settings.max_points,
            )
        points = header.points
        if points is None:
            points = input_bytes // BYTES_PER_UNDECLARED_POINT
        budget = self.settings.job_memory_bytes
        need = estimate_job_bytes(points, params, encoding=header.encoding, input_bytes=input_bytes)
        if budget and need > budget:
            # Over the budget untiled: the worker runs it in tiles, unless even that won't fit
            # at the smallest k (the worker measures the cloud's own and refuses it then).
            try:
                tile_points_for_job(
                    points, smallest_k(params), budget,
                    encoding=header.encoding, input_bytes=input_bytes,
                )  # fmt: skip
            except ValueError as exc:
                self.metrics.jobs_rejected.labels("memory-budget").inc()
                raise ServiceError(
                    "over-memory-budget",
                    f"{points} points with these params need about {need / 2**20:.0f} MiB "
                    f"untiled, and in tiles {exc}; a worker's budget is "
                    f"{budget / 2**20:.0f} MiB",
                    estimated_bytes=need,
                    budget_bytes=budget,
                ) from exc
        self.check_disk(estimate_output_bytes(input_bytes, points))

    def overloaded(self) -> ServiceError:
        """The ``overloaded`` problem (counted), with its ``Retry-After``."""
        self.metrics.jobs_rejected.labels("queue-full").inc()
        return ServiceError(
            "overloaded",
            "the job queue is full; retry after Retry-After seconds",
            headers={"Retry-After": str(self.retry_after_s())},
        )

    def cluster_unavailable(self, reason: str) -> ServiceError:
        """The ``cluster-unavailable`` problem (counted)."""
        self.metrics.jobs_rejected.labels("cluster-unavailable").inc()
        return ServiceError(
            "cluster-unavailable",
            f"{reason}; nothing was kept, retry after Retry-After seconds",
            headers={"Retry-After": str(_CLUSTER_RETRY_S)},
        )

    def draining(self) -> ServiceError:
        """The ``draining`` problem."""
        return ServiceError(
            "draining",
            "the service is shutting down and admits no new jobs",
            headers={"Retry-After": self._drain_retry_after()},
        )

    def stopped(self) -> ServiceError:
        """The ``draining`` problem of an upload still being received when the server stops
        (a retry of an admitted job's request: the job itself is kept)."""
        return ServiceError(
            "draining",
            "the service stopped before this upload ended; retry after Retry-After seconds "
            "with the same Idempotency-Key to get its job, which is kept",
            headers={"Retry-After": self._drain_retry_after()},
        )

    def _drain_retry_after(self) -> str:
        return str(max(1, math.ceil(self.settings.shutdown_grace_s)))

    def retry_after_s(self) -> int:
        """Seconds until a slot is likely free, for ``Retry-After``.

        A slot frees every ``average job time / workers`` seconds. Refused clients get
        successive slots (the n-th refusal in a burst is sent n slots ahead), so they come
        back spread out instead of all at once; never further ahead than the time the whole
        queue takes to drain (clients that give up must not push the others out for ever).
        """
        per_slot = self._avg_job_s / max(self.settings.workers, 1)
        now = time.monotonic()
        with self._lock:
            horizon = now + per_slot * max(self.capacity, _MIN_HORIZON_SLOTS)
            at = min(max(now + per_slot, self._next_retry), horizon)
            self._next_retry = at + per_slot
        return max(1, math.ceil(at - now))

    def observe_job_seconds(self, seconds: float) -> None:
        """Feed the wall time of a finished job into the estimate (moving average)."""
        with self._lock:
            self._avg_job_s = 0.7 * self._avg_job_s + 0.3 * max(0.0, seconds)
