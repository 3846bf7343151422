"""Accuracy of scanclean and its peers on shapes with a known true surface.

Usage::

    python -m bench.quality [--quick] [--cases NAME ...] [--methods NAME ...] [--n 30000]

Cases are ``<shape>-n<noise %>-o<outliers %>`` for shape in sphere, torus, cube, fandisk, noise
0.5/1/2 % of the bounding-box diagonal and outliers 0/10/30 % of the surface points, and
``bunny-<scan>`` / ``bunny-<scan>-o10`` for the six raw bunny scans (without / with 10 %
injected outliers), and ``wall-g3/5/10``: a thin wall (two noisy sheets 3, 5, 10 grid
spacings apart, σ = half a spacing). ``--cases`` takes full names or a family (``cube``, ``bunny``).
``--quick`` runs a small subset. One table per case, one row per method (see
:mod:`bench.metrics` for the definitions), then a summary against the issue's targets; JSON
in ``bench/results/quality[-quick].json``.
"""

from __future__ import annotations

import argparse
import re
import sys
import traceback
from collections.abc import Sequence
from typing import Any

import numpy as np

from bench.common import header, machine, table, write_json
from bench.metrics import evaluate
from bench.peers import METHODS, get_method
from bench.shapes import (
    BUNNY_SCANS,
    Case,
    bunny_case,
    pole_case,
    synthetic_case,
    two_noise_case,
    wall_case,
)

SHAPES = ("sphere", "torus", "cube", "fandisk")
#: Thin walls: two noisy sheets this many grid spacings apart (σ = half a spacing).
WALL_GAPS = (3, 5, 10)
#: Noise ratios of the two halves of bench.shapes.two_noise_case's plane.
TWO_NOISE = (10, 20)
#: Ground spacings (cm) of bench.shapes.pole_case's scene of nine thin poles.
POLE_GROUNDS = (5, 2.5)
NOISES = (0.5, 1.0, 2.0)
OUTLIERS = (0.0, 10.0, 30.0)
#: Shapes with creases at the noise of a metrology scanner (no outliers): there stage 1's
#: spheres are many σ wide, and what they do at a crease shows (crease del %, crease mean).
CREASE_SHAPES = ("cube", "fandisk")
LOW_NOISES = (0.05, 0.2)
QUICK = (
    "sphere-n1-o10",
    "torus-n1-o30",
    "cube-n1-o10",
    "cube-n2-o0",
    "fandisk-n1-o10",
    "wall-g3",
    "bunny-bun000",
    "bunny-bun000-o10",
)
_SYNTHETIC = r"(sphere|torus|cube|plane|fandisk)-n[\d.]+-o[\d.]+"
PEERS = tuple(m for m in METHODS if m not in ("noisy",) and not m.startswith("scanclean"))


def all_cases() -> list[str]:
    """Every case name, in run order."""
    names = [f"{s}-n{n:g}-o{o:g}" for s in SHAPES for n in NOISES for o in OUTLIERS]
    names += [f"{s}-n{n:g}-o0" for s in CREASE_SHAPES for n in LOW_NOISES]
    names += [f"wall-g{g}" for g in WALL_GAPS]
    names += [f"twonoise-r{r}" for r in TWO_NOISE]
    names += [f"poles-g{g:g}" for g in POLE_GROUNDS]
    return names + [f"bunny-{scan}{sfx}" for scan in BUNNY_SCANS for sfx in ("", "-o10")]


def select_cases(requested: Sequence[str] | None, *, quick: bool) -> list[str]:
    """Expand families (``cube``, ``bunny``) and check names."""
    if not requested:
        return list(QUICK) if quick else all_cases()
    names: list[str] = []
    known = all_cases()
    for item in requested:
        family = [c for c in known if c.split("-")[0] == item]
        if family:
            names += family
        elif (
            re.fullmatch(r"(sphere|torus|cube|plane|fandisk)-n[\d.]+-o[\d.]+", item)
            or item in known
        ):
            names.append(item)
        else:
            raise SystemExit(f"unknown case {item!r}; e.g. {', '.join(QUICK)}")
    return names


def build_case(name: str, n_points: int, seed: int) -> Case:
    """The case called ``name``."""
    if name.startswith("bunny-"):
        scan, _, outliers = name.removeprefix("bunny-").partition("-o")
        return bunny_case(scan, outliers=float(outliers or 0) / 100, seed=seed)
    if name.startswith("wall-g"):
        return wall_case(float(name.removeprefix("wall-g")), n_points, seed=seed)
    if name.startswith("poles-g"):
        return pole_case(float(name.removeprefix("poles-g")), seed=seed)
    if name.startswith("twonoise-r"):
        return two_noise_case(float(name.removeprefix("twonoise-r")), n_points, seed=seed)
    shape, noise, outliers = re.fullmatch(r"(\w+)-n([\d.]+)-o([\d.]+)", name).groups()  # type: ignore[union-attr]
    return synthetic_case(
        shape, n_points, noise=float(noise) / 100, outliers=float(outliers) / 100, seed=seed
    )


