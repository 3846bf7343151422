"""What runs inside a worker process: :func:`run_job` on one job folder.

The worker gets a path, never bytes: it reads ``input.ply`` and ``params.json`` from the folder,
runs :func:`core.pipeline.denoise_cloud` with a progress callback that rewrites
``progress.json``, and writes ``result.ply``, ``labels.npy``, ``stats.json`` and the final
``state.json`` (see :mod:`service.jobfiles`). A library error becomes a failed job whose
``error`` is the matching problem document; nothing escapes as a traceback.

``SCANCLEAN_TEST_FAULT`` (test only) injects faults: ``crash-worker`` makes the process
``os._exit`` at the first progress report, ``hang-worker`` makes it sleep there forever.
"""

from __future__ import annotations

import logging
import os
import resource
import sys
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from scanclean.service import jobfiles
from scanclean.service.jobfiles import JobState, JobStatus
from scanclean.service.problems import problem, problem_from_core

log = logging.getLogger("scanclean.worker")

#: Environment set for every worker process before numpy loads: one BLAS thread per worker,
#: since the pool already runs one process per core.
WORKER_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}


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
    import numpy as np

    from scanclean.core.errors import ScancleanError
    from scanclean.core.params import DenoiseParams
    from scanclean.core.pipeline import denoise_cloud
    from scanclean.core.plyio import read_ply, write_ply

    job_dir = Path(job_dir)
    state = jobfiles.read_state(job_dir)
    if state is None:
        return JobStatus.CANCELLED.value
    state = state.model_copy(
        update={
            "status": JobStatus.RUNNING,
            "started_at": jobfiles.now(),
            "worker_pid": os.getpid(),
        }
    )
    jobfiles.write_state(job_dir, state)
    faulted = False

    def progress(stage: str, fraction: float) -> None:
        nonlocal faulted
        jobfiles.atomic_write_json(
            job_dir / jobfiles.PROGRESS, {"stage": stage, "fraction": float(fraction)}
        )
        if not faulted:
            faulted = True
            _fault_hook()

    try:
        params = DenoiseParams.model_validate_json((job_dir / jobfiles.PARAMS).read_bytes())
        cloud = read_ply(job_dir / jobfiles.INPUT)
        out, result = denoise_cloud(cloud, params, progress=progress)
        jobfiles.atomic_write_with(
            job_dir / jobfiles.LABELS, lambda f: np.save(f, np.asarray(result.labels, np.uint8))
        )
        tmp_result = job_dir / ".result.tmp.ply"
        write_ply(tmp_result, out)
        os.replace(tmp_result, job_dir / jobfiles.RESULT)
        stats: dict[str, Any] = {
            "counts": {k: int(v) for k, v in result.counts.items()},
            "timings_ms": {k: float(v) for k, v in result.timings_ms.items()},
            "peak_rss_bytes": _peak_rss_bytes(),
            "output_points": int(out.vertex_count),
            "resolved_params": result.params.model_dump(mode="json"),
        }
        jobfiles.atomic_write_json(job_dir / jobfiles.STATS, stats)
        jobfiles.atomic_write_json(job_dir / jobfiles.PROGRESS, {"stage": "done", "fraction": 1.0})
        final = state.model_copy(
            update={"status": JobStatus.SUCCEEDED, "finished_at": jobfiles.now()}
        )
    except ScancleanError as exc:
        final = _failed(state, problem_from_core(exc, job_id=state.id))
    except Exception as exc:  # keep the worker alive whatever happens
        numeric = _arithmetic_cause(exc)
        if numeric is not None:  # overflow / division by zero from extreme parameter values
            log.warning("numerical error %r", numeric, extra={"job_id": state.id})
            detail = (
                f"the parameters led to a numerical error ({type(numeric).__name__}: "
                f"{numeric}); use less extreme values"
            )
            errors = [{"field": "(root)", "message": str(numeric), "type": "arithmetic"}]
            error = problem("invalid-params", detail, job_id=state.id, errors=errors)
        else:  # a bug, not the client's input
            log.exception("job failed unexpectedly", extra={"job_id": state.id})
            detail = f"Unexpected {type(exc).__name__} in the worker; the job was not processed."
            error = problem("internal-error", detail, job_id=state.id)
        final = _failed(state, error)
    if not job_dir.exists():  # deleted while running (only possible with a foreign executor)
        return JobStatus.CANCELLED.value
    jobfiles.write_state(job_dir, final)
    return final.status.value


def worker_loop(conn: Connection) -> None:
    """Body of a pool worker process: run the jobs sent over ``conn`` one at a time.

    Protocol: the pool sends ``(job_id, job_dir)`` or ``None`` (stop); the worker answers
    ``("ready", None)`` once after start-up and ``(job_id, status)`` after each job.
    """
    for key, value in WORKER_ENV.items():  # already set by the pool; kept for other launchers
        os.environ.setdefault(key, value)
    from scanclean.service.logs import JsonFormatter

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    logging.basicConfig(level=logging.WARNING, handlers=[handler])
    import scanclean.core.pipeline  # noqa: F401  (pay the import once, before the first job)

    conn.send(("ready", None))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        job_id, job_dir = msg
        conn.send((job_id, run_job(Path(job_dir))))
