"""Wall time, throughput and peak memory of scanclean and its peers at several sizes.

Usage::

    python -m bench.speed [--sizes 10000 100000 1000000] [--methods NAME ...] [--budget 150]

Input: a torus at 1 % noise with 10 % outliers, ``size`` points in all, generated once per size
and stored as ``.npy`` under ``bench/results/cache/``. Each (method, size) runs in a fresh
subprocess that loads that array and calls the method once, so the peak RSS
(``ru_maxrss`` of the child) belongs to that run alone; it includes the interpreter, the
method's libraries and the input array (``RSS before`` shows that baseline). A method whose
time at the previous size, scaled linearly, exceeds ``--budget`` seconds is skipped; a child is
killed after 2 × budget. scanclean first runs once on 5,000 of the points so that loading its
numba kernels (compiled once, cached on disk) is not timed; that warm-up is reported. For
scanclean the child also times ``core.plyio`` reading the input as
a binary little-endian PLY and writing it back, reported apart from the algorithm.

``--growth`` runs scanclean alone at 10k … 3M points (or ``--sizes``) and prints how time and
peak memory per point grow. ``--cli N`` times the whole command line on N points (``python
-m scanclean denoise IN.ply -o OUT.ply``: interpreter start, kernel load, read, denoise,
write) with the peak RSS of that process (``wait4``). ``--startup`` measures, in fresh
processes, the kernel load (first ``denoise`` call on 5,000 points minus the second) with a
warm cache, and the compilation with an empty one (``NUMBA_CACHE_DIR`` set to a new folder).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import RESULTS, header, machine, table, write_json
from bench.peers import METHODS, get_method
from scanclean.core.synthetic import make_scan

CACHE = RESULTS / "cache"
DEFAULT_METHODS = tuple(m for m in METHODS if m != "noisy")


def input_path(size: int, seed: int = 0) -> Path:
    """The cached input of ``size`` points (torus, 1 % noise, 10 % outliers)."""
    path = CACHE / f"speed-torus-{size}-s{seed}.npy"
    if not path.exists():
        n_surface = round(size / 1.1)
        scan = make_scan(
            "torus", n_surface, noise=0.01, outliers=0.1, rng=np.random.default_rng(seed)
        )
        CACHE.mkdir(parents=True, exist_ok=True)
        np.save(path, scan.points)
    return path


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def child(method: str, path: Path) -> dict[str, Any]:
    """Run ``method`` once on the array at ``path``; the measurement as a dict."""
    points = np.load(path)
    run = get_method(method)
    warmup = None
    if method.startswith("scanclean"):
        # Load the numba kernels (compiled once, cached on disk) before the clock starts.
        start = time.perf_counter()
        run(points[:5000])
        warmup = time.perf_counter() - start
    rss_before = _rss_mb()
    start = time.perf_counter()
    out = run(points)
    wall = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    record: dict[str, Any] = {
        "method": method,
        "n": len(points),
        "n_out": len(out.points),
        "timings_ms": out.timings_ms,
        "wall_s": wall,
        "rss_before_mb": rss_before,
        "peak_rss_mb": peak,
        "warmup_s": warmup,
    }
    if method.startswith("scanclean"):
        record |= _ply_io(points)
    return record


def _ply_io(points: np.ndarray[Any, Any]) -> dict[str, float]:
    from scanclean.core.plyio import PlyCloud, read_ply, write_ply

    cloud = PlyCloud.from_points(points)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cloud.ply"
        start = time.perf_counter()
        write_ply(path, cloud)
        written = time.perf_counter()
        read_ply(path).points()
        read = time.perf_counter()
    return {"ply_write_s": written - start, "ply_read_s": read - written}


def run_child(method: str, path: Path, timeout: float) -> dict[str, Any]:
    """:func:`child` in a fresh interpreter (same niceness); an error or timeout is recorded."""
    cmd = [sys.executable, "-m", "bench.speed", "--child", method, str(path)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"method": method, "error": f"killed after {timeout:.0f} s"}
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or [f"exit {proc.returncode}"]
        return {"method": method, "error": tail[0]}
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def _stages(t: dict[str, float]) -> str:
    parts = [f"{k} {v / 1e3:.2f}" for k, v in t.items() if k not in ("total", "convert")]
    return " · ".join(parts)


COLUMNS = [
    ("method", "method", ""),
    ("stages", "stages (s)", ""),
    ("total_s", "total s", ".2f"),
    ("convert_s", "convert s", ".2f"),
    ("pts_per_s", "points/s", ",.0f"),
    ("peak_rss_mb", "peak RSS MB", ".0f"),
    ("rss_before_mb", "RSS before MB", ".0f"),
    ("time_ratio", "time ×scanclean", ".2f"),
    ("rss_ratio", "RSS ×scanclean", ".2f"),
]


def _row(record: dict[str, Any]) -> dict[str, Any]:
    if "error" in record:
        return {"method": record["method"], "stages": record["error"]}
    t = record["timings_ms"]
    total = t["total"] / 1e3
    return {
        **record,
        "stages": _stages(t),
        "total_s": total,
        "convert_s": t.get("convert", 0.0) / 1e3,
        "pts_per_s": record["n"] / total if total > 0 else None,
    }


GROWTH_SIZES = (10_000, 30_000, 100_000, 300_000, 1_000_000, 3_000_000)

GROWTH_COLUMNS = [
    ("n", "points", ","),
    ("stages", "stages (s)", ""),
    ("total_s", "total s", ".2f"),
    ("us_per_point", "µs/point", ".2f"),
    ("peak_rss_mb", "peak RSS MB", ".0f"),
    ("bytes_per_point", "(peak − before) B/point", ".0f"),
]


def growth(sizes: Sequence[int], budget: float) -> list[dict[str, Any]]:
    """scanclean alone at every size, each in a fresh child; time and memory per point."""
    rows: list[dict[str, Any]] = []
    for size in sorted(sizes):
        record = run_child("scanclean", input_path(size), timeout=4 * budget)
        row = _row(record)
        row["n"] = size
        if "total_s" in row:
            row["us_per_point"] = 1e6 * row["total_s"] / size
            extra = row["peak_rss_mb"] - row["rss_before_mb"]
            row["bytes_per_point"] = extra * 2**20 / size
        rows.append(row)
        print(f"{size:,} points: {row.get('total_s', row['stages'])}", file=sys.stderr)
    return rows


def cli_run(size: int) -> dict[str, Any]:
    """The whole ``scanclean denoise`` command on the torus of ``size`` points: wall time and
    the peak RSS of that process alone (``os.wait4``), reading and writing binary PLY."""
    from scanclean.core.plyio import PlyCloud, write_ply

    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.ply", Path(tmp) / "out.ply"
        write_ply(src, PlyCloud.from_points(np.load(input_path(size))))
        cmd = [sys.executable, "-m", "scanclean", "denoise", str(src), "-o", str(dst), "-q"]
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        err = proc.stderr.read().decode() if proc.stderr else ""
    return {
        "n": size,
        "wall_s": wall,
        "peak_rss_mb": usage.ru_maxrss / 1024,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "exit": proc.returncode,
        "stderr": err.strip()[-300:],
    }


_STARTUP = """
import json, time, numpy as np
from scanclean.core import denoise
from scanclean.core.synthetic import make_scan
pts = make_scan("torus", 5000, noise=0.01, outliers=0.1, rng=np.random.default_rng(0)).points
t0 = time.perf_counter(); denoise(pts); t1 = time.perf_counter(); denoise(pts)
t2 = time.perf_counter()
print(json.dumps({"first_s": t1 - t0, "second_s": t2 - t1}))
"""


def startup() -> dict[str, float]:
    """Kernel load (warm on-disk cache) and first-use compilation (empty cache), in fresh
    processes: the first ``denoise`` of 5,000 points minus the second."""

    def once(env: dict[str, str]) -> dict[str, float]:
        cmd = [sys.executable, "-c", _STARTUP]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env).stdout
        result: dict[str, float] = json.loads(out.strip().splitlines()[-1])
        return result

    env = dict(os.environ)
    once(env)  # make sure the regular cache is warm
    warm = once(env)
    with tempfile.TemporaryDirectory() as tmp:
        cold = once({**env, "NUMBA_CACHE_DIR": tmp})
    return {
        "load_s": warm["first_s"] - warm["second_s"],
        "compile_s": cold["first_s"] - cold["second_s"],
        "denoise_5k_s": warm["second_s"],
    }


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", type=int, help="default 10k 100k 1M (growth: 10k…3M)")
    parser.add_argument(
        "--methods", nargs="+", default=list(DEFAULT_METHODS), choices=list(METHODS)
    )
    parser.add_argument("--budget", type=float, default=150.0, help="seconds per run (see doc)")
    parser.add_argument("--child", nargs=2, metavar=("METHOD", "NPY"), help=argparse.SUPPRESS)
    parser.add_argument("--growth", action="store_true", help="scanclean alone, 10k to 3M")
    parser.add_argument("--cli", type=int, metavar="N", help="time the CLI on N points")
    parser.add_argument("--startup", action="store_true", help="kernel load and compile time")
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child[0], Path(args.child[1]))))
        return
    if args.growth or args.cli or args.startup:
        print(header())
        extra: dict[str, Any] = {"machine": machine(), "args": vars(args)}
        if args.startup:
            extra["startup"] = times = startup()
            print(
                f"\nkernel load (warm cache) {times['load_s']:.2f} s; first-use compilation "
                f"(empty cache) {times['compile_s']:.2f} s; denoise of 5,000 points "
                f"{times['denoise_5k_s']:.2f} s"
            )
        if args.cli:
            extra["cli"] = cli = cli_run(args.cli)
            print(
                f"\nCLI `scanclean denoise` on {args.cli:,} points (binary PLY in and out): "
                f"{cli['wall_s']:.2f} s wall, {cli['cpu_s']:.2f} s CPU, peak RSS "
                f"{cli['peak_rss_mb']:.0f} MB, exit {cli['exit']} {cli['stderr']}"
            )
        if args.growth:
            run_child("scanclean", input_path(5000), timeout=600)  # compile, untimed
            print("\n### Growth, scanclean alone (torus, 1 % noise, 10 % outliers)\n")
            extra["growth"] = grown = growth(args.sizes or GROWTH_SIZES, args.budget)
            print("\n" + table(grown, GROWTH_COLUMNS))
        write_json("speed-extra", extra)
        return

    payload: dict[str, Any] = {"machine": machine(), "args": vars(args), "sizes": {}}
    print(header())
    if any(m.startswith("scanclean") for m in args.methods):
        # Compile scanclean's numba kernels into the on-disk cache once, untimed.
        run_child("scanclean", input_path(5000), timeout=600)
    last: dict[str, tuple[int, float]] = {}  # method -> (size, seconds) of its last run
    for size in sorted(args.sizes or (10_000, 100_000, 1_000_000)):
        path = input_path(size)
        rows: list[dict[str, Any]] = []
        for method in args.methods:
            if method in last:
                prev_size, prev_s = last[method]
                predicted = prev_s * size / prev_size
                if predicted > args.budget:
                    note = f"skipped: ~{predicted:.0f} s predicted > budget {args.budget:.0f} s"
                    rows.append({"method": method, "stages": note, "skipped": True})
                    continue
            record = run_child(method, path, timeout=2 * args.budget)
            row = _row(record)
            if "total_s" in row:
                last[method] = (size, row["wall_s"])
            else:
                last[method] = (size, float("inf"))
            rows.append(row)
        ours = next((r for r in rows if r["method"] == "scanclean" and "total_s" in r), None)
        for r in rows:
            if ours is not None and "total_s" in r:
                r["time_ratio"] = r["total_s"] / ours["total_s"]
                r["rss_ratio"] = r["peak_rss_mb"] / ours["peak_rss_mb"]
        print(f"\n### {size:,} points (torus, 1 % noise, 10 % outliers)\n")
        print(table(rows, COLUMNS))
        if ours is not None and "ply_read_s" in ours:
            print(
                f"\nscanclean PLY I/O (binary little-endian, {size:,} points, core.plyio): "
                f"read {1e3 * ours['ply_read_s']:.1f} ms, "
                f"write {1e3 * ours['ply_write_s']:.1f} ms; "
                f"warm-up (kernel load, 5,000 points) {ours['warmup_s']:.2f} s"
            )
        sys.stdout.flush()
        payload["sizes"][str(size)] = rows
        write_json("speed", payload)
    print("\nJSON: bench/results/speed.json")


if __name__ == "__main__":
    main()
