"""Start-up recovery, TTL expiry, draining, graceful shutdown, half-received uploads."""

from __future__ import annotations

import asyncio
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from _svc import assert_problem, make_ply, running_app, settings_for, upload, wait_finished

from scanclean.service import jobfiles
from scanclean.service.app import create_app
from scanclean.service.jobfiles import JobState, JobStatus
from scanclean.service.jobs import new_job_id

pytestmark = pytest.mark.anyio


def plant_job(data_dir: Path, status: JobStatus, *, ply: bytes | None = None) -> str:
    job_id = new_job_id()
    job_dir = data_dir / "jobs" / job_id
    job_dir.mkdir(parents=True)
    (job_dir / jobfiles.INPUT).write_bytes(ply or make_ply())
    (job_dir / jobfiles.PARAMS).write_text("{}")
    jobfiles.write_state(
        job_dir, JobState(id=job_id, owner="", status=status, created_at=time.time() - 5)
    )
    return job_id


async def test_restart_fails_running_requeues_queued_and_cleans_debris(tmp_path: Path) -> None:
    was_running = plant_job(tmp_path, JobStatus.RUNNING)
    was_queued = plant_job(tmp_path, JobStatus.QUEUED)
    (tmp_path / "jobs" / "half-admitted").mkdir()
    (tmp_path / "tmp" / "half-upload").mkdir(parents=True)
    async with running_app(settings_for(tmp_path)) as (_app, client):
        failed = (await client.get(f"/v1/jobs/{was_running}")).json()
        assert failed["status"] == "failed"
        assert failed["error"]["type"] == "/problems/server-restarted"
        resumed = await wait_finished(client, was_queued)
        assert resumed["status"] == "succeeded"
        assert not (tmp_path / "jobs" / "half-admitted").exists()
        assert list((tmp_path / "tmp").iterdir()) == []


async def test_a_recorded_error_that_does_not_validate_still_reads(tmp_path: Path) -> None:
    """A job error whose extra members do not validate (another version wrote it) was a 500
    on every GET of its job; now its standard members show."""
    job_id = plant_job(tmp_path, JobStatus.FAILED)
    state = jobfiles.read_state(tmp_path / "jobs" / job_id)
    assert state is not None
    error = {"type": "/problems/invalid-params", "title": "Invalid params", "status": 422,
             "detail": "invalid params: x", "errors": [{"field": "x"}]}  # fmt: skip
    done = {"error": error, "finished_at": time.time()}
    jobfiles.write_state(tmp_path / "jobs" / job_id, state.model_copy(update=done))
    async with running_app(settings_for(tmp_path)) as (_app, client):
        r = await client.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 200, r.text
        assert r.json()["error"]["type"] == "/problems/invalid-params"
        assert r.json()["error"]["detail"] == "invalid params: x"


async def test_finished_jobs_expire_after_ttl(tmp_path: Path) -> None:
    async with running_app(settings_for(tmp_path, job_ttl_s=1.0)) as (_app, client):
        job_id = (await client.post("/v1/jobs", files=upload(make_ply()))).json()["id"]
        await wait_finished(client, job_id)
        deadline = time.monotonic() + 10
        while (tmp_path / "jobs" / job_id).exists():  # the sweeper deletes the folder
            assert time.monotonic() < deadline, "job folder not swept"
            await asyncio.sleep(0.1)
        body = assert_problem(await client.get(f"/v1/jobs/{job_id}"), 410, "job-expired")
        assert body["job_id"] == job_id
        assert "TTL of 1 s" in body["detail"]
        assert_problem(await client.get(f"/v1/jobs/{job_id}/result"), 410, "job-expired")
    # After a restart too, for one more TTL; then the job is unknown.
    async with running_app(settings_for(tmp_path, job_ttl_s=60.0)) as (app, client):
        assert_problem(await client.get(f"/v1/jobs/{job_id}"), 410, "job-expired")
        record = tmp_path / "expired" / job_id
        os.utime(record, (time.time() - 61, time.time() - 61))
        app.state.store.sweep()
        assert not record.exists()
        assert_problem(await client.get(f"/v1/jobs/{job_id}"), 404, "unknown-job")


async def test_draining_refuses_new_jobs_and_is_not_ready(tmp_path: Path) -> None:
    async with running_app(settings_for(tmp_path)) as (app, client):
        app.state.store.begin_drain()
        r = await client.post("/v1/jobs", files=upload(make_ply()))
        assert_problem(r, 503, "draining")
        assert r.headers["retry-after"]
        ready = await client.get("/readyz")
        assert ready.status_code == 503
        assert ready.json()["draining"] is True
        assert ready.json()["ready"] is False
        assert list((tmp_path / "jobs").iterdir()) == []


async def test_a_draining_server_replays_an_admitted_job_to_its_retry(tmp_path: Path) -> None:
    """A station whose answer was lost during a shutdown retries with its Idempotency-Key and
    learns its job (it was 503 ``draining``, as for a new job)."""
    async with running_app(settings_for(tmp_path)) as (app, client):
        ply, key = make_ply(seed=3), {"Idempotency-Key": "station-1-scan-9"}
        first = await client.post("/v1/jobs", files=upload(ply), headers=key)
        assert first.status_code == 202
        await wait_finished(client, first.json()["id"])
        app.state.store.begin_drain()
        again = await client.post("/v1/jobs", files=upload(ply), headers=key)
        assert again.status_code == 202, again.text
        assert again.json()["id"] == first.json()["id"]
        assert again.headers["idempotent-replayed"] == "true"
        other = {"Idempotency-Key": "station-1-scan-10"}
        refused = await client.post("/v1/jobs", files=upload(ply), headers=other)
        assert_problem(refused, 503, "draining")
        assert len(list((tmp_path / "jobs").iterdir())) == 1


