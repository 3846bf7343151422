"""The default executor: a small pool of worker processes, embedded in the service.

Why not :class:`concurrent.futures.ProcessPoolExecutor`: it cannot stop one running task, and
a worker that dies breaks the whole pool. :class:`ProcessPool` instead owns one process per
slot (``spawn`` context, BLAS threads capped through the environment before numpy loads), each
running one job at a time, and one supervisor thread per slot that

* hands the next queued job to its process and waits for the answer,
* kills the process (SIGKILL) when the job is cancelled or runs past its timeout,
* notices when the process dies (``os._exit``, segfault, OOM kill), and
* starts a replacement process in each of those cases, counting a restart.

The job's future then resolves with an :class:`Outcome` saying which of these happened.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import multiprocessing
import multiprocessing.connection
import os
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing.process import BaseProcess
from pathlib import Path

from scanclean.service.executors import (
    ExecutorClosedError,
    Outcome,
    PoolStats,
    QueueFullError,
    wait_grace,
)
from scanclean.service.worker import WORKER_ENV, worker_loop

log = logging.getLogger("scanclean.executor")

_POLL_S = 0.05
_READY_TIMEOUT_S = 120.0
_env_lock = threading.Lock()


@dataclass
class _Task:
    job_id: str
    job_dir: Path
    future: Future[Outcome] = field(default_factory=Future)
    cancel_requested: bool = False
    submitted: float = field(default_factory=time.monotonic)


@dataclass
class _Slot:
    index: int
    process: BaseProcess | None = None
    conn: multiprocessing.connection.Connection | None = None
    ready: bool = False
    task: _Task | None = None


@contextmanager
def _child_environment(env: dict[str, str]) -> Iterator[None]:
    """Temporarily put ``env`` into os.environ: a spawned child copies it at start()."""
    with _env_lock:
        saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        try:
            yield
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


class ProcessPool:
    """Pool of ``workers`` processes, at most ``queue_size`` jobs waiting.

    Parameters
    ----------
    workers : int
        Worker processes, each running one job at a time.
    queue_size : int
        Jobs that may wait beyond those running; past it :meth:`submit` raises
        :class:`QueueFullError`.
    job_timeout_s : float
        Wall-clock budget of one job, from the moment its worker receives it.
    env : dict, optional
        Extra environment for the worker processes (added to :data:`WORKER_ENV`).
    on_restart : callable, optional
        Called with the reason (``"crashed"``, ``"timed-out"``, ``"cancelled"``) each time a
        worker process is replaced.
    """

    def __init__(
        self,
        workers: int,
        queue_size: int,
        job_timeout_s: float,
        *,
        env: dict[str, str] | None = None,
        on_restart: Callable[[str], None] | None = None,
    ) -> None:
        self._ctx = multiprocessing.get_context("spawn")
        self._slots = [_Slot(i) for i in range(workers)]
        self._queue_size = queue_size
        self._timeout = job_timeout_s
        self._env = {**WORKER_ENV, **(env or {})}
        self._on_restart = on_restart
        self._pending: collections.deque[_Task] = collections.deque()
        self._tasks: dict[str, _Task] = {}
        # len(self._tasks), shared with the workers: a job on every core drops to one thread
        # when another comes (service.worker._share_cores). One int, written under _cond.
        self._jobs = self._ctx.Value("i", 0, lock=False)
        self._cond = threading.Condition()
        self._closing = False
        self._threads: list[threading.Thread] = []

    # -- public API -------------------------------------------------------------------------

    def start(self) -> None:
        """Start the worker processes and their supervisor threads."""
        if self._threads:
            return
        for slot in self._slots:
            self._spawn(slot)
            t = threading.Thread(
                target=self._supervise, args=(slot,), name=f"pool-slot-{slot.index}", daemon=True
            )
            t.start()
            self._threads.append(t)

    def submit(self, job_id: str, job_dir: Path) -> Future[Outcome]:
        """Queue a job (see :class:`Executor`)."""
        with self._cond:
            if self._closing:
                raise ExecutorClosedError("the pool is shutting down")
            if len(self._tasks) >= len(self._slots) + self._queue_size:
                raise QueueFullError(f"{len(self._tasks)} jobs queued or running")
            task = _Task(job_id, Path(job_dir))
            self._tasks[job_id] = task
            self._jobs.value = len(self._tasks)
            self._pending.append(task)
            task.future.add_done_callback(lambda _f: self._forget(job_id))
            self._cond.notify()
            return task.future

    def cancel(self, job_id: str) -> bool:
        """Cancel a queued job, or kill the process running it (see :class:`Executor`)."""
        with self._cond:
            task = self._tasks.get(job_id)
            if task is None:
                return False
            if task in self._pending:
                self._pending.remove(task)
                task.future.cancel()
                return True
            task.cancel_requested = True
            return True

    def shutdown(self, *, grace_s: float = 0.0, hurry: threading.Event | None = None) -> None:
        """Stop the pool (see :class:`Executor`)."""
        with self._cond:
            self._closing = True
            pending = list(self._pending)
            self._pending.clear()
            self._cond.notify_all()
        for task in pending:
            task.future.cancel()
        wait_grace(lambda: not any(t.is_alive() for t in self._threads), grace_s, hurry)
        with self._cond:
            for task in self._tasks.values():
                task.cancel_requested = True
        for t in self._threads:
            t.join(10.0)
        for slot in self._slots:
            self._stop_process(slot, graceful=True)

    def unavailable(self) -> str | None:
        """Never: a dead worker is replaced (see :class:`~service.executors.Executor`)."""
        return None

    def stats(self) -> PoolStats:
        """Current counts."""
        with self._cond:
            alive = sum(1 for s in self._slots if s.process is not None and s.process.is_alive())
            running = sum(1 for s in self._slots if s.task is not None)
            return PoolStats(len(self._slots), alive, len(self._pending), running)

    def worker_pids(self) -> list[int | None]:
        """PIDs of the current worker processes (for tests and diagnostics)."""
        return [s.process.pid if s.process is not None else None for s in self._slots]

    # -- supervision ------------------------------------------------------------------------

    def _forget(self, job_id: str) -> None:
        with self._cond:
            self._tasks.pop(job_id, None)
            self._jobs.value = len(self._tasks)

    def _spawn(self, slot: _Slot) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=worker_loop,
            args=(child, self._jobs),
            name=f"scanclean-worker-{slot.index}",
            daemon=True,
        )
        with _child_environment(self._env):
            proc.start()
        child.close()
        slot.process, slot.conn, slot.ready = proc, parent, False

    def _stop_process(self, slot: _Slot, *, graceful: bool) -> None:
        proc, conn = slot.process, slot.conn
        if proc is None or conn is None:
            return
        if graceful and proc.is_alive():
            with contextlib.suppress(OSError):
                conn.send(None)
            proc.join(2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(5.0)
        conn.close()
        slot.process, slot.conn, slot.ready = None, None, False

    def _replace(self, slot: _Slot, reason: str) -> None:
        self._stop_process(slot, graceful=False)
        if reason:
            log.warning("replacing worker %d (%s)", slot.index, reason)
            if self._on_restart is not None:
                self._on_restart(reason)
        with self._cond:
            closing = self._closing
        if not closing:
            self._spawn(slot)

    def _supervise(self, slot: _Slot) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closing:
                    self._cond.wait()
                if self._closing:
                    return
                task = self._pending.popleft()
                if not task.future.set_running_or_notify_cancel():
                    continue
                slot.task = task
            try:
                outcome = self._run(slot, task)
            except Exception:  # supervisor must survive anything; the job fails as crashed
                log.exception("supervisor of worker %d failed", slot.index)
                self._replace(slot, "crashed")
                outcome = Outcome("crashed")
            with self._cond:
                slot.task = None
            task.future.set_result(outcome)

    def _run(self, slot: _Slot, task: _Task) -> Outcome:
        if slot.process is None or not slot.process.is_alive():
            self._replace(slot, "crashed" if slot.process is not None else "")
        if not self._await_ready(slot, task):
            if task.cancel_requested:
                return Outcome("cancelled")
            code = slot.process.exitcode if slot.process is not None else None
            self._replace(slot, "crashed")
            return Outcome("crashed", exit_code=code)
        assert slot.conn is not None
        assert slot.process is not None
        try:
            slot.conn.send((task.job_id, str(task.job_dir), self._threads_for(slot)))
        except OSError:
            self._replace(slot, "crashed")
            return Outcome("crashed")
        deadline = time.monotonic() + self._timeout
        while True:
            ready = multiprocessing.connection.wait(
                [slot.conn, slot.process.sentinel], timeout=_POLL_S
            )
            if slot.conn in ready:
                try:
                    job_id, status, error = slot.conn.recv()
                except (EOFError, OSError, ValueError):
                    pass
                else:
                    if job_id == task.job_id:
                        return Outcome("completed", status=status, error=error)
                    continue
            if not slot.process.is_alive():
                code = slot.process.exitcode
                self._replace(slot, "crashed")
                return Outcome("crashed", exit_code=code)
            if task.cancel_requested:
                self._replace(slot, "cancelled")
                return Outcome("cancelled")
            if time.monotonic() > deadline:
                self._replace(slot, "timed-out")
                return Outcome("timed-out")

    def _threads_for(self, slot: _Slot) -> int:
        """Numba threads for the job about to start in ``slot``: the machine's cores when it
        is the only job (none other running or waiting), else one (one process per core is
        already the pool's parallelism). A job that arrives while a lone job runs gets one
        thread, and the lone one drops to one at its next progress report
        (:func:`service.worker._share_cores`)."""
        with self._cond:
            alone = not self._pending and all(s.task is None for s in self._slots if s is not slot)
        return (os.cpu_count() or 1) if alone else 1

    def _await_ready(self, slot: _Slot, task: _Task) -> bool:
        """Wait for the slot's process to report it has loaded; False if it died or the task
        was cancelled meanwhile."""
        deadline = time.monotonic() + _READY_TIMEOUT_S
        while not slot.ready:
            if task.cancel_requested or time.monotonic() > deadline:
                return False
            assert slot.conn is not None
            assert slot.process is not None
            if slot.conn.poll(_POLL_S):
                try:
                    msg = slot.conn.recv()
                except (EOFError, OSError):
                    return False
                slot.ready = msg == ("ready", None)
            elif not slot.process.is_alive():
                return False
        return True
