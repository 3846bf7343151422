"""The executor seam: the app runs the same on a plain concurrent.futures executor."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from _svc import assert_problem, make_ply, settings_for, upload, wait_finished

from scanclean.core.plyio import read_ply
from scanclean.service.app import create_app
from scanclean.service.executors import Executor
from scanclean.service.executors.futures import FuturesExecutor
from scanclean.service.metrics import Metrics
from scanclean.service.settings import Settings

pytestmark = pytest.mark.anyio


def thread_executor(settings: Settings, _metrics: Metrics) -> Executor:
    return FuturesExecutor(
        ThreadPoolExecutor(settings.workers), workers=settings.workers, queue_size=1
    )


async def test_jobs_run_on_a_thread_pool_executor(tmp_path: Path) -> None:
    app = create_app(settings_for(tmp_path), executor_factory=thread_executor)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://t") as client:
            job = (await client.post("/v1/jobs", files=upload(make_ply()))).json()
            done = await wait_finished(client, job["id"])
            assert done["status"] == "succeeded"
            result = await client.get(f"/v1/jobs/{job['id']}/result")
            assert read_ply(result.content).vertex_count == done["stats"]["counts"]["kept"]
            one_shot = await client.post("/v1/denoise", files=upload(make_ply(seed=1)))
            assert one_shot.status_code == 200
            bad = await client.post("/v1/jobs", files=upload(make_ply()[:-500]))
            failed = await wait_finished(client, bad.json()["id"])
            assert failed["error"]["type"] == "/problems/malformed-ply"
            assert (await client.get("/readyz")).json()["ready"] is True
            assert_problem(await client.get("/v1/jobs/x"), 404, "unknown-job")