async def test_shutdown_requeues_running_jobs_after_grace_and_keeps_queued(tmp_path: Path) -> None:
    settings = settings_for(tmp_path, test_fault="hang-worker", shutdown_grace_s=0.5)
    async with running_app(settings) as (_app, client):
        running = (await client.post("/v1/jobs", files=upload(make_ply(seed=1)))).json()["id"]
        queued = (await client.post("/v1/jobs", files=upload(make_ply(seed=2)))).json()["id"]
        deadline = time.monotonic() + 20
        while (await client.get(f"/v1/jobs/{running}")).json()["status"] != "running":
            assert time.monotonic() < deadline
            await asyncio.sleep(0.05)
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 10
    stopped = jobfiles.read_state(tmp_path / "jobs" / running)
    assert stopped is not None
    assert stopped.status is JobStatus.QUEUED  # stopped by the shutdown: runs at the next start
    assert (stopped.error, stopped.started_at, stopped.worker_pid) == (None, None, None)
    kept = jobfiles.read_state(tmp_path / "jobs" / queued)
    assert kept is not None
    assert kept.status is JobStatus.QUEUED
    async with running_app(settings_for(tmp_path)) as (_app, client):  # nothing was lost
        for job_id in (running, queued):
            assert (await wait_finished(client, job_id))["status"] == "succeeded"


def _post_scope(boundary: str) -> dict[str, Any]:
    """The ASGI scope of a multipart ``POST /v1/jobs``."""
    return {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/v1/jobs",
        "raw_path": b"/v1/jobs",
        "query_string": b"",
        "root_path": "",
        "headers": [(b"content-type", f"multipart/form-data; boundary={boundary}".encode())],
        "client": ("127.0.0.1", 1),
        "server": ("test", 80),
    }


async def test_half_received_upload_leaves_nothing(tmp_path: Path) -> None:
    settings = settings_for(tmp_path)
    app = create_app(settings)
    boundary = "zz"
    part = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="scan"; filename="a.ply"\r\n\r\n'
    ).encode() + make_ply()[:5000]
    messages: list[dict[str, Any]] = [
        {"type": "http.request", "body": part, "more_body": True},
        {"type": "http.disconnect"},
    ]
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    async with app.router.lifespan_context(app):
        await app(_post_scope(boundary), receive, send)
    assert sent[0]["status"] == 422
    assert list((tmp_path / "jobs").iterdir()) == []
    assert list((tmp_path / "tmp").iterdir()) == []


async def test_a_second_app_on_the_same_data_folder_does_not_start(tmp_path: Path) -> None:
    """One server per data folder: a second app's start-up stops before it touches the
    folder. Without the hold it took the first one's running job for one left by a crash
    (failed, `server-restarted`), queued its queued job a second time and deleted its
    half-received uploads."""
    was_queued = plant_job(tmp_path, JobStatus.QUEUED, ply=make_ply(10_000))
    async with running_app(settings_for(tmp_path)) as (_app, client):
        (tmp_path / "tmp" / "upload-in-progress").write_bytes(b"ply\n")
        second = create_app(settings_for(tmp_path))
        with pytest.raises(jobfiles.DataDirInUseError, match="one server per data folder"):
            async with second.router.lifespan_context(second):
                pass
        assert (tmp_path / "tmp" / "upload-in-progress").exists()
        done = await wait_finished(client, was_queued)
        assert done["status"] == "succeeded", done["error"]
    async with running_app(settings_for(tmp_path)) as (_app, client):  # released at the stop
        assert (await client.get(f"/v1/jobs/{was_queued}")).json()["status"] == "succeeded"


async def test_an_upload_in_progress_when_the_drain_begins_is_answered_at_once(
    tmp_path: Path,
) -> None:
    """An upload for a new job cannot be admitted once the drain has begun. It was read on
    to its end for a 503 (and one still arriving when uvicorn's shutdown timed out got
    uvicorn's plain-text 500); now the drain's start answers it 503 draining, with
    Connection: close (the rest is not read) and its folder removed."""
    app = create_app(settings_for(tmp_path))
    boundary = "zz"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="scan"; filename="a.ply"\r\n\r\n'
    ).encode() + make_ply()[:5000]
    chunks = 0

    async def receive() -> dict[str, Any]:  # a body that keeps coming, slowly
        nonlocal chunks
        chunks += 1
        await asyncio.sleep(0 if chunks == 1 else 0.05)
        return {
            "type": "http.request",
            "body": head if chunks == 1 else b"0 0 0\n",
            "more_body": True,
        }

    sent: list[dict[str, Any]] = []

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    async with app.router.lifespan_context(app):
        threading.Timer(0.3, app.state.store.begin_drain).start()  # as from a signal
        t0 = time.monotonic()
        await asyncio.wait_for(app(_post_scope(boundary), receive, send), 10)
        took = time.monotonic() - t0
    assert sent[0]["status"] == 503
    headers = dict(sent[0]["headers"])
    assert headers[b"content-type"] == b"application/problem+json"
    assert headers[b"connection"] == b"close"
    assert int(headers[b"retry-after"]) >= 1
    doc = json.loads(sent[1]["body"])
    assert doc["type"] == "/problems/draining"
    assert "the upload was stopped after" in doc["detail"]
    assert took < 2
    assert list((tmp_path / "jobs").iterdir()) == []
    assert list((tmp_path / "tmp").iterdir()) == []