def _unit(case: Case) -> tuple[float, str]:
    """Scale and name of the length unit the tables use for ``case``."""
    if case.name.startswith("bunny-"):
        return 1e6, "µm"
    return 1e3 / case.diagonal, "‰diag"


COLUMNS = [
    ("method", "method", ""),
    ("mean_u", "mean", ".3f"),
    ("p95_u", "p95", ".3f"),
    ("chamfer_u", "chamfer", ".3f"),
    ("precision", "prec", ".3f"),
    ("recall", "recall", ".3f"),
    ("recall_far", "rec>3σ", ".4f"),
    ("surface_deleted_pct", "surf del %", ".2f"),
    ("dropped_pct", "drop %", ".2f"),
    ("crease_normal_error", "crease °", ".1f"),
    ("crease_deleted_pct", "crease del %", ".2f"),
    ("crease_mean_u", "crease mean", ".3f"),
    ("time_s", "time s", ".2f"),
]


def run_case(case: Case, methods: Sequence[str]) -> list[dict[str, Any]]:
    """Run every method on ``case``; one row per method (errors recorded, not raised)."""
    scale, _ = _unit(case)
    rows: list[dict[str, Any]] = []
    for name in methods:
        row: dict[str, Any] = {"method": name}
        try:
            # What a user of each method would know: where the scanner is (range scans) and
            # whether the data holds outliers at all (a removal step is then skipped).
            out = get_method(name)(
                case.points, view=case.view, outliers=bool(case.is_outlier.any())
            )
            row |= evaluate(case, out)
            row["dropped_pct"] = 100.0 * (1.0 - len(out.points) / len(case.points))
            row["timings_ms"] = out.timings_ms
            row["time_s"] = out.timings_ms["total"] / 1e3
        except Exception as exc:  # a peer failing must not stop the benchmark
            traceback.print_exc(file=sys.stderr)
            row["error"] = f"{type(exc).__name__}: {exc}"
            row["method"] = f"{name} (failed)"
        for key in ("mean", "p95", "chamfer", "crease_mean"):
            value = row.get(key)
            row[f"{key}_u"] = None if value is None else value * scale
        rows.append(row)
    return rows


