"""The Dask back end: jobs run on an existing ``dask.distributed`` cluster (DESIGN §6).

Selected by ``SCANCLEAN_DASK_SCHEDULER=tcp://host:port``. Nothing is shared on disk: the
service reads the job's ``input.ply`` and ``params.json`` and ships their bytes to the
cluster; one task (:func:`run_shipped_job`) runs the local pool's own job code
(:func:`service.worker.process_folder`: every format in, the answered format out, labels,
reasons and stats) in a temporary folder and returns the files' bytes, which the service
writes into the job folder. A scan whose estimated memory exceeds the budget
(:func:`service.budget.tile_points_for_job`) is tiled inside that task: its tiles fan out
over the cluster as separate tasks
(:func:`dask_tile_map`, the job task seceding from its worker thread while it waits) and are
stitched back (:mod:`core.tiling`).

Where this back end differs from the local pool (README, "Dask")
-----------------------------------------------------------------
* Cancel: a running Dask task cannot be interrupted. The job is marked cancelled at once,
  the task is released (``Client.cancel``) and whatever it returns is discarded.
* Timeout: the same wall-clock limit from submission; past it the job fails ``timed-out``
  and its task is released as on cancel.
* A lost Dask worker: the scheduler re-runs its tasks elsewhere (up to Dask's
  ``allowed-failures``); beyond that the job fails ``worker-crashed`` naming Dask's reason.
* Status: a job is ``queued`` until its task starts on a worker (its first progress report),
  not while it waits for a worker thread.
* Progress: the job task publishes it in a Dask ``Variable`` (the workers have no path to
  ``progress.json``) and the service copies it five times a second; a tiled run moves
  with each tile.
* A lost scheduler: the jobs it was running fail ``cluster-unavailable`` (their client
  cancels their tasks, or raises).
* Readiness: ``workers_alive`` is the number of Dask workers the scheduler knows, 0 when the
  scheduler cannot be reached (``/readyz`` then answers 503); jobs submitted meanwhile get 503
  ``cluster-unavailable`` before their body is read.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from prometheus_client import Counter, Gauge

from scanclean.service import jobfiles
from scanclean.service.executors import (
    BackendUnavailableError,
    ExecutorClosedError,
    Outcome,
    PoolStats,
    QueueFullError,
    wait_grace,
)
from scanclean.service.jobfiles import JobStatus
from scanclean.service.logs import adopt_loggers
from scanclean.service.metrics import Metrics

if TYPE_CHECKING:
    from distributed import Client

    from scanclean.core.formats import Format
    from scanclean.core.tiling import TileMap

log = logging.getLogger("scanclean.executor")

#: How often the supervisor looks at a job (cancel, timeout) and the monitor at the cluster.
_POLL_S = 0.2
_MONITOR_S = 1.0
#: Seconds to wait for the scheduler when connecting or asking it something.
_CONNECT_TIMEOUT_S = 3.0
#: How often a job task publishes its progress within a stage (seconds; see _progress_reporter).
_PROGRESS_S = 0.5
#: Task graphs carry scans and tiles (tens of MB); Dask's warning about large graphs is moot.
_LARGE = "4GiB"


def run_shipped_job(
    data: bytes,
    params_json: bytes,
    job_id: str,
    budget_bytes: int,
    input_format: str = "ply",
    progress_key: str | None = None,
) -> dict[str, Any]:
    """The job task: denoise one scan given as bytes; return the job folder's files as bytes.

    Runs on a Dask worker, through the local pool's own code
    (:func:`service.worker.process_folder`, in a temporary folder): the same formats in and
    out, the same files, the same problem documents. Library errors and refusals become
    ``{"status": "failed", "error": problem}``; anything else raises, and the service reports
    the job ``worker-crashed`` with the exception's text. With ``progress_key`` the progress
    goes into the Dask :class:`distributed.Variable` of that name (the service copies it into
    ``progress.json``).

    Returns
    -------
    dict
        ``status`` ("succeeded" / "failed"), ``error`` (problem or None), ``files`` (name →
        bytes: ``result.ply``, ``labels.npy``, ``reasons.npy``, ``stats.json``) and
        ``updates`` (of the job state: ``output_format``, ``input_points``).
    """
    from scanclean.core.errors import ScancleanError
    from scanclean.service.problems import problem_from_core
    from scanclean.service.worker import JobRefusedError, process_folder

    report = _progress_reporter(progress_key)
    report("starting", 0.0)  # the service shows the job running from here (it was queued)
    with tempfile.TemporaryDirectory(prefix="scanclean-") as tmp:
        folder = Path(tmp)
        (folder / jobfiles.INPUT).write_bytes(data)
        (folder / jobfiles.PARAMS).write_bytes(params_json)
        try:
            updates = process_folder(
                folder, job_id, cast("Format", input_format), report,
                budget_bytes=budget_bytes, map_tiles=dask_tile_map(), backend="dask",
            )  # fmt: skip
        except JobRefusedError as exc:
            return {"status": "failed", "error": exc.document, "files": {}, "updates": {}}
        except ScancleanError as exc:
            error = problem_from_core(exc, job_id=job_id)
            return {"status": "failed", "error": error, "files": {}, "updates": {}}
        names = (jobfiles.RESULT, jobfiles.LABELS, jobfiles.REASONS, jobfiles.STATS)
        files = {name: (folder / name).read_bytes() for name in names}
    return {"status": "succeeded", "error": None, "files": files, "updates": updates}


def _progress_reporter(key: str | None) -> Callable[[str, float], None]:
    """A progress callback that publishes ``{"stage", "fraction"}`` in the Dask Variable
    ``key`` (each set is a round trip to the scheduler, so at most every ``_PROGRESS_S``
    seconds, except at each new stage and each step of a tenth: tiles finishing in a burst
    must not be dropped as too soon after the stage began); a no-op without a key or outside
    a Dask task."""
    if key is None:
        return lambda stage, fraction: None
    import distributed

    try:
        variable = distributed.Variable(key, client=distributed.get_client())
    except ValueError:  # not inside a Dask task
        return lambda stage, fraction: None
    last_stage, last_at, last_fraction = [""], [0.0], [0.0]

    def report(stage: str, fraction: float) -> None:
        now = time.monotonic()
        soon = now - last_at[0] < _PROGRESS_S
        if stage == last_stage[0] and soon and fraction - last_fraction[0] < 0.1:
            return
        last_stage[0], last_at[0], last_fraction[0] = stage, now, fraction
        with contextlib.suppress(Exception):  # progress is best effort
            variable.set({"stage": stage, "fraction": float(fraction)})

    return report


def dask_tile_map(client: Client | None = None) -> TileMap:
    """A ``map_tiles`` for :func:`core.tiling.run_tiles` that runs each tile as a Dask task.

    Each of the tiled run's maps (stage 1, the width statistics, stage 2) becomes one task
    per tile, the tile's arrays inside its task; the results come back in order, each as
    soon as it is there (so the run's progress moves per tile). Without ``client`` it must be
    called inside a Dask task: it then uses :func:`distributed.worker_client`, which secedes
    the task from its worker thread while the tiles run, so a one-thread worker can run them.
    """
    import dask
    import distributed

    def run(client: Client, fn: Any, tiles: Iterable[Any], *rest: Iterable[Any]) -> Iterator[Any]:
        # The tiles travel inside their tasks (through the scheduler), not scattered: scattered
        # data lives only on the worker that got it and is lost with it, while a task keeps
        # its arguments and is re-run elsewhere when its worker dies.
        with dask.config.set({"distributed.admin.large-graph-warning-threshold": _LARGE}):
            futures = client.map(fn, list(tiles), *[list(r) for r in rest], pure=False)
        # In order, each as soon as it is there (so the caller's progress moves per tile).
        for future in futures:
            yield future.result()

    def map_tiles(fn: Any, tiles: Iterable[Any], *rest: Iterable[Any]) -> Iterator[Any]:
        # A generator: the worker client stays open (and the task seceded) while the caller
        # takes the results one by one.
        if client is not None:
            yield from run(client, fn, tiles, *rest)
            return
        with distributed.worker_client() as inner:
            yield from run(inner, fn, tiles, *rest)

    return map_tiles


def connect(address: str, timeout_s: float = 5.0) -> Client:
    """A client of the scheduler at ``address`` (not made the default client).

    Raises
    ------
    OSError
        The scheduler cannot be reached within ``timeout_s``.
    """
    from distributed import Client

    # distributed gave its loggers their own plain-text handlers when it was imported
    adopt_loggers("distributed", "distributed.client")
    try:
        return Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:  # distributed raises OSError("Timed out ...")
        raise OSError(f"the Dask scheduler at {address} is unreachable ({exc})") from exc


@dataclass
class _Job:
    job_id: str
    job_dir: Path
    future: Future[Outcome] = field(default_factory=Future)
    cancel_requested: bool = False


class DaskExecutor:
    """The executor seam on a ``dask.distributed`` cluster (see the module docstring).

    Parameters
    ----------
    address : str
        The scheduler, e.g. ``tcp://10.0.0.5:8786``.
    queue_size : int
        Jobs that may wait beyond one per Dask worker thread.
    job_timeout_s : float
        Wall-clock limit of a job, from submission.
    memory_budget_bytes : int
        Per-task memory budget: a job estimated above it is tiled.
    metrics : Metrics, optional
        Registers the back end's own metrics (``scanclean_backend_info``,
        ``scanclean_dask_workers``, ``scanclean_dask_jobs``) in its registry.
    """

    def __init__(
        self,
        address: str,
        *,
        queue_size: int,
        job_timeout_s: float,
        memory_budget_bytes: int,
        metrics: Metrics | None = None,
    ) -> None:
        self.address = address
        self._queue_size = queue_size
        self._timeout_s = job_timeout_s
        self._budget = memory_budget_bytes
        self._client: Client | None = None
        self._jobs: dict[str, _Job] = {}
        self._lock = threading.Lock()
        self._closing = False
        self._stop = threading.Event()
        self._workers = 0
        self._threads = 0
        self._unreachable_said = False
        self._monitor: threading.Thread | None = None
        self._outcomes: Counter | None = None
        if metrics is not None:
            info = Gauge(
                "scanclean_backend_info", "The executor back end in use.", ["backend", "address"],
                registry=metrics.registry,
            )  # fmt: skip
            info.labels("dask", address).set(1)
            Gauge(
                "scanclean_dask_workers", "Dask workers the scheduler knows (0: unreachable).",
                registry=metrics.registry,
            ).set_function(lambda: float(self._workers))  # fmt: skip
            self._outcomes = Counter(
                "scanclean_dask_jobs", "Jobs that ended on the Dask back end, by outcome.",
                ["outcome"], registry=metrics.registry,
            )  # fmt: skip

    # -- the seam -----------------------------------------------------------------------------

    def start(self) -> None:
        """Connect to the scheduler (a failure is logged: the monitor keeps retrying)."""
        if self._monitor is not None:
            return
        self._connect()
        self._monitor = threading.Thread(target=self._watch, name="dask-monitor", daemon=True)
        self._monitor.start()

    def submit(self, job_id: str, job_dir: Path) -> Future[Outcome]:
        """Ship the job to the cluster (see :class:`~service.executors.Executor`).

        Raises
        ------
        QueueFullError
            No room (the service answers 503 ``overloaded``).
        BackendUnavailableError
            The scheduler is out of reach or has no workers (503 ``cluster-unavailable``).
        ExecutorClosedError
            After :meth:`shutdown` started.
        """
        with self._lock:
            if self._closing:
                raise ExecutorClosedError("the executor is shutting down")
            reason = self.unavailable()
            if reason is not None:
                raise BackendUnavailableError(reason)
            if len(self._jobs) >= self._queue_size + max(self._threads, 1):
                raise QueueFullError(f"{len(self._jobs)} jobs queued or running on Dask")
            job = _Job(job_id, Path(job_dir))
            self._jobs[job_id] = job
        job.future.set_running_or_notify_cancel()
        threading.Thread(target=self._supervise, args=(job,), name=f"dask-{job_id}").start()
        return job.future

    def cancel(self, job_id: str) -> bool:
        """Mark the job cancelled; its task is released and its result discarded."""
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                return False
            job.cancel_requested = True
            return True

    def shutdown(self, *, grace_s: float = 0.0, hurry: threading.Event | None = None) -> None:
        """Stop admitting; wait up to ``grace_s`` for running jobs (less once ``hurry`` is
        set); cancel the rest."""
        with self._lock:
            self._closing = True
            jobs = list(self._jobs.values())
        wait_grace(lambda: all(j.future.done() for j in jobs), grace_s, hurry)
        for job in jobs:
            job.cancel_requested = True
        concurrent.futures.wait([j.future for j in jobs], timeout=_CONNECT_TIMEOUT_S)
        self._stop.set()
        if self._client is not None:
            self._client.close(timeout=_CONNECT_TIMEOUT_S)

    def unavailable(self) -> str | None:
        """Why no job can run, from the last look at the cluster (never blocks on it)."""
        if self._client is None:
            return f"the Dask scheduler at {self.address} is unreachable"
        if self._workers == 0:
            return f"the Dask scheduler at {self.address} has no workers (or is unreachable)"
        return None

    def stats(self) -> PoolStats:
        """Counts from the last look at the cluster (never blocks on the scheduler)."""
        with self._lock:
            active = len(self._jobs)
        running = min(active, self._threads)
        return PoolStats(self._threads, self._workers, active - running, running)

    # -- inside ---------------------------------------------------------------------------------

    def _connect(self) -> None:
        try:
            self._client = connect(self.address, _CONNECT_TIMEOUT_S)
            self._look()
        except OSError as exc:
            # Once per outage, not at every retry (each second: the log filled with copies).
            if not self._unreachable_said:
                log.error("Dask scheduler %s unreachable: %s", self.address, exc)
            self._unreachable_said = True
            return
        if self._unreachable_said:
            log.info("Dask scheduler %s reachable again", self.address)
        self._unreachable_said = False

    def _look(self) -> None:
        assert self._client is not None
        info = self._client.scheduler_info(n_workers=-1)
        workers = info.get("workers", {}).values()
        self._workers = len(workers)
        self._threads = sum(int(w.get("nthreads", 1)) for w in workers)

    def _watch(self) -> None:
        while not self._stop.wait(_MONITOR_S):
            client = self._client
            if client is None:
                self._connect()
                continue
            if client.status in ("closing", "closed"):
                # The client gave up on a scheduler that went away (after its own reconnect
                # timeout) and closed itself: its scheduler_info() then answers from its last
                # view without raising, so the service stayed unready for good after the
                # scheduler restarted. Drop it: the next round connects anew.
                log.error("lost the Dask scheduler %s: its client closed", self.address)
                self._workers, self._client = 0, None
                with contextlib.suppress(Exception):
                    client.close(timeout=_CONNECT_TIMEOUT_S)
                continue
            try:
                self._look()
            except Exception as exc:  # scheduler gone, restarting, network
                if self._workers:
                    log.error("lost the Dask scheduler %s: %s", self.address, exc)
                self._workers = 0

    def _supervise(self, job: _Job) -> None:
        try:
            outcome = self._run(job)
        except Exception as exc:  # the service must hear of every job
            log.exception("job %s failed on Dask", job.job_id)
            outcome = self._lost(job, exc)
        with self._lock:
            self._jobs.pop(job.job_id, None)
        if self._outcomes is not None:
            self._outcomes.labels(outcome.status or outcome.kind).inc()
        job.future.set_result(outcome)

    def _lost(self, job: _Job, exc: Exception) -> Outcome:
        """The outcome of a job whose supervision raised: the cluster was lost (the scheduler
        went away while the job ran, so its client raised), or the job crashed."""
        client = self._client
        if self.unavailable() or client is None or client.status in ("closing", "closed"):
            return self._cluster_lost(f"{type(exc).__name__}: {exc}")
        _log_crash(job.job_dir, f"{type(exc).__name__}: {exc}")
        return Outcome("crashed")

    def _cluster_lost(self, why: str) -> Outcome:
        from scanclean.service.problems import problem

        detail = (
            f"the Dask cluster at {self.address} was lost while the job ran ({why}); nothing "
            "was kept: submit the scan again once /readyz answers 200"
        )
        return Outcome("completed", error=problem("cluster-unavailable", detail))

    def _run(self, job: _Job) -> Outcome:
        import dask

        state = jobfiles.read_state(job.job_dir)
        if state is None:
            return Outcome("cancelled")
        ply = (job.job_dir / jobfiles.INPUT).read_bytes()
        params = (job.job_dir / jobfiles.PARAMS).read_bytes()
        assert self._client is not None
        client = self._client
        start, submitted_at = time.monotonic(), jobfiles.now()
        # The upload travels inside the task (see dask_tile_map: a task survives its worker).
        key = f"scanclean-job-{job.job_id}"
        progress = _ProgressCopier(client, f"{key}-progress", job.job_dir)  # before the task
        with dask.config.set({"distributed.admin.large-graph-warning-threshold": _LARGE}):
            task = client.submit(
                run_shipped_job, ply, params, job.job_id, self._budget, state.format,
                f"{key}-progress", key=key, pure=False,
            )  # fmt: skip
        try:
            deadline = start + self._timeout_s
            while not task.done():
                if job.cancel_requested:
                    return Outcome("cancelled")
                if time.monotonic() > deadline:
                    return Outcome("timed-out")
                if progress.poll():  # its first report: not while it waits for a worker thread
                    running = {"status": JobStatus.RUNNING, "started_at": jobfiles.now()}
                    with contextlib.suppress(FileNotFoundError):  # deleted meanwhile
                        jobfiles.write_state(job.job_dir, state.model_copy(update=running))
                time.sleep(min(_POLL_S, max(deadline - time.monotonic(), 0.0) + 0.01))
            if task.status not in ("finished", "error"):
                # Dropped by the cluster, not failed by the job: its client cancels the tasks
                # of a scheduler it lost (a lost worker's task is re-run or ends "error").
                return self._cluster_lost(f"its task was {task.status}")
            if task.status != "finished":
                reason = task.exception()
                _log_crash(job.job_dir, repr(reason))
                return Outcome("crashed")
            answer: dict[str, Any] = task.result()
        finally:
            client.cancel([task])
            progress.close()
        if job.cancel_requested or not job.job_dir.exists():
            return Outcome("cancelled")
        for name, content in answer["files"].items():
            jobfiles.atomic_write_bytes(job.job_dir / name, content)
        jobfiles.atomic_write_json(
            job.job_dir / jobfiles.PROGRESS, {"stage": "done", "fraction": 1.0}
        )
        final = jobfiles.read_state(job.job_dir)
        if final is None:
            return Outcome("cancelled")
        final = final.model_copy(
            update={
                **answer.get("updates", {}),
                "started_at": final.started_at or submitted_at,  # too quick to be seen running
                "status": JobStatus(answer["status"]),
                "finished_at": jobfiles.now(),
                "error": answer["error"],
            }
        )
        jobfiles.write_state(job.job_dir, final)
        return Outcome("completed", status=answer["status"])


class _ProgressCopier:
    """Copies a job task's progress (its Dask Variable, see :func:`run_shipped_job`) into the
    job's ``progress.json`` at each look of the supervisor (every ``_POLL_S`` seconds: a tile
    step can be shorter than ``_PROGRESS_S``, and one round trip per job and look is cheap)."""

    def __init__(self, client: Client, key: str, job_dir: Path) -> None:
        from distributed import Variable

        self._variable = Variable(key, client=client)
        self._job_dir = job_dir
        # Set before the task is submitted, so that a look never waits for it: the scheduler
        # logs every get that times out on an unset Variable as an ERROR with a traceback
        # (300 of them in one bench.dask run, while tasks waited for a worker).
        self._waiting: Any = {"stage": "queued", "fraction": 0.0}
        self._seen = self._waiting
        with contextlib.suppress(Exception):
            self._variable.set(self._seen)

    def poll(self) -> bool:
        """Copy the progress if it moved; whether this was the task's first report (it then
        runs on a worker; before, it waited for a worker thread)."""
        try:
            value = self._variable.get(timeout=0.05)
        except Exception:  # not set yet (TimeoutError), or the scheduler is busy
            return False
        if value == self._seen or not isinstance(value, dict):
            return False
        first = self._seen is self._waiting
        self._seen = value
        with contextlib.suppress(OSError):
            jobfiles.atomic_write_json(self._job_dir / jobfiles.PROGRESS, value)
        return first

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._variable.delete()


def _log_crash(job_dir: Path, reason: str) -> None:
    """Log Dask's reason for a crashed job (the job store writes the failed state from the
    outcome, with its own detail)."""
    log.error("job %s crashed on Dask: %s", job_dir.name, reason)
