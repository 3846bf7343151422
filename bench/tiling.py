"""Tiled runs against untiled ones, a 10M-point scan under a memory budget, the memory model.

Commands (each prints a table; children run in their own processes so peak RSS is theirs)::

    python -m bench.tiling agree  [--points 1000000] [--tile-points 250000] [--noise 0.0005]
    python -m bench.tiling big    [--points 10000000] [--budget 4G]
    python -m bench.tiling memory [--points 100000 400000 1000000] [--k 24 64 256]

``agree``: untiled vs tiled on a torus with 1 % outliers (σ = 0.05 % of the diagonal): time
per point, peak RSS, and the agreement of core.tiling.agreement (labels, positions within
0.01 s̄, the worst difference and its distance to the nearest tile border). ``big``: writes a
binary float32 PLY of a generated scan to a temporary folder and cleans it with
``scanclean denoise --memory-budget``, reporting wall time and the CLI's peak RSS. ``memory``:
peak RSS of untiled runs, for the linear model of core.tiling.estimate_peak_bytes.

Figures on the project's 2-core machine are slowed by whatever else runs on it.
"""

from __future__ import annotations

import argparse
import pickle
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import header, table
from scanclean.core.synthetic import make_scan

NOISE, OUTLIERS = 0.0005, 0.01


def torus_scan(n: int, noise: float = NOISE) -> np.ndarray[Any, Any]:
    return make_scan(
        "torus", n, noise=noise, outliers=OUTLIERS, rng=np.random.default_rng(0)
    ).points


def _peak_rss() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def child(mode: str, n: int, tile_points: int, k: int, out: Path, noise: float = NOISE) -> None:
    """One run in this process; pickles ``{result, seconds, peak_rss, border}`` to ``out``."""
    from scanclean.core.params import DenoiseParams
    from scanclean.core.pipeline import denoise
    from scanclean.core.tile_agreement import border_distance
    from scanclean.core.tiling import plan_tiles, run_tiles

    points = torus_scan(n, noise)
    params = DenoiseParams.model_validate({"small_scale": {"k": k}}) if k else DenoiseParams()
    start = time.perf_counter()
    border = None
    if mode == "untiled":
        result = denoise(points, params)
    else:
        plan = plan_tiles(points, params, tile_points=tile_points)
        result = run_tiles(points, plan)
    seconds = time.perf_counter() - start
    if mode != "untiled":  # the bench's own analysis: not part of the tiled run's time
        border = border_distance(points, plan)
    record = {"result": result, "seconds": seconds, "peak_rss": _peak_rss(), "border": border}
    out.write_bytes(pickle.dumps(record))


def _run_child(*args: str) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp, "r.pkl")
        flags = [a for a in args if a.startswith("--")]
        positional = [a for a in args if not a.startswith("--")]
        cmd = [sys.executable, "-m", "bench.tiling", "child", *positional, str(out), *flags]
        subprocess.run(cmd, check=True)
        record: dict[str, Any] = pickle.loads(out.read_bytes())
        return record


def agree(n: int, tile_points: int, noise: float = NOISE) -> str:
    """Untiled vs tiled at ``n`` points (noise σ as a fraction of the diagonal): time,
    memory, agreement."""
    from scanclean.core.tile_agreement import agreement

    untiled = _run_child("untiled", str(n), "0", "0", f"--noise={noise}")
    tiled = _run_child("tiled", str(n), str(tile_points), "0", f"--noise={noise}")
    found = agreement(tiled["border"], untiled["result"], tiled["result"])
    rows = []
    for name, rec in (("untiled", untiled), (f"tiles of {tile_points:,}", tiled)):
        res = rec["result"]
        rows.append({
            "run": name, "points": res.counts["input"], "tiles": res.counts.get("tiles", 1),
            "us_per_point": 1e6 * rec["seconds"] / res.counts["input"],
            "peak_mb": rec["peak_rss"] / 2**20,
            "kept": res.counts["kept"], "segments": res.counts["segments"],
        })  # fmt: skip
    cols = [("run", "run", "s"), ("points", "points", ",d"), ("tiles", "tiles", "d"),
            ("us_per_point", "µs/point", ".1f"), ("peak_mb", "peak RSS MB", ".0f"),
            ("kept", "kept", ",d"), ("segments", "segments", "d")]  # fmt: skip
    ratio = tiled["seconds"] / untiled["seconds"]
    return "\n".join([
        table(rows, cols),
        f"tiled / untiled time: {ratio:.2f}",
        f"labels equal: {100 * found.labels:.3f} %   positions within 0.01 s̄: "
        f"{100 * found.positions:.3f} %",
        f"worst position difference {found.worst:.3g} s̄, at {found.worst_border:.1f} s̄ from "
        f"the nearest tile border; points with different labels lie at a median "
        f"{found.label_border:.1f} s̄ from a border, points off by more than 0.01 s̄ at "
        f"{found.position_border:.1f} s̄ (all points: {found.typical_border:.1f} s̄)",
        f"position offsets (s̄): 99th percentile {found.p99:.2g}, 99.9th {found.p999:.2g}",
        f"segments untiled / tiled: {found.segments[0]} / {found.segments[1]}",
    ])  # fmt: skip


