"""The Dask back end on a real loopback cluster (``LocalCluster(processes=True)``): jobs run
and match the local library, a big scan is tiled over the workers, cancel and timeout end a
job, an unreachable scheduler makes /readyz fail, and the tile map equals a serial run."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from _svc import assert_problem, make_ply, running_app, settings_for, upload, wait_finished

from scanclean.cli import main
from scanclean.core.pipeline import denoise
from scanclean.core.plyio import read_ply
from scanclean.core.synthetic import make_scan
from scanclean.core.tiling import plan_tiles, run_tiles
from scanclean.service import jobfiles

distributed = pytest.importorskip("distributed")
from scanclean.service.executors.dask import dask_tile_map  # noqa: E402

pytestmark = pytest.mark.anyio


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """Two one-thread worker processes on loopback; yields the scheduler address. The
    scheduler's HTTP server (its /metrics, even without a dashboard) takes a free port: the
    default 8787 may be another test run's."""
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
    ) as local:  # fmt: skip
        yield local.scheduler_address


def big_ply(n: int, seed: int) -> bytes:
    return make_ply(n, seed=seed, outliers=n // 100, encoding="binary_little_endian")


async def test_jobs_run_on_the_cluster_and_match_the_library(cluster: str, tmp_path: Path) -> None:
    settings = settings_for(tmp_path, dask_scheduler=cluster)
    async with running_app(settings) as (_, client):
        ready = (await client.get("/readyz")).json()
        assert ready["ready"] is True
        assert ready["workers_alive"] == 2
        ply = make_ply(800, seed=3)
        job = (await client.post("/v1/jobs", files=upload(ply))).json()
        done = await wait_finished(client, job["id"])
        assert done["status"] == "succeeded", done
        assert done["stats"]["counts"]["kept"] > 700
        result = read_ply((await client.get(f"/v1/jobs/{job['id']}/result")).content)
        local = denoise(read_ply(ply).points())
        assert result.vertex_count == local.counts["kept"]
        assert np.allclose(result.points(), local.points, atol=1e-6)
        bad = (await client.post("/v1/jobs", files=upload(ply[:-300]))).json()
        failed = await wait_finished(client, bad["id"])
        assert failed["error"]["type"] == "/problems/malformed-ply"
        text = (await client.get("/metrics")).text
        assert 'scanclean_backend_info{address="' + cluster + '",backend="dask"} 1.0' in text
        assert 'scanclean_dask_jobs_total{outcome="succeeded"} 1.0' in text
        assert "scanclean_dask_workers 2.0" in text


async def test_a_big_scan_is_tiled_over_the_workers(cluster: str, tmp_path: Path) -> None:
    # 120 MiB is below the estimate for 40k points at their own k (131 MiB at k = 24,
    # service.budget), so the job runs in tiles of ~13k.
    ply = big_ply(40_000, seed=4)
    settings = settings_for(
        tmp_path, dask_scheduler=cluster, memory_budget_bytes=120 * 2**20, max_upload_bytes=10**7,
        max_points=10**5,
    )  # fmt: skip
    async with running_app(settings) as (_, client):
        job = (await client.post("/v1/jobs", files=upload(ply))).json()
        seen = set()
        for _ in range(6000):  # the progress moves with the tiles
            done = (await client.get(f"/v1/jobs/{job['id']}")).json()
            seen.add((done["progress"]["stage"], done["progress"]["fraction"]))
            if done["status"] in ("succeeded", "failed"):
                break
            # Often: a step between two tiles lasts one tile's run (~0.3 s at 11k points).
            await asyncio.sleep(0.02)
        assert done["status"] == "succeeded", done
        assert done["stats"]["counts"]["tiles"] >= 2
        tiles = {fraction for stage, fraction in seen if stage in ("large_scale", "small_scale")}
        assert tiles - {0.0, 1.0}, seen  # at least one tile reported between start and end
        assert done["stats"]["counts"]["kept"] > 0
        stats = jobfiles.read_json(settings.jobs_dir / job["id"] / jobfiles.STATS)
        assert stats["counts"]["tiles"] >= 2
        untiled = denoise(read_ply(ply).points())
        labels = await client.get(
            f"/v1/jobs/{job['id']}/labels", headers={"Accept": "application/json"}
        )
        assert np.mean(np.asarray(labels.json()["labels"]) == untiled.labels) >= 0.999


async def test_every_format_runs_on_the_cluster_with_the_local_pools_files(
    cluster: str, tmp_path: Path
) -> None:
    # The job task runs the local pool's own job code: an XYZ scan comes back as XYZ, with
    # the reasons of every removed point, and the progress moves while it runs.
    from scanclean.core.formats import read_cloud

    # 20k points: the run lasts several of the service's 0.2 s looks at its progress.
    pts = read_ply(make_ply(20_000, seed=7, outliers=200)).points()
    text = "\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts).encode()
    settings = settings_for(tmp_path, dask_scheduler=cluster)
    async with running_app(settings) as (_, client):
        job = (await client.post("/v1/jobs", files=upload(text, name="scan.xyz"))).json()
        assert "id" in job, job
        seen = set()
        for _ in range(600):
            body = (await client.get(f"/v1/jobs/{job['id']}")).json()
            seen.add((body["progress"]["stage"], body["progress"]["fraction"]))
            if body["status"] in ("succeeded", "failed"):
                break
            await asyncio.sleep(0.05)
        assert body["status"] == "succeeded", body
        assert body["input"]["format"] == "xyz"
        counts = body["stats"]["counts"]
        assert counts["input"] == 20_200
        result = await client.get(f"/v1/jobs/{job['id']}/result")
        assert result.headers["content-type"].startswith("text/plain")
        assert read_cloud(result.content).vertex_count == counts["kept"]
        doc = (await client.get(f"/v1/jobs/{job['id']}/labels")).json()
        reasons = np.asarray(doc["reasons"])
        assert np.count_nonzero(reasons == 1) == counts["count_test"]
        assert np.count_nonzero(reasons == 2) == counts["residual_test"]
        assert (settings.jobs_dir / job["id"] / jobfiles.REASONS).exists()
        stats = jobfiles.read_json(settings.jobs_dir / job["id"] / jobfiles.STATS)
        assert stats["backend"] == "dask"
        running = {stage for stage, _ in seen} - {"queued", "starting", "done"}
        assert running, seen


async def test_cancel_and_timeout(cluster: str, tmp_path: Path) -> None:
    # 60k points take seconds even on a warm worker; the limit is a small fraction of that.
    ply = big_ply(60_000, seed=5)
    settings = settings_for(
        tmp_path, dask_scheduler=cluster, job_timeout_s=0.15, max_upload_bytes=10**7,
        max_points=10**5,
    )  # fmt: skip
    async with running_app(settings) as (app, client):
        slow = (await client.post("/v1/jobs", files=upload(ply))).json()
        failed = await wait_finished(client, slow["id"])
        assert failed["status"] == "failed"
        assert failed["error"]["type"] == "/problems/timed-out"
        doomed = (await client.post("/v1/jobs", files=upload(ply))).json()
        assert (await client.delete(f"/v1/jobs/{doomed['id']}")).status_code in (202, 204)
        executor = app.state.store.executor
        for _ in range(50):  # the supervisor notices within a poll and releases the task
            if executor.stats().queued + executor.stats().running == 0:
                break
            await asyncio.sleep(0.1)
        assert executor.stats().running == 0
        assert_problem(await client.get(f"/v1/jobs/{doomed['id']}"), 404, "unknown-job")


async def test_an_unreachable_scheduler_is_not_ready(tmp_path: Path) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    async with running_app(settings_for(tmp_path, dask_scheduler=address)) as (_, client):
        ready = await client.get("/readyz")
        assert ready.status_code == 503
        assert ready.json()["workers_alive"] == 0
        refused = await client.post("/v1/jobs", files=upload(make_ply()))
        assert_problem(refused, 503, "cluster-unavailable")


def test_tiles_on_the_cluster_equal_a_serial_run(cluster: str, rng: np.random.Generator) -> None:
    points = make_scan("sphere", 5_000, noise=0.002, outliers=0.01, rng=rng).points
    plan = plan_tiles(points, tile_points=1_500)
    with distributed.Client(cluster, set_as_default=False) as client:
        remote = run_tiles(points, plan, dask_tile_map(client))
    serial = run_tiles(points, plan)
    assert remote.counts == serial.counts
    assert np.array_equal(remote.labels, serial.labels)
    assert np.array_equal(remote.points, serial.points)
    assert np.array_equal(remote.segments, serial.segments)


def test_cli_runs_the_tiles_of_one_file_on_the_cluster(
    cluster: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "big.ply"
    source.write_bytes(big_ply(6_000, seed=6))
    args = ["denoise", str(source), "-q", "--tile-points", "2000"]
    assert main([*args, "-o", str(tmp_path / "dask.ply"), "--dask", cluster]) == 0
    assert main([*args, "-o", str(tmp_path / "here.ply")]) == 0
    remote, local = read_ply(tmp_path / "dask.ply"), read_ply(tmp_path / "here.ply")
    assert np.array_equal(remote.points(), local.points())
    refused = main([*args, "-o", str(tmp_path / "x.ply"), "--dask", "tcp://127.0.0.1:9"])
    assert refused == 2
    assert "unreachable" in capsys.readouterr().err


def _loopback_cluster(port: int) -> distributed.LocalCluster:
    return distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
        scheduler_port=port, dashboard_address="127.0.0.1:0",
    )  # fmt: skip


async def _ready_becomes(client: httpx.AsyncClient, status: int, within_s: float) -> None:
    deadline = asyncio.get_running_loop().time() + within_s
    while (await client.get("/readyz")).status_code != status:
        assert asyncio.get_running_loop().time() < deadline, f"/readyz never {status}"
        await asyncio.sleep(0.2)


async def test_the_service_comes_back_when_its_scheduler_does(tmp_path: Path) -> None:
    """A scheduler that stops and starts again on its address: the service is unready while
    it is gone and ready again, running jobs, once it is back. Its Dask client closes itself
    after failing to reconnect, and the service kept that closed client: unready for good
    (seen for minutes) until the service itself was restarted."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    first = await asyncio.to_thread(_loopback_cluster, port)
    settings = settings_for(tmp_path, dask_scheduler=first.scheduler_address)
    async with running_app(settings) as (_, client):
        await _ready_becomes(client, 200, 30)
        await asyncio.to_thread(first.close)
        await _ready_becomes(client, 503, 30)
        second = await asyncio.to_thread(_loopback_cluster, port)
        try:
            await _ready_becomes(client, 200, 60)
            job = (await client.post("/v1/jobs", files=upload(make_ply(2000)))).json()
            assert (await wait_finished(client, job["id"]))["status"] == "succeeded"
        finally:
            await asyncio.to_thread(second.close)


async def test_a_lost_cluster_is_named_to_its_running_job_and_to_new_ones(tmp_path: Path) -> None:
    """The scheduler goes away while a job runs: that job fails ``cluster-unavailable`` and a
    new one is refused with it, nothing kept (both were ``worker-crashed`` and ``overloaded``,
    "the queue is full")."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    first = await asyncio.to_thread(_loopback_cluster, port)
    settings = settings_for(
        tmp_path, dask_scheduler=first.scheduler_address, max_upload_bytes=10**7,
        max_points=10**6,
    )  # fmt: skip
    try:
        async with running_app(settings) as (_, client):
            await _ready_becomes(client, 200, 30)
            job = (await client.post("/v1/jobs", files=upload(big_ply(200_000, seed=8)))).json()
            while (await client.get(f"/v1/jobs/{job['id']}")).json()["status"] != "running":
                await asyncio.sleep(0.05)
            await asyncio.to_thread(first.close)
            lost = await wait_finished(client, job["id"])
            assert lost["status"] == "failed"
            assert lost["error"]["type"] == "/problems/cluster-unavailable", lost["error"]
            await _ready_becomes(client, 503, 30)
            refused = await client.post("/v1/jobs", files=upload(make_ply()))
            body = assert_problem(refused, 503, "cluster-unavailable")
            assert "unreachable" in body["detail"] or "no workers" in body["detail"]
            assert refused.headers["retry-after"]
            assert [p.name for p in (tmp_path / "jobs").iterdir()] == [job["id"]]
    finally:
        await asyncio.to_thread(first.close)


async def test_a_job_waiting_for_a_worker_thread_is_queued(cluster: str, tmp_path: Path) -> None:
    """Two worker threads, three jobs: the third shows ``queued`` until a thread takes it (it
    showed ``running``, with progress ``starting``, while its task waited)."""
    settings = settings_for(
        tmp_path, dask_scheduler=cluster, max_upload_bytes=10**7, max_points=10**5
    )
    async with running_app(settings) as (_, client):
        ids = [
            (await client.post("/v1/jobs", files=upload(big_ply(60_000, seed=s)))).json()["id"]
            for s in range(3)
        ]
        seen: set[tuple[str, ...]] = set()
        while True:
            states = [(await client.get(f"/v1/jobs/{i}")).json()["status"] for i in ids]
            seen.add(tuple(sorted(states)))
            if all(s in ("succeeded", "failed") for s in states):
                break
            await asyncio.sleep(0.05)
        assert ("queued", "running", "running") in seen, seen
        for job_id in ids:
            done = (await client.get(f"/v1/jobs/{job_id}")).json()
            assert done["status"] == "succeeded"
            assert done["created_at"] <= done["started_at"] <= done["finished_at"]
