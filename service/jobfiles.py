"""The files of one job folder, and how they are written.

Layout of ``DATA_DIR/jobs/<id>/``:

=================  ======================================  =================
file               content                                 written by
=================  ======================================  =================
``state.json``     :class:`JobState` (status, timestamps)  service, worker
``input.ply``      the upload, byte for byte (any format)  service
``params.json``    the validated request parameters        service
``progress.json``  ``{"stage": ..., "fraction": ...}``     worker
``stats.json``     counts, timings, resolved params, RSS   worker
``result.ply``     the cleaned cloud (``output_format``)   worker
``labels.npy``     ``(n,) uint8`` label per input point    worker
``reasons.npy``    ``(n,) uint8`` reason per input point   worker
=================  ======================================  =================

Every write goes to a temporary file in the same folder and is moved into place with
:func:`os.replace`, so a reader (another process, or the service after a crash) sees either the
old or the new content, never half of one. Changes of ``state.json`` after admission go through
:func:`commit_state`, which holds a lock on the folder and never replaces a final state: a
worker that outlived its server cannot turn a ``failed`` job back into ``succeeded``.

A ``state.json`` that exists but cannot be parsed (empty, truncated, foreign) raises
:class:`DamagedStateError`; the store quarantines such folders (:func:`quarantine`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from enum import StrEnum
from pathlib import Path
from typing import IO, Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from scanclean.core.formats import Format

STATE = "state.json"
INPUT = "input.ply"
PARAMS = "params.json"
PROGRESS = "progress.json"
STATS = "stats.json"
RESULT = "result.ply"
LABELS = "labels.npy"
REASONS = "reasons.npy"
#: Files the worker writes, deleted to make room when the disk is full.
OUTPUTS = (RESULT, LABELS, REASONS, STATS)
#: ``errno`` values meaning "the disk (or quota) is full".
DISK_FULL = frozenset({errno.ENOSPC, errno.EDQUOT})
#: ``errno`` values meaning "the data folder cannot be written": a read-only mount (an
#: operator's remount, or the kernel's after disk errors) or permissions taken away.
UNWRITABLE = frozenset({errno.EROFS, errno.EACCES, errno.EPERM})


class DamagedStateError(Exception):
    """``state.json`` exists but is not a readable :class:`JobState`."""

    def __init__(self, job_dir: Path, reason: str) -> None:
        super().__init__(f"{job_dir / STATE}: {reason}")
        self.job_dir = job_dir
        self.reason = reason


class DataDirInUseError(Exception):
    """Another server (process or app) holds the data folder."""

    def __init__(self, data_dir: Path) -> None:
        super().__init__(
            f"{data_dir} is in use by another scanclean server: one server per data folder "
            "(stop the other one, or give this one its own SCANCLEAN_DATA_DIR)"
        )
        self.data_dir = data_dir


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


#: Latest time stamp a state may hold: 9999-12-31T23:59:59Z, the last second ``datetime`` has.
MAX_TIMESTAMP = 253_402_300_799.0
#: A time stamp of a state file (seconds since the epoch). A file that validated but held
#: ``finished_at: 1e308`` made every GET of its job a 500 (``datetime.fromtimestamp``
#: overflows); out of this range, or not finite, the file is damaged instead (quarantined,
#: 410 ``job-damaged``).
Timestamp = Annotated[float, Field(ge=0, le=MAX_TIMESTAMP, allow_inf_nan=False)]


class JobState(BaseModel):
    """Content of ``state.json``."""

    model_config = ConfigDict(extra="ignore")

    id: str
    owner: str = Field(description="Hash of the API key that created the job ('' when open).")
    status: JobStatus = JobStatus.QUEUED
    created_at: Timestamp
    started_at: Timestamp | None = None
    finished_at: Timestamp | None = None
    filename: str | None = None
    input_bytes: int = 0
    input_points: int = 0
    format: Format = "ply"
    """The upload's format (detected at admission)."""
    output_format: Format | None = None
    """The format of ``result.ply`` (set by the worker)."""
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
    """Read a JSON file; ``None`` when it does not exist (yet) or is not valid JSON (a file
    written by a foreign tool, or damaged)."""
    try:
        return json.loads(path.read_bytes())
    except (FileNotFoundError, NotADirectoryError, ValueError):
        return None


def read_state(job_dir: Path) -> JobState | None:
    """The job's state, or ``None`` when the folder or its state file is gone.

    Raises
    ------
    DamagedStateError
        The file exists but is empty, truncated or not a job state.
    """
    try:
        raw = (job_dir / STATE).read_bytes()
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as exc:  # EIO, EISDIR...: as unreadable as a bad file
        raise DamagedStateError(job_dir, os.strerror(exc.errno or 0)) from None
    try:
        return JobState.model_validate_json(raw)
    except ValidationError as exc:
        reason = (
            "empty file" if not raw.strip() else f"not a job state ({exc.error_count()} errors)"
        )
        raise DamagedStateError(job_dir, reason) from None


def write_state(job_dir: Path, state: JobState) -> None:
    """Replace the job's ``state.json`` (unconditionally: use :func:`commit_state` once the
    job was admitted)."""
    atomic_write_bytes(job_dir / STATE, state.model_dump_json().encode())


