"""``POST /v1/denoise``: one call in, the cleaned cloud out."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse

from scanclean.service import jobfiles
from scanclean.service.deps import OwnerDep, StoreDep
from scanclean.service.downloads import open_download
from scanclean.service.errors import ServiceError, problem_response, problem_responses
from scanclean.service.jobfiles import JobStatus
from scanclean.service.logs import job_id_var
from scanclean.service.problems import problem
from scanclean.service.routes.jobs import IdempotencyKey
from scanclean.service.views import (
    BINARY_CONTENT,
    UPLOAD_REQUEST_BODY,
    admit_job_request,
    result_file,
)

router = APIRouter(tags=["denoise"])

_HEADERS: dict[str, Any] = {
    name: {"description": text, "schema": {"type": "string"}}
    for name, text in {
        "Server-Timing": "Per-stage times in ms: upload, queue, large_scale, small_scale, "
        "total (the pipeline).",
        "Scanclean-Job-Id": "Id of the job; labels and stats stay at /v1/jobs/{id} until it "
        "expires.",
        "Scanclean-Counts": "Points per label and reason: input=..;kept=..;outlier=..;invalid=..;"
        "segments=..;count_test=..;residual_test=..",
        "Content-Location": "URL of this result as a job resource.",
        "Link": "The job and its labels (rel=job, rel=labels).",
    }.items()
}


@router.post(
    "/v1/denoise",
    operation_id="denoiseScan",
    summary="Denoise a scan in one call",
    response_class=FileResponse,
    response_model=None,
    openapi_extra=UPLOAD_REQUEST_BODY,
    responses={
        200: {
            "description": "The cleaned cloud, in the input's format unless "
            "params.output.format names another (see GET /v1/jobs/{id}/result).",
            "content": BINARY_CONTENT,
            "headers": _HEADERS,
        },
        **problem_responses(
            "unauthorized", "invalid-request", "invalid-params", "malformed-ply",
            "malformed-scan", "unsupported-format", "format-not-installed", "everything-removed",
            "degenerate-input", "idempotency-key-reused", "idempotency-key-in-use",
            "unsupported-media-type",
            "upload-too-large", "too-many-points", "over-memory-budget", "overloaded",
            "cluster-unavailable", "draining", "insufficient-storage", "storage-unavailable",
            "out-of-memory", "cancelled", "worker-crashed", "timed-out", "request-timeout",
            "job-damaged",
        ),
    },
)  # fmt: skip
async def denoise(
    request: Request,
    store: StoreDep,
    owner: OwnerDep,
    idempotency_key: IdempotencyKey = None,
) -> StreamingResponse | JSONResponse:
    """Same inputs as `POST /v1/jobs`; waits for the job and answers with the cleaned cloud.

    Errors of the job itself (malformed body, degenerate cloud, every point removed, crash,
    timeout) come back as the job's problem document, with its status.
    """
    state, _, upload_ms = await admit_job_request(
        request, store, owner=owner, idempotency_key=idempotency_key
    )
    job_id = state.id
    job_id_var.set(job_id)
    final = await store.wait(job_id)
    if final is not None and final.status is JobStatus.QUEUED:  # stopped by a shutdown
        raise ServiceError(
            "draining",
            f"the service is shutting down; job {job_id} stays queued and runs after the next "
            f"start (GET /v1/jobs/{job_id})",
            job_id=job_id,
            headers={"Retry-After": str(max(1, int(store.settings.shutdown_grace_s)))},
        )
    if final is None or not final.status.finished:
        raise ServiceError(
            "cancelled", f"job {job_id} was cancelled before it finished", job_id=job_id
        )
    links = {
        "Scanclean-Job-Id": job_id,
        "Link": f'</v1/jobs/{job_id}>; rel="job", </v1/jobs/{job_id}/labels>; rel="labels"',
    }
    if final.status is not JobStatus.SUCCEEDED:
        doc = final.error or problem("internal-error", "the job failed without a reason")
        return problem_response({**doc, "instance": request.url.path}, links)
    job_dir = store.job_dir(job_id)
    stats = jobfiles.read_json(job_dir / jobfiles.STATS) or {}
    timings = {"upload": upload_ms}
    if final.started_at is not None:
        timings["queue"] = max(0.0, (final.started_at - final.created_at) * 1000)
    timings.update({k: float(v) for k, v in stats.get("timings_ms", {}).items()})
    counts = stats.get("counts", {})
    filename, media_type = result_file(final)
    headers = {
        **links,
        "Server-Timing": ", ".join(f"{k};dur={v:.1f}" for k, v in timings.items()),
        "Scanclean-Counts": ";".join(f"{k}={int(v)}" for k, v in counts.items()),
        "Content-Location": f"/v1/jobs/{job_id}/result",
    }
    try:
        return await open_download(
            job_dir / jobfiles.RESULT, filename=filename, media_type=media_type, headers=headers
        )
    except FileNotFoundError:  # deleted by a DELETE racing this answer
        raise ServiceError(
            "cancelled", f"job {job_id} was deleted before its result was sent", job_id=job_id
        ) from None
