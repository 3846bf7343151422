"""How a tiled run compares with the untiled one (issue 8 §2's agreement targets).

:func:`agreement` measures labels and positions of a :func:`core.tiling.denoise_tiled` result
against :func:`core.pipeline.denoise` on the same cloud, and where the differences sit
(:func:`border_distance`: how far each point is from the nearest tile border). Used by
``tests/core/test_tiling.py`` and ``python -m bench.tiling agree``; the tiled run itself never
needs it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanclean.core._types import Floats, Points
from scanclean.core.pipeline import Result
from scanclean.core.tiling import TilePlan


@dataclass(frozen=True)
class Agreement:
    """How a tiled result compares with the untiled one (:func:`agreement`).

    Attributes
    ----------
    labels : float
        Fraction of input points with the same label.
    positions : float
        Fraction of points kept by both whose positions differ by at most ``tolerance``.
    worst : float
        Largest position difference (in spacings s̄).
    worst_border : float
        Distance of that point to the nearest tile border (spacings s̄).
    label_border : float
        Median distance of the points with different labels to the nearest border (s̄; inf
        when none differ).
    position_border : float
        Median distance of the points off by more than the tolerance to the nearest border
        (s̄; inf when none are): small when the differences come from the borders, about
        the typical distance when they come from a cloud-wide parameter.
    typical_border : float
        Median distance of all points kept by both to the nearest border (s̄), to compare.
    p99, p999 : float
        99th and 99.9th percentiles of the position differences (s̄).
    segments : tuple of int
        Segment counts (untiled, tiled).
    """

    labels: float
    positions: float
    worst: float
    worst_border: float
    label_border: float
    position_border: float
    typical_border: float
    p99: float
    p999: float
    segments: tuple[int, int]


def agreement(
    border: Floats, untiled: Result, tiled: Result, *, tolerance: float = 0.01
) -> Agreement:
    """Compare a tiled run with the untiled one (issue targets: ≥ 99.9 % equal labels and
    ≥ 99.9 % of positions within ``tolerance`` · s̄).

    Parameters
    ----------
    border : (n,) float64 ndarray
        Distance of every input point to the nearest tile border (:func:`border_distance`).
    untiled, tiled : Result
    tolerance : float
        In spacings s̄.
    """
    spacing = untiled.params.scale.spacing
    both = np.intersect1d(untiled.source_index, tiled.source_index)
    moved = np.full((len(border), 3), np.nan)
    moved[untiled.source_index] = untiled.points
    moved[tiled.source_index] -= tiled.points
    offset = np.linalg.norm(moved[both], axis=1) / spacing
    border = border / spacing
    differ = np.flatnonzero(untiled.labels != tiled.labels)
    worst = int(np.argmax(offset)) if len(offset) else 0
    off = both[offset > tolerance]
    return Agreement(
        labels=float(np.mean(untiled.labels == tiled.labels)),
        positions=float(np.mean(offset <= tolerance)) if len(offset) else 1.0,
        worst=float(offset[worst]) if len(offset) else 0.0,
        worst_border=float(border[both[worst]]) if len(offset) else np.inf,
        label_border=float(np.median(border[differ])) if len(differ) else np.inf,
        position_border=float(np.median(border[off])) if len(off) else np.inf,
        typical_border=float(np.median(border[both])) if len(both) else np.inf,
        p99=float(np.percentile(offset, 99)) if len(offset) else 0.0,
        p999=float(np.percentile(offset, 99.9)) if len(offset) else 0.0,
        segments=(untiled.counts["segments"], tiled.counts["segments"]),
    )


def border_distance(points: Points, plan: TilePlan) -> Floats:
    """Distance of every owned point to the nearest face of its tile's box that has a
    neighbouring tile (the cloud's own bounding box is no border); inf for invalid rows."""
    out = np.full(len(points), np.inf)
    every = np.concatenate([t.owned for t in plan.tiles])
    outer_low, outer_high = points[every].min(axis=0), points[every].max(axis=0)
    for tile in plan.tiles:
        own = points[tile.owned]
        low, high = own.min(axis=0), own.max(axis=0)
        gaps = np.concatenate(
            [
                np.where(low > outer_low, own - low, np.inf),
                np.where(high < outer_high, high - own, np.inf),
            ],
            axis=1,
        )
        out[tile.owned] = gaps.min(axis=1)
    return out


__all__ = ["Agreement", "agreement", "border_distance"]
