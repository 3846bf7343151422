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
weights), whose intercept c₀ is unbiased but noisier; the move is the mean shrunk towards c₀
by the evidence that they differ (:func:`core._kernels.trilateral_quadric_shift`). Measured:
sparse mesh samples gain (``bench.sampled``), dense synthetic shapes lose (``bench.quality``),
so order 1 is the default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanclean.core._kernels import offset_std, trilateral_quadric_shift, trilateral_shift
from scanclean.core._types import Floats, Points
from scanclean.core.mean_shift import Kernel, Modes, Segments
from scanclean.core.neighbors import NeighborIndex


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
) -> tuple[Points, Floats]:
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
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, not {order!r}")
    shift_kernel = trilateral_shift if order == 1 else trilateral_quadric_shift
    shift = shift_kernel(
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
    out = points + shift[:, None] * modes.normals
    return out, shift