def summarise(name: str, case: Case, rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """scanclean against the best peer, and the issue's outlier targets."""
    scale, unit = _unit(case)
    by = {r["method"]: r for r in rows}
    peers = [r for r in rows if r["method"] in PEERS and r.get("mean") is not None]
    ours = by.get("scanclean", {})
    best = min(peers, key=lambda r: r["mean"]) if peers else None
    summary: dict[str, Any] = {"case": name, "unit": unit}
    if best is not None and ours.get("mean") is not None:
        summary |= {
            "scanclean_mean": ours["mean"] * scale,
            "best_peer": best["method"],
            "best_peer_mean": best["mean"] * scale,
            "ratio": ours["mean"] / best["mean"],
        }
    far, deleted = ours.get("recall_far"), ours.get("surface_deleted_pct")
    summary["recall_far"] = far
    summary["surface_deleted_pct"] = deleted
    summary["mean_ok"] = "yes" if summary.get("ratio", 2.0) <= 1.0 else "NO"
    # Issue targets: recall ≥ 0.995 beyond 3σ (where there are outliers), ≤ 0.5 % surface lost.
    recall_ok = far is None or far >= 0.995
    summary["outliers_ok"] = "yes" if recall_ok and (deleted or 0.0) <= 0.5 else "NO"
    return summary


SUMMARY_COLUMNS = [
    ("case", "case", ""),
    ("unit", "unit", ""),
    ("scanclean_mean", "scanclean mean", ".3f"),
    ("best_peer", "best peer (mean)", ""),
    ("best_peer_mean", "its mean", ".3f"),
    ("ratio", "ours/best", ".2f"),
    ("mean_ok", "≤ best?", ""),
    ("recall_far", "rec>3σ", ".4f"),
    ("surface_deleted_pct", "surf del %", ".2f"),
    ("outliers_ok", "rec≥.995 & del≤.5 %?", ""),
]


def crease_normals(seeds: Sequence[int]) -> list[dict[str, Any]]:
    """Near-crease normal error of each method's own normals (issue 9 §3), one row per seed.

    The case of ``tests/core/test_pipeline.py``'s crease test: a cube of 8000 points with
    0.5 % isotropic noise (``core.synthetic.make_scan``), points whose true sample lies within
    0.1 (about 2.5 spacings) of a second face. Columns: scanclean's output normals; PCA
    normals of the noisy input over scanclean's k; isotropic smoothing (each point to its
    k-NN centroid, then PCA over k); CGAL bilateral k = 120's own normals. Mean sign-free
    angle to the true face normal, in degrees.
    """
    from scanclean.core import denoise
    from scanclean.core.features import local_frames
    from scanclean.core.neighbors import build_tree, knn
    from scanclean.core.synthetic import make_scan

    def angle(a: Any, b: Any) -> float:
        cos = np.clip(np.abs(np.einsum("nd,nd->n", a, b)), 0.0, 1.0)
        return float(np.degrees(np.arccos(cos)).mean())

    rows: list[dict[str, Any]] = []
    for seed in seeds:
        scan = make_scan("cube", 8000, noise=0.005, rng=np.random.default_rng(seed))
        near = np.sort(np.abs(scan.clean), axis=1)[:, 1] > 0.9
        r = denoise(scan.points)
        k = int(r.params.small_scale.k or 24)
        _, idx = knn(build_tree(scan.points), scan.points, k)
        smooth = scan.points[idx].mean(axis=1)
        _, idx_s = knn(build_tree(smooth), smooth, k)
        cgal = get_method("cgal-bilateral-k120")(scan.points, outliers=False)
        assert cgal.normals is not None
        assert cgal.kept_index is not None
        ours_near = near[r.source_index]
        rows.append(
            {
                "seed": seed,
                "scanclean": angle(r.normals[ours_near], scan.normals[r.source_index][ours_near]),
                "raw_pca": angle(local_frames(scan.points, idx).normals[near], scan.normals[near]),
                "isotropic": angle(local_frames(smooth, idx_s).normals[near], scan.normals[near]),
                "cgal_bilateral_k120": angle(
                    cgal.normals[near[cgal.kept_index]],
                    scan.normals[cgal.kept_index][near[cgal.kept_index]],
                ),
                "segments": r.counts["segments"],
            }
        )
        rows[-1]["ratio_to_raw"] = rows[-1]["scanclean"] / rows[-1]["raw_pca"]
    return rows


CREASE_COLUMNS = [
    ("seed", "seed", ""),
    ("scanclean", "scanclean °", ".2f"),
    ("raw_pca", "raw PCA °", ".2f"),
    ("isotropic", "isotropic °", ".2f"),
    ("cgal_bilateral_k120", "CGAL bilateral k120 °", ".2f"),
    ("ratio_to_raw", "ours/raw", ".3f"),
    ("segments", "segments", ""),
]


def _warm_up(methods: Sequence[str]) -> None:
    """Load scanclean's numba kernels (compiled once, cached on disk) before anything is timed."""
    for name in methods:
        if name.startswith("scanclean"):
            get_method(name)(synthetic_case("sphere", 3000, noise=0.01, outliers=0.1).points)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small subset of the cases")
    parser.add_argument("--cases", nargs="+", help="case names or families (default: all)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--n", type=int, default=30_000, help="surface points per synthetic case")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--crease-normals",
        type=int,
        metavar="SEEDS",
        help="instead: the near-crease normal table (issue 9 §3) over seeds 0..SEEDS-1",
    )
    args = parser.parse_args(argv)
    if args.crease_normals:
        print(header())
        print("\n### Near-crease normal error, cube 8000 points, 0.5 % noise\n")
        print(table(crease_normals(range(args.crease_normals)), CREASE_COLUMNS))
        return

    names = select_cases(args.cases, quick=args.quick)
    print(header())
    _warm_up(args.methods)
    out_name = "quality-quick" if args.quick and not args.cases else "quality"
    payload: dict[str, Any] = {"machine": machine(), "args": vars(args), "cases": {}}
    summaries: list[dict[str, Any]] = []
    for name in names:
        case = build_case(name, args.n, args.seed)
        rows = run_case(case, args.methods)
        _, unit = _unit(case)
        n_out = int(case.is_outlier.sum())
        print(
            f"\n### {name}: {len(case.points):,} points ({n_out:,} outliers), "
            f"σ = {case.sigma:.4g}, lengths in {unit}\n"
        )
        print(table(rows, COLUMNS), flush=True)
        summaries.append(summarise(name, case, rows))
        payload["cases"][name] = {
            "n_points": len(case.points),
            "n_outliers": n_out,
            "sigma": case.sigma,
            "diagonal": case.diagonal,
            "rows": [{k: v for k, v in r.items() if not k.endswith("_u")} for r in rows],
        }
        payload["summary"] = summaries
        write_json(out_name, payload)
    print("\n### Summary: scanclean (default) against the best peer by mean distance\n")
    print(table(summaries, SUMMARY_COLUMNS))
    print(f"\nJSON: bench/results/{out_name}.json")


if __name__ == "__main__":
    main()
