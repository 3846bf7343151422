"""The two-stage denoiser of Ni, Gu & Wang (2014): orchestration and the result.

:func:`denoise` takes an ``(n, 3)`` array, :func:`denoise_cloud` a :class:`~core.plyio.PlyCloud`
(and returns the cloud to write, honouring :class:`~core.params.OutputParams`).

Steps
-----
1. Convert and validate: NaN/Inf rows are labelled ``invalid`` and set aside.
2. Measure the cloud (:func:`core.defaults.measure_scale`): median spacing s̄ and noise level
   σ̂, from which every unset parameter is derived (:func:`core.defaults.resolve_params`).
3. Stage 1, large-scale noise (:mod:`core.large_scale`): outliers deleted, the rest mapped to
   fuzzy cluster centres.
4. Stage 2, small-scale noise, ``passes`` times: PCA normals and curvature
   (:mod:`core.features`), joint mean shift and segmentation (:mod:`core.mean_shift`), trilateral
   filter along the normal (:mod:`core.trilateral`).

Degenerate input
----------------
* no points, or no finite point: :class:`~core.errors.DegenerateInputError`;
* fewer finite points than a stage needs (stage 2: ``k + 1``; stage 1: ``MIN_POINTS``):
  :class:`~core.errors.DegenerateInputError` naming the requirement;
* all points coincide (zero spacing): :class:`~core.errors.DegenerateInputError`;
* an absolute length outside [1e-6 · s̄, 1e6 · extent]: :class:`~core.errors.ParameterError`;
* a neighbourhood with fewer than 3 distinct points or collinear points: that point is left
  where it is (not an error).

References
----------
.. [1] Ni, H., Gu, X., Wang, X. (2014). Fuzzy c-Means and Mean Shift Algorithm for 3D-Point
       Clouds Denoising.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from scanclean.core._types import Indices, Normals, Points
from scanclean.core.defaults import check_lengths, measure_scale, resolve_params, resolve_widths
from scanclean.core.errors import DegenerateInputError
from scanclean.core.features import local_frames, orient_outward
from scanclean.core.large_scale import remove_large_scale_noise, surface_outliers
from scanclean.core.mean_shift import cluster_modes, mean_shift, renumber
from scanclean.core.neighbors import NeighborIndex, build_tree, knn
from scanclean.core.params import DenoiseParams, ResolvedParams, SmallScaleParams
from scanclean.core.plyio import PlyCloud
from scanclean.core.trilateral import TrilateralWidths, trilateral_filter

#: Smallest cloud either stage accepts (a spacing and a plane need a few points).
MIN_POINTS = 4
#: Floor of the residual test's noise level, as a fraction of the spacing.
_MIN_NOISE = 0.1

Progress = Callable[[str, float], None]


class Label(IntEnum):
    """What happened to each input point."""

    KEPT = 0
    OUTLIER = 1
    INVALID = 2


@dataclass(frozen=True)
class Result:
    """Output of :func:`denoise` for ``n`` input points of which ``m`` are kept.

    Attributes
    ----------
    points : (m, 3) float64 ndarray
        Denoised positions of the kept points, in input order.
    source_index : (m,) int64 ndarray
        Input index of each kept point.
    labels : (n,) uint8 ndarray
        :class:`Label` of every input point.
    segments : (m,) int32 ndarray
        Segment id of each kept point (0..S−1); all 0 when stage 2 is off.
    normals : (m, 3) float64 ndarray
        Unit normals of the kept points, oriented away from the centroid.
    params : ResolvedParams
        Every parameter with its absolute value.
    counts : dict[str, int]
        ``input``, ``kept``, ``outlier``, ``invalid``, ``segments``.
    timings_ms : dict[str, float]
        Wall time of ``scale``, ``large_scale``, ``small_scale`` and ``total`` (ms).
    """

    points: Points
    source_index: Indices
    labels: npt.NDArray[np.uint8]
    segments: npt.NDArray[np.int32]
    normals: Normals
    params: ResolvedParams
    counts: dict[str, int] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)


def _validate(points: npt.ArrayLike) -> tuple[Points, npt.NDArray[np.bool_]]:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {arr.shape}")
    if len(arr) == 0:
        raise DegenerateInputError("the cloud has no points", n_points=0, required=MIN_POINTS)
    finite = np.asarray(np.isfinite(arr).all(axis=1))
    n_finite = int(finite.sum())
    if n_finite == 0:
        raise DegenerateInputError(
            "the cloud has no finite point (all NaN/Inf)", n_points=0, required=MIN_POINTS
        )
    if n_finite < MIN_POINTS:
        raise DegenerateInputError(
            f"the cloud has {n_finite} finite points; at least {MIN_POINTS} are needed",
            n_points=n_finite,
            required=MIN_POINTS,
        )
    return arr, finite


def denoise(
    points: npt.ArrayLike,
    params: DenoiseParams | None = None,
    *,
    progress: Progress | None = None,
) -> Result:
    """Denoise a point cloud with the two-stage method of Ni, Gu & Wang (2014).

    Parameters
    ----------
    points : (n, 3) array_like of float
        Coordinates in any unit; rows with NaN/Inf are labelled ``invalid``.
    params : DenoiseParams, optional
        Defaults derived from the cloud's own spacing when omitted.
    progress : callable(stage, fraction), optional
        Called with ``stage`` in {"scale", "large_scale", "small_scale", "residual"} (in that
        order; disabled stages are skipped) and the completed fraction of that stage, in
        [0, 1] and non-decreasing within a stage: "large_scale" advances with the FCM batches,
        "small_scale" with each pass and its parts (normals, mean shift, segmentation,
        filter), "residual" with the residual test's two rounds.

    Returns
    -------
    Result

    Raises
    ------
    ValueError
        ``points`` is not (n, 3).
    DegenerateInputError
        See the module docstring.
    """
    params = params or DenoiseParams()
    report: Progress = progress or (lambda stage, fraction: None)
    clock = time.perf_counter()
    timings: dict[str, float] = {}

    # 1. Convert and validate.
    arr, finite = _validate(points)
    # Work in kd-tree order: neighbours then sit close together in memory, which makes the
    # neighbourhood gathers of a million-point cloud several times faster. Everything goes
    # back to input order at the end; `source` maps working rows to input rows.
    source = np.flatnonzero(finite)
    source = source[build_tree(arr[source]).indices]
    work = arr[source]

    # 2. Measure; resolve the defaults that depend only on the input.
    report("scale", 0.0)
    tree = build_tree(work)  # serves the measurement and stage 1 (same points)
    report("scale", 0.3)
    scale, radius12 = measure_scale(work, tree)
    report("scale", 1.0)
    check_lengths(params, scale, float(np.linalg.norm(np.ptp(work, axis=0))))
    resolved = resolve_params(params, scale, radius12, len(work))
    timings["scale"] = _ms(clock)

    # 3. Stage 1: count test and FCM mapping.
    start = time.perf_counter()
    original = work
    outlier = np.zeros(len(work), dtype=bool)
    stage_one_idx = None
    if resolved.large_scale.enabled:
        report("large_scale", 0.0)
        work, outlier, stage_one_idx, resolved = _stage_one(
            work, tree, resolved, functools.partial(report, "large_scale")
        )
        report("large_scale", 1.0)
    timings["large_scale"] = _ms(start) if resolved.large_scale.enabled else 0.0

    # 4. Stage 2, on the kept points.
    kept = np.flatnonzero(~outlier)
    work = work[kept]
    start = time.perf_counter()
    segments = np.zeros(len(work), dtype=np.int32)
    normals = np.zeros_like(work)
    stage_two_idx = None
    if resolved.small_scale.enabled:
        work, normals, segments, stage_two_idx, resolved = _stage_two(work, resolved, report)
    timings["small_scale"] = _ms(start) if resolved.small_scale.enabled else 0.0

    # 5. Residual test against the denoised surface (part of the large-scale stage).
    start = time.perf_counter()
    threshold = resolved.large_scale.residual_threshold
    if resolved.large_scale.enabled and threshold is not None:
        report("residual", 0.0)
        floor = _MIN_NOISE * scale.spacing
        rounds = functools.partial(report, "residual")
        if stage_two_idx is not None:
            far, _, _ = surface_outliers(
                original[kept],
                work,
                stage_two_idx,
                threshold,
                min_noise=floor,
                normals=normals,
                normal_tolerance=0.5 * resolved.small_scale.normal_bandwidth,
                progress=rounds,
            )
        else:
            assert stage_one_idx is not None
            far_all, _, _ = surface_outliers(
                original,
                _scatter(work, kept, original),
                stage_one_idx,
                threshold,
                ~outlier,
                floor,
                progress=rounds,
            )
            far = far_all[kept]
        outlier[kept[far]] = True
        kept, work, normals = kept[~far], work[~far], normals[~far]
        segments = segments[~far]
        timings["large_scale"] += _ms(start)
    if not resolved.small_scale.enabled and len(work) >= MIN_POINTS:
        normals = local_frames(work, knn(build_tree(work), work, 12)[1]).normals
    timings["total"] = _ms(clock)

    # Back to input order.
    back = np.argsort(source[kept], kind="stable")
    kept_source = source[kept][back].astype(np.int64)
    work, normals = work[back], normals[back]
    segments = renumber(segments[back])
    labels = np.full(len(arr), Label.INVALID, dtype=np.uint8)
    labels[source] = Label.OUTLIER
    labels[kept_source] = Label.KEPT
    counts = {
        "input": len(arr),
        "kept": len(kept),
        "outlier": int(outlier.sum()),
        "invalid": int((~finite).sum()),
        "segments": int(segments.max()) + 1 if len(segments) else 0,
    }
    return Result(
        points=work,
        source_index=kept_source,
        labels=labels,
        segments=segments,
        normals=orient_outward(work, normals),
        params=resolved,
        counts=counts,
        timings_ms=timings,
    )


def _scatter(values: Points, rows: Indices, like: Points) -> Points:
    """``like`` with ``values`` written into ``rows``."""
    out = like.copy()
    out[rows] = values
    return out


def _stage_one(
    points: Points, tree: cKDTree, resolved: ResolvedParams, progress: Callable[[float], None]
) -> tuple[Points, npt.NDArray[np.bool_], NeighborIndex, ResolvedParams]:
    """Run stage 1; fills in ``min_neighbors`` when it was derived."""
    ls = resolved.large_scale
    assert ls.radius is not None  # filled by resolve_params
    result = remove_large_scale_noise(
        points,
        tree,
        radius=ls.radius,
        min_neighbors=ls.min_neighbors,
        min_neighbors_fraction=ls.min_neighbors_fraction,
        local_factor=ls.radius_factor if ls.adaptive_radius else 0.0,
        clusters=ls.clusters,
        fuzziness=ls.fuzziness,
        gamma=ls.gamma,
        mapping=ls.mapping,
        move=ls.move,
        max_iterations=ls.max_iterations,
        tolerance=ls.tolerance,
        progress=progress,
    )
    ls = ls.model_copy(update={"min_neighbors": result.min_neighbors})
    resolved = resolved.model_copy(update={"large_scale": ls})
    return result.points, result.outlier, result.neighbors, resolved


def _stage_two(
    points: Points, resolved: ResolvedParams, report: Progress
) -> tuple[Points, Normals, npt.NDArray[np.int32], NeighborIndex, ResolvedParams]:
    """Run stage 2 ``passes`` times; widths are resolved on the first pass and then kept."""
    ss: SmallScaleParams = resolved.small_scale
    assert ss.k is not None
    if len(points) < ss.k + 1:
        raise DegenerateInputError(
            f"stage 2 needs at least k + 1 = {ss.k + 1} points, {len(points)} remain",
            n_points=len(points),
            required=ss.k + 1,
        )
    segments = np.zeros(len(points), dtype=np.int32)
    normals = np.zeros_like(points)
    # One neighbour graph serves every pass: each pass moves points along their normals by
    # about the noise level, far less than the neighbourhood radius, so the k nearest barely
    # change while a new query would cost as much as the rest of the pass.
    report("small_scale", 0.0)
    dist, idx = knn(build_tree(points), points, ss.k)
    assert ss.passes is not None  # filled by resolve_params
    # Each pass is a 1/passes share of the stage: neighbours (first pass) and normals, mean
    # shift, segmentation and the filter at roughly their share of the time.
    step = 1.0 / ss.passes
    for p in range(ss.passes):
        report("small_scale", step * (p + 0.05))
        frames = local_frames(points, idx)
        if p == 0:
            ss = resolve_widths(
                ss, resolved.scale, points, dist, frames.normals, frames.curvature, idx
            )
        assert ss.spatial_bandwidth is not None
        assert ss.curvature_bandwidth is not None
        report("small_scale", step * (p + 0.15))
        modes = mean_shift(
            points,
            frames.normals,
            frames.curvature,
            idx,
            spatial_bandwidth=ss.spatial_bandwidth,
            normal_bandwidth=ss.normal_bandwidth,
            curvature_bandwidth=ss.curvature_bandwidth,
            kernel=ss.kernel,
            max_iterations=ss.max_iterations,
            tolerance=ss.tolerance,
        )
        report("small_scale", step * (p + 0.6))
        segments = cluster_modes(
            modes,
            idx,
            spatial_bandwidth=ss.spatial_bandwidth,
            normal_bandwidth=ss.normal_bandwidth,
            curvature_bandwidth=ss.curvature_bandwidth,
            min_size=ss.min_segment_size,
        )
        assert ss.sigma_spatial is not None
        assert ss.sigma_offset is not None
        assert ss.sigma_curvature is not None
        widths = TrilateralWidths(ss.sigma_spatial, ss.sigma_offset, ss.sigma_curvature)
        report("small_scale", step * (p + 0.75))
        filtered, _ = trilateral_filter(
            points,
            modes,
            segments,
            idx,
            widths,
            normal_bandwidth=ss.normal_bandwidth,
            curvature_bandwidth=ss.curvature_bandwidth,
            kernel=ss.kernel,
        )
        # Degenerate neighbourhoods (collinear, coincident) stay where they are.
        points = np.where(frames.valid[:, None], filtered, points)
        normals = modes.normals
        report("small_scale", step * (p + 1))
    return points, normals, segments, idx, resolved.model_copy(update={"small_scale": ss})


def denoise_cloud(
    cloud: PlyCloud,
    params: DenoiseParams | None = None,
    *,
    progress: Progress | None = None,
) -> tuple[PlyCloud, Result]:
    """Denoise a PLY cloud and build the cloud to write back (see :class:`OutputParams`).

    The output keeps every vertex property of the kept points and every other element
    (vertex-index lists re-indexed), and adds ``label`` (uint8), ``source_index`` (int32),
    ``segment`` (int32, when ``output.segments``) and ``nx ny nz`` (float32, when
    ``output.normals``; not added when the input already has them — they are overwritten).

    Parameters
    ----------
    cloud : PlyCloud
    params : DenoiseParams, optional
    progress : callable(stage, fraction), optional

    Returns
    -------
    out : PlyCloud
    result : Result
    """
    params = params or DenoiseParams()
    result = denoise(cloud.points(), params, progress=progress)
    out_params = params.output
    n = cloud.vertex_count
    if out_params.removed == "drop":
        out = cloud.take_vertices(result.source_index).with_points(result.points)
        rows = result.source_index
        extra: dict[str, np.ndarray] = {"label": result.labels[rows]}
        segment = result.segments
        normals = result.normals
    else:
        positions = cloud.points()
        positions[result.source_index] = result.points
        out = cloud.with_points(positions)
        rows = np.arange(n)
        extra = {"label": result.labels}
        segment = np.full(n, -1, dtype=np.int32)
        segment[result.source_index] = result.segments
        normals = np.zeros((n, 3))
        normals[result.source_index] = result.normals
    extra["source_index"] = rows.astype(np.int32)
    if out_params.segments:
        extra["segment"] = segment.astype(np.int32)
    if out_params.normals:
        for axis, name in enumerate(("nx", "ny", "nz")):
            extra[name] = normals[:, axis].astype(np.float32)
    out = out.with_vertex_properties(extra)
    if out_params.encoding != "same":
        out = out.with_encoding(out_params.encoding)
    return out, result


def _ms(start: float) -> float:
    return round((time.perf_counter() - start) * 1000.0, 3)
