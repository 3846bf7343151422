"""The job store: admission, the hand-off to the executor, queries, cancellation, expiry.

State lives in the job folders (:mod:`service.jobfiles`, the storage); the transitions follow
:mod:`service.transitions` (the state machine). The store keeps in memory only what is rebuilt
at start-up (the Idempotency-Key index), the futures of jobs this process submitted, the slots
reserved by uploads in progress, and final states it could not write yet (full disk; written by
the sweeper once there is room).

Start-up (:meth:`JobStore.open`): jobs left ``running`` by a process that died are marked failed
(``server-restarted``), ``queued`` ones (including those a clean shutdown re-queued) are
submitted again, folders without a state file (a crash mid-admission) are removed, and folders
whose state file is damaged are quarantined. Nothing here lets one bad folder stop the service.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import hashlib
import logging
import os
import re
import secrets
import shutil
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

from scanclean.core.params import DenoiseParams
from scanclean.service import jobfiles, transitions
from scanclean.service.admission import Admission
from scanclean.service.cutoff import Cutoff
from scanclean.service.errors import ServiceError, storage_unavailable
from scanclean.service.executors import (
    BackendUnavailableError,
    Executor,
    ExecutorClosedError,
    Outcome,
    QueueFullError,
)
from scanclean.service.jobfiles import DamagedStateError, JobState, JobStatus
from scanclean.service.metrics import Metrics
from scanclean.service.plyheader import inspect_scan
from scanclean.service.settings import Settings
from scanclean.service.uploads import Upload

log = logging.getLogger("scanclean.service")

_ID_RE = re.compile(r"^[A-Za-z0-9_-]{22}$")

#: The owner of a job submitted while the service ran open (no API keys).
OPEN_OWNER = ""
#: Retry-After (s) of a request whose Idempotency-Key another request is still using.
_KEY_IN_USE_RETRY_S = 2


def visible_to(job_owner: str, caller: str) -> bool:
    """Whether a job of ``job_owner`` is visible to the caller ``caller`` (see
    :func:`service.deps.get_owner`).

    A key sees its own jobs and the ownerless ones, submitted while the service ran open:
    anyone could read those then, and after a restart with keys they are still queued or
    holding results that no key could reach, so they would run and fill the disk for nothing
    until the TTL. A job made with a key stays hidden from other keys and from an open
    service.
    """
    return job_owner in (caller, OPEN_OWNER)


def new_job_id() -> str:
    """An unguessable id (128 random bits, URL-safe)."""
    return secrets.token_urlsafe(16)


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
        self._futures: dict[str, concurrent.futures.Future[Outcome]] = {}
        self._idempotency: dict[tuple[str, str], str] = {}
        self._claimed: set[tuple[str, str]] = set()  # keys of uploads being admitted
        self._deleting: set[str] = set()
        self._damaged: set[str] = set()
        self._unwritten: dict[str, JobState] = {}
        self._lock = threading.Lock()
        # When the drain was asked for (time.monotonic()); set without a lock, see
        # request_drain. One assignment: atomic for every thread.
        self._drain_asked_at: float | None = None
        self._drain_thread: threading.Thread | None = None
        self._hurry = threading.Event()
        self.admission = Admission(settings, metrics, self.jobs_dir, lambda: len(self._futures))
        self._refusing = Cutoff()  # uploads for new jobs: tripped when the drain begins
        self._stopping = Cutoff()  # every upload: tripped when the server stops

    # -- life cycle -------------------------------------------------------------------------

    @property
    def draining(self) -> bool:
        """Whether the service is shutting down (admits nothing)."""
        return self._drain_asked_at is not None

    def deleting(self, job_id: str) -> bool:
        """Whether a ``DELETE`` of the job is under way (its folder is being removed)."""
        with self._lock:
            return job_id in self._deleting

    def open(self) -> None:
        """Create the folders, drop half-received uploads, recover jobs of a previous run
        (and remember the ones it quarantined)."""
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.settings.tmp_dir, ignore_errors=True)
        self.settings.tmp_dir.mkdir(parents=True, exist_ok=True)
        ownerless = 0
        for job_dir in sorted(self.jobs_dir.iterdir()):
            try:
                state = self._recover(job_dir)
                ownerless += state is not None and state.owner == OPEN_OWNER
            except DamagedStateError as exc:
                self._quarantine(exc)
            except Exception:  # one folder must not stop the start-up
                log.exception("could not recover job folder", extra={"job_id": job_dir.name})
        # Jobs quarantined by an earlier run answer job-damaged (410), not unknown-job: their
        # folders are named <id>.<time> (jobfiles.quarantine).
        quarantined = self.settings.quarantine_dir
        if quarantined.is_dir():
            self._damaged.update(p.name.split(".")[0] for p in quarantined.iterdir())
        if ownerless and self.settings.api_keys:
            # The operator who just turned keys on should know that these stay shared.
            log.warning(
                "jobs submitted while the service ran open are reachable with every API key",
                extra={"count": ownerless},
            )
        self.sweep()

    def _recover(self, job_dir: Path) -> JobState | None:
        """Bring one job folder of a previous run back; its state (``None``: the folder was
        removed)."""
        state = jobfiles.read_state(job_dir)
        if state is None:
            shutil.rmtree(job_dir, ignore_errors=True)
            return None
        new = transitions.at_start_up(state)
        if new is not None:
            state = jobfiles.commit_state(job_dir, new)
            log.warning("job interrupted by an abrupt stop", extra={"job_id": state.id})
        self._remember(state)
        if state.status is JobStatus.QUEUED:
            try:
                self._submit(state.id)
            except (QueueFullError, ExecutorClosedError):
                detail = "The service restarted with more queued jobs than its queue holds."
                state = jobfiles.commit_state(
                    job_dir, transitions.failed(state, "server-restarted", detail)
                )
        return state

    def request_drain(self) -> None:
        """Stop admitting now: :attr:`draining` is true and uploads for new jobs are answered
        503 ``draining`` from this call on; the grace period starts now, once
        :meth:`begin_drain` follows (idempotent).

        Safe in a signal handler: takes no lock, starts no thread and logs nothing. A signal
        handler runs in the event loop's thread between two of its bytecodes, and would wait
        for ever for a lock that thread held when the signal came (the store's, the logging
        handler's, or threading's own, which ``Thread.start`` takes).
        """
        if self._drain_asked_at is None:
            self._drain_asked_at = time.monotonic()
        # An upload for a new job could not be admitted any more: answered now, not after
        # its whole body. (Cutoff.trip takes no lock either.)
        self._refusing.trip(self.admission.draining())

    def begin_drain(self) -> None:
        """Stop admitting (:meth:`request_drain`) and start stopping the executor: running
        jobs get what is left of the grace period counted from :meth:`request_drain`, then
        they are stopped and queued again (thread-safe, idempotent; blocking: takes the
        store's lock, so never from a signal handler)."""
        self.request_drain()
        with self._lock:
            if self._drain_thread is not None:
                return
            self._drain_thread = threading.Thread(target=self._drain, name="drain", daemon=True)
            # Started under the lock: a wait_drained in another thread may take the thread as
            # soon as the lock is free, and joining one not yet started raises (CI, once in
            # test_lifecycle's drain during an upload). start() returns once the thread runs,
            # before its target does, so the lock is not held through the drain.
            self._drain_thread.start()
        log.info("draining", extra={"grace_s": self.settings.shutdown_grace_s})

    def _drain(self) -> None:
        asked_at = self._drain_asked_at
        assert asked_at is not None  # set by request_drain before the thread exists
        grace_s = max(0.0, self.settings.shutdown_grace_s - (time.monotonic() - asked_at))
        try:
            self.executor.shutdown(grace_s=grace_s, hurry=self._hurry)
        finally:
            self.end_uploads()

    def end_uploads(self) -> None:
        """End the uploads still being received with 503 ``draining``: the server is about to
        stop (thread-safe, idempotent; called once the drain is over, and by ``scanclean
        serve`` before it stops uvicorn, whose shutdown would cancel them: a cancelled
        upload got uvicorn's plain-text 500)."""
        self._stopping.trip(self.admission.stopped())

    def upload_cutoff(self, *, replay: bool) -> Cutoff:
        """What ends an upload still being received (:func:`service.uploads.receive_upload`):
        for a new job, the start of the drain, after which it could not be admitted; for a
        retry of an admitted job's request (``replay``, which a draining server still
        answers with its job), the server's stop."""
        return self._stopping if replay else self._refusing

    def hurry(self) -> None:
        """End the grace period now (a second stop signal): running jobs are stopped and
        queued again, as when the grace period runs out (thread-safe, idempotent)."""
        self.begin_drain()
        if not self._hurry.is_set():
            self._hurry.set()
            log.info("stopping running jobs now")

    def wait_drained(self, timeout: float | None = None) -> bool:
        """Wait until the drain :meth:`begin_drain` started is over (the executor stopped),
        at most ``timeout`` seconds; whether it is."""
        with self._lock:
            thread = self._drain_thread
        if thread is None:
            return False
        thread.join(timeout)
        return not thread.is_alive()

    def close(self) -> None:
        """Drain (see :meth:`begin_drain`) and wait until the executor stopped."""
        self.begin_drain()
        self.wait_drained()
        self.flush_unwritten()

    def sweep(self) -> int:
        """Delete the folders of jobs finished more than the TTL ago; return how many.

        Also retries final states that could not be written. A damaged folder is quarantined;
        no single folder stops the sweep.
        """
        self.flush_unwritten()
        removed = 0
        cutoff = jobfiles.now() - self.settings.job_ttl_s
        for job_dir in list(self.jobs_dir.iterdir()):
            try:
                state = jobfiles.read_state(job_dir)
                if state is not None and self._expired(state, cutoff):
                    shutil.rmtree(job_dir, ignore_errors=True)
                    jobfiles.record_expiry(self.settings.expired_dir, state)
                    self._forget_key(state)
                    removed += 1
            except DamagedStateError as exc:
                self._quarantine(exc)
            except Exception:
                log.exception("sweep failed on a job folder", extra={"job_id": job_dir.name})
        # A deleted job answers job-expired (410) for one more TTL, then unknown-job.
        jobfiles.sweep_expiries(self.settings.expired_dir, cutoff)
        return removed

    def _quarantine(self, exc: DamagedStateError) -> None:
        job_id = exc.job_dir.name
        with self._lock:
            self._damaged.add(job_id)
            future = self._futures.get(job_id)
        if future is not None and not future.done():
            self.executor.cancel(job_id)
        moved = jobfiles.quarantine(exc.job_dir, self.settings.quarantine_dir)
        self.metrics.jobs_quarantined.inc()
        log.error(
            "damaged job folder quarantined",
            extra={"job_id": job_id, "reason": exc.reason, "moved_to": str(moved)},
        )

    # -- admission --------------------------------------------------------------------------

    def reserve(self, declared_bytes: int | None) -> contextlib.AbstractContextManager[None]:
        """Hold a slot for an upload about to be read (see :meth:`Admission.reserve`).

        Raises
        ------
        ServiceError
            ``draining``, ``cluster-unavailable``, ``overloaded``, ``insufficient-storage``.
        """
        if self.draining:
            raise self.admission.draining()
        reason = self.executor.unavailable()
        if reason is not None:
            raise self.admission.cluster_unavailable(reason)
        return self.admission.reserve(declared_bytes)

    def admit(
        self,
        upload: Upload,
        *,
        owner: str,
        params: DenoiseParams,
        idempotency_key: str | None,
    ) -> tuple[JobState, bool]:
        """Turn a complete upload into a queued job; return it and whether it was a replay.

        Consumes ``upload``: its folder becomes the job folder or is deleted. Blocking (file
        reads, renames): call it from a thread.

        Raises
        ------
        core.errors.PlyFormatError
            A PLY upload whose header is malformed.
        core.formats.UnknownFormatError, core.formats.MissingExtraError
            The upload is of no known format, or of one whose extra is not installed.
        ServiceError
            ``draining``, ``too-many-points``, ``over-memory-budget``,
            ``insufficient-storage``, ``idempotency-key-reused``, ``overloaded``,
            ``cluster-unavailable``.
        """
        try:
            return self._admit(upload, owner, params, idempotency_key)
        except OSError as exc:
            cause = jobfiles.unwritable(exc)
            if cause is not None:
                self.metrics.jobs_rejected.labels("disk-unwritable").inc()
                raise storage_unavailable(cause, "the job could not be stored") from None
            if not jobfiles.is_disk_full(exc):
                raise
            self.metrics.jobs_rejected.labels("disk-full").inc()
            raise ServiceError(
                "insufficient-storage", "the data disk is full; nothing was kept",
                headers={"Retry-After": "60"},
            ) from None  # fmt: skip
        finally:
            upload.discard()  # no-op once the folder was moved into jobs/

    def _admit(
        self, upload: Upload, owner: str, params: DenoiseParams, key: str | None
    ) -> tuple[JobState, bool]:
        params_json = params.model_dump_json()
        fingerprint = hashlib.sha256((upload.scan_sha256 + "\n" + params_json).encode()).hexdigest()
        # A retry of an admitted request replays its job first: that job was checked when it
        # was admitted, and a draining server still owns it (a station whose answer was lost
        # during a shutdown learns its job id instead of a 503).
        if key is not None:
            replay = self._replay(owner, key, fingerprint)
            if replay is not None:
                return replay, True
        if self.draining:
            raise self.admission.draining()
        header = inspect_scan(upload.scan_path, upload.content_type)
        self.admission.check_job(header, params, upload.scan_bytes)
        job_id = new_job_id()
        state = JobState(
            id=job_id,
            owner=owner,
            created_at=jobfiles.now(),
            filename=upload.filename,
            input_bytes=upload.scan_bytes,
            input_points=header.points or 0,  # E57 and XYZ declare none: set by the worker
            format=header.format,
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
            raise self.admission.overloaded() from None
        except BackendUnavailableError as exc:  # lost since the upload began
            shutil.rmtree(job_dir, ignore_errors=True)
            raise self.admission.cluster_unavailable(str(exc)) from None
        except ExecutorClosedError:
            shutil.rmtree(job_dir, ignore_errors=True)
            raise self.admission.draining() from None
        self._remember(state)
        self.metrics.jobs_submitted.inc()
        return state, False

    @contextlib.contextmanager
    def claim_key(self, owner: str, key: str | None) -> Iterator[None]:
        """Hold ``key`` for the upload of one request until its admission is over.

        The index only learns a key once its job is written and submitted, so concurrent
        requests with one key each found it free and each made a job (6 at once: 2 jobs).
        While a request holds its key, another with the same key is refused with 409, as the
        IETF Idempotency-Key draft asks for a request still being processed; its retry then
        replays the job (or, if the first failed, makes it).

        Raises
        ------
        ServiceError
            ``idempotency-key-in-use`` (with ``Retry-After``).
        """
        if key is None:
            yield
            return
        with self._lock:
            busy = (owner, key) in self._claimed
            if not busy:
                self._claimed.add((owner, key))
        if busy:
            raise ServiceError(
                "idempotency-key-in-use",
                f"a request with Idempotency-Key {key!r} is still being processed; retry after "
                "Retry-After seconds to get its job",
                headers={"Retry-After": str(_KEY_IN_USE_RETRY_S)},
            )
        try:
            yield
        finally:
            with self._lock:
                self._claimed.discard((owner, key))

    def has_idempotency_key(self, owner: str, key: str | None) -> bool:
        """Whether a job was admitted under ``key`` for ``owner`` (a retry of that request
        replays the job: it needs no slot, so back-pressure must not refuse it)."""
        if key is None:
            return False
        with self._lock:
            return (owner, key) in self._idempotency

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

    # -- completion (runs in an executor thread) --------------------------------------------

    def _finished(self, job_id: str, future: concurrent.futures.Future[Outcome]) -> None:
        """Record how a job ended. Runs as a future callback, where an exception would be
        swallowed: log everything, and keep a final state that cannot be written in memory."""
        try:
            self._record(job_id, future)
        except Exception:
            log.exception("could not record a job's outcome", extra={"job_id": job_id})
        finally:
            with self._lock:
                self._futures.pop(job_id, None)

    def _record(self, job_id: str, future: concurrent.futures.Future[Outcome]) -> None:
        with self._lock:
            deleting = job_id in self._deleting
        if future.cancelled():  # still queued at shutdown: stays queued on disk for next start
            return
        outcome = future.result()
        job_dir = self.job_dir(job_id)
        try:
            state = jobfiles.read_state(job_dir)
        except DamagedStateError as exc:
            self._quarantine(exc)
            return
        if deleting or state is None:
            self.metrics.jobs_finished.labels("cancelled").inc()
            return
        new = transitions.after_outcome(
            state, outcome, draining=self.draining, timeout_s=self.settings.job_timeout_s
        )
        if new is not None:
            state = self._commit(job_dir, new)
        if new is not None and new.status is JobStatus.QUEUED:
            log.info("job stopped by the shutdown, queued again", extra={"job_id": job_id})
            return
        if outcome.kind == "completed" and state.status is JobStatus.SUCCEEDED:
            self._observe_success(job_dir, state)
        label = state.status.value
        if outcome.kind in ("crashed", "timed-out") and new is not None:
            label = outcome.kind.replace("-", "_")
        self.metrics.jobs_finished.labels(label).inc()
        error_type = (state.error or {}).get("type")
        log.info("job finished", extra={"job_id": job_id, "outcome": label, "error": error_type})

    def _commit(self, job_dir: Path, new: JobState) -> JobState:
        """Write a transition; on a full disk keep it in memory (answered by :meth:`get`,
        written by :meth:`flush_unwritten`)."""
        try:
            return jobfiles.commit_state(job_dir, new)
        except FileNotFoundError:
            return new
        except OSError as exc:
            log.error("could not write a job state: %s", exc, extra={"job_id": new.id})
            with self._lock:
                self._unwritten[new.id] = new
            return new

    def flush_unwritten(self) -> None:
        """Write the final states kept in memory, now that there may be room."""
        with self._lock:
            pending = list(self._unwritten.values())
        for state in pending:
            try:
                jobfiles.commit_state(self.job_dir(state.id), state)
            except FileNotFoundError:
                pass
            except OSError:
                continue
            except DamagedStateError as exc:
                self._quarantine(exc)
            with self._lock:
                self._unwritten.pop(state.id, None)

    def _observe_success(self, job_dir: Path, state: JobState) -> None:
        stats = jobfiles.read_json(job_dir / jobfiles.STATS) or {}
        timings = stats.get("timings_ms", {})
        for stage in ("large_scale", "small_scale"):
            if stage in timings:
                self.metrics.stage_seconds.labels(stage).observe(float(timings[stage]) / 1000)
        if state.started_at is not None and state.finished_at is not None:
            self.admission.observe_job_seconds(state.finished_at - state.started_at)
        self.metrics.points.inc(state.input_points)

    # -- queries ----------------------------------------------------------------------------

    def job_dir(self, job_id: str) -> Path:
        """Folder of ``job_id`` (which must be a well-formed id)."""
        return self.jobs_dir / job_id

    def get(self, owner: str, job_id: str) -> JobState:
        """The state of a job visible to ``owner`` (:func:`visible_to`).

        Raises
        ------
        ServiceError
            ``unknown-job``: malformed id, no such job, or another key's job;
            ``job-expired``: it finished more than the TTL ago (its files are, or are about to
            be, deleted);
            ``job-damaged``: its state file was unreadable (the folder is now quarantined).
        """
        state = None
        finished_at: float | None = None  # of an expired job visible to this owner
        if _ID_RE.match(job_id):
            with self._lock:
                state = self._unwritten.get(job_id)
                damaged = job_id in self._damaged
            if damaged:
                raise self._damaged_error(job_id)
            try:
                state = state or jobfiles.read_state(self.job_dir(job_id))
            except DamagedStateError as exc:
                self._quarantine(exc)
                raise self._damaged_error(job_id) from None
            if state is None:
                expiry = jobfiles.expiry_of(self.settings.expired_dir, job_id)
                if expiry is not None and visible_to(expiry[0], owner):
                    finished_at = expiry[1]
        cutoff = jobfiles.now() - self.settings.job_ttl_s
        visible = state is not None and visible_to(state.owner, owner)
        if state is not None and visible and self._expired(state, cutoff):
            finished_at = state.finished_at
        if finished_at is not None:
            raise self._expired_error(job_id, finished_at)
        if state is None or not visible:
            raise ServiceError("unknown-job", f"no job {job_id!r}", job_id=job_id)
        return state

    def _expired_error(self, job_id: str, finished_at: float) -> ServiceError:
        when = datetime.fromtimestamp(finished_at, tz=UTC).isoformat(timespec="seconds")
        return ServiceError(
            "job-expired",
            f"job {job_id} finished at {when} and its files were deleted after the service's "
            f"job TTL of {self.settings.job_ttl_s:g} s; submit the scan again",
            job_id=job_id,
        )

    @staticmethod
    def _damaged_error(job_id: str) -> ServiceError:
        return ServiceError(
            "job-damaged",
            f"the files of job {job_id} were damaged on the server and moved to quarantine; "
            "submit the scan again",
            job_id=job_id,
        )

    @staticmethod
    def _expired(state: JobState, cutoff: float) -> bool:
        return (
            state.finished_at is not None and state.status.finished and state.finished_at < cutoff
        )

    async def wait(self, job_id: str) -> JobState | None:
        """Wait until the job submitted by this process finishes, or a shutdown stops it; its
        state then (``queued`` when the shutdown re-queued it), or ``None`` when it was
        deleted."""
        with self._lock:
            future = self._futures.get(job_id)
        if future is not None:
            try:
                await asyncio.shield(asyncio.wrap_future(future))
            except asyncio.CancelledError:
                if not future.cancelled():  # our own task is being cancelled
                    raise
        with self._lock:
            unwritten = self._unwritten.get(job_id)
        try:
            return unwritten or await asyncio.to_thread(jobfiles.read_state, self.job_dir(job_id))
        except DamagedStateError as exc:
            self._quarantine(exc)
            raise self._damaged_error(job_id) from None

    def _remove_folder(self, job_id: str) -> None:
        """Delete the job's folder; raise ``storage-unavailable`` if it is still there (a
        read-only data disk: reporting the job deleted would be a lie)."""
        failures: list[OSError] = []

        def failed(_function: object, _path: str, info: tuple[type, BaseException, object]) -> None:
            if isinstance(info[1], OSError):
                failures.append(info[1])

        job_dir = self.job_dir(job_id)
        shutil.rmtree(job_dir, onerror=failed)
        if job_dir.exists() and failures:
            cause = next((e for e in failures if jobfiles.unwritable(e)), failures[0])
            raise storage_unavailable(cause, "the job could not be deleted", job_id=job_id)

    async def delete(self, owner: str, job_id: str) -> None:
        """Cancel the job if it is queued or running (its worker process is killed), then
        delete its folder.

        Raises
        ------
        ServiceError
            ``unknown-job``, ``job-damaged``, ``storage-unavailable`` (the folder could not
            be removed).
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
            await asyncio.to_thread(self._remove_folder, job_id)
            self._forget_key(state)
            with self._lock:
                self._unwritten.pop(job_id, None)
        finally:
            with self._lock:
                self._deleting.discard(job_id)
