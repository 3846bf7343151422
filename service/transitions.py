"""The job state machine: which state a job moves to, as pure functions of what happened.

::

    queued ──▶ running ──▶ succeeded | failed | cancelled      (final: never left again)
      ▲           │
      └───────────┘  re-queued when a shutdown stopped it (it runs again at the next start)

The functions here decide; :class:`service.jobs.JobStore` applies the decision with
:func:`service.jobfiles.commit_state`, which refuses to leave a final state. Keeping the two
apart lets the rules be read (and tested) without a folder, a pool or a clock.
"""

from __future__ import annotations

from typing import Any

from scanclean.service import jobfiles
from scanclean.service.executors import Outcome
from scanclean.service.jobfiles import JobState, JobStatus
from scanclean.service.problems import problem

_DETAIL = {
    "worker-crashed": "The worker process running this job died{code} before finishing it. "
    "Other jobs are unaffected; submitting the job again may succeed.",
    "timed-out": "The job ran longer than the limit of {timeout:g} s and was stopped.",
    "server-restarted": "The service stopped abruptly (killed, not shut down) while this job "
    "was running; submit it again.",
    "unfinished": "The worker ended without recording a final state for this job.",
}


def exit_description(code: int | None) -> str:
    """`` (killed by signal 9)`` / `` (exit code 70)`` / ``""``."""
    if code is None:
        return ""
    if code < 0:
        return f" (killed by signal {-code})"
    return f" (exit code {code})"


def final(state: JobState, status: JobStatus, slug: str, detail: str, **extra: Any) -> JobState:
    """``state`` moved to the final ``status`` with a problem document of type ``slug``."""
    error = problem(slug, detail, job_id=state.id, **extra)
    return state.model_copy(
        update={"status": status, "finished_at": jobfiles.now(), "error": error}
    )


def failed(state: JobState, slug: str, detail: str, **extra: Any) -> JobState:
    """``state`` moved to ``failed``."""
    return final(state, JobStatus.FAILED, slug, detail, **extra)


def requeued(state: JobState) -> JobState:
    """``state`` back in the queue, as if never started."""
    return state.model_copy(
        update={"status": JobStatus.QUEUED, "started_at": None, "worker_pid": None}
    )


def after_outcome(
    state: JobState, outcome: Outcome, *, draining: bool, timeout_s: float
) -> JobState | None:
    """The state a job moves to once its executor reports ``outcome``; ``None`` to leave
    the folder as it is.

    A job the worker finished keeps the worker's final state. A job stopped by a shutdown is
    re-queued (nothing is lost: the next start runs it). A job cancelled by a request, crashed
    or timed out fails or is cancelled with the matching problem. A worker that "completed"
    without leaving a final state (its last write failed, e.g. a full disk) fails the job:
    nothing stays ``running``.
    """
    if state.status.finished:
        return None
    if outcome.kind == "completed":
        if outcome.error is not None:  # what the worker meant to record
            return state.model_copy(
                update={"status": JobStatus.FAILED, "finished_at": jobfiles.now(),
                        "error": {**outcome.error, "job_id": state.id}}
            )  # fmt: skip
        return failed(state, "internal-error", _DETAIL["unfinished"])
    if outcome.kind == "cancelled":
        if draining:
            return requeued(state)
        return final(state, JobStatus.CANCELLED, "cancelled",
                     "The job was cancelled by a request before it finished.")  # fmt: skip
    if outcome.kind == "crashed":
        code = outcome.exit_code
        detail = _DETAIL["worker-crashed"].format(code=exit_description(code))
        return failed(state, "worker-crashed", detail, exit_code=code)
    return failed(state, "timed-out", _DETAIL["timed-out"].format(timeout=timeout_s))


def at_start_up(state: JobState) -> JobState | None:
    """The state a job found on disk at start-up moves to; ``None`` to keep it.

    ``running`` means the previous process died without shutting down (a clean shutdown
    re-queues what it stops), and its workers died with it: the job failed. ``queued`` jobs
    stay queued and are submitted again by the caller.
    """
    if state.status is JobStatus.RUNNING:
        return failed(state, "server-restarted", _DETAIL["server-restarted"])
    return None
