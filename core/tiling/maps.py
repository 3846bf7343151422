"""The functions a tiled run maps over its tiles: arrays in, arrays out (any executor).

Each takes one tile's rows (its owned points first, then its halo) and returns what its owned
points get: stage 1 (:func:`stage_one_tile`), the width statistics
(:func:`width_statistics_tile`), stage 2 and the residual test (:func:`stage_two_tile`), or
the whole pipeline when stage 2 is off (:func:`process_tile`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from scanclean.core._types import Floats, Indices, Normals, Points
from scanclean.core.defaults import offset_std_per_point
from scanclean.core.features import local_frames
from scanclean.core.neighbors import build_tree, knn
from scanclean.core.orientation import propagate_orientation
from scanclean.core.params import ResolvedParams
from scanclean.core.pipeline import (
    Result,
    _stage_one,  # stage 1 with the pipeline's own parameter mapping (one source of truth)
    denoise,
    denoise_after_stage_one,
)
from scanclean.core.tiling._common import _ms
from scanclean.core.trilateral import quadric_evidence

#: Lowest threshold stage 1's count test can have (core.large_scale: max(2, ...)): a tile maps
#: every point with at least this many neighbours, whatever the cloud-wide threshold.
_LEAST_THRESHOLD = 2


@dataclass(frozen=True)
class StageOneTile:
    """What :func:`stage_one_tile` returns for ``m`` owned points.

    Attributes
    ----------
    counts : (m,) int32 ndarray
        Sphere counts (the paper's neighbour count; saturates at ``SPHERE_CAP`` − 1).
    outlier : (m,) bool ndarray
        Outliers at the tile's own threshold (the plan's, or the lowest possible).
    mapped : (m, 3) float64 ndarray
        Fuzzy c-means positions (the input position for outliers); empty with
        ``counts_only``.
    surface_count, flatness : (m,) float64 ndarray
        What the cloud's threshold is lowered by on sparse flat parts
        (:func:`core.large_scale.count_threshold`).
    timings_ms : dict[str, float]
    """

    counts: npt.NDArray[np.int32]
    outlier: npt.NDArray[np.bool_]
    mapped: Points
    surface_count: Floats
    flatness: Floats
    timings_ms: dict[str, float]


@dataclass(frozen=True)
class WidthStatistics:
    """Per-point statistics of :func:`core.defaults.widths_from_statistics` for ``m`` owned
    points (:func:`width_statistics_tile`): the k-th neighbour distance, the PCA curvature,
    the offset spread, the quadric evidence (:func:`core.trilateral.quadric_evidence`) and
    the ``residual_k``-th neighbour distance, each (m,) float64."""

    kth_distance: Floats
    curvature: Floats
    offset_spread: Floats
    quadric_evidence: Floats
    plane_distance: Floats


@dataclass(frozen=True)
class TileResult:
    """What :func:`stage_two_tile` / :func:`process_tile` return for ``m`` owned points.

    Attributes
    ----------
    labels : (m,) uint8 ndarray
        :class:`~core.pipeline.Label` of every owned point.
    reasons : (m,) uint8 ndarray
        :class:`~core.pipeline.Reason` of every owned point.
    kept : (q,) int64 ndarray
        Owned rows (0..m−1, ascending) that are kept.
    points, normals : (q, 3) float64 ndarray
        Their denoised positions and normals, oriented to agree within each of the tile's
        connected parts (:func:`core.orientation.propagate_orientation`; the stitch
        chooses each part's sign).
    segments : (q,) int32 ndarray
        Their segment ids, local to the tile.
    parts : (q,) int64 ndarray
        Their connected part, local to the tile.
    link_rows : (l,) int64 ndarray
        Halo rows (0..h−1, into :attr:`Tile.halo`) near the border and kept in this tile.
    link_segments : (l,) int32 ndarray
        This tile's segment of each of them.
    link_parts : (l,) int64 ndarray, link_normals : (l, 3) float64 ndarray
        This tile's part and normal of each of them.
    timings_ms : dict[str, float]
        Per stage, as :attr:`core.pipeline.Result.timings_ms`.
    """

    labels: npt.NDArray[np.uint8]
    reasons: npt.NDArray[np.uint8]
    kept: Indices
    points: Points
    normals: Normals
    segments: npt.NDArray[np.int32]
    parts: Indices
    link_rows: Indices
    link_segments: npt.NDArray[np.int32]
    link_parts: Indices
    link_normals: Normals
    timings_ms: dict[str, float]


def stage_one_tile(
    points: npt.ArrayLike, n_owned: int, params: ResolvedParams, counts_only: bool = False
) -> StageOneTile:
    """Stage 1 on one tile with its halo (D₁); what its owned points get.

    Parameters
    ----------
    points : (t, 3) array_like of float
        The tile's owned points (first ``n_owned`` rows) then its halo (finite points).
    n_owned : int
    params : ResolvedParams
        The plan's parameters. Without a ``min_neighbors`` every point with at least 2
        neighbours is mapped (the lowest threshold the cloud-wide rule can give); the caller
        applies the cloud's threshold to the counts.
    counts_only : bool
        Only the sphere counts (no fuzzy c-means; ``mapped`` is empty).

    Returns
    -------
    StageOneTile
    """
    start = time.perf_counter()
    arr = np.asarray(points, dtype=np.float64)
    order = build_tree(arr).indices  # kd order, as denoise works (cache-friendly gathers)
    work = arr[order]
    ls = params.large_scale
    threshold = _LEAST_THRESHOLD if ls.min_neighbors is None else ls.min_neighbors
    probe = params.model_copy(
        update={"large_scale": ls.model_copy(update={"min_neighbors": threshold})}
    )
    one, _ = _stage_one(work, build_tree(work), probe, counts_only=counts_only)
    own = np.empty(len(arr), dtype=np.int64)
    own[order] = np.arange(len(arr))  # working row of every input row
    rows = own[:n_owned]
    return StageOneTile(
        counts=one.neighbor_count[rows].astype(np.int32),
        outlier=one.outlier[rows],
        mapped=np.zeros((0, 3)) if counts_only else one.points[rows],
        surface_count=one.surface_count[rows],
        flatness=one.flatness[rows],
        timings_ms={"large_scale": _ms(start)},
    )


def width_statistics_tile(
    points: npt.ArrayLike, n_owned: int, k: int, residual_k: int
) -> WidthStatistics:
    """The width statistics of the owned points of one tile of stage 1's output.

    Parameters
    ----------
    points : (t, 3) array_like of float
        Stage-1 positions of the tile's kept owned points (first ``n_owned`` rows), then of
        the kept points within the plan's ``width_halo``.
    n_owned : int
    k, residual_k : int
        The resolved ``small_scale.k`` and ``small_scale.residual_k``.
    """
    arr = np.asarray(points, dtype=np.float64)
    work = arr[_owned_first_kd_order(arr, n_owned)]
    dist, idx = knn(build_tree(work), work[:n_owned], k)
    frames = local_frames(work, idx)
    spread = offset_std_per_point(work, frames.normals, idx)
    kth = dist[:, -1].copy()
    evidence = quadric_evidence(work, frames.normals, idx, kth, spread)
    plane = dist[:, residual_k - 1].copy()
    return WidthStatistics(kth, np.asarray(frames.curvature), spread, evidence, plane)


def stage_two_tile(
    original: npt.ArrayLike,
    mapped: npt.ArrayLike,
    n_owned: int,
    params: ResolvedParams,
    link_depth: float,
) -> TileResult:
    """Stage 2 and the residual test on one tile of stage 1's output (halo D₂).

    Parameters
    ----------
    original, mapped : (t, 3) array_like of float
        Input and stage-1 positions of the tile's kept owned points (first ``n_owned``
        rows) then of its halo.
    n_owned : int
    params : ResolvedParams
        Fully resolved (``min_neighbors`` and the widths of the whole cloud).
    link_depth : float
        Halo points within this distance of the owned points' bounding box report their
        segment, for :func:`stitch`.
    """
    start = np.asarray(original, dtype=np.float64)
    arr = np.asarray(mapped, dtype=np.float64)
    result, parts = denoise_after_stage_one(start, arr, params)
    return _tile_result(arr, n_owned, result, link_depth, parts)


def process_tile(
    points: npt.ArrayLike, n_owned: int, params: ResolvedParams, link_depth: float
) -> TileResult:
    """The whole :func:`core.pipeline.denoise` on one tile with its halo (D), for the one-map
    run (stage 2 off).

    Parameters
    ----------
    points : (t, 3) array_like of float
        The tile's owned points (first ``n_owned`` rows) then its halo (finite points).
    n_owned : int
    params : ResolvedParams
        The plan's parameters, ``min_neighbors`` resolved (the same for every tile).
    link_depth : float
        As :func:`stage_two_tile`.
    """
    arr = np.asarray(points, dtype=np.float64)
    return _tile_result(arr, n_owned, denoise(arr, params), link_depth)


def _tile_result(
    arr: Points, n_owned: int, result: Result, link_depth: float, parts: Indices | None = None
) -> TileResult:
    """The owned points' share of a tile's ``result`` and its segment and orientation links;
    ``parts``: the connected part of each kept row when ``result.normals`` already agree
    within them (:func:`core.pipeline.denoise_after_stage_one`)."""
    rows = result.source_index
    own = rows < n_owned
    low, high = arr[:n_owned].min(axis=0), arr[:n_owned].max(axis=0)
    outside = np.maximum(np.maximum(low - arr[rows], arr[rows] - high), 0.0)
    link = ~own & (np.linalg.norm(outside, axis=1) <= link_depth)
    # The signs agree within the tile's parts; across tiles they are matched at the stitch
    # through the links (orienting the whole cloud at once would need ~400 B a point more
    # than the driver holds).
    normals = result.normals
    if parts is None:
        normals, parts = propagate_orientation(result.points, result.normals)
    return TileResult(
        labels=result.labels[:n_owned],
        reasons=result.reasons[:n_owned],
        kept=rows[own],
        points=result.points[own],
        normals=normals[own],
        segments=result.segments[own],
        parts=parts[own],
        link_rows=rows[link] - n_owned,
        link_segments=result.segments[link],
        link_parts=parts[link],
        link_normals=normals[link],
        timings_ms=result.timings_ms,
    )


def _owned_first_kd_order(points: Points, n_owned: int) -> Indices:
    """A permutation of the rows: the first ``n_owned`` first, each part in kd-tree order."""
    order = build_tree(points).indices.astype(np.int64)
    return order[np.argsort(order >= n_owned, kind="stable")]


__all__ = [
    "StageOneTile",
    "TileResult",
    "WidthStatistics",
    "process_tile",
    "stage_one_tile",
    "stage_two_tile",
    "width_statistics_tile",
]
