"""Dask back end against the local pool, in one run: ``python -m bench.dask``.

Two tables (needs the ``dask`` extra):

* **jobs**: wall time and throughput of 8 raw bunny scans (``../shared/data/scans/
  stanford_bunny/raw``, about 40k points each, the six scans cycled) submitted at once to the
  service (in-process ASGI client, real lifespan) on the local pool with 1 and 2 worker
  processes and on a loopback Dask cluster (``LocalCluster(processes=True)``, one thread per
  worker) with 1 and 2 workers;
* **one big scan**: a generated torus of ``--scan-points`` points (default 4M) planned once
  and its tiles (``--tile-points``, default 500k) run one after the other in this process,
  over a local process pool of 2, and over Dask with 1 and 2 workers.

BLAS/numba threads are pinned to 1 everywhere, as in the service's workers. On the project's
2-core machine, shared with other work, 2 workers can at best halve the time; the figures are
as measured under that load.
"""

from __future__ import annotations

import os

from scanclean.service.worker import WORKER_ENV

os.environ.update(WORKER_ENV | {"NUMBA_NUM_THREADS": "1"})  # before numpy loads; inherited

import argparse
import asyncio
import multiprocessing
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, cast

import distributed
import httpx

from bench.common import SHARED, header, table
from bench.tiling import torus_scan
from scanclean.core.tiling import TileMap, plan_tiles, run_tiles
from scanclean.service.app import create_app
from scanclean.service.executors.dask import dask_tile_map
from scanclean.service.settings import Settings

# distributed's LocalCluster and Client constructors are unannotated (mypy --strict:
# no-untyped-call); typed here once as what they construct.
_LocalCluster = cast(Callable[..., distributed.LocalCluster], distributed.LocalCluster)
_Client = cast(Callable[..., distributed.Client], distributed.Client)

BUNNY = sorted((SHARED / "stanford_bunny" / "raw").glob("*.ply"))
JOBS = 8


async def _run_jobs(settings: Settings) -> float:
    """Submit the 8 bunny jobs at once; seconds until the last one finished."""
    app = create_app(settings)
    scans = [BUNNY[i % len(BUNNY)].read_bytes() for i in range(JOBS)]
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://b", timeout=60) as c:
            start = time.perf_counter()
            ids = []
            for ply in scans:
                r = await c.post("/v1/jobs", files={"scan": ("s.ply", ply, "application/x-ply")})
                assert r.status_code == 202, r.text
                ids.append(r.json()["id"])
            for job_id in ids:
                while (await c.get(f"/v1/jobs/{job_id}")).json()["status"] not in (
                    "succeeded", "failed", "cancelled",
                ):  # fmt: skip
                    await asyncio.sleep(0.1)
                status = (await c.get(f"/v1/jobs/{job_id}")).json()["status"]
                assert status == "succeeded", status
            return time.perf_counter() - start


def jobs_table() -> str:
    rows: list[dict[str, Any]] = []  # table() rows: a column name to its value
    with tempfile.TemporaryDirectory() as tmp:
        base: dict[str, Any] = {"data_dir": Path(tmp), "queue_size": JOBS, "job_timeout_s": 3600}
        for workers in (1, 2):
            seconds = asyncio.run(_run_jobs(Settings(**base, workers=workers)))
            rows.append({"backend": "local pool", "workers": workers, "seconds": seconds})
        for workers in (1, 2):
            with _LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address="127.0.0.1:0",
            ) as cluster:  # fmt: skip
                settings = Settings(**base, dask_scheduler=cluster.scheduler_address)
                seconds = asyncio.run(_run_jobs(settings))
            rows.append({"backend": "dask", "workers": workers, "seconds": seconds})
    for row in rows:
        row["jobs_per_min"] = 60 * JOBS / row["seconds"]
    cols = [("backend", "back end", "s"), ("workers", "workers", "d"),
            ("seconds", "wall s (8 jobs)", ".1f"), ("jobs_per_min", "jobs/min", ".1f")]  # fmt: skip
    return table(rows, cols)


def big_table(n: int, tile_points: int) -> str:
    points = torus_scan(n)
    start = time.perf_counter()
    plan = plan_tiles(points, tile_points=tile_points)
    plan_s = time.perf_counter() - start
    rows = []

    def run(name: str, workers: int, map_tiles: TileMap) -> None:
        start = time.perf_counter()
        result = run_tiles(points, plan, map_tiles)
        seconds = time.perf_counter() - start
        rows.append({"run": name, "workers": workers, "seconds": seconds,
                     "us_per_point": 1e6 * seconds / len(points),
                     "kept": result.counts["kept"]})  # fmt: skip

    run("this process, one tile after the other", 1, map)
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        run("local process pool", 2, pool.map)
    for workers in (1, 2):
        with _LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address="127.0.0.1:0", memory_limit=0,
        ) as cluster, _Client(cluster, set_as_default=False) as client:  # fmt: skip
            run("dask", workers, dask_tile_map(client))
    cols = [("run", "tiles run by", "s"), ("workers", "workers", "d"),
            ("seconds", "wall s", ".0f"), ("us_per_point", "µs/point", ".1f"),
            ("kept", "kept", ",d")]  # fmt: skip
    return (
        f"{len(points):,} points, {len(plan.tiles)} tiles of ≤ {tile_points:,} "
        f"(halos {plan.halo / plan.params.scale.spacing:.1f} s̄ for stage 1, "
        f"{plan.stage_two_halo / plan.params.scale.spacing:.1f} s̄ for stage 2), planned in "
        f"{plan_s:.0f} s "
        f"(scale + split, not in the rows)\n" + table(rows, cols)
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.dask", description=__doc__)
    parser.add_argument("--scan-points", type=int, default=4_000_000)
    parser.add_argument("--tile-points", type=int, default=500_000)
    parser.add_argument("--skip-jobs", action="store_true", help="only the big scan")
    args = parser.parse_args(argv)
    print(header())
    if not args.skip_jobs:
        print(jobs_table())
        print()
    print(big_table(args.scan_points, args.tile_points))


if __name__ == "__main__":
    main()
