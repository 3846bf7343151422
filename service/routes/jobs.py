"""``/v1/jobs``: submit a scan, poll it, fetch its result and labels, cancel it."""

from __future__ import annotations

import asyncio
import io
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.responses import FileResponse, StreamingResponse

from scanclean.service import jobfiles
from scanclean.service.deps import OwnerDep, StoreDep
from scanclean.service.downloads import content_disposition, open_download
from scanclean.service.errors import ServiceError, problem_responses
from scanclean.service.jobfiles import JobState, JobStatus
from scanclean.service.jobs import JobStore
from scanclean.service.logs import job_id_var
from scanclean.service.models import Job, Labels
from scanclean.service.negotiation import preferred
from scanclean.service.views import (
    BINARY_CONTENT,
    UPLOAD_REQUEST_BODY,
    admit_job_request,
    download_name,
    job_view,
    result_file,
)

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

NPY_MEDIA_TYPE = "application/x-npy"
JSON_MEDIA_TYPE = "application/json"
_AUTH = ("unauthorized",)
_LOOKUP = (*_AUTH, "unknown-job", "job-expired", "job-damaged", "invalid-request")
LABEL_LEGEND = {"kept": 0, "outlier": 1, "invalid": 2}
REASON_LEGEND = {"none": 0, "count_test": 1, "residual_test": 2, "invalid": 3}

IdempotencyKey = Annotated[
    str | None,
    Header(
        min_length=1,
        max_length=255,
        description="Retrying with the same key and the same body returns the same job "
        "instead of creating another.",
    ),
]


def _finished_job(store: JobStore, owner: str, job_id: str) -> JobState:
    state = store.get(owner, job_id)
    job_id_var.set(job_id)
    if not state.status.finished:
        raise ServiceError(
            "result-not-ready",
            f"job {job_id} is {state.status.value}; poll GET /v1/jobs/{job_id} until it has "
            "succeeded",
            job_id=job_id,
            headers={"Retry-After": "1"},
        )
    if state.status is not JobStatus.SUCCEEDED:
        raise ServiceError(
            "job-failed",
            f"job {job_id} {state.status.value} and has no result; see its 'error'",
            job_id=job_id,
            job_error=state.error,
        )
    return state


@router.post(
    "",
    operation_id="submitJob",
    status_code=202,
    summary="Submit a scan for denoising",
    response_description="The job, queued. `Location` is its URL.",
    openapi_extra=UPLOAD_REQUEST_BODY,
    responses={
        202: {"headers": {
            "Location": {"description": "Job URL.", "schema": {"type": "string"}},
            "Idempotent-Replayed": {
                "description": "'true' when an earlier job with this Idempotency-Key and "
                "body was returned instead of a new one.",
                "schema": {"type": "string"},
            },
        }},
        **problem_responses(
            *_AUTH, "invalid-request", "invalid-params", "malformed-ply",
            "unsupported-format", "format-not-installed", "idempotency-key-reused",
            "idempotency-key-in-use",
            "unsupported-media-type", "upload-too-large",
            "too-many-points", "over-memory-budget", "overloaded", "cluster-unavailable",
            "draining", "insufficient-storage", "storage-unavailable", "request-timeout",
        ),
    },
)  # fmt: skip
async def create_job(
    request: Request,
    response: Response,
    store: StoreDep,
    owner: OwnerDep,
    idempotency_key: IdempotencyKey = None,
) -> Job:
    """Upload a scan (multipart `scan`: PLY, LAS, LAZ, E57, PCD or XYZ) with optional `params`
    (JSON) and queue a job.

    Back-pressure (queue full, disk full, draining) answers before the body is read. The upload
    streams to disk with a byte cap; its header is checked (format, point count, memory
    estimate) before the job is queued. The rest of the file is read by the worker: a malformed
    body makes the job fail with `malformed-ply` (or `malformed-scan` for the other formats),
    and a job that removes every point (with output.removed='drop') with `everything-removed`.
    """
    state, replayed, _ = await admit_job_request(
        request, store, owner=owner, idempotency_key=idempotency_key
    )
    job_id_var.set(state.id)
    response.headers["Location"] = f"/v1/jobs/{state.id}"
    if replayed:
        response.headers["Idempotent-Replayed"] = "true"
    return job_view(store, state)


