"""Service benchmarks: ``python bench/service.py [--rounds N] [--jobs N]`` (overhead),
``--faults`` (issue 7's fault table), ``--load`` (100 clients, early refusal),
``--calibrate-memory`` (the memory model of ``service.budget``), ``--lone DIR...`` (a lone
job's latency on an idle pool, servers of each checkout taking turns), ``--health DIR...``
(``/healthz`` latency during big uploads, servers from each checkout in turn).
``--pythonpath DIR`` runs the server of ``--faults`` / ``--load`` from another checkout (e.g. an
export of the commit before the hardening: "before").

On one 40k-point raw bunny scan (``bun000.ply``), in one run:

* **direct**: ``core.pipeline.denoise_cloud`` in this process (read + denoise + write);
* **one client**: ``POST /v1/denoise`` against a real server (``python -m scanclean serve``,
  2 worker processes), one request at a time. Direct calls and requests are *interleaved* (direct,
  request, direct, request ...) so both see the same machine load, and the overhead is the
  median of the paired ratios;
* **8 clients**: throughput (jobs/min) with 8 concurrent clients, against the ideal of the
  2 workers each running the direct time back to back.

The service's overhead (upload, queueing, job files, response) should stay under 15 % of the
direct time. The pipeline's own time inside the worker (``Server-Timing: total``) is reported
too, which separates the service's cost from CPU contention. BLAS/numba threads are capped at
1 here as in the workers. Writes ``bench/results/service.json``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would shadow the
# ``service`` package: drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

from scanclean.service.worker import WORKER_ENV  # noqa: E402

# Before numpy loads; the direct runs use one numba thread, as a worker of a busy pool.
os.environ.update(WORKER_ENV | {"NUMBA_NUM_THREADS": "1"})

import argparse  # noqa: E402
import asyncio  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import signal  # noqa: E402
import socket  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from scanclean.core.pipeline import denoise_cloud  # noqa: E402
from scanclean.core.plyio import read_ply, write_ply  # noqa: E402

REPO = _HERE.parent
SCAN = REPO.parent / "shared/data/scans/stanford_bunny/raw/bun000.ply"
CLIENTS = 8
WORKERS = 2


def pct(values: list[float], q: float) -> float:
    """The ``q``-th percentile (linear interpolation)."""
    return float(np.percentile(np.asarray(values), q))


def direct_once(raw: bytes) -> tuple[float, float]:
    """Wall time of read + denoise + write in this process, and the pipeline's own time."""
    t0 = time.perf_counter()
    out, result = denoise_cloud(read_ply(raw))
    write_ply(io.BytesIO(), out)
    return time.perf_counter() - t0, result.timings_ms["total"] / 1000


def _direct_job(path: str) -> float:
    return direct_once(Path(path).read_bytes())[0]


def parallel_direct(jobs: int) -> float:
    """Jobs per minute of WORKERS plain processes calling denoise_cloud back to back: the
    throughput the machine gives right now without the service (same load, same caps)."""
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(WORKERS, mp_context=ctx) as pool:
        list(pool.map(_direct_job, [str(SCAN)] * WORKERS))  # warm-up, one per process
        t0 = time.perf_counter()
        list(pool.map(_direct_job, [str(SCAN)] * jobs))
        return jobs / (time.perf_counter() - t0) * 60


def request_once(client: httpx.Client, raw: bytes) -> tuple[float, float]:
    """Latency of one ``POST /v1/denoise`` and the pipeline time the worker reported."""
    t0 = time.perf_counter()
    r = client.post("/v1/denoise", files={"scan": (SCAN.name, raw)})
    elapsed = time.perf_counter() - t0
    r.raise_for_status()
    timing = dict(p.strip().split(";dur=") for p in r.headers["server-timing"].split(","))
    return elapsed, float(timing["total"]) / 1000


def start_server(
    data_dir: Path, pythonpath: str | None = None
) -> tuple[subprocess.Popen[bytes], str]:
    """``python -m scanclean serve`` on a free loopback port, ready (from the checkout at
    ``pythonpath``, default this one)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = os.environ | {
        "SCANCLEAN_DATA_DIR": str(data_dir),
        "SCANCLEAN_WORKERS": str(WORKERS),
        "SCANCLEAN_QUEUE_SIZE": "32",
        "SCANCLEAN_LOG_LEVEL": "warning",
    }
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    cmd = [sys.executable, "-m", "scanclean", "serve", "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(cmd, env=env, cwd=pythonpath or REPO, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("server did not start")


async def throughput(url: str, raw: bytes, jobs: int) -> tuple[float, list[float]]:
    """Jobs per minute with CLIENTS concurrent clients sharing ``jobs`` one-shot requests."""
    todo = list(range(jobs))
    latencies: list[float] = []

    async def client_loop(client: httpx.AsyncClient) -> None:
        while todo:
            todo.pop()
            t0 = time.perf_counter()
            r = await client.post("/v1/denoise", files={"scan": (SCAN.name, raw)})
            r.raise_for_status()
            latencies.append(time.perf_counter() - t0)

    limits = httpx.Limits(max_connections=CLIENTS)
    async with httpx.AsyncClient(base_url=url, timeout=600, limits=limits) as client:
        t0 = time.perf_counter()
        await asyncio.gather(*(client_loop(client) for _ in range(CLIENTS)))
        elapsed = time.perf_counter() - t0
    return jobs / elapsed * 60, latencies


def faults_main(pythonpath: str) -> int:
    """Print issue 7's fault table for the server at ``pythonpath``."""
    from bench.service_faults import fault_table

    rows = fault_table(pythonpath)
    print(f"\nfault table, server from {pythonpath}\n")
    print("| case | outcome | s |\n|---|---|---:|")
    for name, text, seconds in rows:
        print(f"| {name} | {text} | {seconds:.1f} |")
    _save("service_faults", pythonpath, [list(r) for r in rows])
    return 0


