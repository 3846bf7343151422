"""The catalogue of problem types (RFC 9457) and the mapping of core errors onto them.

Pure Python (no web framework), so the worker process builds the same problem documents the
HTTP layer serves. Type URIs are relative references, ``/problems/<slug>``: resolved against
the service's own address they point at ``GET /problems/<slug>``, which describes the type.
They are stable: clients may switch on them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from scanclean.core.errors import (
    DegenerateInputError,
    ParameterError,
    PlyFormatError,
    ScancleanError,
)
from scanclean.core.formats import CloudFormatError, MissingExtraError, UnknownFormatError

#: Prefix of every problem ``type``.
TYPE_PREFIX = "/problems/"
#: Longest string kept in a problem document (``detail`` and every other member, however
#: deep): a message quoting a 20 MB token, or a job id of 5000 characters echoed back, must not
#: make a 20 MB state file and answer. Longer text is cut to a prefix ending in "…".
MAX_DETAIL_CHARS = 400


@dataclass(frozen=True)
class ProblemType:
    """One kind of problem: its slug (last part of the type URI), title and HTTP status."""

    slug: str
    title: str
    status: int
    description: str

    @property
    def uri(self) -> str:
        """The ``type`` member of documents of this kind."""
        return TYPE_PREFIX + self.slug


_TYPES = [
    ProblemType("malformed-ply", "Malformed PLY file", 422,
                "The scan is not a PLY file the service can read; detail names the line, "
                "element or property."),
    ProblemType("malformed-scan", "Malformed scan file", 422,
                "The scan is a LAS, LAZ, E57, PCD or XYZ file the service cannot read; "
                "`format` names the format, detail what is wrong."),
    ProblemType("unsupported-format", "Unsupported scan format", 415,
                "The scan is of no format the service reads (PLY, LAS, LAZ, E57, PCD, XYZ); "
                "detail shows the first bytes seen."),
    ProblemType("format-not-installed", "Format support not installed", 415,
                "The scan's format needs an optional extra the service was installed "
                "without; `extra` names it (pip install 'scanclean[<extra>]')."),
    ProblemType("everything-removed", "Every point was removed", 422,
                "The job ran, but every point was removed and output.removed is 'drop', so "
                "there is no result; `counts` gives the points removed by each test. Check "
                "the scan's units and the params, or use output.removed='keep' to see them."),
    ProblemType("degenerate-input", "Cloud cannot be denoised", 422,
                "The file is valid but the cloud cannot be processed as asked (no finite "
                "point, fewer points than a stage needs)."),
    ProblemType("invalid-params", "Invalid parameters", 422,
                "The params field is not valid JSON for the parameter model, or the values "
                "cannot be used together; `errors` lists each field and why."),
    ProblemType("invalid-request", "Invalid request", 422,
                "The request is not shaped as documented (missing form field, bad header, "
                "bad query parameter); `errors` lists what."),
    ProblemType("malformed-request", "Malformed HTTP request", 400,
                "The request is not valid HTTP/1.1 (its request line, a header or its "
                "framing could not be parsed); it was answered before reaching the API, and "
                "the connection closed."),
    ProblemType("idempotency-key-reused", "Idempotency-Key reused", 422,
                "This Idempotency-Key was already used with a different request body."),
    ProblemType("idempotency-key-in-use", "Idempotency-Key in use", 409,
                "A request with this Idempotency-Key is still being received or admitted; "
                "retry after Retry-After seconds to get its job."),
    ProblemType("unsupported-media-type", "Unsupported media type", 415,
                "Uploads must be multipart/form-data with a `scan` file part."),
    ProblemType("not-acceptable", "Not acceptable", 406,
                "None of the media types in Accept can be produced for this resource."),
    ProblemType("unauthorized", "Missing or invalid API key", 401,
                "Send `Authorization: Bearer <key>` with a key configured on the service."),
    ProblemType("not-found", "Not found", 404, "No resource at this path."),
    ProblemType("method-not-allowed", "Method not allowed", 405,
                "The resource exists but does not support this method; see Allow."),
    ProblemType("unknown-job", "Unknown job", 404,
                "No job with this id is visible to the caller (never existed, deleted, "
                "expired more than a TTL ago, or owned by another key)."),
    ProblemType("result-not-ready", "Result not ready", 409,
                "The job has not finished yet; poll GET /v1/jobs/{id} until it has."),
    ProblemType("job-failed", "Job did not succeed", 409,
                "The job failed or was cancelled, so it has no result; see its `error`."),
    ProblemType("range-not-satisfiable", "Range not satisfiable", 416,
                "The Range header asks for bytes past the end of the file; Content-Range "
                "gives its size."),
    ProblemType("upload-too-large", "Upload too large", 413,
                "The request body exceeds the service's byte cap (max_upload_bytes)."),
    ProblemType("request-timeout", "Request timed out", 408,
                "The client sent nothing for longer than the body timeout, or sent its body "
                "slower than the minimum rate (min_body_bytes_per_s); nothing was kept."),
    ProblemType("too-many-points", "Too many points", 413,
                "The scan holds more points than the service accepts (max_points): declared "
                "by its PLY, LAS/LAZ or PCD header at upload, counted by the worker for E57 "
                "and XYZ."),
    ProblemType("overloaded", "Service overloaded", 503,
                "The job queue is full; retry after the number of seconds in Retry-After."),
    ProblemType("cluster-unavailable", "Compute cluster unavailable", 503,
                "The service's Dask scheduler cannot be reached or has no workers (/readyz "
                "says so too). Nothing was kept; retry after Retry-After. A job running when "
                "the cluster was lost fails with this type."),
    ProblemType("draining", "Service shutting down", 503,
                "The service is shutting down and admits no new jobs (retry after "
                "Retry-After, elsewhere or later); an upload still being received is "
                "stopped and nothing of it kept; a job it stopped stays queued and runs "
                "after the next start."),
    ProblemType("insufficient-storage", "Not enough disk space", 507,
                "The data disk has less free space than the upload and its outputs need (or "
                "filled up while the job wrote them). Nothing was kept; retry later."),
    ProblemType("storage-unavailable", "Data folder not writable", 503,
                "The service cannot write its data folder (a read-only mount or lost "
                "permissions; /readyz says so too). Nothing was kept or changed; retry after "
                "Retry-After, once the operator has fixed the disk."),
    ProblemType("over-memory-budget", "Job needs too much memory", 413,
                "The memory this scan and these params need, estimated from its header, "
                "exceeds a worker's budget (worker_memory_bytes; memory_budget_bytes on Dask) "
                "even when processed in tiles (a scan over the budget that fits in tiles is "
                "tiled, not refused). Send fewer points, a smaller small_scale.k or fewer "
                "passes."),
    ProblemType("out-of-memory", "Job ran out of memory", 507,
                "The job needed more memory than the worker's hard limit and was stopped; "
                "other jobs are unaffected."),
    ProblemType("job-expired", "Job expired", 410,
                "The job finished longer ago than the service keeps jobs (job_ttl_s) and its "
                "files were deleted. Submit the scan again."),
    ProblemType("job-damaged", "Job files damaged", 410,
                "The job's state file on the server was unreadable; the folder was moved to "
                "quarantine for the operator. Submit the scan again."),
    ProblemType("worker-crashed", "Worker process crashed", 502,
                "The worker process running the job died (crash, out-of-memory kill). The job "
                "failed; other jobs are unaffected. Retrying may succeed."),
    ProblemType("timed-out", "Job timed out", 504,
                "The job ran longer than the service's per-job timeout and was stopped."),
    ProblemType("cancelled", "Job cancelled", 409,
                "The job was cancelled (by DELETE or by a shutdown) before it finished."),
    ProblemType("server-restarted", "Interrupted by a restart", 503,
                "The service restarted while the job was running; submit it again."),
    ProblemType("internal-error", "Internal error", 500,
                "An unexpected error; the log has the details under the request id."),
]  # fmt: skip

#: Every problem type, by slug.
PROBLEM_TYPES: dict[str, ProblemType] = {t.slug: t for t in _TYPES}


def problem(
    slug: str,
    detail: str,
    *,
    job_id: str | None = None,
    instance: str | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Build a problem document (a JSON object) of type ``slug``.

    Raises
    ------
    KeyError
        ``slug`` is not in :data:`PROBLEM_TYPES`.
    """
    kind = PROBLEM_TYPES[slug]
    doc: dict[str, Any] = {
        "type": kind.uri,
        "title": kind.title,
        "status": kind.status,
        "detail": detail,
    }
    if instance is not None:
        doc["instance"] = instance
    if job_id is not None:
        doc["job_id"] = job_id
    doc.update({k: v for k, v in extra.items() if v is not None})
    return clip_members(doc)


