"""How far the residual test's cut can move recall and deletion, with the noise level known.

Usage::

    python -m bench.residual_cut [--cases sphere-n2-o30 ...] [--cuts 2.7 2.8 2.9 3.0]
                                 [--points 30000] [--seed 0]

Issue 9 §4 asks, at 2 % noise and 30 % outliers, for far-outlier recall ≥ 0.99 (outliers
more than 3 σ from the true surface) with ≤ 0.5 % of the surface deleted, on every shape. Both
sides of that target are set by one number per point: its residual (offset from the denoised
surface, :func:`core.large_scale.surface_outliers`) against the cut, a multiple of σ̂. This
bench runs ``denoise`` with the defaults on each ``bench.quality`` case, keeps the residual
test's last-round residuals (by wrapping the function the pipeline calls), and reports:

* **σ̂/σ**: the cloud-wide noise level the test used, over the true σ;
* **oracle/σ**: 1.4826 · the median residual of the *surface* rows alone, which no estimator
  that cannot tell surface from stray points can beat (the residuals of a shape come out
  smaller or larger than its true offsets: creases are judged by the nearer of two planes);
* the default's far-outlier recall and surface deleted, as ``bench.quality`` counts them;
* for each cut t: recall and surface deleted if every row were cut at t · oracle (the count
  test's deletions included; the last round's residuals stand for all three rounds').

If no single t meets the target on every shape with the oracle's σ, no estimate of σ can with
these residuals: only a better residual could.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from bench.common import header, table
from bench.metrics import FAR
from bench.shapes import synthetic_case
from scanclean.core import (
    _kernels,  # noqa: F401  (numba's TBB layer before anything else)
    pipeline,
)
from scanclean.core.params import DenoiseParams
from scanclean.core.pipeline import Reason, denoise

CASES = ("sphere-n2-o30", "torus-n2-o30", "cube-n2-o30", "fandisk-n2-o30")
CUTS = (2.7, 2.8, 2.9, 3.0)


def _residuals_of(points: np.ndarray, params: DenoiseParams) -> tuple[Any, np.ndarray, float]:
    """``denoise(points)``, the residual test's residual of every input point (NaN where it
    was not judged, inf where no surface is near) and its cloud-wide σ̂ (of the largest call,
    with noise regimes)."""
    calls: list[tuple[np.ndarray, np.ndarray, float]] = []
    judged = getattr(pipeline, "surface_outliers")  # noqa: B009

    def recording(original: np.ndarray, *args: Any, **kwargs: Any) -> Any:
        outlier, residual, noise = judged(original, *args, **kwargs)
        calls.append((np.array(original), np.array(residual), float(noise)))
        return outlier, residual, noise

    setattr(pipeline, "surface_outliers", recording)  # noqa: B010 (the name the pipeline calls)
    try:
        result = denoise(points, params)
    finally:
        setattr(pipeline, "surface_outliers", judged)  # noqa: B010
    residual = np.full(len(points), np.nan)
    tree = cKDTree(points)
    for original, values, _ in calls:
        _, rows = tree.query(original)
        residual[rows] = values
    noise = max(calls, key=lambda c: len(c[0]))[2] if calls else float("nan")
    return result, residual, noise


def run_case(name: str, n_points: int, seed: int, cuts: Sequence[float]) -> dict[str, Any]:
    """One row of the table for the ``bench.quality`` case ``name``."""
    case = build(name, n_points, seed)
    result, residual, noise = _residuals_of(case.points, DenoiseParams())
    sigma = case.sigma
    distance, _ = case.truth.nearest(case.points)
    surface = ~case.is_outlier
    far = case.is_outlier & (distance > FAR * sigma)
    counted = result.reasons == Reason.COUNT_TEST
    deleted = result.reasons != Reason.NONE
    judged = ~np.isnan(residual)  # inf: too few surface-like neighbours, an outlier at any cut
    oracle = 1.4826 * float(np.median(residual[surface & np.isfinite(residual)]))
    row: dict[str, Any] = {
        "case": name,
        "noise": noise / sigma,
        "oracle": oracle / sigma,
        "recall": float(deleted[far].mean()),
        "deleted": 100 * float(deleted[surface].mean()),
    }
    for t in cuts:
        cut = counted | (judged & (residual > t * oracle))
        row[f"recall_{t:g}"] = float(cut[far].mean())
        row[f"deleted_{t:g}"] = 100 * float(cut[surface].mean())
    return row


def build(name: str, n_points: int, seed: int) -> Any:
    """The synthetic ``bench.quality`` case ``name`` (``<shape>-n<σ %>-o<outliers %>``)."""
    shape, noise, outliers = name.split("-")
    return synthetic_case(
        shape,
        n_points,
        noise=float(noise[1:]) / 100,
        outliers=float(outliers[1:]) / 100,
        seed=seed,
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES))
    parser.add_argument("--cuts", nargs="+", type=float, default=list(CUTS))
    parser.add_argument("--points", type=int, default=30_000, help="surface points per case")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(header())
    rows = [run_case(name, args.points, args.seed, args.cuts) for name in args.cases]
    columns = [
        ("case", "case", ""),
        ("noise", "σ̂/σ", ".3f"),
        ("oracle", "oracle/σ", ".3f"),
        ("recall", "rec>3σ", ".4f"),
        ("deleted", "surf del %", ".2f"),
    ]
    for t in args.cuts:
        columns += [(f"recall_{t:g}", f"rec @{t:g}", ".4f")]
        columns += [(f"deleted_{t:g}", f"del % @{t:g}", ".2f")]
    print(f"\nDefaults, then every row cut at t · oracle (seed {args.seed})\n")
    print(table(rows, columns))


if __name__ == "__main__":
    main()
