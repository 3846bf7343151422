"""Issue 7's faults and the 100-client early-refusal load test, against a real server.

Used by ``python bench/service.py --faults`` and ``--load``. Every case talks to the server
only over HTTP and through the data folder, so the same code measures any version of the
service: ``--pythonpath /work/main`` runs the server from another checkout (the "before").
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parent.parent
BUNNY = REPO.parent / "shared/data/scans/stanford_bunny/raw/bun045.ply"


@dataclass
class Server:
    """A running ``scanclean serve``."""

    url: str
    data_dir: Path
    proc: subprocess.Popen[bytes]
    log: Path

    def stop(self, timeout: float = 90) -> tuple[int | None, float]:
        """SIGTERM; exit status (None if killed after ``timeout``) and seconds taken."""
        t0 = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code: int | None = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            code = None
        return code, time.monotonic() - t0


def start(
    tmp: Path, pythonpath: str, *, wrap: list[str] | None = None, wait: bool = True, **env: str
) -> Server:
    """Start a server on a free loopback port with ``PYTHONPATH=pythonpath``."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    data = tmp / "data"
    log = tmp / f"server-{port}.log"
    environ = os.environ | {
        "PYTHONPATH": pythonpath,
        "SCANCLEAN_DATA_DIR": str(data),
        "SCANCLEAN_WORKERS": "1",
        "SCANCLEAN_LOG_LEVEL": "info",
    } | env  # fmt: skip
    cmd = [*(wrap or []), sys.executable, "-m", "scanclean", "serve"]
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [*cmd, "--host", "127.0.0.1", "--port", str(port)],
            # cwd = the checkout: ``python -m`` puts the cwd first on sys.path
            env=environ, cwd=pythonpath, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    srv = Server(f"http://127.0.0.1:{port}", data, proc, log)
    deadline = time.monotonic() + 60
    while wait and time.monotonic() < deadline:
        if proc.poll() is not None:
            return srv
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(srv.url + "/healthz", timeout=2).status_code == 200:
                return srv
        time.sleep(0.1)
    return srv


def xyz_ply(points: np.ndarray, comments: str = "") -> bytes:
    header = (
        f"ply\nformat ascii 1.0\n{comments}element vertex {len(points)}\n"
        "property double x\nproperty double y\nproperty double z\nend_header\n"
    )
    return (header + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.tolist())).encode()


def sphere(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v + rng.normal(scale=0.005, size=v.shape)


def files(ply: bytes, params: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"scan": ("scan.ply", ply, "application/octet-stream")}
    if params is not None:
        out["params"] = (None, params, "application/json")
    return out


def poll(client: httpx.Client, job_id: str, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    body: dict[str, Any] = {}
    while time.monotonic() < deadline:
        r = client.get(f"/v1/jobs/{job_id}")
        if r.status_code != 200:
            return {"status": f"GET {r.status_code}"}
        body = r.json()
        if body["status"] in ("succeeded", "failed", "cancelled"):
            return body
        time.sleep(0.1)
    return body | {"status": f"{body.get('status')} after {timeout:g} s"}


def outcome(body: dict[str, Any]) -> str:
    err = body.get("error") or {}
    return f"{body['status']} {err.get('type', '').removeprefix('/problems/')}".strip()


def answer(r: httpx.Response) -> str:
    kind = r.headers.get("content-type", "").split(";")[0]
    slug = ""
    if kind == "application/problem+json":
        slug = " " + r.json().get("type", "").removeprefix("/problems/")
    return f"{r.status_code}{slug}" + ("" if slug else f" {kind}")


@contextlib.contextmanager
def tmpfs(path: Path, size: str) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], check=True)
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(path: Path) -> None:
    with path.open("wb") as f, contextlib.suppress(OSError):
        while True:
            f.write(b"\0" * (1 << 20))
            f.flush()


# -- the cases: each returns (outcome, seconds) -------------------------------------------------

Case = Callable[[Path, str], str]


def case_disk_full(tmp: Path, pp: str) -> str:
    with tmpfs(tmp / "data", "12m"):
        srv = start(tmp, pp, SCANCLEAN_MIN_FREE_BYTES="0")
        try:
            with httpx.Client(base_url=srv.url, timeout=30) as c:
                job = c.post("/v1/jobs", files=files(BUNNY.read_bytes())).json()["id"]
                fill(srv.data_dir / "filler")
                first = outcome(poll(c, job, 30))
                try:
                    full = answer(c.post("/v1/jobs", files=files(BUNNY.read_bytes())))
                except httpx.TransportError as exc:
                    full = type(exc).__name__
            return f"job: {first}; POST on full disk: {full}"
        finally:
            srv.proc.kill()
            srv.proc.wait()


