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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scanclean.core._kernels import offset_std, trilateral_shift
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

    Returns
    -------
    points : (n, 3) float64 ndarray
        Filtered positions.
    displacement : (n,) float64 ndarray
        Signed move w_i along n_i (cloud units).
    """
    shift = trilateral_shift(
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
