"""Joint spatial–range mean shift and mode clustering (Sec. 3.3 and Step 3 of the paper).

Every point is a sample ``x_j = (position, normal, curvature)`` of the joint domain. From each
point we climb to the local mode of the density estimate (Eq. 5–7) with a flat spatial window
of radius ``h_s`` times a range kernel over the normal and curvature differences:

    w_j = [|p_j − y_s| ≤ h_s] · g(δ(n_j, y_n)² / h_n² + (κ_j − y_κ)² / h_κ²)

with ``δ(a, b) = sqrt(2 − 2|a·b|)`` the sign-free normal distance (normals from PCA have no
sign, so they are sign-aligned to the current mode before averaging). The candidates of a point
are its k nearest neighbours, computed once; the iterations run in a compiled kernel
(:func:`core._kernels.mean_shift_modes`), each point stopping once its mode settles.

Points whose modes are close in all three parts (within two spatial windows and 0.35 of the
range bandwidths) and that are k-neighbours of each other form a segment (union–find,
compiled), provided both are *core* points: a point whose mode is more curved than the typical
mode and agrees with fewer than half its neighbours (the band of turning modes along a crease)
links to nothing and joins the segment of its range-nearest agreeing core neighbour.
Segments smaller than ``min_size`` are merged into the neighbouring segment whose mode is
nearest in range.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from scanclean.core._kernels import agreeing_edges, link_components, mean_shift_modes
from scanclean.core._types import Floats, Mask, Normals, Points
from scanclean.core.features import sign_free_distance
from scanclean.core.neighbors import NeighborIndex, chunks

#: ``(n,) int32`` segment id of every point.
Segments = npt.NDArray[np.int32]

Kernel = Literal["gaussian", "epanechnikov"]

#: Fraction of the range bandwidths within which two neighbouring modes are linked. Joining is
#: transitive: at half the bandwidths a chain of links crossed a 90° crease in about 1 of 20
#: draws; at 0.35 in none of 20 (each face stays one segment).
_LINK = 0.35
_LINK_SPATIAL = 3.0
#: Share of a point's k-neighbours its mode must agree with for the point to link at all. Near
#: a crease the modes turn gradually from one face's normal to the other's, a few degrees per
#: neighbour, so links of any tightness chain across (in the pipeline, on a 5000-point cube at
#: 0.5 % noise, one segment held all six faces on every seed). A mode in that band agrees with
#: the neighbours along the crease but not with those across it, while a mode on a face
#: (plane, sphere or torus alike) agrees with nearly all of them.
_CORE = 0.5


@dataclass(frozen=True)
class Modes:
    """The mode reached from every point (n of them).

    Attributes
    ----------
    positions : (n, 3) float64 ndarray
    normals : (n, 3) float64 ndarray
        Filtered unit normals (sign follows the point's own PCA normal).
    curvature : (n,) float64 ndarray
        Filtered surface variation.
    """

    positions: Points
    normals: Normals
    curvature: Floats


def range_kernel(squared: Floats, kernel: Kernel) -> Floats:
    """Profile of the range kernel at a squared normalised distance (Eq. 6)."""
    if kernel == "gaussian":
        return np.exp(-0.5 * squared)
    return np.maximum(1.0 - squared, 0.0)


def range_distance2(
    n_a: Normals, k_a: Floats, n_b: Normals, k_b: Floats, h_n: float, h_k: float
) -> Floats:
    """Squared normalised range distance δ(n_a, n_b)²/h_n² + (κ_a − κ_b)²/h_κ² (broadcasting)."""
    return (sign_free_distance(n_a, n_b) / h_n) ** 2 + ((k_a - k_b) / h_k) ** 2


def mean_shift(
    points: Points,
    normals: Normals,
    curvature: Floats,
    idx: NeighborIndex,
    *,
    spatial_bandwidth: float,
    normal_bandwidth: float,
    curvature_bandwidth: float,
    kernel: Kernel = "gaussian",
    max_iterations: int = 20,
    tolerance: float = 1e-3,
) -> Modes:
    """Climb from every point to its mode in the joint domain (Eq. 5–7).

    Parameters
    ----------
    points : (n, 3) float64 ndarray
    normals : (n, 3) float64 ndarray
        Unit PCA normals (any sign).
    curvature : (n,) float64 ndarray
        Surface variation.
    idx : (n, k) int32 ndarray
        Candidate neighbours of every point (its k nearest, itself first).
    spatial_bandwidth : float
        Radius h_s of the flat spatial window (cloud units).
    normal_bandwidth, curvature_bandwidth : float
        Range bandwidths h_n (δ units) and h_κ.
    kernel : {"gaussian", "epanechnikov"}
        Range kernel profile.
    max_iterations : int
    tolerance : float
        A point has converged when its mode moved less than ``tolerance`` bandwidths in
        every part (position in h_s, normal in h_n, curvature in h_κ).

    Returns
    -------
    Modes
    """
    positions, mode_n, mode_k = mean_shift_modes(
        np.ascontiguousarray(points),
        np.ascontiguousarray(normals),
        np.ascontiguousarray(curvature),
        np.ascontiguousarray(idx),
        float(spatial_bandwidth),
        float(normal_bandwidth),
        float(curvature_bandwidth),
        kernel == "gaussian",
        int(max_iterations),
        float(tolerance),
    )
    return Modes(positions, mode_n, mode_k)


def cluster_modes(
    modes: Modes,
    idx: NeighborIndex,
    *,
    spatial_bandwidth: float,
    normal_bandwidth: float,
    curvature_bandwidth: float,
    min_size: int = 5,
    typical_curvature: float | None = None,
) -> Segments:
    """Segment the cloud: k-neighbours whose modes agree within all bandwidths join (Step 3).

    Parameters
    ----------
    modes : Modes
    idx : (n, k) int32 ndarray
        k-nearest-neighbour graph (itself first).
    spatial_bandwidth, normal_bandwidth, curvature_bandwidth : float
        Two modes agree when their positions are within 2 h_s, their normals within 0.35 h_n
        (δ units) and their curvatures within 0.35 h_κ. Joining is transitive, so a link must
        be tighter than the bandwidth itself: with the full h_n, chains of points across a
        crease (whose PCA normals turn gradually) join both faces. Even tight links chain
        through the band of modes that turn along a crease, so only core points link (see
        ``_CORE``); the others each join one core neighbour's segment.
    min_size : int
        Segments with fewer points merge into the neighbouring segment whose mode is nearest
        in range (up to three sweeps; a segment with no larger neighbour stays).
    typical_curvature : float, optional
        Surface variation of a typical mode, against which a mode counts as creased (see the
        body); the median of ``modes.curvature`` by default. The pipeline passes one value
        resolved for the whole cloud, so that the tiles of a tiled run decide alike.

    Returns
    -------
    (n,) int32 ndarray
        Segment ids 0..S−1, numbered in order of each segment's first point.
    """
    close = agreeing_edges(
        modes.positions,
        modes.normals,
        modes.curvature,
        np.ascontiguousarray(idx),
        _LINK_SPATIAL * float(spatial_bandwidth),
        _LINK * normal_bandwidth,
        _LINK * curvature_bandwidth,
    )
    # Only points whose mode agrees with most of their neighbours ("core" points, as in
    # DBSCAN) link to each other; every other point then joins the segment of its range-nearest
    # agreeing core neighbour. One parent each cannot join two segments, so the band of
    # turning modes along a crease no longer bridges the faces.
    # The band's modes are also more curved than the typical mode (a crease neighbourhood is
    # far from flat) by more than a link allows; on a torus the modes that disagree with many
    # neighbours (where the normal turns fastest) are not, and must stay core.
    typical = np.median(modes.curvature) if typical_curvature is None else typical_curvature
    creased = modes.curvature > typical + _LINK * curvature_bandwidth
    core = (close[:, 1:].mean(axis=1) >= _CORE) | ~creased
    linked = close & core[:, None] & core[idx]
    labels: npt.NDArray[np.int64] = link_components(linked, np.ascontiguousarray(idx))
    labels = _attach(
        labels, close & core[idx], ~core, modes, idx, normal_bandwidth, curvature_bandwidth
    )
    for _ in range(3):
        small = np.bincount(labels)[labels] < min_size
        if not small.any():
            break
        # Each point of a small segment takes its range-nearest neighbour outside small ones.
        outside = ~small[idx]
        labels = _attach(labels, outside, small, modes, idx, normal_bandwidth, curvature_bandwidth)
    return renumber(labels)


def renumber(segments: npt.NDArray[np.integer[Any]]) -> Segments:
    """Segment ids made consecutive (0..S−1), numbered in order of each one's first point."""
    _, first, inverse = np.unique(segments, return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first))
    return rank[inverse].astype(np.int32)


def _attach(
    labels: npt.NDArray[np.int64],
    allowed: npt.NDArray[np.bool_],
    who: Mask,
    modes: Modes,
    idx: NeighborIndex,
    h_n: float,
    h_k: float,
) -> npt.NDArray[np.int64]:
    """Give every point of ``who`` the label of its range-nearest neighbour where ``allowed``
    ((n, k) bool over ``idx``); a point with no allowed neighbour keeps its label."""
    out = labels.copy()
    everyone = np.flatnonzero(who)
    # In chunks: the (rows, k, 3) gather of neighbour normals is 1.5 GB for every point of a
    # million-point cloud at k = 64 (the segmentation was the run's memory peak).
    for part in chunks(len(everyone)):
        rows = everyone[part]
        cand = idx[rows]
        d2 = range_distance2(
            modes.normals[rows][:, None],
            modes.curvature[rows][:, None],
            modes.normals[cand],
            modes.curvature[cand],
            h_n,
            h_k,
        )
        d2 = np.where(allowed[rows], d2, np.inf)
        best = np.argmin(d2, axis=1)
        found = np.isfinite(d2[np.arange(len(rows)), best])
        out[rows[found]] = labels[cand[found, best[found]]]
    return out