def case_empty_state_at_start(tmp: Path, pp: str) -> str:
    job = tmp / "data/jobs/AAAAAAAAAAAAAAAAAAAAAA"
    job.mkdir(parents=True)
    (job / "state.json").write_bytes(b"")
    srv = start(tmp, pp)
    if srv.proc.poll() is not None:
        return f"server exited {srv.proc.returncode}"
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        r = answer(c.get("/v1/jobs/AAAAAAAAAAAAAAAAAAAAAA"))
    code, took = srv.stop()
    return f"started; GET: {r}; SIGTERM exit {code} in {took:.1f} s"


def case_memory_budget(tmp: Path, pp: str) -> str:
    srv = start(tmp, pp, SCANCLEAN_WORKER_MEMORY_BYTES=str(300 * 2**20))
    try:
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            r = c.post("/v1/jobs", files=files(BUNNY.read_bytes(), '{"small_scale":{"k":256}}'))
            if r.status_code != 202:
                return f"k=256 bunny: {answer(r)} (refused before running)"
            body = poll(c, r.json()["id"], 120)
            rss = (body.get("stats") or {}).get("peak_rss_bytes", 0) / 2**20
            return f"k=256 bunny: admitted, {outcome(body)}, worker peak {rss:.0f} MiB"
    finally:
        srv.proc.kill()
        srv.proc.wait()


def case_orphan(tmp: Path, pp: str) -> str:
    srv = start(tmp, pp)
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        job = c.post("/v1/jobs", files=files(BUNNY.read_bytes())).json()["id"]
        while c.get(f"/v1/jobs/{job}").json()["status"] != "running":
            time.sleep(0.05)
    pid = json.loads((srv.data_dir / "jobs" / job / "state.json").read_bytes())["worker_pid"]
    srv.proc.kill()
    srv.proc.wait()
    time.sleep(1.5)
    alive = Path(f"/proc/{pid}").exists() and "Z" not in Path(f"/proc/{pid}/stat").read_text()
    again = start(tmp, pp)
    with httpx.Client(base_url=again.url, timeout=30) as c:
        first = c.get(f"/v1/jobs/{job}").json()["status"]
        time.sleep(8)
        later = c.get(f"/v1/jobs/{job}").json()["status"]
    again.proc.kill()
    again.proc.wait()
    if alive:
        os.kill(pid, signal.SIGKILL)
    return f"worker alive 1.5 s after SIGKILL: {alive}; after restart {first}, 8 s later {later}"


def case_sigterm_waiting_client(tmp: Path, pp: str) -> str:
    srv = start(tmp, pp, SCANCLEAN_SHUTDOWN_GRACE_S="3", SCANCLEAN_TEST_FAULT="hang-worker")
    got: list[str] = []

    def one_shot() -> None:
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            try:
                got.append(answer(c.post("/v1/denoise", files=files(xyz_ply(sphere(300))))))
            except httpx.TransportError as exc:
                got.append(type(exc).__name__)

    t = threading.Thread(target=one_shot)
    t.start()
    jobs = srv.data_dir / "jobs"
    while not (jobs.exists() and any(jobs.iterdir())):
        time.sleep(0.05)
    job = next(jobs.iterdir())
    time.sleep(1.0)
    code, took = srv.stop()
    t.join(30)
    status = json.loads((job / "state.json").read_bytes())["status"]
    return (
        f"client got {got[0] if got else '?'}; exit {code} in {took:.1f} s (grace 3); job {status}"
    )


def case_hidden_count(tmp: Path, pp: str) -> str:
    srv = start(tmp, pp, SCANCLEAN_MAX_POINTS="1000")
    try:
        pts = sphere(1500)
        ply = xyz_ply(pts).replace(b"end_header\n", b"comment x\x0belement vertex 3\nend_header\n")
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            r = c.post("/v1/jobs", files=files(ply))
            if r.status_code == 202:
                return f"202, job records {r.json()['input']['points']} points (limit 1000)"
            return answer(r)
    finally:
        srv.proc.kill()
        srv.proc.wait()


