"""Trilateral filter along the normal (Eq. 8 and Step 4 of the paper).

Each point ``v_i`` moves along its filtered normal ``n_i`` by the normalised, weighted mean of
its neighbours' signed offsets ``h_ij = n_i · (q_j − v_i)``:

    w_i = Σ_j G_ij g_ij h_ij / Σ_j G_ij g_ij,        v_i ← v_i + w_i n_i

    G_ij = G_σ1(|v_i − q_j|) · G_σ2(h_ij) · G_σ3(|κ_i − κ_j|) · (1 + r_ij)

with Gaussians G_σ, r_ij = 1 when i and j share a segment (else 0) and g_ij the mean-shift range
kernel between the two modes. Two departures from the printed Eq. (8), both needed for it to
mean anything: the signed offset (as printed every point would move outward) and G_σ3 of the
curvature *difference* (a Gaussian of its inverse would favour dissimilar curvature). The
normalisation is the one every bilateral filter has (Fleishman et al. 2003). The sums run in a
compiled kernel (:func:`core._kernels.trilateral_shift`).

A weighted mean of offsets is a first-order (plane) estimate: on a surface of curvature κ the
neighbours' offsets are biased by about κ r²/2, so every pass pulls points towards the inside
of convex parts, by more where the sampling is sparse. ``order=2``
(``small_scale.trilateral_order``) keeps the weights G_ij g_ij and also fits a weighted
least-squares quadric h ≈ c₀ + c₁u + c₂v + c₃u² + c₄uv + c₅v² over the neighbours' tangent
coordinates (an osculating jet of order 2, Cazals & Pouget 2005, with the filter's robust
weights), whose intercept c₀ is unbiased but noisier; the move is the mean m shrunk towards
c₀ by the evidence that they differ: m + max(0, 1 − 1/z²)(c₀ − m), z² the Hausman statistic
(:func:`core._kernels.trilateral_quadric_terms`; positive-part James–Stein). Measured: sparse
mesh samples gain (``bench.sampled``), dense synthetic shapes lose (``bench.quality``).
By default (``trilateral_order`` unset) the choice is made once per cloud, from the same test
on the PCA neighbourhoods of stage 1's output (:func:`quadric_evidence`, :func:`default_order`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanclean.core._kernels import (
    offset_std,
    plane_quadric_evidence,
    trilateral_quadric_terms,
    trilateral_shift,
)
from scanclean.core._types import Floats, Points
from scanclean.core.mean_shift import Kernel, Modes, Segments
from scanclean.core.neighbors import NeighborIndex

#: Median :func:`quadric_evidence` from which an unset order is 2 (:func:`default_order`).
ORDER_TWO_EVIDENCE = 1.0


@dataclass(frozen=True)
class TrilateralWidths:
    """Kernel widths of Eq. (8), absolute (σ1, σ2 in cloud units; σ3 in curvature units)."""

    spatial: float
    offset: float
    curvature: float


def offset_spread(points: Points, normals: Points, idx: NeighborIndex) -> float:
    """Median over points of the standard deviation of the offsets h_ij (σ2's default).

    Parameters
    ----------
    points : (n, 3) float64 ndarray
    normals : (n, 3) float64 ndarray
    idx : (n, k) int32 ndarray

    Returns
    -------
    float
        Cloud units; 0 for a perfect plane.
    """
    spread = offset_std(
        np.ascontiguousarray(points), np.ascontiguousarray(normals), np.ascontiguousarray(idx)
    )
    return float(np.median(spread)) if len(spread) else 0.0


def quadric_evidence(
    points: Points, normals: Points, idx: NeighborIndex, kth_distance: Floats, spread: Floats
) -> Floats:
    """Evidence z² for curvature beyond a plane in every point's PCA neighbourhood.

    The test of ``order=2`` (module docstring) on the unfiltered neighbourhood: z² = d² / v
    with d = c₀ − m between the intercepts of a weighted quadric and a weighted plane
    (constant) fit of the offsets along the PCA normal, and v its variance on a flat surface
    (:func:`core._kernels.plane_quadric_evidence`). The weights are the filter's defaults
    taken per point (σ1 half the point's k-th neighbour distance, σ2 twice its offset
    spread), so that every point's value depends only on its own neighbourhood and a tiled
    run computes exactly the untiled values. It grows with κ r² / σ. On flat ground truth its
    median is below 1 but not χ²₁'s 0.455: 0.2 on raw noisy planes, 0.47–0.57 on noisy planes
    after stage 1, 0.24–0.29 on the 2 %-noise synthetic shapes of ``bench.quality`` (the
    offset Gaussian down-weights large offsets, which v does not model).

    Parameters
    ----------
    points : (n, 3) float64 ndarray
    normals : (q, 3) float64 ndarray
        PCA normals of the first q points.
    idx : (q, k) int32 ndarray
        Neighbours of the first q points (itself first).
    kth_distance : (q,) float64 ndarray
        Distance to the k-th neighbour (cloud units).
    spread : (q,) float64 ndarray
        Standard deviation of the offsets over each row (:func:`core._kernels.offset_std`).

    Returns
    -------
    (q,) float64 ndarray
        z² (dimensionless); NaN where the fit is degenerate or the offsets have no spread.
    """
    dv = plane_quadric_evidence(
        np.ascontiguousarray(points),
        np.ascontiguousarray(normals),
        np.ascontiguousarray(idx),
        np.ascontiguousarray(kth_distance, dtype=np.float64),
        np.ascontiguousarray(spread, dtype=np.float64),
    )
    d, v = np.asarray(dv[:, 0], dtype=np.float64), np.asarray(dv[:, 1], dtype=np.float64)
    z2: Floats = np.full(len(d), np.nan)
    np.divide(d * d, v, out=z2, where=v > 0)
    return z2


def default_order(evidence: Floats) -> int:
    """``small_scale.trilateral_order`` when unset: 2 if the median of the finite
    :func:`quadric_evidence` values reaches :data:`ORDER_TWO_EVIDENCE`, else 1.

    A cloud-wide rule, because the per-point test is too noisy to decide alone (with
    ``order=2`` everywhere, 30k-point synthetic shapes come out up to 25 % worse). Measured
    medians (``bench.sampled`` protocol, and ``bench.quality``'s cases): 0.26–0.45 on the flat
    and thin meshes at 10K (woody, alligator), where order 2 hurts; 0.24–0.94 on the 39
    30k-point synthetic shapes and 0.23–0.84 on every mesh at 50K, where it hurts or does not
    pay; 1.2–2.3 on 8 of the 12 meshes at 10K and 1 % noise and 10.2–17.4 on the 12 raw bunny
    range scans, where it helps (bunny: mean distance 1.2–4.8 % lower). Between 0.66 and 0.96
    (beetle, cow, teapot at 10K) it helped a little and the rule forgoes it, and so it does at
    10K and 3 % noise, where order 2 would lower the mean P2M from 3.07 to 2.21 but the medians
    are 0.27–1.2: the null level falls with the noise (above), so a rule calibrated against it
    would be the next step.
    """
    finite = evidence[np.isfinite(evidence)]
    return 2 if len(finite) and float(np.median(finite)) >= ORDER_TWO_EVIDENCE else 1


def trilateral_filter(
    points: Points,
    modes: Modes,
    segments: Segments,
    idx: NeighborIndex,
    widths: TrilateralWidths,
    *,
    normal_bandwidth: float,
    curvature_bandwidth: float,
    kernel: Kernel = "gaussian",
    order: int = 1,
) -> tuple[Points, Floats, Floats]:
    """Move every point along its filtered normal (Eq. 8).

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Current positions v.
    modes : Modes
        Filtered normals and curvature from :func:`core.mean_shift.mean_shift`.
    segments : (n,) int32 ndarray
    idx : (n, k) int32 ndarray
        Neighbours of every point (itself first).
    widths : TrilateralWidths
    normal_bandwidth, curvature_bandwidth : float
        Bandwidths of the range kernel g between modes.
    kernel : {"gaussian", "epanechnikov"}
    order : {1, 2}
        1: the weighted mean offset (Eq. 8); 2: corrected by a weighted quadric fit (module
        docstring).

    Returns
    -------
    points : (n, 3) float64 ndarray
        Filtered positions.
    displacement : (n,) float64 ndarray
        Signed move w_i along n_i (cloud units).
    plane_displacement : (n,) float64 ndarray
        The order-1 move (Eq. 8's weighted mean offset); ``displacement`` itself at order 1.
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, not {order!r}")
    args = (
        np.ascontiguousarray(points),
        np.ascontiguousarray(modes.normals),
        np.ascontiguousarray(modes.curvature),
        np.ascontiguousarray(segments),
        np.ascontiguousarray(idx),
        -0.5 / widths.spatial**2,
        -0.5 / widths.offset**2,
        -0.5 / widths.curvature**2,
        float(normal_bandwidth),
        float(curvature_bandwidth),
        kernel == "gaussian",
    )
    if order == 1:
        shift = trilateral_shift(*args)
        mean = shift
    else:
        mean, d, v = trilateral_quadric_terms(*args).T
        # Positive-part James–Stein: m + max(0, 1 − 1/z²) d with z² = d² / v.
        shrink = np.where(d * d > v, 1.0 - v / np.maximum(d * d, np.finfo(float).tiny), 0.0)
        shift = mean + shrink * d
    out = points + shift[:, None] * modes.normals
    return out, shift, mean
