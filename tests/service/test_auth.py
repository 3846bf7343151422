"""API keys: 401 without a valid key, and a key sees only its own jobs."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

import pytest
from _svc import assert_problem, make_ply, running_app, settings_for, upload, wait_finished

pytestmark = pytest.mark.anyio

ALPHA = {"Authorization": "Bearer alpha-key"}
BETA = {"Authorization": "Bearer beta-key"}


async def test_keys_guard_the_job_endpoints(tmp_path: Path) -> None:
    settings = settings_for(tmp_path, api_keys=("alpha-key", "beta-key"))
    async with running_app(settings) as (_app, client):
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic YTpi"}):
            r = await client.post("/v1/jobs", files=upload(make_ply()), headers=headers)
            assert_problem(r, 401, "unauthorized")
            assert r.headers["www-authenticate"].startswith("Bearer")
        assert list((tmp_path / "jobs").iterdir()) == []
        assert_problem(
            await client.post("/v1/denoise", files=upload(make_ply())), 401, "unauthorized"
        )

        r = await client.post("/v1/jobs", files=upload(make_ply()), headers=ALPHA)
        assert r.status_code == 202
        job_id = r.json()["id"]
        client.headers.update(ALPHA)
        await wait_finished(client, job_id)
        for suffix in ("", "/result", "/labels"):
            assert (
                await client.get(f"/v1/jobs/{job_id}{suffix}", headers=ALPHA)
            ).status_code == 200
            other = await client.get(f"/v1/jobs/{job_id}{suffix}", headers=BETA)
            assert assert_problem(other, 404, "unknown-job")["job_id"] == job_id
        assert_problem(await client.delete(f"/v1/jobs/{job_id}", headers=BETA), 404, "unknown-job")
        assert (tmp_path / "jobs" / job_id).exists()
        # the same Idempotency-Key under two keys names two different jobs
        key = {"Idempotency-Key": "k1"}
        a = await client.post("/v1/jobs", files=upload(make_ply(seed=1)), headers=ALPHA | key)
        b = await client.post("/v1/jobs", files=upload(make_ply(seed=1)), headers=BETA | key)
        assert a.status_code == b.status_code == 202
        assert a.json()["id"] != b.json()["id"]
        # operational endpoints stay open
        client.headers.clear()
        assert (await client.get("/healthz")).status_code == 200
        assert (await client.get("/v1/params/schema")).status_code == 200
        assert (await client.delete(f"/v1/jobs/{job_id}", headers=ALPHA)).status_code == 204


async def test_an_expired_job_of_another_key_stays_unknown(tmp_path: Path) -> None:
    settings = settings_for(tmp_path, api_keys=("alpha-key", "beta-key"), job_ttl_s=1.0)
    async with running_app(settings) as (app, client):
        client.headers.update(ALPHA)
        job_id = (await client.post("/v1/jobs", files=upload(make_ply()))).json()["id"]
        await wait_finished(client, job_id)
        await asyncio.sleep(1.1)
        app.state.store.sweep()  # unless the service's own sweeper was first
        assert not (tmp_path / "jobs" / job_id).exists()
        assert_problem(await client.get(f"/v1/jobs/{job_id}"), 410, "job-expired")
        other = await client.get(f"/v1/jobs/{job_id}", headers=BETA)
        assert_problem(other, 404, "unknown-job")


async def test_open_service_warns_at_start(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="scanclean.service"):
        async with running_app(settings_for(tmp_path)) as (_app, client):
            r = await client.post("/v1/jobs", files=upload(make_ply()))
            assert r.status_code == 202  # no key needed
            await wait_finished(client, r.json()["id"])
    assert any("runs open" in rec.getMessage() for rec in caplog.records)


async def test_jobs_of_an_open_service_stay_reachable_once_keys_are_set(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A job submitted while the service ran open is reachable with every key after a restart
    with keys, and the start-up log counts such jobs (it was 404 ``unknown-job`` for every
    key: queued ones ran and all of them held the disk until the TTL, out of anyone's reach);
    a job made with a key stays its own."""
    async with running_app(settings_for(tmp_path)) as (_app, client):
        open_id = (await client.post("/v1/jobs", files=upload(make_ply()))).json()["id"]
        await wait_finished(client, open_id)
    keyed = settings_for(tmp_path, api_keys=("alpha-key", "beta-key"))
    with caplog.at_level(logging.WARNING, logger="scanclean.service"):
        async with running_app(keyed) as (_app, client):
            assert_problem(await client.get(f"/v1/jobs/{open_id}"), 401, "unauthorized")
            for headers in (ALPHA, BETA):
                for suffix in ("", "/result", "/labels"):
                    r = await client.get(f"/v1/jobs/{open_id}{suffix}", headers=headers)
                    assert r.status_code == 200, r.text
            alpha_id = (
                await client.post("/v1/jobs", files=upload(make_ply(seed=2)), headers=ALPHA)
            ).json()["id"]
            client.headers.update(ALPHA)
            await wait_finished(client, alpha_id)
            client.headers.clear()
            other = await client.get(f"/v1/jobs/{alpha_id}", headers=BETA)
            assert_problem(other, 404, "unknown-job")
            assert (await client.delete(f"/v1/jobs/{open_id}", headers=BETA)).status_code == 204
    counts = [rec.__dict__.get("count") for rec in caplog.records if "ran open" in rec.msg]
    assert counts == [1]
    # back to open: the keyed job is not handed to everyone
    async with running_app(settings_for(tmp_path)) as (_app, client):
        assert_problem(await client.get(f"/v1/jobs/{alpha_id}"), 404, "unknown-job")
