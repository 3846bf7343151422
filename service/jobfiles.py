"""The files of one job folder, and how they are written.

Layout of ``DATA_DIR/jobs/<id>/``:

=================  ======================================  =================
file               content                                 written by
=================  ======================================  =================
``state.json``     :class:`JobState` (status, timestamps)  service, worker
``input.ply``      the upload, byte for byte               service
``params.json``    the validated request parameters        service
``progress.json``  ``{"stage": ..., "fraction": ...}``     worker
``stats.json``     counts, timings, resolved params, RSS   worker
``result.ply``     the cleaned cloud                       worker
``labels.npy``     ``(n,) uint8`` label per input point    worker
=================  ======================================  =================

Every write goes to a temporary file in the same folder and is moved into place with
:func:`os.replace`, so a reader (another process, or the service after a crash) sees either the
old or the new content, never half of one. The service writes ``state.json`` only while no
worker owns the job (before submission, after the worker finished or was killed); the worker
writes it only while it runs the job.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import IO, Any

from pydantic import BaseModel, ConfigDict, Field

STATE = "state.json"
INPUT = "input.ply"
PARAMS = "params.json"
PROGRESS = "progress.json"
STATS = "stats.json"
RESULT = "result.ply"
LABELS = "labels.npy"


class JobStatus(StrEnum):
    """Life cycle: queued → running → succeeded | failed | cancelled."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def finished(self) -> bool:
        """Whether the job has reached a final state."""
        return self in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)


class JobState(BaseModel):
    """Content of ``state.json``."""

    model_config = ConfigDict(extra="ignore")

    id: str
    owner: str = Field(description="Hash of the API key that created the job ('' when open).")
    status: JobStatus = JobStatus.QUEUED
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None
    filename: str | None = None
    input_bytes: int = 0
    input_points: int = 0
    idempotency_key: str | None = None
    fingerprint: str | None = None
    worker_pid: int | None = None
    error: dict[str, Any] | None = None


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file + :func:`os.replace`)."""
    atomic_write_with(path, lambda f: f.write(data))


def atomic_write_with(path: Path, write: Callable[[IO[bytes]], object]) -> None:
    """Call ``write(file)`` on a temporary file beside ``path``, then move it into place."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically."""
    atomic_write_bytes(path, json.dumps(obj, separators=(",", ":")).encode())


def read_json(path: Path) -> Any:
    """Read a JSON file; ``None`` when it does not exist (yet)."""
    try:
        return json.loads(path.read_bytes())
    except FileNotFoundError:
        return None


def read_state(job_dir: Path) -> JobState | None:
    """The job's state, or ``None`` when the folder or its state file is gone."""
    try:
        return JobState.model_validate_json((job_dir / STATE).read_bytes())
    except FileNotFoundError:
        return None


def write_state(job_dir: Path, state: JobState) -> None:
    """Replace the job's ``state.json``."""
    atomic_write_bytes(job_dir / STATE, state.model_dump_json().encode())


def now() -> float:
    """Wall-clock time stamp used in every state file (seconds since the epoch)."""
    return time.time()
