"""What runs inside a worker process: :func:`run_job` on one job folder.

The worker gets a path, never bytes: it reads ``input.ply`` (in the format admission detected,
:func:`core.formats.read_cloud`) and ``params.json`` from the folder, runs
:func:`core.pipeline.denoise_cloud` with a progress callback that rewrites ``progress.json``,
and writes ``result.ply`` (in ``output.format``: by default the input's), ``labels.npy``,
``reasons.npy``, ``stats.json`` and the final ``state.json`` (see :mod:`service.jobfiles`).
Every point removed with ``output.removed=drop`` fails the job with ``everything-removed``. A
library error becomes a failed job whose ``error`` is the matching problem document; nothing
escapes as a traceback.

Limits of a pool worker (:func:`worker_loop`): it dies with the service (a watchdog thread waits
on the parent's sentinel, so an orphan never goes on computing and writing), and its address
space is capped at its size after start-up plus ``SCANCLEAN_WORKER_MEMORY_BYTES``
(``RLIMIT_AS``), so a job that needs more fails with ``out-of-memory`` instead of waking the
kernel's OOM killer. A full disk fails the job with ``insufficient-storage`` after deleting its
partial outputs.

``SCANCLEAN_TEST_FAULT`` (test only) injects faults: ``crash-worker`` makes the process
``os._exit`` at the first progress report, ``hang-worker`` makes it sleep there forever,
``exhaust-memory`` makes it allocate until it hits its memory limit.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import multiprocessing.connection
import os
import resource
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

from scanclean.service import jobfiles
from scanclean.service.jobfiles import JobState, JobStatus
from scanclean.service.problems import problem, problem_from_core

if TYPE_CHECKING:
    from scanclean.core.formats import Format
    from scanclean.core.params import DenoiseParams

#: Environment variable carrying a worker's memory budget in bytes (0 or unset: no limit).
MEMORY_ENV = "SCANCLEAN_WORKER_MEMORY_BYTES"
#: Environment variable carrying the service's point cap (0 or unset: none), checked once the
#: cloud is read: E57 and XYZ headers declare no count for admission to check.
MAX_POINTS_ENV = "SCANCLEAN_WORKER_MAX_POINTS"

log = logging.getLogger("scanclean.worker")

#: Environment set for every worker process before numpy loads: one BLAS thread per worker,
#: since the pool already runs one process per core. Numba's pool is sized for the machine,
#: but a job runs on as many of its threads as the pool gives it (:func:`worker_loop`): one
#: when other jobs run or wait, every core for a lone job on an idle pool, until another job
#: arrives (:func:`_share_cores`). One malloc arena: glibc reserves 64 MiB of address space
#: for each thread's own arena, which the memory budget (RLIMIT_AS) counts as used; with
#: them, a 40k-point tiled job under a 100 MiB budget ran in 49-51 s (58 s of it in the
#: kernel) or crashed (SIGSEGV in 4 of 7 in-process runs; a server's worker once by SIGABRT),
#: with one arena in 3.9-4.6 s, 3 runs of 3 (an unlimited 300k torus: 19-25 s either way).
WORKER_ENV = {
    "MALLOC_ARENA_MAX": "1",
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": str(os.cpu_count() or 1),
}


#: The pool's count of jobs queued or running (a shared ``multiprocessing.Value``), given to
#: :func:`worker_loop` by the local pool; None in other processes.
_pool_jobs: Any = None


def _share_cores() -> None:
    """Drop to one numba thread when the job runs on several and another job has come.

    Called at each progress report (between kernels: at least once per stage, per FCM batch
    and per stage-2 part), so a lone job on all cores stops competing with a job that
    arrives while it runs. Kernels use static ``prange`` partitions, so three threads on two
    cores leave one core's share waiting for a preempted thread.
    """
    if _pool_jobs is None or _pool_jobs.value <= 1:
        return
    import numba

    if numba.get_num_threads() > 1:
        numba.set_num_threads(1)


def _peak_rss_bytes() -> int:
    # ru_maxrss is in KiB on Linux. The worker process is reused, so this is its peak so far.
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _fault_hook() -> None:
    fault = os.environ.get("SCANCLEAN_TEST_FAULT", "")
    if fault == "crash-worker":
        os._exit(70)
    if fault == "hang-worker":
        while True:
            time.sleep(3600)
    if fault == "exhaust-memory":  # what an estimate that is far too low would lead to
        if int(os.environ.get(MEMORY_ENV) or 0) <= 0:  # never eat an unlimited machine
            raise MemoryError("test fault without a memory limit")
        hoard = []
        while True:
            hoard.append(bytearray(64 * 2**20))


def _arithmetic_cause(exc: BaseException) -> ArithmeticError | None:
    """The ArithmeticError that ``exc`` is or was raised from (compiled kernels wrap a
    ZeroDivisionError in a SystemError), else ``None``."""
    seen: BaseException | None = exc
    for _ in range(10):
        if seen is None:
            return None
        if isinstance(seen, ArithmeticError):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def _failed(state: JobState, error: dict[str, Any]) -> JobState:
    return state.model_copy(
        update={"status": JobStatus.FAILED, "finished_at": jobfiles.now(), "error": error}
    )


def _unexpected_error(exc: BaseException, state: JobState) -> dict[str, Any]:
    """The problem document for an exception that is not a library error."""
    if isinstance(exc, MemoryError):
        budget = int(os.environ.get(MEMORY_ENV) or 0)
        log.warning("job ran out of memory", extra={"job_id": state.id})
        limit = f" of {budget / 2**20:.0f} MiB" if budget else ""
        return problem(
            "out-of-memory",
            f"the job needed more memory than the worker's budget{limit}; send a smaller "
            "scan, smaller neighbourhoods (small_scale.k) or fewer passes",
            job_id=state.id,
        )
    if jobfiles.is_disk_full(exc):
        log.warning("disk full while writing outputs", extra={"job_id": state.id})
        return problem(
            "insufficient-storage",
            "the data disk filled up while the job wrote its outputs; they were deleted. "
            "Submit it again once there is free space.",
            job_id=state.id,
        )
    unwritable = jobfiles.unwritable(exc)
    if unwritable is not None:
        log.warning("data folder not writable", extra={"job_id": state.id})
        return problem(
            "storage-unavailable",
            f"the job could not write its outputs: the data folder cannot be written "
            f"({unwritable.strerror or unwritable}). Submit it again once the disk is fixed.",
            job_id=state.id,
        )
    numeric = _arithmetic_cause(exc)
    if numeric is not None:  # overflow / division by zero from extreme parameter values
        log.warning("numerical error %r", numeric, extra={"job_id": state.id})
        detail = (
            f"the parameters led to a numerical error ({type(numeric).__name__}: "
            f"{numeric}); use less extreme values"
        )
        errors = [{"field": "(root)", "message": str(numeric), "type": "arithmetic"}]
        return problem("invalid-params", detail, job_id=state.id, errors=errors)
    log.exception("job failed unexpectedly", extra={"job_id": state.id})
    detail = f"Unexpected {type(exc).__name__} in the worker; the job was not processed."
    return problem("internal-error", detail, job_id=state.id)


def _everything_removed(counts: dict[str, int], job_id: str) -> dict[str, Any]:
    """The ``everything-removed`` problem, with the counts by reason."""
    detail = (
        f"every one of the {counts['input']} points was removed ({counts.get('count_test', 0)} "
        f"by the count test, {counts.get('residual_test', 0)} by the residual test, "
        f"{counts['invalid']} invalid); nothing was written. Check the scan's units and the "
        "params, or send output.removed='keep' to get them labelled"
    )
    return problem("everything-removed", detail, job_id=job_id, counts=counts)


def _too_many_points(points: int, limit: int, job_id: str) -> dict[str, Any]:
    detail = f"the file holds {points} points; the limit is {limit}"
    return problem("too-many-points", detail, job_id=job_id, points=points, limit=limit)


def _invalid_output(field: str, message: str, job_id: str) -> dict[str, Any]:
    """The ``invalid-params`` problem of an output the scan cannot be written to: the scan is
    valid, the parameter ``field`` asked for what its format cannot hold."""
    errors = [{"field": field, "message": message, "type": "value_error"}]
    return problem("invalid-params", f"invalid params: {message}", job_id=job_id, errors=errors)


class JobRefusedError(Exception):
    """The worker refuses a job that read correctly (too many points, every point removed);
    ``document`` is its problem."""

    def __init__(self, document: dict[str, Any]) -> None:
        super().__init__(document["detail"])
        self.document = document


def _job_inputs(job_dir: Path, job_id: str) -> tuple[DenoiseParams, Path]:
    """The job's parameters and the path of its scan, as admission wrote them.

    Raises
    ------
    JobRefusedError
        ``job-damaged`` when the scan is missing or ``params.json`` cannot be read or does
        not validate (files changed on disk while the job waited, e.g. across a restart):
        they ended the job as ``internal-error`` ("Unexpected FileNotFoundError",
        "ValidationError in the worker").
    """
    from pydantic import ValidationError

    from scanclean.core.params import DenoiseParams

    source = job_dir / jobfiles.INPUT
    if not source.is_file():
        detail = f"the job's {jobfiles.INPUT} is missing; submit the scan again"
        raise JobRefusedError(problem("job-damaged", detail, job_id=job_id))
    try:
        params = DenoiseParams.model_validate_json((job_dir / jobfiles.PARAMS).read_bytes())
    except (OSError, ValidationError) as exc:
        detail = (
            f"the job's {jobfiles.PARAMS} cannot be used ({type(exc).__name__}); submit the "
            "scan again"
        )
        raise JobRefusedError(problem("job-damaged", detail, job_id=job_id)) from None
    return params, source


def _process(job_dir: Path, state: JobState, progress: Any) -> dict[str, Any]:
    """:func:`process_folder` for a local pool worker (its budget from the environment)."""
    budget = int(os.environ.get(MEMORY_ENV) or 0)
    return process_folder(job_dir, state.id, state.format, progress, budget_bytes=budget)


def process_folder(
    job_dir: Path,
    job_id: str,
    input_format: Format,
    progress: Any,
    *,
    budget_bytes: int,
    map_tiles: Any = map,
    backend: str = "local",
) -> dict[str, Any]:
    """Read, denoise, write the outputs (everything but ``state.json``); return the updates
    of the job state (``output_format``, ``input_points``).

    The one implementation of a job's work, for the local pool (:func:`run_job`) and the Dask
    back end (:func:`service.executors.dask.run_shipped_job`, in a temporary folder). A job
    whose estimate exceeds ``budget_bytes`` (:func:`service.budget.tile_points_for_cloud`) runs
    in tiles (:func:`core.tiling.denoise_tiled`), its tiles mapped by ``map_tiles``.

    Parameters
    ----------
    job_dir : Path
        Holds ``input.ply`` (in ``input_format``) and ``params.json``.
    job_id : str
    input_format : str
        As detected at admission (:class:`service.jobfiles.JobState` ``format``).
    progress : callable(stage, fraction)
    budget_bytes : int
        Memory the job may use above an idle worker (0: unlimited, never tiled).
    map_tiles : callable, optional
        How the tiles of a tiled run are mapped (the builtin: one after the other).
    backend : str
        Recorded in ``stats.json``.

    Raises
    ------
    JobRefusedError
        No point is left and removed points are dropped (``everything-removed``; nothing is
        written), more points than ``SCANCLEAN_WORKER_MAX_POINTS`` (``too-many-points``:
        the formats that declare no count are only counted here), or a budget that not even
        a tiled run fits (``over-memory-budget``; admission refuses those it can count).
    """
    import warnings

    import numpy as np

    from scanclean.core.formats import (
        WRITABLE,
        OutputFormatError,
        format_conflict,
        kept_rows_conflict,
        output_format,
        read_cloud,
        write_cloud,
    )
    from scanclean.core.pipeline import (
        EverythingRemovedWarning,
        cloud_output,
        denoise_cloud,
        output_names,
        with_scan_viewpoint,
    )
    from scanclean.core.tiling import denoise_tiled
    from scanclean.service.budget import tile_points_for_cloud

    threads = _numba_threads()  # given by the pool; may drop to one (_share_cores)
    params, source = _job_inputs(job_dir, job_id)
    cloud = read_cloud(source, format=input_format)
    limit = int(os.environ.get(MAX_POINTS_ENV) or 0)
    if limit and cloud.vertex_count > limit:
        raise JobRefusedError(_too_many_points(cloud.vertex_count, limit, job_id))
    same = input_format if input_format in WRITABLE else None  # E57, read only: PLY
    fmt = output_format(cloud, same if params.output.format == "same" else params.output.format)
    # Before the work, not when writing its result (and not as a malformed scan: it is not).
    for field, conflict in (
        ("output.removed", kept_rows_conflict(cloud, fmt, params.output.removed)),
        ("output.format", format_conflict(cloud, fmt)),
    ):
        if conflict is not None:
            raise JobRefusedError(_invalid_output(field, conflict, job_id))
    try:
        tile_points = tile_points_for_cloud(
            cloud.points(), params, budget_bytes,
            encoding=cloud.encoding, input_bytes=source.stat().st_size,
        )  # fmt: skip
    except ValueError as exc:
        detail = f"{cloud.vertex_count} points do not fit the budget even in tiles: {exc}"
        raise JobRefusedError(
            problem("over-memory-budget", detail, job_id=job_id, budget_bytes=budget_bytes)
        ) from exc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EverythingRemovedWarning)  # answered as a problem
        if tile_points is None:
            out, result = denoise_cloud(cloud, params, progress=progress)
        else:
            params = with_scan_viewpoint(cloud, params)  # as denoise_cloud does
            result = denoise_tiled(
                cloud.points(), params, tile_points=tile_points, map_tiles=map_tiles,
                progress=progress,
            )  # fmt: skip
            out = cloud_output(cloud, result, params.output)
    counts = {k: int(v) for k, v in result.counts.items()}
    counts.setdefault("tiles", 1)
    counts.setdefault("noise_regimes", 1)
    if counts["kept"] == 0 and params.output.removed == "drop":
        raise JobRefusedError(_everything_removed(counts, job_id))
    labels, reasons = np.asarray(result.labels, np.uint8), np.asarray(result.reasons, np.uint8)
    jobfiles.atomic_write_with(job_dir / jobfiles.LABELS, lambda f: np.save(f, labels))
    jobfiles.atomic_write_with(job_dir / jobfiles.REASONS, lambda f: np.save(f, reasons))
    tmp_result = job_dir / ".result.tmp"
    try:
        write_cloud(tmp_result, out, format=fmt, noise_class=params.output.las_noise_class)
    except OutputFormatError as exc:  # what no check before the work foresaw (a value's range)
        jobfiles.remove_outputs(job_dir)
        raise JobRefusedError(_invalid_output(exc.field, str(exc), job_id)) from exc
    os.replace(tmp_result, job_dir / jobfiles.RESULT)
    stats: dict[str, Any] = {
        "counts": counts,
        "timings_ms": {k: float(v) for k, v in result.timings_ms.items()},
        # The worker process's peak so far (a reused worker may have run bigger jobs).
        "peak_rss_bytes": _peak_rss_bytes(),
        "output_points": int(out.vertex_count),
        "output_format": fmt,
        # What each added property is called in the result: a requested name the scan
        # already uses is renamed (<name>_1), and the station must learn it from here.
        "output_names": {k: list(v) for k, v in output_names(cloud, params.output).items()},
        "resolved_params": result.params.model_dump(mode="json"),
        "backend": backend,
        "numba_threads": threads,
        "numba_threads_at_end": _numba_threads(),
    }
    jobfiles.atomic_write_json(job_dir / jobfiles.STATS, stats)
    jobfiles.atomic_write_json(job_dir / jobfiles.PROGRESS, {"stage": "done", "fraction": 1.0})
    return {"output_format": fmt, "input_points": counts["input"]}


def run_job(job_dir: Path) -> str:
    """Run the job in ``job_dir`` to completion; return its final status.

    Parameters
    ----------
    job_dir : Path
        A job folder holding ``state.json``, ``input.ply`` and ``params.json``.

    Returns
    -------
    str
        ``"succeeded"`` or ``"failed"`` (also written to ``state.json``); ``"cancelled"`` when
        the folder vanished (the job was deleted) before the worker picked it up.
    """
    return run_job_reporting(job_dir)[0]


def run_job_reporting(job_dir: Path) -> tuple[str, dict[str, Any] | None]:
    """:func:`run_job`, also returning the problem document of a failed job when it could
    not be written to ``state.json`` (so the service can record it)."""
    from scanclean.core.errors import ScancleanError

    job_dir = Path(job_dir)
    try:
        state = jobfiles.read_state(job_dir)
    except jobfiles.DamagedStateError as exc:
        return JobStatus.FAILED.value, problem("job-damaged", str(exc))
    if state is None:
        return JobStatus.CANCELLED.value, None
    if state.status.finished:  # e.g. failed by a restarted service before this ran
        return state.status.value, None
    running = state.model_copy(
        update={
            "status": JobStatus.RUNNING,
            "started_at": jobfiles.now(),
            "worker_pid": os.getpid(),
        }
    )
    try:
        state = jobfiles.commit_state(job_dir, running)
    except FileNotFoundError:
        return JobStatus.CANCELLED.value, None
    except OSError as exc:  # not even the state fits: the service records the failure
        return JobStatus.FAILED.value, _unexpected_error(exc, state)
    if state.status.finished:
        return state.status.value, None
    faulted = False

    def progress(stage: str, fraction: float) -> None:
        nonlocal faulted
        with contextlib.suppress(OSError):  # progress is best effort (the disk may be full)
            jobfiles.atomic_write_json(
                job_dir / jobfiles.PROGRESS, {"stage": stage, "fraction": float(fraction)}
            )
        if not faulted:
            faulted = True
            _fault_hook()
        _share_cores()

    try:
        done = _process(job_dir, state, progress)
        final = state.model_copy(
            update={"status": JobStatus.SUCCEEDED, "finished_at": jobfiles.now(), **done}
        )
    except JobRefusedError as exc:
        final = _failed(state, exc.document)
    except ScancleanError as exc:
        final = _failed(state, problem_from_core(exc, job_id=state.id))
    except Exception as exc:  # (MemoryError included) keep the worker alive whatever happens
        if jobfiles.is_disk_full(exc) and job_dir.exists():
            jobfiles.remove_outputs(job_dir)
        final = _failed(state, _unexpected_error(exc, state))
    try:
        written = jobfiles.commit_state(job_dir, final)
    except FileNotFoundError:  # deleted while running (only possible with a foreign executor)
        return JobStatus.CANCELLED.value, None
    except OSError as exc:  # even a few hundred bytes did not fit
        log.error("could not record the final state: %s", exc, extra={"job_id": state.id})
        lost = final.error if final.status is JobStatus.FAILED else None
        return JobStatus.FAILED.value, lost or _unexpected_error(exc, state)
    return written.status.value, None


def _apply_memory_limit() -> None:
    """Cap the address space at its current size plus the budget (``RLIMIT_AS``)."""
    budget = int(os.environ.get(MEMORY_ENV) or 0)
    if budget <= 0:
        return
    with open("/proc/self/statm") as f:
        size = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    limit = size + budget
    _soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))


def _die_with_parent() -> None:
    """Kill this process as soon as the process that started it exits (for any reason, even
    SIGKILL): an orphan must not go on running and writing job state."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return
    sentinel = parent.sentinel

    def watch() -> None:
        multiprocessing.connection.wait([sentinel])
        os._exit(75)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _numba_threads() -> int:
    """Threads the job's numba kernels ran on."""
    import numba

    return int(numba.get_num_threads())