def _shared_cases(tmp: Path, pp: str) -> list[tuple[str, str, float]]:
    """The cases that can share one server."""
    srv = start(tmp, pp)
    rows: list[tuple[str, str, float]] = []

    def timed(name: str, run: Callable[[httpx.Client], str]) -> None:
        t0 = time.monotonic()
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            try:
                text = run(c)
            except Exception as exc:  # a bench records what happened, whatever it was
                text = f"{type(exc).__name__}: {exc}"[:120]
        rows.append((name, text, time.monotonic() - t0))

    def junk_token(c: httpx.Client) -> str:
        ply = xyz_ply(sphere(300))
        head, body = ply.split(b"end_header\n", 1)
        junk = head + b"end_header\n" + b"7" * 2_000_000 + b"x 0 0\n" + body.split(b"\n", 1)[1]
        job = c.post("/v1/jobs", files=files(junk)).json()["id"]
        body_ = poll(c, job, 60)
        size = (srv.data_dir / "jobs" / job / "state.json").stat().st_size
        return (
            f"{outcome(body_)}; state.json {size} B, GET {len(c.get(f'/v1/jobs/{job}').content)} B"
        )

    def methods(c: httpx.Client) -> str:
        for i in range(2000):
            c.request(f"X{i}", "/healthz")
        t0 = time.monotonic()
        text = c.get("/metrics").text
        scrape = time.monotonic() - t0
        series = sum(1 for line in text.splitlines() if line.startswith("scanclean_http_requests"))
        return f"{series} request series, /metrics {len(text)} B in {scrape * 1000:.0f} ms"

    def infinity(c: httpx.Client) -> str:
        r = c.post(
            "/v1/jobs", files=files(xyz_ply(sphere(300)), '{"large_scale":{"radius":Infinity}}')
        )
        if r.status_code == 202:
            stored = r.json()["params"]["large_scale"]["radius"]
            return f"202, stored radius = {stored}"
        return answer(r)

    def far_vertex(c: httpx.Client) -> str:
        pts = np.vstack([sphere(2000), [[1e308, -1e308, 1e308]]])
        job = c.post("/v1/jobs", files=files(xyz_ply(pts))).json()["id"]
        return outcome(poll(c, job, 60))

    def scaled(factor: float) -> Callable[[httpx.Client], str]:
        def run(c: httpx.Client) -> str:
            job = c.post("/v1/jobs", files=files(xyz_ply(sphere(2000) * factor))).json()["id"]
            body = poll(c, job, 60)
            return f"{outcome(body)}: {(body.get('error') or {}).get('detail', '')[:60]}"

        return run

    def download_delete(c: httpx.Client) -> str:
        bad = total = 0
        for _ in range(4):
            job = c.post("/v1/jobs", files=files(xyz_ply(sphere(20000)))).json()["id"]
            poll(c, job, 120)
            results: list[bool] = []

            def get(job: str = job, results: list[bool] = results) -> None:
                with httpx.Client(base_url=srv.url, timeout=30) as g:
                    for _ in range(10):
                        try:
                            r = g.get(f"/v1/jobs/{job}/result")
                            ok = r.status_code == 404 or (
                                r.status_code == 200
                                and len(r.content) == int(r.headers["content-length"])
                            )
                        except httpx.TransportError:
                            ok = False
                        results.append(ok)

            threads = [threading.Thread(target=get) for _ in range(6)]
            for t in threads:
                t.start()
            time.sleep(0.2)
            c.delete(f"/v1/jobs/{job}")
            for t in threads:
                t.join()
            bad += results.count(False)
            total += len(results)
        return f"{bad} of {total} responses truncated or failed"

    def health_under_uploads(c: httpx.Client) -> str:
        big = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000\n" + (
            b"property float x\nproperty float y\nproperty float z\nend_header\n"
        ) + bytes(48_000_000)  # fmt: skip

        def up() -> None:
            with httpx.Client(base_url=srv.url, timeout=120) as u, contextlib.suppress(Exception):
                u.post("/v1/jobs", files=files(big))

        threads = [threading.Thread(target=up) for _ in range(4)]
        for t in threads:
            t.start()
        worst = 0.0
        while any(t.is_alive() for t in threads):
            t0 = time.monotonic()
            c.get("/healthz")
            worst = max(worst, time.monotonic() - t0)
            time.sleep(0.02)
        return f"/healthz worst {worst * 1000:.0f} ms during 4 x 48 MB uploads"

    timed("8. 2 MB junk token", junk_token)
    timed("7. 2,000 made-up methods", methods)
    timed("12. radius = Infinity", infinity)
    timed("10. vertex at (1e308, -1e308, 1e308)", far_vertex)
    timed("13. cloud x 1e200", scaled(1e200))
    timed("13. cloud x 1e-200", scaled(1e-200))
    timed("14. 240 downloads racing DELETE", download_delete)
    timed("15. health during uploads", health_under_uploads)
    srv.proc.kill()
    srv.proc.wait()
    return rows