def clip(text: str, limit: int = MAX_DETAIL_CHARS) -> str:
    """``text``, or its first ``limit - 1`` characters and "…" when longer."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


def clip_members(doc: dict[str, Any]) -> dict[str, Any]:
    """``doc`` with every string in it, however deep in lists and objects, cut by
    :func:`clip`.

    Every member, not only ``detail``: ``job_id`` echoed a 5000-character path segment in
    full, and any member may quote what a client sent.
    """
    clipped: dict[str, Any] = _clip_value(doc)
    return clipped


def _clip_value(value: Any) -> Any:
    if isinstance(value, str):
        return clip(value)
    if isinstance(value, dict):
        return {k: _clip_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clip_value(v) for v in value]
    return value


def problem_from_core(exc: ScancleanError, *, job_id: str | None = None) -> dict[str, Any]:
    """Map a library error onto its problem document (one family → one type)."""
    if isinstance(exc, PlyFormatError):
        return problem(
            "malformed-ply",
            str(exc),
            job_id=job_id,
            element=exc.element,
            line=exc.line,
            row=exc.row,
            property=exc.prop,
            offset=exc.offset,
        )
    if isinstance(exc, UnknownFormatError):  # before CloudFormatError, its base
        return problem("unsupported-format", str(exc), job_id=job_id)
    if isinstance(exc, CloudFormatError):
        return problem("malformed-scan", str(exc), job_id=job_id, format=exc.format)
    if isinstance(exc, MissingExtraError):
        return problem(
            "format-not-installed", str(exc), job_id=job_id, format=exc.format, extra=exc.extra
        )
    if isinstance(exc, DegenerateInputError):
        return problem(
            "degenerate-input",
            str(exc),
            job_id=job_id,
            n_points=exc.n_points,
            required=exc.required,
        )
    if isinstance(exc, ParameterError):
        return problem(
            "invalid-params",
            str(exc),
            job_id=job_id,
            errors=[
                {
                    "field": clip(exc.field or "(root)"),
                    "message": clip(exc.message),
                    "type": "parameter_error",
                }
            ],
        )
    return problem("degenerate-input", str(exc) or type(exc).__name__, job_id=job_id)