def _use_threads(threads: int) -> None:
    """Let the next job's numba kernels run on ``threads`` threads (at most numba's pool)."""
    import numba

    most = int(getattr(numba.config, "NUMBA_NUM_THREADS", 1))
    numba.set_num_threads(max(1, min(threads, most)))


def worker_loop(conn: Connection, pool_jobs: Any = None) -> None:
    """Body of a pool worker process: run the jobs sent over ``conn`` one at a time.

    Protocol: the pool sends ``(job_id, job_dir[, threads])`` or ``None`` (stop); the worker
    answers ``("ready", None)`` once after start-up and ``(job_id, status, error)`` after each
    job (``error`` is ``None`` unless the final state could not be written). ``threads``
    (default 1) is how many numba threads the job's kernels may use; ``pool_jobs`` (a shared
    int: the pool's jobs queued or running) lets a job on several threads drop to one when
    another job comes (:func:`_share_cores`).
    """
    global _pool_jobs
    _pool_jobs = pool_jobs
    _die_with_parent()
    for key, value in WORKER_ENV.items():  # already set by the pool; kept for other launchers
        os.environ.setdefault(key, value)
    from scanclean.service.logs import JsonFormatter

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    logging.basicConfig(level=logging.WARNING, handlers=[handler])
    import scanclean.core.pipeline  # noqa: F401  (pay the import once, before the first job)

    _apply_memory_limit()
    conn.send(("ready", None))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        job_id, job_dir, *rest = msg
        _use_threads(int(rest[0]) if rest else 1)
        status, error = run_job_reporting(Path(job_dir))
        conn.send((job_id, status, error))