def case_idle_connections(tmp: Path, pp: str) -> str:
    limited = ["bash", "-c", 'ulimit -n 256 && exec "$0" "$@"']
    srv = start(tmp, pp, wrap=limited)
    host, port = srv.url.removeprefix("http://").split(":")
    socks = []
    try:
        for _ in range(300):
            with contextlib.suppress(OSError):
                socks.append(socket.create_connection((host, int(port)), timeout=2))
        t0 = time.monotonic()
        try:
            health = str(httpx.get(srv.url + "/healthz", timeout=5).status_code)
        except httpx.TransportError as exc:
            health = type(exc).__name__
        took = time.monotonic() - t0
        time.sleep(2)
        log_kib = srv.log.stat().st_size / 1024
        return f"/healthz {health} in {took:.2f} s; log {log_kib:.0f} KiB after 2 s"
    finally:
        for s in socks:
            s.close()
        srv.proc.kill()
        srv.proc.wait()


CASES: list[tuple[str, Case]] = [
    ("1. full disk (12 MB tmpfs)", case_disk_full),
    ("2. empty state.json at start", case_empty_state_at_start),
    ("3. bunny, k = 256, 300 MiB budget", case_memory_budget),
    ("4. comment hides the count", case_hidden_count),
    ("5. server SIGKILLed mid-job", case_orphan),
    ("6. SIGTERM, one-shot client waiting", case_sigterm_waiting_client),
    ("9. 300 idle sockets, 256 fds", case_idle_connections),
]


def fault_table(pythonpath: str) -> list[tuple[str, str, float]]:
    """Run every case against a server from ``pythonpath``; rows (case, outcome, seconds)."""
    rows: list[tuple[str, str, float]] = []
    for name, case in CASES:
        with tempfile.TemporaryDirectory(prefix="scanclean-fault-") as tmp:
            t0 = time.monotonic()
            try:
                text = case(Path(tmp), pythonpath)
            except Exception as exc:  # a bench records what happened, whatever it was
                text = f"{type(exc).__name__}: {exc}"[:120]
            rows.append((name, text, time.monotonic() - t0))
            print(f"  {name}: {text}", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="scanclean-fault-") as tmp:
        rows += _shared_cases(Path(tmp), pythonpath)
    return sorted(rows, key=lambda r: int(r[0].split(".")[0]))


# -- the load test -------------------------------------------------------------------------------


async def _expect_post(url: str, body: bytes, boundary: str) -> tuple[int, int, float]:
    """POST /v1/jobs as curl does for big bodies (``Expect: 100-continue``, body sent only
    when invited or after 1 s); (status, body bytes sent, Retry-After)."""
    host, port = url.removeprefix("http://").split(":")
    reader, writer = await asyncio.open_connection(host, int(port))
    try:
        writer.write(
            f"POST /v1/jobs HTTP/1.1\r\nhost: {host}\r\ncontent-type: multipart/form-data; "
            f"boundary={boundary}\r\ncontent-length: {len(body)}\r\n"
            "expect: 100-continue\r\nconnection: close\r\n\r\n".encode()
        )
        await writer.drain()
        sent = 0
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 1.0)
        except TimeoutError:
            head = b"HTTP/1.1 100 (timeout)"
        if head.startswith(b"HTTP/1.1 100"):
            writer.write(body)
            sent = len(body)
            with contextlib.suppress(ConnectionError):
                await asyncio.wait_for(writer.drain(), 60)
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 60)
            while head.startswith(b"HTTP/1.1 100"):  # a late invitation: the answer follows
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 60)
        status = int(head.split()[1])
        retry = 1.0
        for line in head.decode("latin-1").split("\r\n"):
            if line.lower().startswith("retry-after:"):
                retry = float(line.split(":")[1])
        return status, sent, retry
    finally:
        writer.close()
        with contextlib.suppress(ConnectionError):
            await writer.wait_closed()


