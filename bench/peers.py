"""The benchmarked methods: scanclean and its peers, all on an in-memory ``(n, 3)`` array.

Every method is ``f(points, *, view=None, outliers=True) -> MethodOutput`` and times itself;
``view`` is the unit direction towards the scanner when the data has one (a range scan's +z,
see :class:`bench.shapes.Case`), ``outliers`` whether the data may hold any (a method that
only removes outliers keeps its setting; a smoother with a removal step skips it when False).
``timings_ms["total"]`` is the algorithm alone, ``"convert"`` the copy into and out of the
peer's own structure (Open3D's ``PointCloud``, CGAL's ``Point_set_3``), reported apart.

========================  ========================================================================
``noisy``                 the input unchanged (baseline)
``o3d-stat``              Open3D ``remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)``
``o3d-radius``            Open3D ``remove_radius_outlier(nb_points=6, radius=5 s̄)``, s̄ the median
                          nearest-neighbour distance (timed): a planar sample at spacing s̄ has
                          about 17 points in that ball, so few surface points fall below 6
``cgal-bilateral-k12``    CGAL ``remove_outliers`` (k = 24, threshold_percent = 100,
                          threshold_distance = 2 × the median over points of the mean distance
                          to their 24 nearest: the same statistic the step thresholds, so it
                          keeps 98–99.9 % of a raw scan; skipped where the data has no
                          outliers), ``jet_estimate_normals`` (k = 12), oriented towards the
                          scanner where the data has one, then 3 × ``bilateral_smooth_point_set``
                          (k = 12, 25°)
``cgal-bilateral-k120``   the same with k = 120 for normals and smoothing: CGAL's example setting
                          (k = 120, sharpness 25°, 3 iterations)
``cgal-bilateral-k120-``  as the bench had it before (issue 9 §5): removal threshold 2 ×
``example``               ``compute_average_spacing(k=6)`` (CGAL's manual example for an unknown
                          outlier ratio; deletes up to 41 % of a raw bunny scan), always run,
                          normals unoriented
``cgal-jet-k24``          CGAL ``jet_smooth_point_set`` (k = 24), a smoother only: no removal
``cgal-jet-k120``         the same with k = 120
``scanclean``             ``core.denoise(points, DenoiseParams())``
``scanclean-paper``       ``core.denoise(points, DenoiseParams.paper())``: the paper's settings
``scanclean-quadric``     the defaults with ``small_scale.trilateral_order = 2`` (core.trilateral)
``scanclean-order1``      the defaults with ``small_scale.trilateral_order = 1`` (Eq. 8 alone)
========================  ========================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from bench.common import MethodOutput, Stopwatch, median_spacing

# Before Open3D, whose wheel bundles an older libtbb.so.12: whichever loads first is the one
# the process uses, and numba refuses that one (TBB_INTERFACE_VERSION 12050 < 12060) and
# falls back to its workqueue layer, so scanclean ran under another layer than it ships with
# wherever a peer's Open3D was imported first (bench.quality, bench.sampled's sampling).
from scanclean.core import _kernels  # noqa: F401  (it loads the tbb wheel's library)
from scanclean.core._types import Indices, Normals, Points

Method = Callable[..., MethodOutput]
#: k of CGAL ``remove_outliers`` (its manual's example) and of the statistic its threshold uses.
_OUTLIER_K = 24
#: The tuned threshold, in medians of the mean distance to the ``_OUTLIER_K`` nearest
#: (measured on the raw bunny scans: 2 → 1.6–2.0 % of the scan deleted, 3 → 0.1–0.2 % but
#: 0.78 of the far outliers of sphere-n1-o10 found instead of 0.96).
_OUTLIER_FACTOR = 2.0


def noisy(points: Points, *, view: Normals | None = None, outliers: bool = True) -> MethodOutput:
    """The input, unchanged."""
    return MethodOutput(points.copy(), np.arange(len(points)), None, {"total": 0.0})


# --- Open3D ------------------------------------------------------------------------------------


def _o3d_cloud(points: Points) -> Any:
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _import_open3d() -> None:
    """Import Open3D before the clock starts (only what a method needs: RSS is per method)."""
    import open3d  # noqa: F401


def _import_cgal() -> None:
    """Import the CGAL modules before the clock starts."""
    from CGAL import CGAL_Kernel, CGAL_Point_set_3, CGAL_Point_set_processing_3  # noqa: F401


def _o3d_result(cloud: Any, index: Any, sw: Stopwatch) -> MethodOutput:
    with sw.section("convert"):
        pts = np.asarray(cloud.points, dtype=np.float64).copy()
        kept = np.asarray(index, dtype=np.int64)
    return MethodOutput(pts, kept, None, sw.timings())


def o3d_statistical(
    points: Points, *, view: Normals | None = None, outliers: bool = True
) -> MethodOutput:
    """Open3D statistical outlier removal, 20 neighbours, 2 standard deviations."""
    _import_open3d()
    sw = Stopwatch()
    with sw.section("convert"):
        cloud = _o3d_cloud(points)
    with sw.section("outliers"):
        out, index = cloud.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    return _o3d_result(out, index, sw)


def o3d_radius(
    points: Points, *, view: Normals | None = None, outliers: bool = True
) -> MethodOutput:
    """Open3D radius outlier removal: fewer than 6 points within 5 s̄ → removed."""
    _import_open3d()
    sw = Stopwatch()
    with sw.section("convert"):
        cloud = _o3d_cloud(points)
    with sw.section("spacing"):
        radius = 5.0 * median_spacing(points)
    with sw.section("outliers"):
        out, index = cloud.remove_radius_outlier(nb_points=6, radius=radius)
    return _o3d_result(out, index, sw)


# --- CGAL --------------------------------------------------------------------------------------


def _cgal_set(points: Points) -> tuple[Any, Any]:
    """A ``Point_set_3`` holding ``points`` and an int map ``idx`` with each input index."""
    from CGAL.CGAL_Kernel import Point_3
    from CGAL.CGAL_Point_set_3 import Point_set_3

    ps = Point_set_3()
    for x, y, z in points.tolist():
        ps.insert(Point_3(x, y, z))
    idx = ps.add_int_map("idx")
    for i, handle in enumerate(ps.indices()):
        idx.set(handle, i)
    return ps, idx


def _cgal_arrays(ps: Any, idx: Any) -> tuple[Points, Indices, Normals | None]:
    kept = np.fromiter((idx.get(h) for h in ps.indices()), dtype=np.int64)
    pts = np.array([(p.x(), p.y(), p.z()) for p in ps.points()], dtype=np.float64)
    normals = None
    if ps.has_normal_map():
        normals = np.array([(v.x(), v.y(), v.z()) for v in ps.normals()], dtype=np.float64)
    return pts.reshape(-1, 3), kept, normals if normals is None else normals.reshape(-1, 3)


def cgal_bilateral(
    points: Points,
    *,
    k: int,
    sharpness: float = 25.0,
    iterations: int = 3,
    remove_outliers: bool = True,
    example: bool = False,
    view: Normals | None = None,
    outliers: bool = True,
) -> MethodOutput:
    """CGAL ``remove_outliers`` → ``jet_estimate_normals`` → ``bilateral_smooth_point_set``.

    The removal runs when ``remove_outliers`` and ``outliers`` (data without outliers: the
    step can only delete surface there) with the tuned threshold (module docstring), or with
    ``example`` the CGAL manual's 2 × ``compute_average_spacing(k=6)``. With ``view`` the
    jet normals are flipped towards it (a range scan looks along its own +z), without the
    ``mst_orient_normals`` pass, which on a raw range scan leaves most points unoriented and
    (after ``collect_garbage``) deletes them; without, and with ``example``, they stay as
    ``jet_estimate_normals`` leaves them.
    """
    from CGAL import CGAL_Point_set_processing_3 as psp

    _import_cgal()
    sw = Stopwatch()
    with sw.section("convert"):
        ps, idx = _cgal_set(points)
    if remove_outliers and (outliers or example):
        with sw.section("outliers"):
            if example:
                threshold = 2.0 * psp.compute_average_spacing(ps, 6)
            else:
                dist, _ = cKDTree(points).query(points, k=_OUTLIER_K + 1)
                typical = float(np.median(np.asarray(dist)[:, 1:].mean(axis=1)))
                threshold = _OUTLIER_FACTOR * typical
            psp.remove_outliers(ps, _OUTLIER_K, 0.0, 100.0, threshold)
            ps.collect_garbage()
    with sw.section("normals"):
        psp.jet_estimate_normals(ps, k)
    if view is not None and not example:
        with sw.section("orient"):
            _orient_towards(ps, np.asarray(view, dtype=np.float64))
    with sw.section("smooth"):
        for _ in range(iterations):
            psp.bilateral_smooth_point_set(ps, k, 0.0, sharpness)
    with sw.section("convert"):
        pts, kept, normals = _cgal_arrays(ps, idx)
    return MethodOutput(pts, kept, normals, sw.timings())


def _orient_towards(ps: Any, view: Normals) -> None:
    """Flip the normals of ``ps`` whose dot product with ``view`` (3,) is negative."""
    from CGAL.CGAL_Kernel import Vector_3

    normal_map = ps.normal_map()
    handles = list(ps.indices())
    normals = np.array([(v.x(), v.y(), v.z()) for v in ps.normals()], dtype=np.float64)
    for i in np.flatnonzero(normals.reshape(-1, 3) @ view < 0).tolist():
        x, y, z = (-normals[i]).tolist()
        normal_map.set(handles[i], Vector_3(x, y, z))


def cgal_jet(
    points: Points,
    *,
    k: int,
    iterations: int = 1,
    view: Normals | None = None,
    outliers: bool = True,
) -> MethodOutput:
    """CGAL ``jet_smooth_point_set`` (degree-2 jets), ``iterations`` times; no point is removed."""
    from CGAL import CGAL_Point_set_processing_3 as psp

    _import_cgal()
    sw = Stopwatch()
    with sw.section("convert"):
        ps, idx = _cgal_set(points)
    with sw.section("smooth"):
        for _ in range(iterations):
            psp.jet_smooth_point_set(ps, k)
    with sw.section("convert"):
        pts, kept, _ = _cgal_arrays(ps, idx)
    return MethodOutput(pts, kept, None, sw.timings())


# --- scanclean ---------------------------------------------------------------------------------


def scanclean(
    points: Points,
    *,
    paper: bool = False,
    quadric: bool = False,
    plane: bool = False,
    one_regime: bool = False,
    view: Normals | None = None,
    outliers: bool = True,
) -> MethodOutput:
    """``core.denoise`` with the default parameters, the paper's literal ones, or the
    defaults with ``small_scale.trilateral_order`` forced to 2 (``quadric``) or 1 (``plane``)
    instead of chosen from the cloud, or with the whole cloud's parameters everywhere
    (``one_regime``: ``noise_regimes`` off)."""
    from scanclean.core import DenoiseParams, denoise

    params = DenoiseParams.paper() if paper else DenoiseParams(noise_regimes=not one_regime)
    if quadric or plane:
        small = params.small_scale.model_copy(update={"trilateral_order": 2 if quadric else 1})
        params = params.model_copy(update={"small_scale": small})
    result = denoise(points, params)
    timings = {key: float(value) for key, value in result.timings_ms.items()}
    return MethodOutput(result.points, result.source_index, result.normals, timings)


METHODS: dict[str, Method] = {
    "noisy": noisy,
    "o3d-stat": o3d_statistical,
    "o3d-radius": o3d_radius,
    "cgal-bilateral-k12": partial(cgal_bilateral, k=12),
    "cgal-bilateral-k120": partial(cgal_bilateral, k=120),
    "cgal-bilateral-k120-example": partial(cgal_bilateral, k=120, example=True),
    "cgal-jet-k24": partial(cgal_jet, k=24),
    "cgal-jet-k120": partial(cgal_jet, k=120),
    "scanclean": scanclean,
    "scanclean-paper": partial(scanclean, paper=True),
    "scanclean-quadric": partial(scanclean, quadric=True),
    "scanclean-order1": partial(scanclean, plane=True),
    "scanclean-one-regime": partial(scanclean, one_regime=True),
}


def get_method(name: str) -> Method:
    """The method called ``name`` (``ValueError`` listing the known ones otherwise)."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}") from None
