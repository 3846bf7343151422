"""The executor seam: what the service needs from a back end that runs jobs.

The service talks to any object of the :class:`Executor` protocol (``submit`` returning a
:class:`concurrent.futures.Future` of an :class:`Outcome`, ``cancel``, ``shutdown``,
``stats``). Each back end lives in its own module:

:mod:`.local`
    :class:`~.local.ProcessPool`, the default: one worker process per slot, embedded in the
    service.
:mod:`.futures`
    :class:`~.futures.FuturesExecutor`, an adapter for any
    :class:`concurrent.futures.Executor`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

OutcomeKind = Literal["completed", "crashed", "timed-out", "cancelled"]
#: Seconds between looks at the running jobs while a shutdown waits for them.
_GRACE_POLL_S = 0.1


@dataclass(frozen=True)
class Outcome:
    """How a submitted job ended, as far as the executor knows.

    ``completed``: the worker returned ``status`` (the job's own final state is in its folder;
    when the worker could not write it, ``error`` is the problem it meant to record);
    ``crashed``: the worker process died (``exit_code`` < 0 is the signal number, negated);
    ``timed-out`` / ``cancelled``: the executor killed the worker.
    """

    kind: OutcomeKind
    status: str | None = None
    exit_code: int | None = None
    error: dict[str, Any] | None = None


class QueueFullError(Exception):
    """The executor holds as many jobs as it may (running + queued)."""


class ExecutorClosedError(Exception):
    """The executor is shutting down and takes no new jobs."""


class BackendUnavailableError(Exception):
    """The executor's back end cannot run jobs now (a Dask scheduler out of reach, or one
    without workers); the message says which."""


@dataclass(frozen=True)
class PoolStats:
    """Counts for health checks and metrics."""

    workers: int
    alive: int
    queued: int
    running: int


class Executor(Protocol):
    """What the service needs from a job executor."""

    def start(self) -> None:
        """Start the workers (idempotent)."""

    def submit(self, job_id: str, job_dir: Path) -> Future[Outcome]:
        """Queue ``run_job(job_dir)``.

        Raises
        ------
        QueueFullError
            No room for another job.
        BackendUnavailableError
            The back end cannot run jobs now (see :meth:`unavailable`).
        ExecutorClosedError
            After :meth:`shutdown` started.
        """

    def unavailable(self) -> str | None:
        """Why the back end cannot run jobs now (never blocks), or ``None`` when it can. A
        local pool always can: it replaces a dead worker itself."""

    def cancel(self, job_id: str) -> bool:
        """Stop the job, queued or running (its worker process really stops); ``False`` if
        unknown."""

    def shutdown(self, *, grace_s: float = 0.0, hurry: threading.Event | None = None) -> None:
        """Stop admitting; let running jobs finish for up to ``grace_s``, or until ``hurry``
        is set (:func:`wait_grace`); cancel the rest (queued jobs' futures are cancelled);
        stop the workers."""

    def stats(self) -> PoolStats:
        """Current counts."""


def wait_grace(done: Callable[[], bool], grace_s: float, hurry: threading.Event | None) -> None:
    """Wait until ``done()``, for at most ``grace_s`` seconds, and not past ``hurry`` being
    set (a second stop signal: the operator wants out now)."""
    hurry = hurry if hurry is not None else threading.Event()
    deadline = time.monotonic() + grace_s
    while not done():
        left = deadline - time.monotonic()
        if left <= 0 or hurry.wait(min(left, _GRACE_POLL_S)):
            return
