"""Small pieces shared by the benchmark commands: method output, timing, tables, JSON."""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from scanclean.core._types import Floats, Indices, Normals, Points

#: Project root (the folder holding ``bench/``) and the shared data next to it.
ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data" / "scans"
RESULTS = ROOT / "bench" / "results"


@dataclass(frozen=True)
class MethodOutput:
    """What every benchmarked method returns.

    Attributes
    ----------
    points : (m, 3) float64 ndarray
        The cleaned cloud.
    kept_index : (m,) int64 ndarray or None
        Input index of each output point; None when the method does not say (then it is
        assumed to keep every point, in order, if ``m == n``).
    normals : (m, 3) float64 ndarray or None
        Normals the method computed, if any.
    timings_ms : dict of str to float
        Wall time in ms: always ``"total"`` (the algorithm, excluding conversion to and from
        the peer's own data structure), plus per-stage entries and ``"convert"`` when known.
    """

    points: Points
    kept_index: Indices | None
    normals: Normals | None
    timings_ms: dict[str, float] = field(default_factory=dict)


class Stopwatch:
    """Accumulates named wall-time sections in ms."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + 1e3 * (time.perf_counter() - start)

    def timings(self, *, exclude: Sequence[str] = ("convert",)) -> dict[str, float]:
        """Sections plus ``total`` = sum of the sections not in ``exclude``."""
        total = sum(v for k, v in self.ms.items() if k not in exclude)
        return {**self.ms, "total": total}


def median_spacing(points: Points) -> float:
    """Median distance of each point to its nearest other point."""
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(np.asarray(d)[:, 1]))


def nearest_distance(source: Points, target: Points) -> Floats:
    """Distance from each ``source`` point to its nearest ``target`` point, ``(len(source),)``."""
    if len(target) == 0:
        return np.full(len(source), np.inf)
    d, _ = cKDTree(target).query(source, k=1)
    return np.asarray(d, dtype=np.float64)


# --- tables ------------------------------------------------------------------------------------


def _fmt(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, str):
        return value
    return format(value, spec)


def table(rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str, str]]) -> str:
    """Render rows as an aligned markdown table.

    Parameters
    ----------
    rows : sequence of dict
        One dict per row.
    columns : sequence of (key, header, format spec)
        Which keys to show, their header and a ``format`` spec (``""`` for strings).
    """
    cells = [[_fmt(r.get(key), spec) for key, _, spec in columns] for r in rows]
    headers = [h for _, h, _ in columns]
    left = [i == 0 or spec == "" for i, (_, _, spec) in enumerate(columns)]
    widths = [max([len(h)] + [len(c[i]) for c in cells]) for i, h in enumerate(headers)]

    def line(values: Sequence[str]) -> str:
        parts = [
            v.ljust(w) if lft else v.rjust(w)
            for v, w, lft in zip(values, widths, left, strict=True)
        ]
        return "| " + " | ".join(parts) + " |"

    rule = (
        "|"
        + "|".join(
            "-" * (w + 1) + ("-" if lft else ":") for w, lft in zip(widths, left, strict=True)
        )
        + "|"
    )
    return "\n".join([line(headers), rule, *(line(c) for c in cells)])


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
        "load_average": os.getloadavg(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def header() -> str:
    """One line naming the commit, the machine and its load (timings depend on all three)."""
    commit = ROOT / "COMMIT"
    if commit.exists():
        rev = commit.read_text().strip()
    else:
        proc = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=False,
        )
        rev = proc.stdout.strip() or "unknown"
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    now = time.strftime("%H:%M UTC", time.gmtime())
    return f"scanclean {rev} · {os.cpu_count()} CPUs · load average {load} · {now}"


def write_json(name: str, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``bench/results/<name>.json`` and return the path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=1, default=_json_default) + "\n")
    return path


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
