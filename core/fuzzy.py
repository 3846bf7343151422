"""Batched improved fuzzy c-means over many small point sets at once.

Stage 1 of Ni, Gu & Wang (2014) clusters the points inside every point's sphere with fuzzy
c-means (FCM, Bezdek 1981; the paper's Eq. 1). All spheres of a chunk come as padded
``(b, K, 3)`` arrays with a mask; the iterations run in a compiled kernel
(:func:`core._kernels.fcm_sets`), each set stopping as soon as its centres settle.

Each iteration: distances ``d_ij`` to the centres; improved distances; memberships
``u_ij = d_ij^(−p) / Σ_l d_il^(−p)`` with ``p = 2/(m−1)``; centres ``c_j = Σ_i u_ij^m x_i /
Σ_i u_ij^m``.

"Improved" FCM (Liu et al. 2005) makes short distances shorter and long ones longer before the
membership update: ``d̃_ij = d_ij · (d_ij / ρ_j)^γ`` with ``ρ_j`` the fuzzy radius of cluster
``j``. The centre update stays the membership-weighted mean.

A centre is a mean, and the mean of a curved patch lies off the surface, inside its convex
side: :func:`curvature_offset` measures by how much, for stage 1's correction
(:func:`core.large_scale.remove_large_scale_noise`).

References
----------
.. [1] Ni, H., Gu, X., Wang, X. (2014). Fuzzy c-Means and Mean Shift Algorithm for 3D-Point
       Clouds Denoising. (Sec. 3.1, Eq. 1.)
.. [2] Bezdek, J. C. (1981). Pattern Recognition with Fuzzy Objective Function Algorithms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanclean.core._kernels import fcm_sets, fcm_start, set_quadric_evidence
from scanclean.core._types import Floats, Mask, Normals, Points


@dataclass(frozen=True)
class FuzzyResult:
    """FCM output for a batch of ``b`` point sets of up to ``K`` points and ``C`` clusters.

    Attributes
    ----------
    centres : (b, C, 3) float64 ndarray
    memberships : (b, K, C) float64 ndarray
        Rows sum to 1 over clusters on real slots, 0 on padded slots.
    iterations : int
        Iterations run until the last set converged (or the cap).
    """

    centres: Points
    memberships: Floats
    iterations: int


def initial_centres(neighbors: Points, mask: Mask, axes: Points, clusters: int) -> Points:
    """Deterministic FCM start: extremes along the first principal axis, then farthest points.

    Parameters
    ----------
    neighbors : (b, K, 3) float64 ndarray
    mask : (b, K) bool ndarray
    axes : (b, 3) float64 ndarray
        First principal axis of each set.
    clusters : int
        C in 1..4. C = 1 starts at the mean.

    Returns
    -------
    (b, C, 3) float64 ndarray
    """
    start: Points = fcm_start(
        np.ascontiguousarray(neighbors),
        np.ascontiguousarray(mask),
        np.ascontiguousarray(axes),
        int(clusters),
    )
    return start


def fuzzy_c_means(
    neighbors: Points,
    mask: Mask,
    initial: Points,
    *,
    fuzziness: float = 2.0,
    gamma: float = 1.0,
    max_iterations: int = 50,
    tolerance: float = 1e-6,
) -> FuzzyResult:
    """Improved fuzzy c-means on a batch of padded point sets.

    Parameters
    ----------
    neighbors : (b, K, 3) float64 ndarray
        Points of each set; padded slots hold anything finite.
    mask : (b, K) bool ndarray
        True on real points. Every set needs at least one.
    initial : (b, C, 3) float64 ndarray
        Starting centres (see :func:`initial_centres`).
    fuzziness : float
        Fuzzifier m > 1 of Eq. (1).
    gamma : float
        Improved-FCM exponent γ ≥ 0 (0 = standard FCM).
    max_iterations : int
        Iteration cap.
    tolerance : float
        Absolute: a set has converged when no centre moved more than this (cloud units).

    Returns
    -------
    FuzzyResult
    """
    centres = initial.copy()
    b, k, c = len(neighbors), neighbors.shape[1], initial.shape[1]
    if c == 1:
        u = np.broadcast_to(mask[:, :, None], (b, k, 1)).astype(np.float64)
        w = u[:, :, 0] ** fuzziness
        centres = (np.einsum("bk,bkd->bd", w, neighbors) / w.sum(axis=1)[:, None])[:, None]
        return FuzzyResult(centres, u, 1)
    # Floor on distances: a point sitting exactly on a centre would divide by zero.
    floor = max(tolerance * 1e-3, 1e-300)
    centres, memberships, iterations = fcm_sets(
        np.ascontiguousarray(neighbors),
        np.ascontiguousarray(mask),
        centres,
        float(fuzziness),
        float(gamma),
        int(max_iterations),
        float(tolerance),
        floor,
    )
    return FuzzyResult(centres, memberships, int(iterations.max(initial=0)))


@dataclass(frozen=True)
class SetQuadric:
    """:func:`curvature_offset` of ``b`` point sets ((b,) float64 arrays, NaN without a fit).

    Attributes
    ----------
    offset : (b,) float64 ndarray
        d = c₀ − m along the set's normal (cloud units).
    evidence : (b,) float64 ndarray
        Hausman's z² = d² / var(d) on a flat surface.
    misfit : (b,) float64 ndarray
        Median |h − fit| of the set's offsets from the quadric (cloud units): about half the
        noise σ where the noise is all that is left (0.46-0.52 σ̂ at the median on
        bench.quality's cube, fandisk and sphere; the six coefficients take up part of it);
        far more where no one smooth surface runs through the set (a crease, or where a thin
        pole meets the ground).
    """

    offset: Floats
    evidence: Floats
    misfit: Floats


def curvature_offset(neighbors: Points, mask: Mask, normals: Normals, *, least: int) -> SetQuadric:
    """How far each set's mean lies off its surface along the normal, the evidence, and how
    much of the set the quadric leaves unexplained.

    Parameters
    ----------
    neighbors : (b, K, 3) float64 ndarray
        Points of each set, the point p itself in slot 0; padded slots hold anything finite.
    mask : (b, K) bool ndarray
        True on real points (slot 0 included).
    normals : (b, 3) float64 ndarray
        Unit normal of each set (any sign); a zero row gets no fit.
    least : int
        Fewest real points a set needs for its fit (≥ 7: the quadric has six coefficients).

    Returns
    -------
    SetQuadric
        ``offset``: d = c₀ − m along ``normals`` (cloud units): c₀ is the value at p of the
        least-squares quadric height field h ≈ c₀ + c₁u + c₂v + c₃u² + c₄uv + c₅v² over the
        set (u, v tangent coordinates from p), m the set's mean offset h̄. NaN where the set
        has fewer than ``least`` points or its fit is degenerate (collinear or coincident
        points). ``evidence``: z² = d² / v, v the variance of d on a flat surface (Hausman's
        test, as stage 2's :func:`core.trilateral.quadric_evidence`, here unweighted); χ²₁
        on a noisy plane, inf where the quadric fits exactly and d ≠ 0 (a noise-free curved
        surface), NaN where ``offset`` is. ``misfit``: the median |h − fit| (cloud units).

    Notes
    -----
    On a surface of curvature κ across the set, the offsets of the set's points from p's
    tangent plane are about −κu²/2, so the mean m of a set of radius ρ sinks by κρ²/8 (a
    disc) below the surface at p, while the quadric's c₀ does not: d is that bias, with the
    sign that undoes it. Measured on a 5 cm pole (2 mm noise, sampled every 2.5 cm) in the
    48 mm spheres of the ground around it, stage 1's moves sank the pole by 5.8 mm, κρ²/8
    with ρ = 48 mm. c₀ has about four times the variance of m (six coefficients from the
    same points), which is why d is an estimate of a bias to be used with its evidence, not
    a replacement for m.
    """
    dv = set_quadric_evidence(
        np.ascontiguousarray(neighbors),
        np.ascontiguousarray(mask),
        np.ascontiguousarray(normals),
        int(least),
    )
    d, v = np.asarray(dv[:, 0], dtype=np.float64), np.asarray(dv[:, 1], dtype=np.float64)
    evidence: Floats = np.full(len(d), np.nan)
    exact = (v == 0) & (d != 0)
    evidence[exact] = np.inf
    np.divide(d * d, v, out=evidence, where=v > 0)
    return SetQuadric(d, evidence, np.asarray(dv[:, 2], dtype=np.float64))
