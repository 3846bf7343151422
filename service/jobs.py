"""The job store: job folders on disk, their state machine, and the hand-off to the executor.

State lives in the folder (see :mod:`service.jobfiles`); the store keeps in memory only what
is rebuilt at start-up (the Idempotency-Key index) and the futures of jobs this process
submitted. At start-up (:meth:`JobStore.open`) jobs left ``running`` by a previous process are
marked failed (``server-restarted``), jobs left ``queued`` are submitted again, and folders
without a state file (a crash mid-admission) are removed.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hashlib
import logging
import math
import os
import re
import secrets
import shutil
import threading
from pathlib import Path
from typing import Any

from scanclean.core.params import DenoiseParams
from scanclean.service import jobfiles
from scanclean.service.errors import ServiceError
from scanclean.service.executors import Executor, ExecutorClosedError, Outcome, QueueFullError
from scanclean.service.jobfiles import JobState, JobStatus
from scanclean.service.metrics import Metrics
from scanclean.service.plyheader import read_header
from scanclean.service.problems import problem
from scanclean.service.settings import Settings
from scanclean.service.uploads import Upload

log = logging.getLogger("scanclean.service")

_ID_RE = re.compile(r"^[A-Za-z0-9_-]{22}$")
_OUTCOME_DETAIL = {
    "crashed": "The worker process running this job died{code} before finishing it. Other "
    "jobs are unaffected; submitting the job again may succeed.",
    "timed-out": "The job ran longer than the limit of {timeout:g} s and was stopped.",
}


def new_job_id() -> str:
    """An unguessable id (128 random bits, URL-safe)."""
    return secrets.token_urlsafe(16)


def _exit_description(code: int | None) -> str:
    if code is None:
        return ""
    if code < 0:
        return f" (killed by signal {-code})"
    return f" (exit code {code})"


class JobStore:
    """Create, look up, cancel and expire jobs.

    Parameters
    ----------
    settings : Settings
        Data dir, limits, TTL.
    executor : Executor
        Where jobs run.
    metrics : Metrics
        Counters to update as jobs finish.
    """

    def __init__(self, settings: Settings, executor: Executor, metrics: Metrics) -> None:
        self.settings = settings
        self.executor = executor
        self.metrics = metrics
        self.jobs_dir = settings.jobs_dir
        self.draining = False
        self._futures: dict[str, concurrent.futures.Future[Outcome]] = {}
        self._idempotency: dict[tuple[str, str], str] = {}
        self._deleting: set[str] = set()
        self._lock = threading.Lock()
        self._avg_job_s = 5.0

    # -- life cycle -------------------------------------------------------------------------

    def open(self) -> None:
        """Create the folders, drop half-received uploads, recover jobs of a previous run."""
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.settings.tmp_dir, ignore_errors=True)
        self.settings.tmp_dir.mkdir(parents=True, exist_ok=True)
        for job_dir in sorted(self.jobs_dir.iterdir()):
            state = jobfiles.read_state(job_dir)
            if state is None:
                shutil.rmtree(job_dir, ignore_errors=True)
            elif state.status is JobStatus.RUNNING:
                self._fail(job_dir, state, "server-restarted",
                           "The service restarted while this job was running.")  # fmt: skip
            elif state.status is JobStatus.QUEUED:
                self._remember(state)
                try:
                    self._submit(state.id)
                except (QueueFullError, ExecutorClosedError):
                    detail = "The service restarted and could not queue this job again."
                    self._fail(job_dir, state, "server-restarted", detail)
            else:
                self._remember(state)
        self.sweep()

    def close(self) -> None:
        """Drain: refuse new jobs, give running ones the grace period, cancel the rest."""
        self.draining = True
        self.executor.shutdown(grace_s=self.settings.shutdown_grace_s)

    def sweep(self) -> int:
        """Delete the folders of jobs finished more than the TTL ago; return how many."""
        removed = 0
        cutoff = jobfiles.now() - self.settings.job_ttl_s
        for job_dir in list(self.jobs_dir.iterdir()):
            state = jobfiles.read_state(job_dir)
            if state is not None and self._expired(state, cutoff):
                shutil.rmtree(job_dir, ignore_errors=True)
                self._forget_key(state)
                removed += 1
        return removed

    # -- admission --------------------------------------------------------------------------

    def admit(
        self,
        upload: Upload,
        *,
        owner: str,
        params: DenoiseParams,
        idempotency_key: str | None,
    ) -> tuple[JobState, bool]:
        """Turn a complete upload into a queued job; return it and whether it was a replay.

        Consumes ``upload``: its folder becomes the job folder or is deleted.

        Raises
        ------
        core.errors.PlyFormatError
            The upload is not a PLY file (header check).
        ServiceError
            ``draining``, ``too-many-points``, ``idempotency-key-reused``, ``overloaded``.
        """
        try:
            return self._admit(upload, owner, params, idempotency_key)
        finally:
            upload.discard()  # no-op once the folder was moved into jobs/

    def _admit(
        self, upload: Upload, owner: str, params: DenoiseParams, key: str | None
    ) -> tuple[JobState, bool]:
        if self.draining:
            raise self._draining_error()
        header = read_header(upload.scan_path)
        if header.vertex_count > self.settings.max_points:
            raise ServiceError(
                "too-many-points",
                f"the file declares {header.vertex_count} vertices; the limit is "
                f"{self.settings.max_points}",
                points=header.vertex_count,
                limit=self.settings.max_points,
            )
        params_json = params.model_dump_json()
        fingerprint = hashlib.sha256((upload.scan_sha256 + "\n" + params_json).encode()).hexdigest()
        if key is not None:
            replay = self._replay(owner, key, fingerprint)
            if replay is not None:
                return replay, True
        job_id = new_job_id()
        state = JobState(
            id=job_id,
            owner=owner,
            created_at=jobfiles.now(),
            filename=upload.filename,
            input_bytes=upload.scan_bytes,
            input_points=header.vertex_count,
            idempotency_key=key,
            fingerprint=fingerprint,
        )
        jobfiles.atomic_write_bytes(upload.folder / jobfiles.PARAMS, params_json.encode())
        jobfiles.write_state(upload.folder, state)
        job_dir = self.job_dir(job_id)
        os.rename(upload.folder, job_dir)
        try:
            self._submit(job_id)
        except QueueFullError:
            shutil.rmtree(job_dir, ignore_errors=True)
            self.metrics.jobs_rejected.labels("queue-full").inc()
            raise ServiceError(
                "overloaded",
                "the job queue is full; retry later",
                headers={"Retry-After": str(self.retry_after_s())},
            ) from None
        except ExecutorClosedError:
            shutil.rmtree(job_dir, ignore_errors=True)
            raise self._draining_error() from None
        self._remember(state)
        self.metrics.jobs_submitted.inc()
        return state, False

    def _replay(self, owner: str, key: str, fingerprint: str) -> JobState | None:
        with self._lock:
            job_id = self._idempotency.get((owner, key))
        state = jobfiles.read_state(self.job_dir(job_id)) if job_id else None
        if state is None:
            return None
        if state.fingerprint != fingerprint:
            raise ServiceError(
                "idempotency-key-reused",
                f"Idempotency-Key {key!r} was used for job {state.id} with a different scan or "
                "params; use a new key for a new request",
                job_id=state.id,
            )
        return state

    def _remember(self, state: JobState) -> None:
        if state.idempotency_key is not None:
            with self._lock:
                self._idempotency[(state.owner, state.idempotency_key)] = state.id

    def _forget_key(self, state: JobState) -> None:
        if state.idempotency_key is not None:
            with self._lock:
                if self._idempotency.get((state.owner, state.idempotency_key)) == state.id:
                    del self._idempotency[(state.owner, state.idempotency_key)]

    def _submit(self, job_id: str) -> None:
        future = self.executor.submit(job_id, self.job_dir(job_id))
        with self._lock:
            self._futures[job_id] = future
        future.add_done_callback(lambda f: self._finished(job_id, f))

    def _draining_error(self) -> ServiceError:
        return ServiceError(
            "draining",
            "the service is shutting down and admits no new jobs",
            headers={"Retry-After": "30"},
        )

    def retry_after_s(self) -> int:
        """Seconds until a queue slot is likely free (for ``Retry-After``)."""
        stats = self.executor.stats()
        waiting = (stats.queued + stats.running) / max(stats.workers, 1)
        return max(1, min(120, math.ceil(self._avg_job_s * max(waiting, 1) / 2)))

    # -- completion (runs in an executor thread) --------------------------------------------

    def _finished(self, job_id: str, future: concurrent.futures.Future[Outcome]) -> None:
        with self._lock:
            self._futures.pop(job_id, None)
            deleting = job_id in self._deleting
        if future.cancelled():  # still queued at shutdown: stays queued on disk for next start
            return
        outcome = future.result()
        job_dir = self.job_dir(job_id)
        state = jobfiles.read_state(job_dir)
        if deleting or state is None:
            self.metrics.jobs_finished.labels("cancelled").inc()
            return
        label = outcome.kind.replace("-", "_")
        if outcome.kind == "completed":
            label = state.status.value
            if state.status is JobStatus.SUCCEEDED:
                self._observe_success(job_dir, state)
        elif state.status.finished:  # the worker finished just before it was stopped
            label = state.status.value
        elif outcome.kind == "cancelled":
            reason = "the service shut down" if self.draining else "a request"
            self._finish(job_dir, state, JobStatus.CANCELLED, "cancelled",
                         f"The job was cancelled by {reason} before it finished.")  # fmt: skip
        elif outcome.kind == "crashed":
            detail = _OUTCOME_DETAIL["crashed"].format(code=_exit_description(outcome.exit_code))
            self._fail(job_dir, state, "worker-crashed", detail, exit_code=outcome.exit_code)
        else:
            detail = _OUTCOME_DETAIL["timed-out"].format(timeout=self.settings.job_timeout_s)
            self._fail(job_dir, state, "timed-out", detail)
        self.metrics.jobs_finished.labels(label).inc()
        log.info("job finished", extra={"job_id": job_id, "outcome": label})

    def _observe_success(self, job_dir: Path, state: JobState) -> None:
        stats = jobfiles.read_json(job_dir / jobfiles.STATS) or {}
        timings = stats.get("timings_ms", {})
        for stage in ("large_scale", "small_scale"):
            if stage in timings:
                self.metrics.stage_seconds.labels(stage).observe(float(timings[stage]) / 1000)
        if "total" in timings:
            self._avg_job_s = 0.8 * self._avg_job_s + 0.2 * float(timings["total"]) / 1000
        self.metrics.points.inc(state.input_points)

    def _fail(self, job_dir: Path, state: JobState, slug: str, detail: str, **extra: Any) -> None:
        self._finish(job_dir, state, JobStatus.FAILED, slug, detail, **extra)

    def _finish(
        self,
        job_dir: Path,
        state: JobState,
        status: JobStatus,
        slug: str,
        detail: str,
        **extra: Any,
    ) -> None:
        error = problem(slug, detail, job_id=state.id, **extra)
        final = state.model_copy(
            update={"status": status, "finished_at": jobfiles.now(), "error": error}
        )
        if job_dir.exists():
            jobfiles.write_state(job_dir, final)

    # -- queries ----------------------------------------------------------------------------

    def job_dir(self, job_id: str) -> Path:
        """Folder of ``job_id`` (which must be a well-formed id)."""
        return self.jobs_dir / job_id

    def get(self, owner: str, job_id: str) -> JobState:
        """The state of a job visible to ``owner``.

        Raises
        ------
        ServiceError
            ``unknown-job``: malformed id, no such job, expired, or another key's job.
        """
        state = jobfiles.read_state(self.job_dir(job_id)) if _ID_RE.match(job_id) else None
        cutoff = jobfiles.now() - self.settings.job_ttl_s
        if state is None or state.owner != owner or self._expired(state, cutoff):
            raise ServiceError("unknown-job", f"no job {job_id!r}", job_id=job_id)
        return state

    @staticmethod
    def _expired(state: JobState, cutoff: float) -> bool:
        return (
            state.finished_at is not None and state.status.finished and state.finished_at < cutoff
        )

    async def wait(self, job_id: str) -> JobState | None:
        """Wait until the job submitted by this process finishes; its final state, or ``None``
        when it was dropped (cancelled while queued at shutdown, or deleted)."""
        with self._lock:
            future = self._futures.get(job_id)
        if future is not None:
            try:
                await asyncio.shield(asyncio.wrap_future(future))
            except asyncio.CancelledError:
                if not future.cancelled():  # our own task is being cancelled
                    raise
        return jobfiles.read_state(self.job_dir(job_id))

    async def delete(self, owner: str, job_id: str) -> None:
        """Cancel the job if it is queued or running (its worker process is killed), then
        delete its folder.

        Raises
        ------
        ServiceError
            ``unknown-job``.
        """
        state = self.get(owner, job_id)
        with self._lock:
            self._deleting.add(job_id)
            future = self._futures.get(job_id)
        try:
            if future is not None and not future.done():
                self.executor.cancel(job_id)
                wrapped = asyncio.wrap_future(future)
                try:
                    await asyncio.wait_for(asyncio.shield(wrapped), timeout=10)
                except TimeoutError:
                    log.warning("job did not stop within 10 s", extra={"job_id": job_id})
                except asyncio.CancelledError:
                    if not future.cancelled():
                        raise
            await asyncio.to_thread(shutil.rmtree, self.job_dir(job_id), True)
            self._forget_key(state)
        finally:
            with self._lock:
                self._deleting.discard(job_id)
