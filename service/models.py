"""Response bodies of the API (pydantic), as documented in ``openapi.json``."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field

from scanclean.core.params import DenoiseParams, ResolvedParams
from scanclean.service.jobfiles import JobStatus


class FieldError(BaseModel):
    """One invalid field of a request."""

    field: str = Field(description="Dotted path of the field ('large_scale.radius', 'scan').")
    message: str = Field(description="Why it is invalid.")
    type: str = Field(description="Machine-readable kind of error (pydantic's error type).")


class Problem(BaseModel):
    """An RFC 9457 problem document (``application/problem+json``).

    ``type`` is a stable relative URI ``/problems/<slug>``; ``GET /problems/<slug>`` describes
    it. Members beyond the standard five carry context: ``job_id``, ``errors`` (field errors),
    for malformed PLY files ``element``, ``line``, ``row``, ``property``, ``offset``, for the
    other formats ``format`` (and ``extra``, the pip extra, for ``format-not-installed``), and
    for ``everything-removed`` the ``counts`` by reason.
    """

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="Problem type URI, e.g. '/problems/malformed-ply'.")
    title: str = Field(description="Short summary of the problem type.")
    status: int = Field(description="HTTP status code of this occurrence.")
    detail: str = Field(description="What went wrong here, in words a person can act on.")
    instance: str | None = Field(None, description="Path of the request that failed.")
    job_id: str | None = Field(None, description="The job concerned, where there is one.")
    errors: list[FieldError] | None = Field(None, description="Invalid fields, for 422s.")


class ProblemTypeInfo(BaseModel):
    """Description of one problem type (the target of a problem's ``type`` URI)."""

    type: str = Field(description="The type URI, '/problems/<slug>'.")
    title: str = Field(description="Short summary.")
    status: int = Field(description="HTTP status of documents of this type.")
    description: str = Field(description="When it happens and what to do.")


class Progress(BaseModel):
    """Where the job is."""

    stage: str = Field(
        description="'queued', 'starting', 'scale', 'large_scale', 'small_scale', "
        "'residual', 'done', or the stage it stopped in. A tiled run moves with each tile: "
        "'large_scale' over stage 1's tiles, then 'small_scale' over stage 2's."
    )
    fraction: float = Field(ge=0, le=1, description="Completed fraction of the stage.")


class Counts(BaseModel):
    """Points per label and per removal reason, and segments."""

    input: int = Field(description="Input vertices.")
    kept: int = Field(description="Points kept (label 0).")
    outlier: int = Field(description="Points removed (label 1): count_test + residual_test.")
    invalid: int = Field(description="Points with NaN/Inf coordinates, or beyond ±1e150 (label 2).")
    count_test: int = Field(0, description="Outliers removed by stage 1's count test (reason 1).")
    residual_test: int = Field(
        0, description="Outliers removed by the residual test after stage 2 (reason 2)."
    )
    segments: int = Field(description="Segments found by stage 2.")
    duplicates: int = Field(
        0,
        description="Input points that repeat another point's position exactly: each is "
        "denoised as the point it repeats (same label, position, normal and segment).",
    )
    tiles: int = Field(
        1,
        description="Spatial tiles the scan was processed in: 1 untiled; more when its "
        "memory estimate exceeded the worker's budget (the result is the same up to the "
        "documented tiling differences).",
    )
    noise_regimes: int = Field(
        1,
        description="Parts of like noise level the scan was denoised in, each with its own "
        "derived parameters (params.noise_regimes): 1 when its noise level is about the "
        "same throughout; more where a part is at least five times as noisy as another.",
    )


class Timings(BaseModel):
    """Per-stage wall time in milliseconds (a disabled stage reports 0)."""

    scale: float = Field(0.0, description="Measuring spacing and noise level.")
    large_scale: float = Field(description="Stage 1: outlier deletion and fuzzy c-means.")
    small_scale: float = Field(description="Stage 2: mean shift and trilateral filter.")
    total: float = Field(description="The whole pipeline.")


class Stats(BaseModel):
    """What the run measured."""

    counts: Counts
    timings_ms: Timings
    output_points: int = Field(description="Points in the result.")
    output_format: str = Field("ply", description="Format of the result: ply, las, laz, pcd, xyz.")
    output_names: dict[str, list[str]] = Field(
        default_factory=dict,
        description="The properties the result adds, by role (label, reason, source_index, "
        "segment, normals), as written: a requested name the scan already uses becomes "
        "<name>_1 (output.on_clash).",
    )
    peak_rss_bytes: int = Field(
        description="Peak resident memory of the worker process (since it started; a worker "
        "runs one job at a time, so this bounds the job's own peak)."
    )


class InputInfo(BaseModel):
    """The uploaded scan."""

    filename: str | None = Field(
        description="Filename the client gave the `scan` part: its last component ('/' and "
        "'\\' both separate), without control characters or dots and blanks at its ends, at "
        "most 255 bytes of UTF-8. Downloads are named after it."
    )
    bytes: int = Field(description="Size of the upload.")
    format: str = Field(
        description="Its format, detected from the content (or the part's "
        "content type): ply, las, laz, e57, pcd, xyz."
    )
    points: int = Field(
        description="Points its header declares (E57 and XYZ declare none: 0 "
        "until the job ran, then the points read)."
    )


class Links(BaseModel):
    """Related resources."""

    self: str = Field(description="This job.")
    result: str = Field(description="The cleaned cloud (once succeeded).")
    labels: str = Field(description="Label per input point (once succeeded).")


class Job(BaseModel):
    """A denoising job."""

    id: str = Field(description="Unguessable job id.")
    status: JobStatus
    created_at: datetime = Field(description="When the upload was accepted (UTC).")
    started_at: datetime | None = Field(description="When a worker picked the job up.")
    finished_at: datetime | None = Field(description="When the job reached its final state.")
    progress: Progress
    input: InputInfo
    params: DenoiseParams = Field(description="The parameters as requested (defaults filled).")
    resolved_params: ResolvedParams | None = Field(
        description="Every length and count as used (absolute values), once the job ran."
    )
    stats: Stats | None = Field(description="Counts, timings and memory, once succeeded.")
    error: Problem | None = Field(description="Why the job failed or was cancelled.")
    links: Links


class Labels(BaseModel):
    """One label and one removal reason per input point, in input order."""

    job_id: str = Field(description="The job.")
    count: int = Field(description="Number of labels (= input vertices).")
    legend: dict[str, int] = Field(description="Label names and their values.")
    labels: list[int] = Field(description="0 = kept, 1 = outlier, 2 = invalid.")
    reason_legend: dict[str, int] = Field(description="Reason names and their values.")
    reasons: list[int] | None = Field(
        description="Which test removed each point: 0 = none (kept), 1 = count test (stage "
        "1), 2 = residual test (after stage 2), 3 = invalid coordinates. Null for a job run "
        "by a service version that did not record them."
    )


class Health(BaseModel):
    """Liveness."""

    status: str = Field(description="Always 'ok' when the process answers.")


class Readiness(BaseModel):
    """Readiness: whether new jobs would be admitted and run."""

    ready: bool = Field(description="All checks pass.")
    draining: bool = Field(description="Shutting down: new jobs are refused.")
    workers: int = Field(description="Configured worker processes.")
    workers_alive: int = Field(description="Worker processes currently alive.")
    queued: int = Field(description="Jobs waiting for a worker.")
    running: int = Field(description="Jobs being processed.")
    uploading: int = Field(
        description="Uploads being received. Each holds a slot of the queue until its job is "
        "queued or refused, so queued + running + uploading at workers + queue_size means new "
        "jobs get 503 overloaded."
    )
    disk_free_bytes: int = Field(description="Free space on the data dir's file system.")
    min_free_bytes: int = Field(description="Free space below which the service is not ready.")
    data_writable: bool = Field(
        description="The data folder can be written (false on a read-only mount)."
    )
