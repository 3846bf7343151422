"""Service settings, read from ``SCANCLEAN_*`` environment variables (pydantic-settings).

Never instantiate at import time: the app takes a :class:`Settings` (``create_app(settings)``)
and routes read it through :func:`service.deps.get_settings`, which tests can override.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

#: The smallest memory budget a job fits in: its fixed share beyond the points
#: (``service.budget.FIXED_BYTES``).
_MIN_BUDGET_BYTES = 64 * 2**20
#: Values of ``SCANCLEAN_TEST_FAULT``. Test-only fault injection, never set it in production.
TestFault = Literal["", "crash-worker", "hang-worker", "exhaust-memory"]


class Settings(BaseSettings):
    """Everything the service can be configured with.

    Each field is the environment variable ``SCANCLEAN_<NAME>`` (upper case).
    """

    model_config = SettingsConfigDict(env_prefix="SCANCLEAN_", extra="ignore", frozen=True)

    host: str = Field("127.0.0.1", description="Address uvicorn binds to.")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0 = any free port).")
    workers: int = Field(2, ge=1, le=64, description="Worker processes (one job each at a time).")
    data_dir: Path = Field(
        Path(".scanclean-data"), description="Root of the job folders (DATA_DIR/jobs/<id>/)."
    )
    max_upload_bytes: int = Field(
        256 * 1024 * 1024, ge=1024, description="Cap on a whole request body, in bytes."
    )
    max_points: int = Field(
        1_000_000,
        ge=1,
        description="Cap on the vertex count declared in the PLY header (the default is what "
        "the default worker_memory_bytes takes untiled with default params at k up to 64; "
        "noisier clouds, whose automatic k grows to 128, run tiled).",
    )
    queue_size: int = Field(
        16, ge=0, description="Jobs that may wait for a worker; beyond it new jobs get 503."
    )
    job_timeout_s: float = Field(
        600.0, gt=0, description="A job running longer is killed and fails (timed-out)."
    )
    job_ttl_s: float = Field(
        24 * 3600.0, gt=0, description="Finished jobs are deleted this long after they end."
    )
    shutdown_grace_s: float = Field(
        30.0,
        ge=0,
        description="On shutdown, running jobs get this long to finish; those that do not are "
        "stopped and queued again for the next start. The process exits within this plus "
        "about 5 s.",
    )
    min_free_bytes: int = Field(
        256 * 1024 * 1024,
        ge=0,
        description="Free space kept on the data disk: /readyz fails and uploads are refused "
        "(507) below it, or when an upload and its outputs would take the disk below it.",
    )
    worker_memory_bytes: int = Field(
        2560 * 1024 * 1024,
        ge=0,
        description="Memory budget of one worker's job (bytes; 0 = unlimited, else at least "
        "64 MiB, a job's fixed share). A job whose "
        "estimate exceeds it runs in tiles (core.tiling); one that would not fit even in "
        "tiles is refused (413 over-memory-budget). Each worker's address space is capped "
        "at its start-up size plus this, so an overrun fails the job (out-of-memory). Size "
        "the container at workers x (this + 300 MiB) + 300 MiB.",
    )
    max_connections: int = Field(
        256,
        ge=8,
        description="Open client connections at most (capped below the open-file limit); "
        "beyond it the oldest idle connection is closed, else the new one is.",
    )
    keep_alive_timeout_s: float = Field(
        5.0, gt=0, description="An idle keep-alive connection is closed after this long."
    )
    header_timeout_s: float = Field(
        10.0, gt=0, description="A connection that has not sent a whole request head (the "
        "request line and headers) this long after it opened or went idle is closed.",
    )  # fmt: skip
    body_timeout_s: float = Field(
        30.0, gt=0, description="A request body that sends nothing for this long is cut off."
    )
    min_body_bytes_per_s: float = Field(
        8192.0,
        ge=0,
        description="Once a request body has been arriving for body_timeout_s, it must bring at "
        "least this many bytes a second over each last body_timeout_s, else it is cut off "
        "(408): a trickling upload would hold its admission slot for ever. 8 KiB/s is a poor "
        "mobile link; a 100 MB scan over 1 MB/s is 128 times above it. 0 = no floor.",
    )
    api_keys: Annotated[tuple[str, ...], NoDecode] = Field(
        (), description="Comma-separated bearer keys. Empty: the service runs open."
    )
    console: bool = Field(
        True, description="Serve the operator console (a browser page over this API) at /."
    )
    log_level: Literal["debug", "info", "warning", "error"] = Field(
        "info", description="Level of the JSON-lines log."
    )
    dask_scheduler: str = Field(
        "",
        description="Address of a dask.distributed scheduler (tcp://host:port): jobs run on "
        "that cluster instead of the local worker pool (needs the 'dask' extra). Empty: the "
        "local pool.",
    )
    memory_budget_bytes: int = Field(
        3 * 1024**3,
        ge=_MIN_BUDGET_BYTES,
        description="Memory a job may use on one Dask worker: a scan estimated above it is "
        "processed in tiles (core.tiling), one that would not fit even in tiles is refused "
        "(413 over-memory-budget). Used by the Dask back end (worker_memory_bytes is the "
        "local pool's).",
    )
    test_fault: TestFault = Field(
        "",
        description="TEST ONLY. 'crash-worker': the worker os._exit()s mid-job; "
        "'hang-worker': the worker sleeps forever mid-job; 'exhaust-memory': the worker "
        "allocates memory without bound mid-job.",
    )

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        if isinstance(value, str):
            keys = tuple(k.strip() for k in value.split(",") if k.strip())
            # Something that names no key (",,", " , ") is a mistake, not a wish to run open:
            # only an empty value does that.
            if value.strip() and not keys:
                raise ValueError(f"{value!r} names no key (leave it empty to run open)")
            return keys
        return value

    @field_validator("worker_memory_bytes")
    @classmethod
    def _a_budget_a_job_fits_in(cls, value: int) -> int:
        # Below a job's fixed share every job would be refused, with budgets of "-1 MiB".
        if 0 < value < _MIN_BUDGET_BYTES:
            raise ValueError(f"must be 0 (unlimited) or at least {_MIN_BUDGET_BYTES} (64 MiB)")
        return value

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower(cls, value: object) -> object:
        return value.lower() if isinstance(value, str) else value

    @property
    def job_memory_bytes(self) -> int:
        """The memory budget of a job on the back end in use (0: unlimited)."""
        return self.memory_budget_bytes if self.dask_scheduler else self.worker_memory_bytes

    @property
    def jobs_dir(self) -> Path:
        """Folder holding one sub-folder per job."""
        return self.data_dir / "jobs"

    @property
    def quarantine_dir(self) -> Path:
        """Folder where damaged job folders are moved for inspection."""
        return self.data_dir / "quarantine"

    @property
    def expired_dir(self) -> Path:
        """Folder of the small records of jobs the TTL deleted (they answer 410
        ``job-expired`` for one more TTL)."""
        return self.data_dir / "expired"

    @property
    def tmp_dir(self) -> Path:
        """Folder for uploads still being received (same file system as :attr:`jobs_dir`)."""
        return self.data_dir / "tmp"


@lru_cache(maxsize=1)
def settings_from_env() -> Settings:
    """The settings of the environment, read once per process."""
    return Settings()
