"""Integration: a real server (``python -m scanclean serve``, uvicorn, 2 worker processes) on a free
loopback port, driven over HTTP with the raw Stanford bunny scans."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from _svc import REPO, SCANS, make_ply

from scanclean.core.plyio import read_ply
from scanclean.service import jobfiles

pytestmark = pytest.mark.slow

BUNNY = SCANS / "bun045.ply"


@dataclass
class Server:
    url: str
    data_dir: Path
    proc: subprocess.Popen[bytes]
    log: Path

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=60, **kwargs)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


#: The default command: the service's own entry point (``scanclean serve`` calls the same).
MODULE = [sys.executable, "-m", "scanclean", "serve"]
#: The console script.
SCRIPT = [str(Path(sys.executable).parent / "scanclean"), "serve"]


def start_server(tmp: Path, command: list[str] = MODULE, *extra: str, **env: str) -> Server:
    port = free_port()
    data_dir = tmp / "data"
    log = tmp / "server.log"
    environ = os.environ | {
        "SCANCLEAN_DATA_DIR": str(data_dir),
        "SCANCLEAN_WORKERS": "2",
        "SCANCLEAN_QUEUE_SIZE": "4",
        "SCANCLEAN_SHUTDOWN_GRACE_S": "30",
    } | env  # fmt: skip
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [*command, "--host", "127.0.0.1", "--port", str(port), *extra],
            env=environ,
            cwd=REPO,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    server = Server(f"http://127.0.0.1:{port}", data_dir, proc, log)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert proc.poll() is None, log.read_text()
        try:
            if httpx.get(server.url + "/readyz", timeout=2).status_code == 200:
                return server
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise AssertionError("server did not become ready:\n" + log.read_text())


#: A graceful stop on SIGTERM exits 0 (service.cli keeps uvicorn's re-raised signal from
#: turning it into -15).
CLEAN_EXIT = (0,)


def wait_exit(server: Server) -> int:
    """The server process's exit status, within 60 s (else it is killed and this raises)."""
    try:
        return server.proc.wait(60)
    except subprocess.TimeoutExpired:
        server.proc.kill()
        raise


def stop_server(server: Server) -> int:
    server.proc.send_signal(signal.SIGTERM)
    return wait_exit(server)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_server(tmp_path_factory.mktemp("server"))
    yield srv
    assert stop_server(srv) in CLEAN_EXIT, srv.log.read_text()[-3000:]
    assert '"service stopped"' in srv.log.read_text()


def files(ply: bytes, name: str = "scan.ply") -> dict[str, Any]:
    return {"scan": (name, ply, "application/octet-stream")}


def poll(client: httpx.Client, job_id: str, timeout: float = 120) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        body: dict[str, Any] = client.get(f"/v1/jobs/{job_id}").json()
        if body["status"] in ("succeeded", "failed", "cancelled"):
            return body
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish")


def wait_running_pid(server: Server, client: httpx.Client, job_id: str) -> int:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if client.get(f"/v1/jobs/{job_id}").json()["status"] == "running":
            state = jobfiles.read_state(server.data_dir / "jobs" / job_id)
            assert state is not None
            assert state.worker_pid is not None
            return state.worker_pid
        time.sleep(0.05)
    raise AssertionError("job never ran")


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); count it as gone
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split(") ")[-1][:1] != "Z"


def test_bunny_scan_end_to_end(server: Server) -> None:
    raw = BUNNY.read_bytes()
    source = read_ply(raw)
    with server.client() as client:
        r = client.post("/v1/jobs", files=files(raw, "bun045.ply"))
        assert r.status_code == 202, r.text
        assert r.json()["input"]["points"] == source.vertex_count == 40097
        job = poll(client, r.json()["id"])
        assert job["status"] == "succeeded", job
        counts = job["stats"]["counts"]
        assert counts["input"] == source.vertex_count
        assert 0 < counts["outlier"] < counts["kept"]

        result = read_ply(client.get(job["links"]["result"]).content)
        assert result.vertex_count == counts["kept"]
        assert result.encoding == source.encoding
        assert set(source.vertex_property_names) <= set(result.vertex_property_names)
        assert [e.name for e in result.elements] == [e.name for e in source.elements]
        idx = result.vertex_property("scalar_source_index")
        for name in source.vertex_property_names:
            if name not in "xyz":  # every other vertex property is carried over unchanged
                np.testing.assert_array_equal(
                    result.vertex_property(name), source.vertex_property(name)[idx]
                )
        moved = np.linalg.norm(result.points() - source.points()[idx], axis=1)
        assert np.median(moved) < 0.001  # denoising moves points by a fraction of a mm

        labels = client.get(job["links"]["labels"]).json()
        assert labels["count"] == source.vertex_count
        arr = np.asarray(labels["labels"])
        np.testing.assert_array_equal(np.flatnonzero(arr == 0), np.sort(idx))
        assert int((arr == 1).sum()) == counts["outlier"]


