"""Shared pieces of the job routes: reading a job request, shaping a job response."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from datetime import UTC, datetime
from typing import Any

from fastapi import Request
from pydantic import ValidationError

from scanclean.core.formats import EXTENSIONS, MEDIA_TYPES, SUFFIXES, WRITABLE
from scanclean.core.params import DenoiseParams, ResolvedParams
from scanclean.service import jobfiles
from scanclean.service.errors import ServiceError, describe, field_errors
from scanclean.service.jobfiles import JobState, JobStatus
from scanclean.service.jobs import JobStore
from scanclean.service.models import InputInfo, Job, Links, Problem, Progress, Stats
from scanclean.service.uploads import (
    MAX_NAME_BYTES,
    check_content_length,
    clean_filename,
    fit_bytes,
    receive_upload,
)

log = logging.getLogger("scanclean.service")

#: The documented request body of ``POST /v1/jobs`` and ``POST /v1/denoise`` (the body is
#: parsed by :mod:`service.uploads`, not by FastAPI, so it is declared here by hand).
UPLOAD_REQUEST_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {"$ref": "#/components/schemas/JobUpload"},
                "encoding": {"params": {"contentType": "application/json"}},
            }
        },
    }
}

#: A result body: one media type per format written (:data:`core.formats.MEDIA_TYPES`).
BINARY_CONTENT: dict[str, Any] = {
    MEDIA_TYPES[fmt]: {"schema": {"type": "string", "format": "binary"}} for fmt in WRITABLE
}

#: Component schema of that body.
JOB_UPLOAD_SCHEMA: dict[str, Any] = {
    "title": "JobUpload",
    "type": "object",
    "required": ["scan"],
    "additionalProperties": False,
    "properties": {
        "scan": {
            "type": "string",
            "format": "binary",
            "description": "The scan: PLY (ascii or binary), LAS, LAZ, E57, PCD or XYZ/CSV "
            "text, detected from its content (a part content type application/vnd.las, "
            "application/vnd.laszip, model/e57, model/ply or text/csv names it instead). At "
            "most max_upload_bytes for the whole body and max_points points.",
        },
        "params": {
            "$ref": "#/components/schemas/DenoiseParams",
            "description": "Parameters as a JSON object (every field optional); see "
            "GET /v1/params/schema.",
        },
    },
}


def parse_params(raw: bytes | None) -> DenoiseParams:
    """Validate the ``params`` part; absent or blank means the defaults.

    Raises
    ------
    ServiceError
        ``invalid-params`` with one entry per invalid field.
    """
    if raw is None or not raw.strip():
        return DenoiseParams()
    try:
        return DenoiseParams.model_validate_json(raw)
    except ValidationError as exc:
        errors = field_errors(exc.errors())
        detail = f"invalid params: {describe(errors)}"
        raise ServiceError("invalid-params", detail, errors=errors) from None


async def admit_job_request(
    request: Request, store: JobStore, *, owner: str, idempotency_key: str | None
) -> tuple[JobState, bool, float]:
    """Admit the job a request uploads: the job, whether it was a replay, and the upload's
    duration (ms).

    Back-pressure comes first: a request is refused (draining, queue full, disk full, body
    too large) *before* its body is read, so a refused client sends no more than its headers
    (a client sending ``Expect: 100-continue`` not even those). The upload then streams to
    disk, and the header and budget checks and the hand-off run off the event loop. A
    request whose Idempotency-Key another request is still using is refused (409) first.
    """
    check_content_length(request, store.settings.max_upload_bytes)
    declared = request.headers.get("content-length")
    # A retry of an admitted request (its answer was lost) replays that job: no slot needed,
    # and no claim on its key (concurrent replays are harmless).
    admitted = store.has_idempotency_key(owner, idempotency_key)
    claim = contextlib.nullcontext() if admitted else store.claim_key(owner, idempotency_key)
    slot = (
        contextlib.nullcontext()
        if admitted
        else store.reserve(int(declared) if declared and declared.isdigit() else None)
    )
    with claim, slot:
        t0 = time.perf_counter()
        upload = await receive_upload(
            request,
            tmp_root=store.settings.tmp_dir,
            max_bytes=store.settings.max_upload_bytes,
            idle_timeout_s=store.settings.body_timeout_s,
            min_bytes_per_s=store.settings.min_body_bytes_per_s,
            cutoff=store.upload_cutoff(replay=admitted),
        )
        upload_ms = (time.perf_counter() - t0) * 1000
        try:
            params = parse_params(upload.params_raw)
        except BaseException:
            upload.discard()
            raise
        state, replayed = await asyncio.to_thread(
            store.admit, upload, owner=owner, params=params, idempotency_key=idempotency_key
        )
    return state, replayed, upload_ms


def result_file(state: JobState) -> tuple[str, str]:
    """The download name and media type of a job's result: ``<input stem>.clean<suffix>``,
    the suffix and type of the format written (``scan.las`` → ``scan.clean.las``)."""
    fmt = state.output_format or "ply"
    return download_name(state, f".clean{SUFFIXES[fmt]}"), MEDIA_TYPES[fmt]


def download_name(state: JobState, suffix: str) -> str:
    """``<input stem><suffix>``, the name of a download of this job, at most
    :data:`~service.uploads.MAX_NAME_BYTES` bytes of UTF-8: the stem is shortened, not the
    suffix that tells what the file is (a 255-byte upload name made a 265-byte one)."""
    stem = fit_bytes(_download_stem(state), MAX_NAME_BYTES - len(suffix.encode()))
    return (stem.rstrip(". ") or "scan") + suffix


def _download_stem(state: JobState) -> str:
    """The upload's name without its format's extension (``scan.las`` → ``scan``)."""
    # Cleaned again: a job stored by an older version may hold a name that was not.
    name = clean_filename(state.filename or "") or "scan"
    stem, dot, suffix = name.rpartition(".")
    return stem if dot and stem and f".{suffix.lower()}" in EXTENSIONS else name


def _ts(value: float | None) -> datetime | None:
    return None if value is None else datetime.fromtimestamp(value, tz=UTC)


def _progress(store: JobStore, state: JobState) -> Progress:
    if state.status is JobStatus.QUEUED:
        return Progress(stage="queued", fraction=0.0)
    if state.status is JobStatus.SUCCEEDED:
        return Progress(stage="done", fraction=1.0)
    raw = jobfiles.read_json(store.job_dir(state.id) / jobfiles.PROGRESS)
    if not isinstance(raw, dict):
        return Progress(stage="starting", fraction=0.0)
    fraction = min(max(float(raw.get("fraction", 0.0)), 0.0), 1.0)
    return Progress(stage=str(raw.get("stage", "starting")), fraction=fraction)


def _problem(state: JobState) -> Problem:
    """A job's recorded error; only its standard members if the rest does not validate (an
    error recorded by another version must not make the job unreadable: that was a 500)."""
    try:
        return Problem.model_validate(state.error)
    except ValidationError:
        log.warning("job error does not validate; shown in part", extra={"job_id": state.id})
        raw = state.error or {}
        fallback = {"type": "/problems/internal-error", "title": "Internal error", "status": 500}
        standard = {k: raw[k] for k in ("type", "title", "status", "detail") if k in raw}
        try:
            return Problem.model_validate(fallback | standard | {"job_id": state.id})
        except ValidationError:
            return Problem.model_validate(fallback | {"job_id": state.id})


def job_links(job_id: str) -> Links:
    """Links of a job."""
    base = f"/v1/jobs/{job_id}"
    return Links(self=base, result=f"{base}/result", labels=f"{base}/labels")


def job_view(store: JobStore, state: JobState) -> Job:
    """The API representation of a job."""
    job_dir = store.job_dir(state.id)
    raw_params = jobfiles.read_json(job_dir / jobfiles.PARAMS)
    stats_raw = (
        jobfiles.read_json(job_dir / jobfiles.STATS)
        if state.status is JobStatus.SUCCEEDED
        else None
    )
    stats = resolved = None
    if isinstance(stats_raw, dict):
        try:
            stats = Stats.model_validate(stats_raw)
            resolved = ResolvedParams.model_validate(stats_raw.get("resolved_params"))
        except ValidationError:  # written by another version of the service: leave them out
            log.warning("unreadable stats.json", extra={"job_id": state.id})
            stats = resolved = None
    return Job(
        id=state.id,
        status=state.status,
        created_at=datetime.fromtimestamp(state.created_at, tz=UTC),
        started_at=_ts(state.started_at),
        finished_at=_ts(state.finished_at),
        progress=_progress(store, state),
        input=InputInfo(
            filename=state.filename,
            bytes=state.input_bytes,
            format=state.format,
            points=state.input_points,
        ),
        params=DenoiseParams.model_validate(raw_params or {}),
        resolved_params=resolved,
        stats=stats,
        error=_problem(state) if state.error else None,
        links=job_links(state.id),
    )
