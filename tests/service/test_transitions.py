"""The job state machine (service.transitions) and the locked commit (service.jobfiles)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from scanclean.service import jobfiles, transitions
from scanclean.service.executors import Outcome
from scanclean.service.jobfiles import DamagedStateError, JobState, JobStatus
from scanclean.service.problems import MAX_DETAIL_CHARS, problem


def state(status: JobStatus = JobStatus.RUNNING) -> JobState:
    return JobState(id="j" * 22, owner="", status=status, created_at=time.time(), worker_pid=7)


@pytest.mark.parametrize("status", [JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED])
def test_a_final_state_is_never_left(status: JobStatus) -> None:
    for kind in ("completed", "crashed", "timed-out", "cancelled"):
        outcome = Outcome(kind)  # type: ignore[arg-type]
        assert transitions.after_outcome(state(status), outcome, draining=True, timeout_s=1) is None
    assert transitions.at_start_up(state(status)) is None


def test_a_shutdown_requeues_and_a_request_cancels() -> None:
    stopped = Outcome("cancelled")
    requeued = transitions.after_outcome(state(), stopped, draining=True, timeout_s=1)
    assert requeued is not None
    assert (requeued.status, requeued.started_at, requeued.worker_pid) == (
        JobStatus.QUEUED,
        None,
        None,
    )
    cancelled = transitions.after_outcome(state(), stopped, draining=False, timeout_s=1)
    assert cancelled is not None
    assert cancelled.status is JobStatus.CANCELLED


def test_a_worker_that_could_not_write_its_state_fails_the_job_with_its_reason() -> None:
    lost = problem("insufficient-storage", "disk full")
    new = transitions.after_outcome(
        state(), Outcome("completed", error=lost), draining=False, timeout_s=1
    )
    assert new is not None
    assert new.status is JobStatus.FAILED
    assert new.error is not None
    assert new.error["type"] == "/problems/insufficient-storage"
    silent = transitions.after_outcome(state(), Outcome("completed"), draining=False, timeout_s=1)
    assert silent is not None
    assert silent.status is JobStatus.FAILED  # nothing stays running


def test_crash_and_timeout_name_their_cause() -> None:
    crashed = transitions.after_outcome(
        state(), Outcome("crashed", exit_code=-9), draining=False, timeout_s=1
    )
    assert crashed is not None
    assert crashed.error is not None
    assert "signal 9" in crashed.error["detail"]
    timed = transitions.after_outcome(state(), Outcome("timed-out"), draining=False, timeout_s=2.5)
    assert timed is not None
    assert timed.error is not None
    assert "2.5 s" in timed.error["detail"]


def test_commit_state_refuses_to_leave_a_final_state(tmp_path: Path) -> None:
    jobfiles.write_state(tmp_path, state())
    done = state(JobStatus.FAILED)
    assert jobfiles.commit_state(tmp_path, done).status is JobStatus.FAILED
    late = state(JobStatus.SUCCEEDED)
    assert jobfiles.commit_state(tmp_path, late).status is JobStatus.FAILED
    on_disk = jobfiles.read_state(tmp_path)
    assert on_disk is not None
    assert on_disk.status is JobStatus.FAILED


@pytest.mark.parametrize("raw", [b"", b"{", b"\0\0", b'{"id": 3}'])
def test_a_damaged_state_file_is_reported_and_quarantined(tmp_path: Path, raw: bytes) -> None:
    job = tmp_path / "jobs" / "x"
    job.mkdir(parents=True)
    (job / jobfiles.STATE).write_bytes(raw)
    with pytest.raises(DamagedStateError) as info:
        jobfiles.read_state(job)
    moved = jobfiles.quarantine(info.value.job_dir, tmp_path / "quarantine")
    assert moved is not None
    assert moved.parent == tmp_path / "quarantine"
    assert not job.exists()


def test_problem_details_are_cut_to_a_prefix() -> None:
    doc = problem("malformed-ply", "bad token " + "7" * 10_000_000, property="p" * 5000)
    assert len(doc["detail"]) == MAX_DETAIL_CHARS
    assert doc["detail"].endswith("…")
    assert len(doc["property"]) == MAX_DETAIL_CHARS
    assert problem("malformed-ply", "short")["detail"] == "short"
