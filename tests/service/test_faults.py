"""Timeouts, back-pressure, cancellation and worker crashes (in process, real worker pool)."""

from __future__ import annotations

import asyncio
import os
import time
from pathlib import Path

import httpx
import pytest
from _svc import assert_problem, make_ply, running_app, settings_for, upload, wait_finished

from scanclean.service import jobfiles

pytestmark = pytest.mark.anyio


def metric(text: str, name: str) -> float:
    """Value of the sample ``name`` (with its labels) in a Prometheus exposition."""
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    raise AssertionError(f"no sample {name}")


async def wait_status(client: httpx.AsyncClient, job_id: str, status: str) -> None:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if (await client.get(f"/v1/jobs/{job_id}")).json()["status"] == status:
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"job {job_id} never became {status}")


def pid_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


async def test_hung_job_times_out_and_queue_refuses_overflow(tmp_path: Path) -> None:
    settings = settings_for(tmp_path, test_fault="hang-worker", job_timeout_s=2.0, queue_size=1)
    async with running_app(settings) as (_app, client):
        first = (await client.post("/v1/jobs", files=upload(make_ply(seed=1)))).json()["id"]
        await wait_status(client, first, "running")
        r = await client.get(f"/v1/jobs/{first}/result")
        assert_problem(r, 409, "result-not-ready")
        assert r.headers["retry-after"] == "1"
        deadline = time.monotonic() + 10
        while (running := (await client.get(f"/v1/jobs/{first}")).json())["progress"][
            "stage"
        ] == "starting":  # running, before the first progress report
            assert time.monotonic() < deadline
            await asyncio.sleep(0.05)
        assert running["progress"]["stage"] in ("scale", "large_scale", "small_scale")
        assert 0 <= running["progress"]["fraction"] <= 1
        assert running["started_at"] is not None

        second = await client.post("/v1/jobs", files=upload(make_ply(seed=2)))
        assert second.status_code == 202  # fills the queue (1 running + 1 waiting)
        third = await client.post("/v1/jobs", files=upload(make_ply(seed=3)))
        assert_problem(third, 503, "overloaded")
        assert int(third.headers["retry-after"]) >= 1
        assert len(list((tmp_path / "jobs").iterdir())) == 2

        done = await wait_finished(client, first)
        assert done["status"] == "failed"
        assert done["error"]["type"] == "/problems/timed-out"
        assert done["error"]["job_id"] == first
        assert "2 s" in done["error"]["detail"]
        assert_problem(await client.get(f"/v1/jobs/{first}/result"), 409, "job-failed")
        assert (await client.delete(f"/v1/jobs/{second.json()['id']}")).status_code == 204
        text = (await client.get("/metrics")).text
        assert metric(text, 'scanclean_pool_restarts_total{reason="timed-out"}') == 1
        assert metric(text, 'scanclean_jobs_total{outcome="timed_out"}') == 1
        assert metric(text, 'scanclean_jobs_rejected_total{reason="queue-full"}') == 1


async def test_delete_kills_the_running_worker(tmp_path: Path) -> None:
    async with running_app(settings_for(tmp_path, test_fault="hang-worker")) as (_app, client):
        job_id = (await client.post("/v1/jobs", files=upload(make_ply()))).json()["id"]
        await wait_status(client, job_id, "running")
        state = jobfiles.read_state(tmp_path / "jobs" / job_id)
        assert state is not None
        assert state.worker_pid is not None
        assert not pid_gone(state.worker_pid)
        t0 = time.monotonic()
        assert (await client.delete(f"/v1/jobs/{job_id}")).status_code == 204
        assert time.monotonic() - t0 < 2.0
        assert pid_gone(state.worker_pid)
        assert not (tmp_path / "jobs" / job_id).exists()
        assert_problem(await client.get(f"/v1/jobs/{job_id}"), 404, "unknown-job")
        text = (await client.get("/metrics")).text
        assert metric(text, 'scanclean_pool_restarts_total{reason="cancelled"}') == 1


async def test_crashing_worker_fails_the_job_and_the_pool_recovers(tmp_path: Path) -> None:
    async with running_app(settings_for(tmp_path, test_fault="crash-worker")) as (_app, client):
        job_id = (await client.post("/v1/jobs", files=upload(make_ply()))).json()["id"]
        job = await wait_finished(client, job_id)
        assert job["status"] == "failed"
        assert job["error"]["type"] == "/problems/worker-crashed"
        assert job["error"]["exit_code"] == 70
        assert "exit code 70" in job["error"]["detail"]
        r = await client.post("/v1/denoise", files=upload(make_ply(seed=4)))
        body = assert_problem(r, 502, "worker-crashed")
        assert body["job_id"] == r.headers["scanclean-job-id"]
        text = (await client.get("/metrics")).text
        assert metric(text, 'scanclean_pool_restarts_total{reason="crashed"}') == 2
        assert metric(text, 'scanclean_jobs_total{outcome="crashed"}') == 2
        deadline = time.monotonic() + 10
        while (await client.get("/readyz")).json()["workers_alive"] != 1:
            assert time.monotonic() < deadline
            await asyncio.sleep(0.05)


async def test_one_shot_answers_cancelled_when_its_job_is_deleted(tmp_path: Path) -> None:
    async with running_app(settings_for(tmp_path, test_fault="hang-worker")) as (_app, client):
        waiting = asyncio.create_task(client.post("/v1/denoise", files=upload(make_ply())))
        deadline = time.monotonic() + 20
        while not list((tmp_path / "jobs").iterdir()):
            assert time.monotonic() < deadline
            await asyncio.sleep(0.05)
        job_id = next((tmp_path / "jobs").iterdir()).name
        await wait_status(client, job_id, "running")
        assert (await client.delete(f"/v1/jobs/{job_id}")).status_code == 204
        body = assert_problem(await asyncio.wait_for(waiting, 10), 409, "cancelled")
        assert body["job_id"] == job_id