def test_one_shot_denoise_of_a_bunny_scan(server: Server) -> None:
    raw = (SCANS / "bun000.ply").read_bytes()
    with server.client() as client:
        r = client.post("/v1/denoise", files=files(raw, "bun000.ply"))
        assert r.status_code == 200, r.text
        stages = {
            part.split(";")[0].strip(): float(part.split("dur=")[1])
            for part in r.headers["server-timing"].split(",")
        }
        assert stages["large_scale"] > 0
        assert stages["small_scale"] > 0
        assert stages["total"] >= stages["large_scale"]
        counts = dict(kv.split("=") for kv in r.headers["scanclean-counts"].split(";"))
        assert read_ply(r.content).vertex_count == int(counts["kept"])
        job = client.get(f"/v1/jobs/{r.headers['scanclean-job-id']}").json()
        assert job["stats"]["counts"]["kept"] == int(counts["kept"])


def test_a_librarys_own_log_line_is_json_too(server: Server) -> None:
    """python-multipart's warning on a body without its boundary is a JSON log line with the
    request id (it went to Python's last-resort handler: the bare text ``No boundary found in
    multipart body`` among the JSON lines)."""
    before = server.log.stat().st_size
    with server.client() as client:
        r = client.post(
            "/v1/jobs",
            content=b"hello",
            headers={"Content-Type": "multipart/form-data; boundary=XYZ", "X-Request-ID": "nb-1"},
        )
    assert r.status_code == 422, r.text
    with server.log.open("rb") as log:
        log.seek(before)
        lines = log.read().decode().splitlines()
    docs = [json.loads(line) for line in lines]  # every line, not only ours, is one object
    warning = next(d for d in docs if d["msg"] == "No boundary found in multipart body")
    assert warning["level"] == "warning"
    assert warning["request_id"] == "nb-1"


def test_cancelling_a_running_job_stops_its_process(server: Server) -> None:
    with server.client() as client:
        job_id = client.post("/v1/jobs", files=files(BUNNY.read_bytes())).json()["id"]
        pid = wait_running_pid(server, client, job_id)
        assert pid_alive(pid)
        t0 = time.monotonic()
        assert client.delete(f"/v1/jobs/{job_id}").status_code == 204
        while pid_alive(pid):
            assert time.monotonic() - t0 < 2.0, "worker still alive 2 s after DELETE"
            time.sleep(0.02)
        assert not (server.data_dir / "jobs" / job_id).exists()
        assert client.get(f"/v1/jobs/{job_id}").status_code == 404
        follow_up = client.post("/v1/jobs", files=files(make_ply(2000))).json()["id"]
        assert poll(client, follow_up)["status"] == "succeeded"


def test_killed_worker_fails_only_its_job(server: Server) -> None:
    with server.client() as client:
        restarts_before = _metric(client, 'scanclean_pool_restarts_total{reason="crashed"}')
        victim = client.post("/v1/jobs", files=files(BUNNY.read_bytes())).json()["id"]
        bystander = client.post("/v1/jobs", files=files(make_ply(2000, seed=3))).json()["id"]
        pid = wait_running_pid(server, client, victim)
        os.kill(pid, signal.SIGKILL)
        failed = poll(client, victim)
        assert failed["status"] == "failed"
        assert failed["error"]["type"] == "/problems/worker-crashed"
        assert "signal 9" in failed["error"]["detail"]
        assert poll(client, bystander)["status"] == "succeeded"
        after = client.post("/v1/jobs", files=files(make_ply(2000, seed=4))).json()["id"]
        assert poll(client, after)["status"] == "succeeded"
        restarts = _metric(client, 'scanclean_pool_restarts_total{reason="crashed"}')
        assert restarts == restarts_before + 1
        assert client.get("/readyz").json()["workers_alive"] == 2


def _metric(client: httpx.Client, name: str) -> float:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    raise AssertionError(name)