@contextlib.contextmanager
def _locked(job_dir: Path) -> Iterator[None]:
    """An exclusive ``flock`` on the folder itself (no lock file: it works on a full disk)."""
    fd = os.open(job_dir, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def exclusive_data_dir(data_dir: Path) -> Iterator[None]:
    """Hold the data folder (created if missing) while the block runs: one server per folder.

    A second server on the same folder would take the first one's running jobs for jobs
    left by a crash and fail them (``server-restarted``), run its queued jobs a second time
    and delete its half-received uploads (:meth:`service.jobs.JobStore.open`). An exclusive,
    non-blocking ``flock`` on the folder itself (no lock file: it works on a full disk, and
    the kernel drops it when the process dies, however it dies).

    Raises
    ------
    DataDirInUseError
        Another holder has it: another process, or another app in this one.
    OSError
        The folder cannot be created or opened.
    """
    if data_dir.exists() and not data_dir.is_dir():  # mkdir would only say "File exists"
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(data_dir))
    data_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(data_dir, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DataDirInUseError(data_dir) from None
        yield
    finally:
        os.close(fd)


def commit_state(job_dir: Path, state: JobState) -> JobState:
    """Replace ``state.json`` with ``state`` unless the job already reached a final state;
    return the state now on disk.

    When the disk is full the job's outputs are deleted to make room and the write is tried
    once more (a few hundred bytes fit where a result did not).

    Raises
    ------
    FileNotFoundError
        The folder is gone (the job was deleted).
    DamagedStateError
        The current state cannot be read.
    OSError
        The write failed even after freeing the outputs.
    """
    with _locked(job_dir):
        current = read_state(job_dir)
        if current is not None and current.status.finished:
            return current
        try:
            write_state(job_dir, state)
        except OSError as exc:
            if exc.errno not in DISK_FULL:
                raise
            remove_outputs(job_dir)
            write_state(job_dir, state)
        return state


def remove_outputs(job_dir: Path) -> None:
    """Delete the worker's outputs and temporary files (to free space)."""
    for path in job_dir.iterdir():
        if path.name in OUTPUTS or path.name.startswith("."):
            path.unlink(missing_ok=True)


def record_expiry(expired_dir: Path, state: JobState) -> None:
    """Note that the TTL deleted ``state``'s job (best effort: a full or read-only disk
    costs only the record, and the job then answers 404 instead of 410)."""
    record = {"owner": state.owner, "finished_at": state.finished_at}
    try:
        expired_dir.mkdir(exist_ok=True)
        atomic_write_bytes(expired_dir / state.id, json.dumps(record).encode())
    except OSError:
        pass


def expiry_of(expired_dir: Path, job_id: str) -> tuple[str, float] | None:
    """The owner and finish time of a job the TTL deleted, if its record is still kept."""
    record = read_json(expired_dir / job_id)
    if not isinstance(record, dict):
        return None
    owner, finished_at = record.get("owner"), record.get("finished_at")
    if not isinstance(owner, str) or not isinstance(finished_at, (int, float)):
        return None
    if not 0 <= finished_at <= MAX_TIMESTAMP:  # a damaged record: as if there were none
        return None
    return owner, float(finished_at)


def sweep_expiries(expired_dir: Path, cutoff: float) -> None:
    """Delete the expiry records older than ``cutoff`` (a Unix time)."""
    if not expired_dir.is_dir():
        return
    for path in expired_dir.iterdir():
        try:
            if path.stat().st_mtime < cutoff:
                path.unlink()
        except OSError:
            pass


def quarantine(job_dir: Path, quarantine_dir: Path) -> Path | None:
    """Move a damaged job folder out of the way (kept for inspection); its new path, or
    ``None`` when it could not be moved (then it is deleted)."""
    quarantine_dir.mkdir(parents=True, exist_ok=True)
    target = quarantine_dir / f"{job_dir.name}.{int(time.time())}"
    try:
        os.rename(job_dir, target)
        return target
    except OSError:
        shutil.rmtree(job_dir, ignore_errors=True)
        return None


#: numpy's message for a short write to a file (``ndarray.tofile``, hence ``np.save`` to a real
#: file): "80000 requested and 3968 written", an ``OSError`` without ``errno``.
_SHORT_WRITE = re.compile(r"\d+ requested and \d+ written")


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` (or what it was raised from) is an out-of-space ``OSError``.

    That includes numpy's short write (:data:`_SHORT_WRITE`): ``fwrite`` reports no errno
    there, and a regular file written short on the data disk means the disk (or the quota)
    is full; read as anything else the job ended ``internal-error`` instead of
    ``insufficient-storage``.
    """
    return _raised_from(exc, _out_of_space) is not None


def _out_of_space(exc: OSError) -> bool:
    return exc.errno in DISK_FULL or (exc.errno is None and bool(_SHORT_WRITE.search(str(exc))))


def unwritable(exc: BaseException) -> OSError | None:
    """The ``OSError`` behind ``exc`` (itself or what it was raised from) that says the data
    folder cannot be written (:data:`UNWRITABLE`), if any."""
    return _raised_from(exc, lambda e: e.errno in UNWRITABLE)


def unwritable_reason(folder: Path) -> str | None:
    """Why ``folder`` cannot be written, or None when it can.

    ``access(2)`` answers ``EROFS`` on a read-only mount for root too (whom the permission
    bits would not stop), so this holds for the service however it runs.
    """
    if os.access(folder, os.W_OK):
        return None
    try:
        read_only = bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError as exc:
        return exc.strerror or str(exc)
    return "Read-only file system" if read_only else "Permission denied"


def _raised_from(exc: BaseException, matches: Callable[[OSError], bool]) -> OSError | None:
    """The first ``OSError`` that ``matches`` in ``exc``'s chain of causes, if any."""
    seen: BaseException | None = exc
    for _ in range(10):
        if seen is None:
            return None
        if isinstance(seen, OSError) and matches(seen):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def now() -> float:
    """Wall-clock time stamp used in every state file (seconds since the epoch)."""
    return time.time()