def load_main(pythonpath: str, clients: int) -> int:
    """Print the early-refusal load test for the server at ``pythonpath``."""
    from bench.service_faults import load_test

    s = load_test(pythonpath, clients)
    retry = s["retry_after"]
    print(f"\n{clients} clients, one job each, 2 workers + 16 queued; server from {pythonpath}\n")
    print("| admitted | refused | refused body MB | per admitted job MB | Retry-After values "
          "| distinct | errors | s |")  # fmt: skip
    print("|---:|---:|---:|---:|---|---:|---:|---:|")
    per_job = s["refused_bytes"] / max(s["admitted"], 1) / 1e6
    spread = f"{min(retry):g}–{max(retry):g}" if retry else "—"
    print(f"| {s['admitted']} | {s['refused']} | {s['refused_bytes'] / 1e6:.1f} | {per_job:.2f} "
          f"| {spread} | {len(set(retry))} | {s['errors']} | {s['seconds']:.0f} |")  # fmt: skip
    print(f"\nanswers by status: {s['statuses']}")
    _save("service_load", pythonpath, s)
    return 0


def health_main(pythonpaths: list[str], rounds: int = 2) -> int:
    """Print /healthz latency during 4 x 48 MB uploads, servers of ``pythonpaths`` taking
    turns (so they see the same machine load)."""
    from bench.service_faults import health_during_uploads

    print(
        "| server | round | p50 ms | p95 ms | worst ms | probes |\n|---|---:|---:|---:|---:|---:|"
    )
    for r in range(rounds):
        for pp in pythonpaths:
            lat = sorted(health_during_uploads(pp))
            print(f"| {pp} | {r + 1} | {pct(lat, 50) * 1000:.0f} | {pct(lat, 95) * 1000:.0f} | "
                  f"{lat[-1] * 1000:.0f} | {len(lat)} |")  # fmt: skip
    return 0


def lone_main(pythonpaths: list[str], rounds: int) -> int:
    """Latency of a lone job (one request at a time, the pool otherwise idle) on servers of
    ``pythonpaths`` taking turns request by request (so they see the same machine load)."""
    import tempfile

    raw = SCAN.read_bytes()
    servers = []
    with tempfile.TemporaryDirectory() as tmp:
        try:
            for i, pp in enumerate(pythonpaths):
                servers.append(start_server(Path(tmp, f"data{i}"), pp))
            clients = [httpx.Client(base_url=url, timeout=600) for _, url in servers]
            for client in clients:
                request_once(client, raw)  # warm-up: the kernels compile or load
            times: list[list[tuple[float, float]]] = [[] for _ in servers]
            for _ in range(rounds):
                for i, client in enumerate(clients):
                    times[i].append(request_once(client, raw))
        finally:
            for proc, _ in servers:
                proc.terminate()
                proc.wait(30)
    print(f"\nlone job: {SCAN.name}, one request at a time, {WORKERS} workers, {rounds} rounds\n")
    print("| server | median latency s | median pipeline s |\n|---|---:|---:|")
    for pp, rows in zip(pythonpaths, times, strict=True):
        lat, pipe = [r[0] for r in rows], [r[1] for r in rows]
        print(f"| {pp} | {pct(lat, 50):.2f} | {pct(pipe, 50):.2f} |")
    return 0


def calibrate_main() -> int:
    """Print measured peak memory next to ``service.budget``'s estimate."""
    from bench.service_faults import calibrate_memory

    print("| points | params | measured MiB | estimated MiB | estimate / measured |")
    print("|---:|---|---:|---:|---:|")
    for n, params, measured, estimate in calibrate_memory():
        print(f"| {n} | `{params}` | {measured / 2**20:.0f} | {estimate / 2**20:.0f} | "
              f"{estimate / measured:.2f} |")  # fmt: skip
    return 0


def _save(name: str, pythonpath: str, data: object) -> None:
    results = REPO / "bench/results"
    results.mkdir(parents=True, exist_ok=True)
    tag = "after" if Path(pythonpath).resolve() == REPO else Path(pythonpath).name
    (results / f"{name}-{tag}.json").write_text(json.dumps(data, indent=2))