def test_concurrent_uploads_none_lost(server: Server) -> None:
    clouds = [make_ply(2000, seed=100 + i) for i in range(24)]

    async def one(client: httpx.AsyncClient, ply: bytes) -> tuple[str, Any]:
        r = await client.post("/v1/jobs", files=files(ply))
        if r.status_code == 503:
            assert r.headers["content-type"].startswith("application/problem+json")
            assert r.json()["type"] == "/problems/overloaded"
            assert int(r.headers["retry-after"]) >= 1
            return "refused", None
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        while True:
            body = (await client.get(f"/v1/jobs/{job_id}")).json()
            if body["status"] not in ("queued", "running"):
                return body["status"], job_id
            await asyncio.sleep(0.1)

    async def main() -> list[tuple[str, Any]]:
        limits = httpx.Limits(max_connections=32)
        async with httpx.AsyncClient(base_url=server.url, timeout=120, limits=limits) as client:
            return await asyncio.wait_for(
                asyncio.gather(*(one(client, ply) for ply in clouds)), timeout=180
            )

    before = set((server.data_dir / "jobs").iterdir())
    outcomes = asyncio.run(main())
    statuses = [s for s, _ in outcomes]
    assert len(outcomes) == 24
    assert set(statuses) <= {"succeeded", "refused"}, statuses
    assert statuses.count("succeeded") >= 6  # 2 running + 4 queued fit at any time
    accepted = {job_id for s, job_id in outcomes if s == "succeeded"}
    created = {p.name for p in set((server.data_dir / "jobs").iterdir()) - before}
    assert created == accepted  # every admitted upload is a job; no refused one left files


def test_ctrl_c_stops_scanclean_serve_cleanly(tmp_path: Path) -> None:
    """Ctrl-C (SIGINT), as the README and `serve --example` tell a user to stop the server:
    a graceful stop with status 0 and no error line (it printed "scanclean: error:
    interrupted" and exited 130 after shutting down cleanly)."""
    srv = start_server(tmp_path, SCRIPT)
    srv.proc.send_signal(signal.SIGINT)
    status = wait_exit(srv)
    log = srv.log.read_text()
    assert status == 0, log[-3000:]
    assert '"service stopped"' in log
    assert "scanclean: error" not in log, log[-3000:]


def test_a_second_ctrl_c_stops_the_running_job_at_once(tmp_path: Path) -> None:
    """The first Ctrl-C drains (running jobs get SCANCLEAN_SHUTDOWN_GRACE_S, 30 s here); a
    second one ends the grace period: the running job is stopped and queued again, and the
    server exits 0 well before the grace period is over (1.5 s; before, the whole 30 s)."""
    srv = start_server(tmp_path, SCRIPT, "--workers", "1")
    with srv.client() as client:
        big = make_ply(1_000_000, outliers=0, encoding="binary_little_endian")
        job_id = client.post("/v1/jobs", files=files(big)).json()["id"]
        wait_running_pid(srv, client, job_id)
    start = time.monotonic()
    srv.proc.send_signal(signal.SIGINT)
    deadline = start + 10
    while '"draining"' not in srv.log.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    srv.proc.send_signal(signal.SIGINT)
    status = wait_exit(srv)
    elapsed = time.monotonic() - start
    log = srv.log.read_text()
    assert status == 0, log[-3000:]
    assert elapsed < 20, f"exited {elapsed:.1f} s after the first Ctrl-C"
    state = jobfiles.read_state(srv.data_dir / "jobs" / job_id)
    assert state is not None
    assert state.status.value == "queued", log[-3000:]  # runs again at the next start