@router.get(
    "/{job_id}",
    operation_id="getJob",
    summary="Job status",
    responses=problem_responses(*_LOOKUP),
)
async def get_job(job_id: str, store: StoreDep, owner: OwnerDep) -> Job:
    """Status, progress, timestamps, parameters, statistics and error of a job."""
    return job_view(store, store.get(owner, job_id))


@router.get(
    "/{job_id}/result",
    operation_id="getJobResult",
    summary="The cleaned cloud",
    response_class=FileResponse,
    responses={
        200: {
            "content": BINARY_CONTENT,
            "description": "The cleaned cloud, in the input's format (an E57 input gives "
            "PLY) unless params.output.format names another; a PLY keeps the input's "
            "encoding unless params.output.encoding says otherwise. Content-Type and the "
            "file name's suffix follow the format (application/vnd.las for LAS, "
            "application/vnd.laszip for LAZ, text/plain for XYZ, application/octet-stream "
            "for PLY and PCD).",
        },
        206: {
            "content": BINARY_CONTENT,
            "description": "The byte range that `Range: bytes=a-b` (or `a-`, `-n`) asked "
            "for, with Content-Range; several ranges, or an `If-Range` other than the "
            "result's ETag, get the whole file (200).",
        },
        **problem_responses(*_LOOKUP, "result-not-ready", "job-failed", "range-not-satisfiable"),
    },
)  # fmt: skip
async def get_result(
    job_id: str, request: Request, store: StoreDep, owner: OwnerDep
) -> StreamingResponse:
    """The result of a succeeded job (409 `result-not-ready` before, `job-failed` if failed);
    one byte range of it with `Range` (206), to resume a download."""
    state = _finished_job(store, owner, job_id)
    filename, media_type = result_file(state)
    try:
        return await open_download(
            store.job_dir(job_id) / jobfiles.RESULT,
            filename=filename,
            media_type=media_type,
            request_headers=request.headers,
            job_id=job_id,
        )
    except FileNotFoundError:  # deleted between the lookup and the open, or lost
        raise _gone(store, store.job_dir(job_id) / jobfiles.RESULT, job_id) from None


