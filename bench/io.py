"""PLY I/O: peak memory and time of ``read_ply`` / ``write_ply`` on big generated scans.

Writes a scan-like vertex table (``float x y z``, ``uchar red green blue``, ``float
intensity``: 19 bytes a row in binary, about 45 characters in ASCII) of each size as
``binary_little_endian`` and ``ascii`` PLY into a temporary folder, then reads each file
``--repeat`` times, every time in a fresh interpreter, so the child's peak RSS (``VmHWM``:
``ru_maxrss`` would carry the parent's peak across ``exec``) is that read alone. **RSS ×file**
is (peak RSS − RSS before the call) / file size, the number the targets are about (≤ 1.2 for
binary, ≤ 3 for ASCII); the interpreter with numpy and scanclean, about 30 MB, is the
"before". Time is the best of the repeats. ``write`` rows time
``write_ply`` of the cloud just read (the same child, after the read's peak was taken).

``--code DIR`` measures another checkout (its ``scanclean`` is imported in the child), e.g.
``--code /work/main`` for the code before a change; the files are generated the same way
for both (by numpy, not by the code measured).

    nice .venv/bin/python -m bench.io --sizes 1000000 10000000
    nice .venv/bin/python -m bench.io --sizes 1000000 --code /work/main
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import ROOT, header, table, write_json

#: The vertex row of the generated scans.
LAYOUT = (
    ("x", "float", "<f4"), ("y", "float", "<f4"), ("z", "float", "<f4"),
    ("red", "uchar", "u1"), ("green", "uchar", "u1"), ("blue", "uchar", "u1"),
    ("intensity", "float", "<f4"),
)  # fmt: skip
ENCODINGS = ("binary_little_endian", "ascii")

#: Runs in the child interpreter (``python -c``) with the measured checkout first on sys.path.
CHILD = """
import json, sys, time
def status(key):  # MiB; VmHWM is this process's peak (ru_maxrss would carry the parent's)
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith(key + ":")) / 1024
from scanclean.core.plyio import read_ply, write_ply
before = status("VmRSS")
start = time.perf_counter()
cloud = read_ply(sys.argv[1])
read_s = time.perf_counter() - start
peak = status("VmHWM")
n = cloud.vertex_count
start = time.perf_counter()
write_ply(sys.argv[2], cloud)
write_s = time.perf_counter() - start
print(json.dumps({"before_mb": before, "peak_mb": peak, "read_s": read_s,
                  "write_s": write_s, "n": n}))
"""


def make_scan(path: Path, n: int, encoding: str, rng: np.random.Generator) -> None:
    """Write ``n`` rows of :data:`LAYOUT` to ``path`` in ``encoding``, in 1M-row blocks."""
    lines = ["ply", f"format {encoding} 1.0", "comment bench.io", f"element vertex {n}"]
    lines += [f"property {t} {name}" for name, t, _ in LAYOUT]
    dt = np.dtype([(name, code) for name, _, code in LAYOUT])
    with path.open("wb") as f:
        f.write(("\n".join(lines) + "\nend_header\n").encode())
        for start in range(0, n, 1_000_000):
            m = min(1_000_000, n - start)
            rows = np.empty(m, dt)
            for name in ("x", "y", "z"):
                rows[name] = rng.normal(scale=10.0, size=m).round(5)
            for name in ("red", "green", "blue"):
                rows[name] = rng.integers(0, 256, m)
            rows["intensity"] = rng.random(m).round(4)
            if encoding == "ascii":
                np.savetxt(f, rows, fmt="%.5f %.5f %.5f %d %d %d %.4f")
            else:
                f.write(rows.tobytes())


def measure(code: Path, path: Path, out: Path, repeat: int) -> dict[str, Any]:
    """Read ``path`` ``repeat`` times with ``code``'s reader, each in a fresh interpreter."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    runs = []
    for _ in range(repeat):
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, str(path), str(out)],
            cwd=code, env=env, capture_output=True, text=True, check=False,
        )  # fmt: skip
        if proc.returncode != 0:
            tail = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
            return {"error": tail}
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    size_mb = path.stat().st_size / 2**20
    peak = max(r["peak_mb"] for r in runs)
    before = min(r["before_mb"] for r in runs)
    return {
        "file_mb": size_mb,
        "before_mb": before,
        "peak_mb": peak,
        "rss_ratio": (peak - before) / size_mb,
        "read_s": min(r["read_s"] for r in runs),
        "write_s": min(r["write_s"] for r in runs),
        "mb_per_s": size_mb / min(r["read_s"] for r in runs),
    }


COLUMNS = [
    ("case", "case", ""),
    ("file_mb", "file MB", ".1f"),
    ("read_s", "read s", ".2f"),
    ("mb_per_s", "read MB/s", ".0f"),
    ("peak_mb", "peak RSS MB", ".0f"),
    ("before_mb", "RSS before MB", ".0f"),
    ("rss_ratio", "RSS ×file", ".2f"),
    ("write_s", "write s", ".2f"),
    ("error", "error", ""),
]


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", type=int, default=[1_000_000, 10_000_000])
    parser.add_argument("--encodings", nargs="+", default=list(ENCODINGS), choices=ENCODINGS)
    parser.add_argument("--repeat", type=int, default=3, help="reads per file (best time)")
    parser.add_argument("--code", type=Path, default=ROOT, help="checkout whose reader is run")
    parser.add_argument("--tmp", type=Path, default=None, help="folder for the files")
    args = parser.parse_args(argv)

    print(header())
    print(f"reader: {args.code.resolve()}")
    rows: list[dict[str, Any]] = []
    rng = np.random.default_rng(20140101)
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        for size in sorted(args.sizes):
            for encoding in args.encodings:
                path = Path(tmp) / f"scan-{size}-{encoding}.ply"
                make_scan(path, size, encoding, rng)
                record = measure(args.code.resolve(), path, Path(tmp) / "out.ply", args.repeat)
                rows.append({"case": f"{size:,} {encoding}", **record})
                path.unlink()
                print(f"  {rows[-1]['case']}: {record}", file=sys.stderr, flush=True)
    print()
    print(table(rows, COLUMNS))
    name = "io" if args.code.resolve() == ROOT else "io-" + args.code.resolve().name
    settings = {k: str(v) for k, v in vars(args).items()}
    print(f"\nJSON: {write_json(name, {'args': settings, 'rows': rows})}")


if __name__ == "__main__":
    main()