def serve_that_cannot_start(
    data_dir: Path, port: int | None = None
) -> subprocess.CompletedProcess[str]:
    """`scanclean serve` on ``data_dir`` and ``port`` (default: a free one), which is expected
    to exit at once (a minute at most, else this raises)."""
    return subprocess.run(
        [*SCRIPT, "--host", "127.0.0.1", "--port", str(port or free_port())],
        env=os.environ | {"SCANCLEAN_DATA_DIR": str(data_dir)},
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_a_second_server_on_the_same_data_folder_refuses_to_start(tmp_path: Path) -> None:
    """`scanclean serve` twice on one SCANCLEAN_DATA_DIR (another port): the second exits 1
    at once, saying why, and the first server's running job goes on to succeed. Before, the
    second one started, failed that job (`server-restarted`, "stopped abruptly") while it was
    running and went on serving the same folder."""
    srv = start_server(tmp_path, SCRIPT, "--workers", "1")
    with srv.client() as client:
        big = make_ply(300_000, outliers=0, encoding="binary_little_endian")
        job_id = client.post("/v1/jobs", files=files(big)).json()["id"]
        wait_running_pid(srv, client, job_id)
        second = serve_that_cannot_start(srv.data_dir)
        assert second.returncode == 1, second.stderr[-3000:]
        assert f"{srv.data_dir} is in use by another scanclean server" in second.stderr
        assert poll(client, job_id)["status"] == "succeeded"
    assert stop_server(srv) in CLEAN_EXIT


def test_a_port_in_use_is_said_before_the_data_folder_is_touched(tmp_path: Path) -> None:
    """The port is bound before the app starts: a port in use is one line on stderr and exit
    status 1, and the data folder's half-received uploads (which start-up clears) are left
    alone. Before, the app started first (workers, recovery) and uvicorn then logged the
    bind error and exited 3."""
    partial = tmp_path / "data" / "tmp" / "upload-in-progress"
    partial.parent.mkdir(parents=True)
    partial.write_bytes(b"ply\n")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = serve_that_cannot_start(tmp_path / "data", port)
    assert result.returncode == 1, result.stderr[-3000:]
    assert result.stderr.strip() == (
        f"scanclean serve: cannot listen on 127.0.0.1:{port}: Address already in use"
    )
    assert partial.exists()


def test_a_port_in_use_creates_no_data_folder(tmp_path: Path) -> None:
    """README: a server whose port is taken fails "before it touches the folder"; it created
    a missing SCANCLEAN_DATA_DIR (with its parents) first, then said the port was taken."""
    data = tmp_path / "not" / "yet"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        result = serve_that_cannot_start(data, taken.getsockname()[1])
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Address already in use" in result.stderr
    assert not (tmp_path / "not").exists()


@pytest.mark.parametrize("kind", ["a file", "uncreatable"])
def test_a_data_folder_that_cannot_be_used_is_one_line_and_status_1(
    tmp_path: Path, kind: str
) -> None:
    """SCANCLEAN_DATA_DIR naming a file, or a folder that cannot be created: one line on
    stderr (it was a traceback inside a JSON log line and exit status 3)."""
    if kind == "a file":
        data, reason = tmp_path / "data", "Not a directory"
        data.write_text("not a folder")
    else:
        data, reason = Path("/proc/scanclean-nope"), "No such file or directory"
    result = serve_that_cannot_start(data)
    assert result.returncode == 1, result.stderr[-3000:]
    assert result.stderr.strip() == (
        f"scanclean serve: cannot use the data folder {data} (SCANCLEAN_DATA_DIR): {reason}"
    )


def test_scanclean_serve_drains_on_sigterm(tmp_path: Path) -> None:
    """`scanclean serve --workers 1` (flag over SCANCLEAN_WORKERS=2); on SIGTERM the running
    job finishes before the process exits, and until then the server still answers: new
    jobs get 503 `draining` and /readyz says so, on new connections too (before, uvicorn
    closed the listener at the signal, so they were refused while the job ran on)."""
    srv = start_server(tmp_path, SCRIPT, "--workers", "1")
    with srv.client() as client:
        assert client.get("/readyz").json()["workers"] == 1
        job_id = client.post("/v1/jobs", files=files(BUNNY.read_bytes())).json()["id"]
        wait_running_pid(srv, client, job_id)
        srv.proc.send_signal(signal.SIGTERM)
        for _ in range(10):  # nothing is admitted once the signal arrived
            with srv.client() as fresh:  # a new connection each time
                r = fresh.post("/v1/jobs", files=files(make_ply(100)))
                assert r.status_code == 503, r.text
                assert r.json()["type"] == "/problems/draining"
                ready = fresh.get("/readyz")
                assert (ready.status_code, ready.json()["draining"]) == (503, True)
            time.sleep(0.05)
        assert client.get(f"/v1/jobs/{job_id}").json()["status"] == "running"
    assert stop_server(srv) in CLEAN_EXIT
    assert [p.name for p in (srv.data_dir / "jobs").iterdir()] == [job_id]
    state = jobfiles.read_state(srv.data_dir / "jobs" / job_id)
    assert state is not None
    assert state.status.value == "succeeded"
    assert '"service stopped"' in srv.log.read_text()
