"""Local surface features from neighbourhoods: PCA normals and surface variation.

Implements Eq. (2)–(4) of Ni, Gu & Wang (2014): the covariance of a point's neighbourhood,
its eigen-decomposition, the normal as the eigenvector of the smallest eigenvalue and the
curvature estimate ("surface variation", Pauly et al. 2002) κ = λ0 / (λ0 + λ1 + λ2).
A compiled kernel (:func:`core._kernels.pca_frames`) reads the neighbours in place (no
``(n, k, 3)`` gather), builds each 3×3 covariance and diagonalises it by Jacobi rotations —
about 20× faster than covariances plus a batched ``numpy.linalg.eigh`` (measured: 0.09 s vs
1.75 s for 100k neighbourhoods of 24), and equal to it to rounding.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from scanclean.core._kernels import pca_frames
from scanclean.core._types import Floats, Mask, Normals, Points
from scanclean.core.neighbors import NeighborIndex, chunks

#: Nearest neighbours whose offsets define a point's own sheet (see :func:`own_side`).
_OWN_SIDE = 8
#: MAD → σ for a Gaussian.
_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class LocalFrames:
    """PCA of every point's neighbourhood.

    Attributes
    ----------
    normals : (n, 3) float64 ndarray
        Unit eigenvector of the smallest eigenvalue (sign arbitrary).
    axes : (n, 3) float64 ndarray
        Unit eigenvector of the largest eigenvalue (first principal axis).
    eigenvalues : (n, 3) float64 ndarray
        λ0 ≤ λ1 ≤ λ2 of the neighbourhood covariance (cloud units squared).
    curvature : (n,) float64 ndarray
        Surface variation λ0 / (λ0 + λ1 + λ2) in [0, 1/3]; 0 where undefined.
    valid : (n,) bool ndarray
        False where the neighbourhood has fewer than 3 points or is degenerate
        (all points coincide or are collinear): such points keep their position.
    """

    normals: Normals
    axes: Normals
    eigenvalues: Floats
    curvature: Floats
    valid: Mask


def neighborhood_pca(
    points: Points, idx: NeighborIndex, weights: Floats | None = None
) -> tuple[Points, Floats, Floats]:
    """Weighted mean, covariance eigenvalues and eigenvectors of every neighbourhood (Eq. 2–3).

    Parameters
    ----------
    points : (n, 3) float64 ndarray
    idx : (b, k) int32 ndarray
        Neighbour indices into ``points``; slots of weight 0 may hold any index.
    weights : (b, k) float64 ndarray, optional
        Non-negative weights; all 1 by default.

    Returns
    -------
    mean : (b, 3) float64 ndarray
    eigenvalues : (b, 3) float64 ndarray
        Ascending. A row with zero total weight gets 0 (and the identity as eigenvectors).
    eigenvectors : (b, 3, 3) float64 ndarray
        Unit eigenvectors as columns, in the order of the eigenvalues.
    """
    w = np.zeros((0, 0)) if weights is None else np.ascontiguousarray(weights, dtype=np.float64)
    mean, evals, evecs = pca_frames(np.ascontiguousarray(points), np.ascontiguousarray(idx), w)
    return mean, evals, evecs


def local_frames(points: Points, idx: NeighborIndex, mask: Mask | None = None) -> LocalFrames:
    """PCA normals, principal axes and surface variation over neighbourhoods (Eq. 2–4).

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Data points the indices refer to.
    idx : (q, k) int32 ndarray
        Neighbourhood of each of the ``q`` query points (padded slots may hold ``n`` when
        ``mask`` marks them False).
    mask : (q, k) bool ndarray, optional
        Which slots are real neighbours; all of them by default.

    Returns
    -------
    LocalFrames
        One frame per query point.
    """
    q = idx.shape[0]
    normals = np.zeros((q, 3))
    axes = np.zeros((q, 3))
    eigenvalues = np.zeros((q, 3))
    for part in chunks(q):
        w = None if mask is None else mask[part].astype(np.float64)
        _, evals, evecs = neighborhood_pca(points, idx[part], w)
        normals[part] = evecs[:, :, 0]
        axes[part] = evecs[:, :, 2]
        eigenvalues[part] = np.maximum(evals, 0.0)
    count = idx.shape[1] if mask is None else mask.sum(axis=1)
    total = eigenvalues.sum(axis=1)
    # A neighbourhood is usable when it spans a plane: the two largest eigenvalues must be
    # clearly positive relative to the spread (rules out coincident and collinear points).
    scale = np.maximum(total, np.finfo(np.float64).tiny)
    valid = (np.asarray(count) >= 3) & (eigenvalues[:, 1] > 1e-12 * scale) & (total > 0)
    curvature = np.where(valid, eigenvalues[:, 0] / scale, 0.0)
    return LocalFrames(normals, axes, eigenvalues, curvature, valid)


def own_side(
    points: Points,
    idx: NeighborIndex,
    normals: Normals,
    width: float = 4.0,
) -> Mask:
    """Which neighbours lie on the query's own sheet of surface, not on a facing one.

    Near a thin wall the neighbourhood of a point on one side also holds points of the other
    side, a gap away along the normal. The offsets ``h_j = n·(p_j − p_0)`` of the
    ``_OWN_SIDE`` nearest neighbours (which the facing side reaches last) give the location
    ``m`` of the point's own sheet (their median) and, pooled over all queries, the spread
    ``s`` of a sheet (1.4826 · the median of ``|h_j − m|``: one robust number from many
    samples, where eight per point would be too few). A neighbour with ``|h_j − m| > width · s``
    is on another sheet.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
    idx : (q, k) int32 ndarray
        Neighbourhoods, nearest first, the query point itself in column 0.
    normals : (q, 3) float64 ndarray
        PCA normal of each query's neighbourhood (any sign).
    width : float
        Half-width of the own sheet, in spreads.

    Returns
    -------
    (q, k) bool ndarray
        True for neighbours on the query's own side (column 0 always).
    """
    h = np.empty(idx.shape)
    for part in chunks(idx.shape[0]):
        rows = idx[part]
        h[part] = np.einsum("qkd,qd->qk", points[rows] - points[rows[:, :1]], normals[part])
    near = h[:, 1 : _OWN_SIDE + 1]  # the query's own offset is 0 by construction: left out
    centre = np.median(near, axis=1, keepdims=True)
    spread = _MAD_TO_SIGMA * float(np.median(np.abs(near - centre)))
    own: Mask = np.abs(h - centre) <= width * spread
    own[:, 0] = True
    return own


def crease_normals(
    points: Points,
    neighbors: NeighborIndex,
    candidates: Callable[[npt.NDArray[np.intp]], NeighborIndex],
    floor: float,
    *,
    mask: Mask | None = None,
    crease: float = 4.0,
    thinner: float = 0.5,
) -> tuple[Normals, Mask]:
    """PCA normals that do not blend the two faces of a crease (shifted neighbourhoods).

    Near a crease a point's own k-neighbourhood spans both faces and its PCA normal lies
    between them (about 45° off at a 90° crease). Some of its neighbours' neighbourhoods lie
    on one face only and still contain the point: their plane is the point's face. So, where a
    point's own neighbourhood is thick (its plane-fit spread sqrt(λ0) above ``crease`` times
    the cloud's median), the normal is taken from the flattest neighbourhood among its
    ``candidates`` whose plane passes within max(its spread, ``floor``) of the point, when
    that one is at most ``thinner`` times as thick as the point's own; elsewhere the plain
    PCA normal stays (on smooth surfaces a shifted neighbourhood only adds tilt). This is the
    neighbourhood-shifting idea of Wang, Yu, Zhu & Cao (2013, "Decoupling noise and features
    via weighted l1-analysis compressed sensing", Sec. 4.1), with the spread as its score.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
    neighbors : (n, k) int32 ndarray
        Every point's own neighbourhood (itself first): the size of every plane fit.
    candidates : callable
        ``candidates(rows)`` gives the ``(len(rows), c)`` nearest points (c ≥ k, itself
        first) of the given rows, whose neighbourhoods such a point may take. It is asked only
        for the thick rows (a few per cent near creases): a wide query for every point would
        cost a million-point cloud 1.5 GB at c = 128.
    floor : float
        Smallest distance (cloud units) within which a plane counts as passing through the
        point: about the noise level, so that a flat, noise-free face still qualifies.
    mask : (n, k) bool ndarray, optional
        Which slots of ``neighbors`` are real (False slots may hold any index); all of them
        by default.
    crease, thinner : float
        See above.

    Returns
    -------
    normals : (n, 3) float64 ndarray
        Unit normals (sign arbitrary).
    valid : (n,) bool ndarray
        False where the point's own neighbourhood is degenerate (see :func:`local_frames`).
    """
    n = len(points)
    normals = np.zeros((n, 3))
    means = np.zeros((n, 3))
    spread = np.zeros(n)
    valid = np.zeros(n, dtype=bool)
    for part in chunks(n):
        weights = None if mask is None else mask[part].astype(np.float64)
        mean, evals, evecs = neighborhood_pca(points, neighbors[part], weights)
        evals = np.maximum(evals, 0.0)
        total = np.maximum(evals.sum(axis=1), np.finfo(np.float64).tiny)
        normals[part], means[part] = evecs[:, :, 0], mean
        spread[part] = np.sqrt(evals[:, 0])
        valid[part] = (evals[:, 1] > 1e-12 * total) & (evals.sum(axis=1) > 0)
    typical = float(np.median(spread[valid])) if valid.any() else 0.0
    thick = np.flatnonzero(valid & (spread > crease * max(typical, 1e-2 * floor)))
    out = normals.copy()
    for part in chunks(len(thick)):
        rows = thick[part]
        cand = candidates(rows)
        # Distance of the point from each candidate's plane, and whether that plane is usable.
        off = np.abs(np.einsum("qcd,qcd->qc", points[rows][:, None] - means[cand], normals[cand]))
        usable = valid[cand] & (off <= np.maximum(spread[cand], floor))
        score = np.where(usable, spread[cand], np.inf)
        best = np.argmin(score, axis=1)
        pick = cand[np.arange(len(rows)), best]
        better = np.isfinite(score[np.arange(len(rows)), best]) & (
            spread[pick] < thinner * spread[rows]
        )
        out[rows[better]] = normals[pick[better]]
    return out, valid


def sign_free_distance(a: Normals, b: Normals) -> Floats:
    """Distance between unoriented unit normals, δ(a, b) = sqrt(2 − 2|a·b|) ∈ [0, √2].

    ``a`` and ``b`` broadcast against each other over leading axes; the last axis is 3.
    """
    dot: Floats = np.abs(np.einsum("...d,...d->...", a, b))
    distance: Floats = np.sqrt(np.maximum(2.0 - 2.0 * dot, 0.0))
    return distance