@router.get(
    "/{job_id}/labels",
    operation_id="getJobLabels",
    summary="Label and removal reason per input point",
    response_model=Labels,
    responses={
        200: {
            "content": {
                NPY_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
            },
            "description": "JSON by default (labels and reasons); a `(n,) uint8` .npy file "
            f"with `format=npy` or an Accept that prefers `{NPY_MEDIA_TYPE}` (by q-value, "
            "then by the more specific range; a tie or an Accept taking neither gets JSON): "
            "the labels, or the reasons with `field=reasons`.",
        },
        **problem_responses(*_LOOKUP, "result-not-ready", "job-failed"),
    },
)
async def get_labels(
    job_id: str,
    request: Request,
    store: StoreDep,
    owner: OwnerDep,
    format: Annotated[
        Literal["json", "npy"] | None,
        Query(description="Force the representation (overrides Accept)."),
    ] = None,
    field: Annotated[
        Literal["labels", "reasons"],
        Query(description="Which array a .npy answer holds (JSON holds both)."),
    ] = "labels",
) -> Response:
    """One label per input point, in input order (0 kept, 1 outlier, 2 invalid), and which
    test removed it (0 none, 1 count test, 2 residual test, 3 invalid)."""
    state = _finished_job(store, owner, job_id)
    job_dir = store.job_dir(job_id)
    # JSON unless asked for npy, or unless Accept prefers npy by its q-values (an Accept
    # that takes neither still gets JSON, the default, rather than a 406).
    wants_npy = format == "npy" or (
        format is None
        and preferred(request.headers.get("accept"), (JSON_MEDIA_TYPE, NPY_MEDIA_TYPE))
        == NPY_MEDIA_TYPE
    )
    if wants_npy:
        name = jobfiles.REASONS if field == "reasons" else jobfiles.LABELS
        download = download_name(state, f".{field}.npy")
        raw = await _read_job_file(store, job_dir / name, job_id)
        _load_npy(raw, job_dir / name, job_id)  # a truncated file is damaged, not a 200
        return Response(
            raw,
            media_type=NPY_MEDIA_TYPE,
            headers={"content-disposition": content_disposition(download)},
        )
    labels_path = job_dir / jobfiles.LABELS
    labels = _load_npy(await _read_job_file(store, labels_path, job_id), labels_path, job_id)
    reasons: list[int] | None = None  # a job finished by a version that did not record them
    if (job_dir / jobfiles.REASONS).exists():
        raw_reasons = await _read_job_file(store, job_dir / jobfiles.REASONS, job_id)
        reasons = _load_npy(raw_reasons, job_dir / jobfiles.REASONS, job_id).tolist()
    body = Labels(
        job_id=job_id,
        count=int(labels.size),
        legend=LABEL_LEGEND,
        labels=labels.tolist(),
        reason_legend=REASON_LEGEND,
        reasons=reasons,
    )
    return Response(body.model_dump_json(), media_type=JSON_MEDIA_TYPE)


async def _read_job_file(store: JobStore, path: Path, job_id: str) -> bytes:
    """A job file's bytes.

    Raises
    ------
    ServiceError
        ``unknown-job`` when the job is gone (deleted between the lookup and the read),
        ``job-damaged`` when its folder is there without this file (:func:`_gone`).
    """
    try:
        return await asyncio.to_thread(path.read_bytes)
    except FileNotFoundError:
        raise _gone(store, path, job_id) from None


def _gone(store: JobStore, path: Path, job_id: str) -> ServiceError:
    """The error for a finished job's output file that is not there: ``unknown-job`` when a
    DELETE won the race (the folder is gone, or being removed: a download racing the DELETE
    met a folder without its result and answered 410 ``job-damaged``, 1 in 3-4 runs of
    test_hostile's race under load), else ``job-damaged``. A succeeded job whose result had
    been removed by hand answered 404 ``unknown-job`` while ``GET /v1/jobs/{id}`` said it
    succeeded."""
    if store.deleting(job_id) or not path.parent.exists():
        return ServiceError("unknown-job", f"no job {job_id!r}", job_id=job_id)
    return ServiceError(
        "job-damaged",
        f"job {job_id!r} finished but its {path.name} is missing; submit the scan again",
        job_id=job_id,
    )


def _load_npy(raw: bytes, path: Path, job_id: str) -> np.ndarray:
    """A job's ``.npy`` output, or ``job-damaged`` when it does not parse (a truncated
    labels.npy made the JSON answer a 500 and the npy answer a 200 with the broken bytes)."""
    try:
        return np.asarray(np.load(io.BytesIO(raw), allow_pickle=False))
    except (ValueError, EOFError, OSError) as exc:
        raise ServiceError(
            "job-damaged",
            f"job {job_id!r} finished but its {path.name} is damaged ({exc}); submit the scan "
            "again",
            job_id=job_id,
        ) from None


@router.delete(
    "/{job_id}",
    operation_id="deleteJob",
    status_code=204,
    summary="Cancel and delete a job",
    responses=problem_responses(*_LOOKUP, "storage-unavailable"),
)
async def delete_job(job_id: str, store: StoreDep, owner: OwnerDep) -> Response:
    """Cancel a queued or running job (its worker process is stopped) and delete its files.
    A finished job's files are deleted."""
    job_id_var.set(job_id)
    await store.delete(owner, job_id)
    return Response(status_code=204)