async def _load(url: str, clients: int, ply: bytes, max_wait: float) -> dict[str, Any]:
    boundary = "scancleanbench"
    body = (
        (
            f'--{boundary}\r\nContent-Disposition: form-data; name="scan"; filename="s.ply"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        ).encode()
        + ply
        + f"\r\n--{boundary}--\r\n".encode()
    )
    stats: dict[str, Any] = {"admitted": 0, "refused": 0, "refused_bytes": 0, "errors": 0}
    stats |= {"retry_after": [], "statuses": {}}

    async def client() -> None:
        while True:
            try:
                status, sent, retry = await _expect_post(url, body, boundary)
            except (OSError, TimeoutError, asyncio.IncompleteReadError):
                stats["errors"] += 1
                await asyncio.sleep(1)
                continue
            stats["statuses"][status] = stats["statuses"].get(status, 0) + 1
            if status == 202:
                stats["admitted"] += 1
                return
            stats["refused"] += 1
            stats["refused_bytes"] += sent
            stats["retry_after"].append(retry)
            await asyncio.sleep(min(retry, max_wait))

    t0 = time.monotonic()
    await asyncio.gather(*(client() for _ in range(clients)))
    stats["seconds"] = time.monotonic() - t0
    stats["upload_bytes"] = len(body)
    return stats


def load_test(pythonpath: str, clients: int = 100, points: int = 8000) -> dict[str, Any]:
    """``clients`` concurrent clients each submitting one job (retrying after Retry-After,
    at most 10 s) to a 2-worker server with a queue of 16."""
    with tempfile.TemporaryDirectory(prefix="scanclean-load-") as tmp:
        srv = start(
            Path(tmp), pythonpath, SCANCLEAN_WORKERS="2", SCANCLEAN_QUEUE_SIZE="16",
            SCANCLEAN_LOG_LEVEL="warning",
        )  # fmt: skip
        try:
            ply = xyz_ply(sphere(points))
            return asyncio.run(_load(srv.url, clients, ply, max_wait=10.0))
        finally:
            srv.proc.kill()
            srv.proc.wait()


# -- memory calibration of service.budget -------------------------------------------------------

_CALIBRATE = """
import json, resource, sys
import numpy as np
from scanclean.core.params import DenoiseParams
from scanclean.core.pipeline import denoise
from scanclean.core.synthetic import make_scan
n, params = int(sys.argv[1]), DenoiseParams.model_validate_json(sys.argv[2])
scan = make_scan("torus", n, noise=0.01, outliers=0.1, rng=np.random.default_rng(0))
pts = np.asarray(scan.points)
denoise(pts[:2000], params)  # load the kernels first
base = int(open("/proc/self/statm").read().split()[1]) * 4096
denoise(pts, params)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"points": len(pts), "delta": peak - base}))
"""

CALIBRATION_RUNS = [
    (50_000, "{}"),
    (200_000, "{}"),
    (200_000, '{"small_scale":{"k":24}}'),
    (50_000, '{"small_scale":{"k":256}}'),
    (50_000, '{"small_scale":{"k":64,"passes":5}}'),
    (50_000, '{"large_scale":{"radius_factor":10}}'),
]


def calibrate_memory() -> list[tuple[int, str, int, int]]:
    """Peak RSS above the loaded process for each calibration run, next to the estimate of
    :func:`service.budget.estimate_job_bytes`: rows (points, params, measured, estimated)."""
    from scanclean.core.params import DenoiseParams
    from scanclean.service.budget import estimate_job_bytes

    rows = []
    for n, params in CALIBRATION_RUNS:
        out = subprocess.run(
            [sys.executable, "-c", _CALIBRATE, str(n), params],
            capture_output=True, check=True, cwd=REPO,
            env=os.environ | {"OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"},
        )  # fmt: skip
        got = json.loads(out.stdout.decode().strip().splitlines()[-1])
        estimate = estimate_job_bytes(got["points"], DenoiseParams.model_validate_json(params))
        rows.append((got["points"], params, got["delta"], estimate))
    return rows


# -- /healthz under uploads, interleaved before/after ------------------------------------------


def health_during_uploads(pythonpath: str, uploads: int = 4, size: int = 48_000_000) -> list[float]:
    """``/healthz`` latencies (s) while ``uploads`` bodies of ``size`` bytes stream in (all
    refused after the upload by the vertex cap, so only receiving them costs anything)."""
    big = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000\n" + (
        b"property float x\nproperty float y\nproperty float z\nend_header\n"
    ) + bytes(size)  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="scanclean-health-") as tmp:
        srv = start(
            Path(tmp), pythonpath, SCANCLEAN_MAX_POINTS="1000", SCANCLEAN_LOG_LEVEL="warning"
        )
        try:

            def up() -> None:
                with (
                    httpx.Client(base_url=srv.url, timeout=120) as u,
                    contextlib.suppress(Exception),
                ):
                    u.post("/v1/jobs", files=files(big))

            threads = [threading.Thread(target=up) for _ in range(uploads)]
            for t in threads:
                t.start()
            latencies = []
            with httpx.Client(base_url=srv.url, timeout=30) as c:
                while any(t.is_alive() for t in threads):
                    t0 = time.monotonic()
                    c.get("/healthz")
                    latencies.append(time.monotonic() - t0)
                    time.sleep(0.02)
            return latencies
        finally:
            srv.proc.kill()
            srv.proc.wait()
