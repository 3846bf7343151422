"""An adapter from any :class:`concurrent.futures.Executor` to the executor seam."""

from __future__ import annotations

import concurrent.futures
import logging
import threading
from concurrent.futures import Future
from pathlib import Path

from scanclean.service.executors import (
    ExecutorClosedError,
    Outcome,
    PoolStats,
    QueueFullError,
    wait_grace,
)
from scanclean.service.worker import run_job

log = logging.getLogger("scanclean.executor")


class FuturesExecutor:
    """The seam's second implementation: any :class:`concurrent.futures.Executor` (a
    ``ThreadPoolExecutor``, Dask's ``Client(addr).get_executor(pure=False)`` with workers
    sharing the data dir) running :func:`service.worker.run_job`.

    What such a back end cannot do, and this adapter therefore does not promise: stop a job
    that has started (``cancel`` only stops queued ones; a deleted job's folder vanishes and the
    worker gives up when it next writes), a per-job timeout, or telling a crash from an error
    (a task that raised is reported ``crashed``).
    """

    def __init__(self, inner: concurrent.futures.Executor, *, workers: int, queue_size: int):
        self._inner = inner
        self._workers = workers
        self._capacity = workers + queue_size
        self._tasks: dict[str, concurrent.futures.Future[str]] = {}
        self._lock = threading.Lock()
        self._closing = False

    def start(self) -> None:
        """Nothing to start: the back end runs already."""

    def submit(self, job_id: str, job_dir: Path) -> Future[Outcome]:
        """Queue ``run_job(job_dir)`` on the back end (see :class:`Executor`)."""
        with self._lock:
            if self._closing:
                raise ExecutorClosedError("the executor is shutting down")
            if len(self._tasks) >= self._capacity:
                raise QueueFullError(f"{len(self._tasks)} jobs queued or running")
            inner = self._inner.submit(run_job, Path(job_dir))
            self._tasks[job_id] = inner
        outer: Future[Outcome] = Future()
        outer.set_running_or_notify_cancel()

        def relay(done: concurrent.futures.Future[str]) -> None:
            with self._lock:
                self._tasks.pop(job_id, None)
            if done.cancelled():
                outer.set_result(Outcome("cancelled"))
            elif done.exception() is not None:
                log.error("job %s raised in the executor", job_id, exc_info=done.exception())
                outer.set_result(Outcome("crashed"))
            else:
                outer.set_result(Outcome("completed", status=done.result()))

        inner.add_done_callback(relay)
        return outer

    def cancel(self, job_id: str) -> bool:
        """Cancel the job if it has not started; ``True`` if it was known."""
        with self._lock:
            inner = self._tasks.get(job_id)
        if inner is None:
            return False
        inner.cancel()
        return True

    def shutdown(self, *, grace_s: float = 0.0, hurry: threading.Event | None = None) -> None:
        """Stop admitting, cancel queued jobs, wait up to ``grace_s`` for running ones (less
        once ``hurry`` is set)."""
        with self._lock:
            self._closing = True
            pending = list(self._tasks.values())
        for task in pending:
            task.cancel()
        wait_grace(lambda: all(task.done() for task in pending), grace_s, hurry)
        self._inner.shutdown(wait=False, cancel_futures=True)

    def unavailable(self) -> str | None:
        """Never: a dead worker is replaced (see :class:`~service.executors.Executor`)."""
        return None

    def stats(self) -> PoolStats:
        """Counts (a running task is one the back end has started)."""
        with self._lock:
            running = sum(1 for t in self._tasks.values() if t.running())
            return PoolStats(self._workers, self._workers, len(self._tasks) - running, running)
