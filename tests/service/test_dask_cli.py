"""The Dask back end with real processes: ``dask scheduler`` and two ``dask worker`` CLI
processes on loopback, a real ``scanclean serve`` pointed at them, jobs submitted over HTTP;
the Dask worker running a job is killed (SIGKILL) mid-job, and every job must still succeed
(the scheduler re-runs the lost task on the other worker)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from _svc import REPO, make_ply
from test_server import files, free_port, poll, start_server, stop_server

from scanclean.core.plyio import read_ply

distributed = pytest.importorskip("distributed")

pytestmark = pytest.mark.slow

DASK = [str(Path(sys.executable).parent / "dask")]


def spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as out:
        return subprocess.Popen(args, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[tuple[str, dict[str, subprocess.Popen[bytes]]]]:
    """A scheduler and two one-thread workers (no nanny: a killed worker stays dead): its
    address and the processes by name (``scheduler``, ``w0``, ``w1``)."""
    address = f"tcp://127.0.0.1:{free_port()}"
    port = address.rsplit(":", 1)[1]
    scheduler = spawn([*DASK, "scheduler", "--host", "127.0.0.1", "--port", port,
                       "--no-dashboard"], tmp_path / "scheduler.log")  # fmt: skip
    workers = {
        name: spawn([*DASK, "worker", address, "--nthreads", "1", "--no-nanny", "--name", name,
                     "--no-dashboard", "--host", "127.0.0.1"], tmp_path / f"{name}.log")
        for name in ("w0", "w1")
    }  # fmt: skip
    procs = {"scheduler": scheduler, **workers}
    try:
        with distributed.Client(address, timeout=30, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=60)
        yield address, procs
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs.values():
            try:
                proc.wait(3)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def test_jobs_survive_a_killed_dask_worker(
    tmp_path: Path, dask_cluster: tuple[str, dict[str, subprocess.Popen[bytes]]]
) -> None:
    address, workers = dask_cluster
    server = start_server(tmp_path, SCANCLEAN_DASK_SCHEDULER=address)
    try:
        scans = [make_ply(12_000, seed=s, outliers=120, encoding="binary_little_endian")
                 for s in range(3)]  # fmt: skip
        with server.client() as http, distributed.Client(address, set_as_default=False) as dc:
            ids = [http.post("/v1/jobs", files=files(ply)).json()["id"] for ply in scans]
            # Kill the worker that is running a job, while it runs.
            victim = None
            deadline = time.monotonic() + 60
            while victim is None and time.monotonic() < deadline:
                for addr, keys in dc.processing().items():
                    if any(str(k).startswith("scanclean-job-") for k in keys):
                        victim = dc.scheduler_info(n_workers=-1)["workers"][addr]["name"]
                time.sleep(0.05)
            assert victim is not None, "no job ever ran"
            workers[victim].send_signal(signal.SIGKILL)
            workers[victim].wait(10)
            done = [poll(http, job_id, timeout=120) for job_id in ids]
            assert [d["status"] for d in done] == ["succeeded"] * 3, done
            for job_id, ply, body in zip(ids, scans, done, strict=True):
                result = read_ply(http.get(f"/v1/jobs/{job_id}/result").content)
                assert result.vertex_count == body["stats"]["counts"]["kept"] > 11_000
                labels = http.get(f"/v1/jobs/{job_id}/labels").json()["labels"]
                assert len(labels) == read_ply(ply).vertex_count
                assert np.sum(np.asarray(labels) == 0) == result.vertex_count
            ready = http.get("/readyz").json()
            assert ready["workers_alive"] == 1, ready
    finally:
        assert stop_server(server) == 0, server.log.read_text()[-3000:]
    assert [line for line in server.log.read_text().splitlines() if line[:1] != "{"] == []


def test_a_lost_scheduler_is_logged_once_as_json_lines(
    tmp_path: Path, dask_cluster: tuple[str, dict[str, subprocess.Popen[bytes]]]
) -> None:
    """distributed's own complaint ("Failed to reconnect to scheduler") was a plain-text line
    in the JSON-lines log, and the service's "unreachable" came once per second."""
    address, procs = dask_cluster
    server = start_server(tmp_path, SCANCLEAN_DASK_SCHEDULER=address)
    try:
        with server.client() as http:
            procs["scheduler"].send_signal(signal.SIGKILL)
            procs["scheduler"].wait(10)
            deadline = time.monotonic() + 60
            while "unreachable" not in server.log.read_text():
                assert time.monotonic() < deadline, server.log.read_text()[-3000:]
                time.sleep(0.2)
            time.sleep(5)  # several more looks at the scheduler
            assert http.get("/readyz").status_code == 503
    finally:
        assert stop_server(server) == 0, server.log.read_text()[-3000:]
    lines = server.log.read_text().splitlines()
    assert [line for line in lines if line[:1] != "{"] == []
    records = [json.loads(line) for line in lines]
    assert any(r["logger"].startswith("distributed") for r in records)
    assert sum("unreachable" in r["msg"] for r in records) == 1
