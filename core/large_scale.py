"""Stage 1: large-scale noise — radius-count deletion and fuzzy c-means mapping.

Sec. 3.1 and Fig. 1 of Ni, Gu & Wang (2014): for every point ``p`` count the other points
inside the sphere of radius ``r`` around it. With fewer than ``size`` (``min_neighbors``) the
point is an outlier and deleted; otherwise fuzzy c-means clusters the sphere's points and ``p``
is replaced by its cluster centre (:mod:`core.fuzzy`).

One addition (``residual_threshold``): a stray point that lies close to the surface has plenty
of neighbours and survives the count test, yet sits several noise widths off the surface. We
measure each point's offset from the plane through its neighbours' *mapped* positions (which
lie near the surface, unlike the sphere's own mean, which is pulled towards ``p``) and delete
points whose offset exceeds ``residual_threshold · σ̂``, σ̂ being the robust spread of those
offsets over the whole cloud.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from core._types import Counts, Floats, Indices, Mask, Points
from core.features import local_frames, weighted_covariance
from core.fuzzy import fuzzy_c_means, initial_centres
from core.neighbors import chunks, knn

#: Spheres per FCM batch: bounds the (b, K, C) temporaries to tens of MB.
_FCM_CHUNK = 16_384
#: Most points of a sphere that take part in the clustering (the nearest ones).
_MAX_SPHERE = 64
#: MAD → σ for a Gaussian.
_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class LargeScaleResult:
    """Outcome of stage 1 for ``n`` input points.

    Attributes
    ----------
    points : (n, 3) float64 ndarray
        Mapped positions (cluster centres); outliers keep their input position.
    outlier : (n,) bool ndarray
        Points deleted by the count test or the residual test.
    neighbor_count : (n,) int64 ndarray
        Points other than ``p`` inside its sphere.
    residual : (n,) float64 ndarray
        Offset of each point from its neighbours' mapped surface (cloud units); NaN for
        count outliers.
    noise : float
        Robust noise level σ̂ (cloud units) from the residuals of the count-kept points.
    """

    points: Points
    outlier: Mask
    neighbor_count: Counts
    residual: Floats
    noise: float


def sphere_counts(tree: cKDTree, points: Points, radius: float) -> Counts:
    """Number of other points within ``radius`` of each point ((n,) int64)."""
    counts = np.empty(len(points), dtype=np.int64)
    for part in chunks(len(points)):
        counts[part] = tree.query_ball_point(
            points[part], radius, return_length=True, workers=-1
        )
    return counts - 1


def remove_large_scale_noise(
    points: Points,
    tree: cKDTree,
    *,
    radius: float,
    min_neighbors: int,
    clusters: int,
    fuzziness: float,
    gamma: float,
    mapping: Literal["soft", "hard"],
    max_iterations: int,
    tolerance: float,
    residual_threshold: float | None,
    counts: Counts | None = None,
) -> LargeScaleResult:
    """Stage 1 of the denoiser.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Finite input points; ``tree`` is built over them.
    tree : cKDTree
    radius : float
        Sphere radius r (cloud units).
    min_neighbors : int
        The paper's ``size``.
    clusters, fuzziness, gamma, max_iterations : see :func:`core.fuzzy.fuzzy_c_means`.
    mapping : {"soft", "hard"}
        "soft": the membership-weighted mean of the centres (weights u^m of ``p``);
        "hard": the centre of ``p``'s highest-membership cluster.
    tolerance : float
        FCM convergence, relative to ``radius``.
    residual_threshold : float or None
        Multiple of σ̂ beyond which a point is deleted by the residual test; None disables.
    counts : (n,) int64 ndarray, optional
        Precomputed :func:`sphere_counts` for this radius.

    Returns
    -------
    LargeScaleResult
    """
    n = len(points)
    if counts is None:
        counts = sphere_counts(tree, points, radius)
    outlier = counts < min_neighbors
    kept = np.flatnonzero(~outlier)
    mapped = points.copy()
    residual = np.full(n, np.nan)
    if len(kept) == 0:
        return LargeScaleResult(mapped, outlier, counts, residual, 0.0)

    # The sphere's points, nearest first, capped at _MAX_SPHERE (enough for a stable FCM).
    k_sphere = int(min(_MAX_SPHERE, max(min_neighbors, np.quantile(counts[kept], 0.9)) + 1))
    padded = np.vstack([points, np.zeros((1, 3))])
    for part in chunks(len(kept), _FCM_CHUNK):
        rows = kept[part]
        dist, idx = knn(tree, points[rows], k_sphere, upper_bound=radius)
        mask = np.isfinite(dist)
        nb = padded[idx]
        frames = local_frames(points, idx, mask)
        fcm = fuzzy_c_means(
            nb,
            mask,
            initial_centres(nb, mask, frames.axes, clusters),
            fuzziness=fuzziness,
            gamma=gamma,
            max_iterations=max_iterations,
            tolerance=tolerance * radius,
        )
        own = fcm.memberships[:, 0, :]  # slot 0 is p itself (distance 0)
        if mapping == "soft":
            w = own**fuzziness
            mapped[rows] = np.einsum("bc,bcd->bd", w, fcm.centres) / w.sum(axis=1)[:, None]
        else:
            best = np.argmax(own, axis=1)
            mapped[rows] = fcm.centres[np.arange(len(rows)), best]

    residual[kept] = _surface_offsets(points, mapped, tree, kept, k_sphere, radius, outlier)
    noise = _MAD_TO_SIGMA * float(np.median(residual[kept]))
    if residual_threshold is not None and noise > 0:
        far = residual > residual_threshold * noise  # NaN compares False
        outlier = outlier | far
        mapped[far] = points[far]
    return LargeScaleResult(mapped, outlier, counts, residual, noise)


def _surface_offsets(
    points: Points,
    mapped: Points,
    tree: cKDTree,
    rows: Indices,
    k: int,
    radius: float,
    outlier: Mask,
) -> Floats:
    """Unsigned offset of each ``points[rows]`` from the plane fitted to its neighbours' mapped
    positions (the point itself and count outliers excluded)."""
    out = np.empty(len(rows))
    padded = np.vstack([mapped, np.zeros((1, 3))])
    usable = np.append(~outlier, False)
    for part in chunks(len(rows), _FCM_CHUNK):
        sel = rows[part]
        dist, idx = knn(tree, points[sel], k, upper_bound=radius)
        w = (np.isfinite(dist) & usable[idx]).astype(np.float64)
        w[:, 0] = 0.0  # not the point itself
        lonely = w.sum(axis=1) == 0
        w[lonely, 0] = 1.0
        mean, cov = weighted_covariance(padded[idx], w)
        _, evecs = np.linalg.eigh(cov)
        normal = evecs[:, :, 0]
        out[part] = np.abs(np.einsum("bd,bd->b", normal, points[sel] - mean))
        out[part][lonely] = 0.0
    return out