def write_scan(path: Path, n: int) -> int:
    """A binary little-endian float32 PLY of the generated torus (n + 1 % outliers)."""
    points = torus_scan(n).astype("<f4")
    head = (f"ply\nformat binary_little_endian 1.0\ncomment bench.tiling torus\n"
            f"element vertex {len(points)}\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n")  # fmt: skip
    with path.open("wb") as f:
        f.write(head.encode())
        points.tofile(f)
    return len(points)


def big(n: int, budget: str) -> str:
    """``scanclean denoise --memory-budget`` on a generated ``n``-point binary scan."""
    with tempfile.TemporaryDirectory() as tmp:
        source, target = Path(tmp, "big.ply"), Path(tmp, "out.ply")
        count = write_scan(source, n)
        cmd = [sys.executable, "-m", "scanclean", "denoise", str(source), "-o", str(target),
               "--memory-budget", budget]  # fmt: skip
        start = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:  # e.g. a budget too small for the driver: say what the CLI said
            sys.exit(f"scanclean denoise exited {done.returncode}:\n{done.stderr.strip()}")
        seconds = time.perf_counter() - start
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
        size = source.stat().st_size
    row = {"points": count, "file_mb": size / 2**20, "budget": budget, "seconds": seconds,
           "us_per_point": 1e6 * seconds / count, "peak_mb": peak / 2**20}  # fmt: skip
    cols = [("points", "points", ",d"), ("file_mb", "file MB", ".0f"), ("budget", "budget", "s"),
            ("seconds", "wall s", ".0f"), ("us_per_point", "µs/point", ".1f"),
            ("peak_mb", "peak RSS MB", ".0f")]  # fmt: skip
    return table([row], cols) + "\n\n" + done.stdout


def memory(sizes: Sequence[int], ks: Sequence[int]) -> str:
    """Peak RSS of untiled runs, beside core.tiling.estimate_peak_bytes."""
    from scanclean.core.params import DenoiseParams
    from scanclean.core.tiling import estimate_peak_bytes

    rows = []
    for n in sizes:
        for k in ks:
            rec = _run_child("untiled", str(n), "0", str(k))
            est = estimate_peak_bytes(n, DenoiseParams.model_validate({"small_scale": {"k": k}}))
            rows.append({"points": n, "k": k, "peak_mb": rec["peak_rss"] / 2**20,
                         "estimate_mb": est / 2**20, "ratio": est / rec["peak_rss"]})  # fmt: skip
    cols = [("points", "points", ",d"), ("k", "k", "d"), ("peak_mb", "peak RSS MiB", ".0f"),
            ("estimate_mb", "estimate MiB", ".0f"),
            ("ratio", "estimate / peak", ".2f")]  # fmt: skip
    return table(rows, cols)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.tiling", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    a = sub.add_parser("agree")
    a.add_argument("--points", type=int, default=1_000_000)
    a.add_argument("--tile-points", type=int, default=250_000)
    a.add_argument("--noise", type=float, default=NOISE, help="σ / diagonal (default 0.0005)")
    b = sub.add_parser("big")
    b.add_argument("--points", type=int, default=10_000_000)
    b.add_argument("--budget", default="4G")
    m = sub.add_parser("memory")
    m.add_argument("--points", type=int, nargs="+", default=[100_000, 400_000, 1_000_000])
    m.add_argument("--k", type=int, nargs="+", default=[24, 64, 256])
    c = sub.add_parser("child")
    for name in ("mode", "n", "tile_points", "k", "out"):
        c.add_argument(name)
    c.add_argument("--noise", type=float, default=NOISE)
    args = parser.parse_args(argv)
    if args.command == "child":
        child(args.mode, int(args.n), int(args.tile_points), int(args.k), Path(args.out),
              args.noise)  # fmt: skip
        return
    print(header())
    if args.command == "agree":
        print(agree(args.points, args.tile_points, args.noise))
    elif args.command == "big":
        print(big(args.points, args.budget))
    else:
        print(memory(args.points, args.k))


if __name__ == "__main__":
    main()