def main(argv: list[str]) -> int:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10, help="interleaved direct/request pairs")
    ap.add_argument("--jobs", type=int, default=16, help="requests of the 8-client run")
    ap.add_argument("--faults", action="store_true", help="issue 7's fault table")
    ap.add_argument("--load", action="store_true", help="100-client early-refusal load test")
    ap.add_argument("--clients", type=int, default=100, help="clients of --load")
    ap.add_argument("--calibrate-memory", action="store_true", help="service.budget's model")
    ap.add_argument(
        "--lone", nargs="+", metavar="DIR",
        help="latency of a lone job on an idle pool, servers of these checkouts taking turns",
    )  # fmt: skip
    ap.add_argument(
        "--health", nargs="+", metavar="DIR", help="/healthz during uploads, per checkout"
    )
    ap.add_argument("--pythonpath", default=str(REPO), help="checkout the server runs from")
    args = ap.parse_args(argv)
    if args.faults:
        return faults_main(args.pythonpath)
    if args.load:
        return load_main(args.pythonpath, args.clients)
    if args.calibrate_memory:
        return calibrate_main()
    if args.health:
        return health_main(args.health)
    if args.lone:
        return lone_main(args.lone, args.rounds)
    raw = SCAN.read_bytes()
    points = read_ply(raw).vertex_count
    load_before = os.getloadavg()[0]

    direct: list[tuple[float, float]] = []
    served: list[tuple[float, float]] = []
    with tempfile.TemporaryDirectory(prefix="scanclean-bench-") as tmp:
        proc, url = start_server(Path(tmp))
        try:
            with httpx.Client(base_url=url, timeout=600) as client:
                direct_once(raw)  # warm-up: imports, numba cache, both workers
                request_once(client, raw)
                request_once(client, raw)
                for _ in range(args.rounds):
                    direct.append(direct_once(raw))
                    served.append(request_once(client, raw))
            baseline_before = parallel_direct(args.jobs)
            jobs_per_min, loaded = asyncio.run(throughput(url, raw, args.jobs))
            baseline = (baseline_before + parallel_direct(args.jobs)) / 2
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(60)

    d_wall = [d for d, _ in direct]
    s_wall = [s for s, _ in served]
    ratio = statistics.median(s / d for (s, _), (d, _) in zip(served, direct, strict=True))
    d50 = statistics.median(d_wall)
    ideal = WORKERS * 60 / d50
    overhead = f"{(ratio - 1) * 100:+.1f} %"
    rows = [
        ("direct denoise_cloud (read+denoise+write)", d_wall, [p for _, p in direct], "—"),
        ("POST /v1/denoise, 1 client", s_wall, [p for _, p in served], overhead),
        (f"POST /v1/denoise, {CLIENTS} clients", loaded, [], "(queueing)"),
    ]  # fmt: skip
    print(f"\nscan: {SCAN.name}, {points} points; {WORKERS} workers; {os.cpu_count()} cores; "
          f"load average {load_before:.1f} → {os.getloadavg()[0]:.1f}\n")  # fmt: skip
    print(f"| {'what':<42} | {'p50 s':>6} | {'p95 s':>6} | {'pipeline p50 s':>14} | "
          f"{'overhead':>10} |")  # fmt: skip
    print(f"|{'-' * 44}|{'-' * 8}|{'-' * 8}|{'-' * 16}|{'-' * 12}|")
    for what, wall, pipe, over in rows:
        inner = f"{statistics.median(pipe):.3f}" if pipe else "—"
        print(f"| {what:<42} | {pct(wall, 50):>6.3f} | {pct(wall, 95):>6.3f} | {inner:>14} | "
              f"{over:>10} |")  # fmt: skip
    title = f"throughput, {args.jobs} jobs"
    print(f"\n| {title:<42} | {'jobs/min':>8} | {'vs direct':>9} |")
    print(f"|{'-' * 44}|{'-' * 10}|{'-' * 11}|")
    for what, value in [
        (f"{WORKERS} direct processes, back to back", baseline),
        (f"service, {WORKERS} workers, {CLIENTS} clients", jobs_per_min),
        (f"ideal: {WORKERS} × 1 / direct p50 (idle machine)", ideal),
    ]:
        print(f"| {what:<42} | {value:>8.1f} | {value / baseline:>9.0%} |")
    results = REPO / "bench/results"
    results.mkdir(parents=True, exist_ok=True)
    (results / "service.json").write_text(
        json.dumps(
            {
                "scan": SCAN.name,
                "points": points,
                "direct": direct,
                "served": served,
                "loaded_latency_s": loaded,
                "jobs_per_min": jobs_per_min,
                "ideal_jobs_per_min": ideal,
                "direct_parallel_jobs_per_min": baseline,
                "overhead_median_ratio": ratio - 1,
                "load_average": load_before,
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
