"""Liveness, readiness and metrics."""

from __future__ import annotations

import asyncio
import shutil

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST

from scanclean.service import jobfiles
from scanclean.service.deps import MetricsDep, SettingsDep, StoreDep
from scanclean.service.models import Health, Readiness
from scanclean.service.settings import Settings

router = APIRouter(tags=["operations"])
_PROM_TYPE = CONTENT_TYPE_LATEST.split(";")[0]


@router.get("/healthz", operation_id="getHealth", summary="Liveness")
async def healthz() -> Health:
    """200 whenever the process serves requests."""
    return Health(status="ok")


@router.get(
    "/readyz",
    operation_id="getReadiness",
    summary="Readiness",
    response_model=Readiness,
    responses={503: {"model": Readiness, "description": "Not ready (see the fields)."}},
)
async def readyz(store: StoreDep, settings: SettingsDep) -> JSONResponse:
    """Ready when at least one worker process is alive, the data disk has headroom and can be
    written, and the service is not draining; 503 with the same body otherwise."""
    stats = store.executor.stats()
    free = (await asyncio.to_thread(shutil.disk_usage, settings.data_dir)).free
    writable = await asyncio.to_thread(_writable, settings)
    ready = stats.alive > 0 and free >= settings.min_free_bytes and writable
    ready = ready and not store.draining
    body = Readiness(
        ready=ready,
        draining=store.draining,
        workers=stats.workers,
        workers_alive=stats.alive,
        queued=stats.queued,
        running=stats.running,
        uploading=store.admission.uploading,
        disk_free_bytes=free,
        min_free_bytes=settings.min_free_bytes,
        data_writable=writable,
    )
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


def _writable(settings: Settings) -> bool:
    """Whether the job and upload folders can be written."""
    folders = (settings.jobs_dir, settings.tmp_dir)
    return all(jobfiles.unwritable_reason(d) is None for d in folders)


@router.get(
    "/metrics",
    operation_id="getMetrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {_PROM_TYPE: {"schema": {"type": "string"}}}}},
)  # fmt: skip
async def metrics(metrics: MetricsDep) -> Response:
    """Requests, jobs by outcome, queue depth, running jobs, stage durations, points
    processed, pool restarts."""
    # rendering takes a while with many series: off the event loop, so /healthz stays fast
    return Response(await asyncio.to_thread(metrics.render), media_type=CONTENT_TYPE_LATEST)
