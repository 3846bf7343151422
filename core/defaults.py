"""Scale-free defaults: measure a cloud, then derive every unset parameter from it.

Every default length is a multiple of the cloud's median spacing s̄ or of its noise level σ̂
(DESIGN §2), so results are equivariant under uniform scaling. :func:`measure_scale` measures,
:func:`resolve_params` fills in what depends only on the input, :func:`resolve_widths` the
stage-2 widths that depend on stage 1's output, and :func:`check_lengths` rejects absolute
lengths that no cloud of this size can use.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from scanclean.core._kernels import offset_std
from scanclean.core._types import Floats, Mask, Normals, Points
from scanclean.core.errors import DegenerateInputError, ParameterError
from scanclean.core.features import local_frames, own_side
from scanclean.core.neighbors import NeighborIndex, build_tree, chunks, knn
from scanclean.core.params import MIN_K, DenoiseParams, ResolvedParams, Scale, SmallScaleParams
from scanclean.core.trilateral import default_order, quadric_evidence

#: Neighbourhood sizes tried when measuring the noise level (see measure_scale).
_SCALE_K = (16, 32, 64)
#: Accepted absolute lengths: [low · spacing, high · bounding-box diagonal].
_LENGTH_RANGE = (1e-6, 1e6)
#: Noise levels (in spacings) from which stage 2 runs twice, and three times, by default.
_PASSES = (0.5, 1.4)
#: Smallest automatic k of stage 2.
K_MIN = 24
#: Automatic k of stage 2 where it fits quadrics (see resolve_params): the neighbourhood of
#: CGAL's jet smoothing at its best on smooth shapes.
K_QUADRIC = 120
#: Stage 2 fits quadrics over K_QUADRIC neighbours where the noise level is at least this
#: many spacings and fewer than _QUADRIC_FACING of the K_QUADRIC-neighbourhoods hold a second
#: sheet (Scale.facing: the far side of a wall, but also curvature and detail that a plane
#: over K_QUADRIC neighbours does not fit within the noise; stray points are left out, see
#: _facing_share). Measured (on every cloud, before measure_scale skipped it below
#: _QUADRIC_NOISE): walls 3 and 5 spacings thick 1.0 and 0.67 (10: under 0.01); the raw
#: bunny scans σ̂ = 0.10-0.12 s̄, facing 0.65-0.82; at k = 120 wall-g3 went from 0.77 to
#: 6.8 ‰ of the diagonal and the bunny's far-outlier recall from 0.996-0.998 to 0.986-0.990.
#: bench.sampled's meshes at 10K points and 1 % noise have facing 0.27-0.62 except the smooth
#: or flat three (0.00-0.05), and there k = 120 raised the mean CD by 5 % (cow, fandisk,
#: bunny: +13-16 %); with the line at 0.25 the mean CD of every group of bench.sampled and the
#: mean error of every synthetic shape of bench.quality (σ̂ ≥ 0.65 s̄, facing ≤ 0.22 but for
#: fandisk at 2 % noise without outliers, 0.25) went down or stayed.
_QUADRIC_NOISE = 0.5
_QUADRIC_FACING = 0.25
#: Where less than this share of the K_QUADRIC-neighbourhoods holds a second sheet, the
#: shape is smooth at that scale and the quadric fits run one pass more. A quadric pass
#: removes less noise than one of CGAL's jet fits over as many neighbours (its kernels weigh
#: the far ones down), so on smooth shapes more passes pay: bench.quality, sphere at 0.5 %
#: noise (facing 0.001), 1.04 / 0.764 / 0.694 ‰ of the diagonal with 1 / 2 / 3 passes,
#: against 0.758 for jet k = 120. On detailed shapes they wear detail away: one pass more
#: on every quadric cloud raised bench.sampled's mean CD at 10K points and 2 % noise by 2 %
#: (teapot +11 %; the shapes it cost over 1 % there and at 3 % have facing 0.14-0.25) and
#: at 50K and 1 % cost cow and suzanne 5 % (facing 0.14-0.18); the nearest shape above the
#: line, beetle at 10K and 1 % (facing 0.039-0.045 over seeds 0-2), lost 2 % (seed 0).
#: Smooth ones stay under it with outliers (sphere and torus at 0.5 % noise and 30 %
#: outliers: 0.018-0.029 over seeds 0-2).
_SMOOTH_FACING = 0.03
#: Extents (cloud units) within which float64 squared distances between neighbours neither
#: underflow nor overflow (their limits are near 1e±154; a margin for dense clouds).
_EXTENT_RANGE = (1e-140, 1e140)
#: Largest number of points measure_scale queries.
_SCALE_SAMPLE = 20_000
#: A neighbourhood counts as thin (a piece of surface, not of the noise band) when its radius
#: exceeds this many noise widths.
_THIN = 5.0
#: Share of a neighbourhood off the point's own side from which it counts as holding a facing
#: sheet (see _facing_sheets).
_FACING = 0.15
#: Sample rows per chunk of the facing-sheet measurement (_facing_share).
_FACING_CHUNK = 2_000
#: A sample row whose K_QUADRIC-th neighbour is this many times the median distance off is a
#: stray point's, left out of Scale.facing (_facing_share).
_STRAY_RADIUS = 1.5
#: Default support radius of the residual test, in median k-th neighbour distances: a sheet's
#: edge (half a neighbourhood, about √2 as far) stays within it. 1.2 caught more stray points
#: at 2 % noise and 30 % outliers but let the edges of a thin wall go (bench.quality wall-g3:
#: surface deleted 0.69 -> 1.06 %; 1.5: 0.66 %).
SUPPORT_FACTOR = 1.5


def _no_spacing(points: Points) -> DegenerateInputError:
    """Why no nearest-neighbour distance is positive and finite: the points coincide, or the
    cloud's scale is beyond float64 (squared distances under- or overflow, near 1e±154)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    if np.array_equal(lo, hi):
        return DegenerateInputError(
            "all points coincide: the cloud has no extent", n_points=len(points)
        )
    with np.errstate(over="ignore"):
        extent = float(np.max(hi - lo))
    return DegenerateInputError(
        f"the point spacing cannot be measured: the cloud spans {extent:.3g} units, and at "
        "this scale squared distances between neighbours "
        f"{'overflow' if extent > 1 else 'underflow'} float64; rescale the coordinates "
        "(e.g. to millimetres or metres)",
        n_points=len(points),
    )


def measure_scale(points: Points, tree: cKDTree | None = None) -> Scale:
    """Median spacing s̄, noise level σ̂, facing share and median 12-neighbour radius of a
    cloud.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Finite points, n ≥ MIN_POINTS.
    tree : cKDTree, optional
        A kd-tree over ``points`` (built when omitted).

    Returns
    -------
    scale : Scale
        ``spacing`` = median distance to the nearest *distinct* point. ``noise`` = median over
        points of sqrt(λ0) of the PCA of the k nearest neighbours (bias-corrected), taking the
        smallest k in (16, 32, 64) whose neighbourhood is at least five times wider than it is
        thick: a neighbourhood inside the noise band would measure the band's width instead.
        ``facing`` = share of the sampled points, stray points left out, whose
        K_QUADRIC-neighbourhood holds a second sheet (:func:`_facing_share`); None where
        ``noise`` < _QUADRIC_NOISE · ``spacing``, which keeps plane fits whatever it is.
        ``radius12`` = median distance to the 12th nearest other point.

    Raises
    ------
    DegenerateInputError
        When all points coincide, or when their scale is beyond float64 (no positive, finite
        neighbour distance).

    Notes
    -----
    Clouds above ``_SCALE_SAMPLE`` points are measured on every ⌈n / _SCALE_SAMPLE⌉-th
    point (against the whole cloud): medians of 20k samples are stable to well under 1 %.
    """
    stride = -(-len(points) // _SCALE_SAMPLE)
    sample = points[::stride]
    # Refuse a scale beyond float64 before the neighbour query: there squared distances
    # under- or overflow, the tree cannot prune and the query takes seconds for nothing. The
    # central 98 % of the sample decides, so one stray point at 1e308 does not.
    with np.errstate(over="ignore", invalid="ignore"):
        lo, hi = np.percentile(sample, [1, 99], axis=0)
        core_extent = float(np.max(hi - lo))
    if core_extent > 0 and not _EXTENT_RANGE[0] <= core_extent <= _EXTENT_RANGE[1]:
        raise _no_spacing(points)
    tree = tree if tree is not None else build_tree(points)
    dist, idx = knn(tree, sample, _SCALE_K[-1] + 1)
    # Distances to a point near the float64 limit overflow, and the tree reports such
    # neighbours as missing (index n): they stand for the query itself (column 0), at inf.
    missing = idx >= len(points)
    if missing.any():
        idx = np.where(missing, idx[:, :1], idx)
    others = dist[:, 1:]
    nearest = np.where(others > 0, others, np.inf).min(axis=1)
    if not np.isfinite(nearest).any():
        raise _no_spacing(points)
    spacing = float(np.median(nearest[np.isfinite(nearest)]))
    noise = 0.0
    for k in _SCALE_K:
        if k + 1 > idx.shape[1]:
            break
        # Where a facing sheet is in the neighbourhood, the plane is fitted to the point's own
        # side only; elsewhere the plain fit stays: its noise level is the one every default
        # was tuned on.
        nb = idx[:, : k + 1]
        walled, own = _facing_sheets(points, nb)
        own[~walled] = True
        frames = local_frames(points, nb, own)
        # E[λ0] of a c-point plane fit is about σ²·(c−3)/c: undo that shrinkage.
        count = own.sum(axis=1)
        shrink = np.sqrt(count / np.maximum(count - 3, 1))
        per_point = np.sqrt(frames.eigenvalues[:, 0]) * shrink
        # A neighbourhood reaching a point near the float64 limit overflows (inf or NaN): it
        # measures nothing, so the median is taken over the others.
        finite = per_point[np.isfinite(per_point)]
        noise = float(np.median(finite)) if finite.size else 0.0
        if float(np.median(dist[:, k])) >= _THIN * noise:
            break
    radius12 = float(np.median(dist[:, min(12, dist.shape[1] - 1)]))
    # Facing sheets only matter where the noise calls for quadrics over K_QUADRIC neighbours
    # (resolve_params); below that its 121-neighbour queries of up to _SCALE_SAMPLE rows
    # would decide nothing.
    facing = _facing_share(points, tree, sample) if noise >= _QUADRIC_NOISE * spacing else None
    return Scale(spacing=spacing, noise=noise, facing=facing, radius12=radius12)


def _facing_share(points: Points, tree: cKDTree, sample: Points) -> float:
    """Share of the surface rows of ``sample`` whose K_QUADRIC-neighbourhood holds a second
    sheet (1 when the cloud has no more points).

    A stray point's own neighbourhood is a wide scatter that reads as walled: rows whose
    K_QUADRIC-th neighbour lies beyond _STRAY_RADIUS times the median are left out, which
    keeps the share of a shape with 10-30 % outliers near its clean share instead of rising
    with the outliers. Measured in chunks: the 121-column tables of a whole 20k sample and
    their temporaries (~100 MB) would set the peak of a small tiled job.
    """
    if len(points) <= K_QUADRIC:
        return 1.0
    walled = np.empty(len(sample), dtype=bool)
    reach = np.empty(len(sample))
    for part in chunks(len(sample), _FACING_CHUNK):
        dist, idx = knn(tree, sample[part], K_QUADRIC + 1)
        idx = np.where(idx >= len(points), idx[:, :1], idx)  # missing: see measure_scale
        walled[part] = _facing_sheets(points, idx)[0]
        reach[part] = dist[:, -1]
    surface = reach <= _STRAY_RADIUS * np.median(reach)
    return float(np.mean(walled[surface] if surface.any() else walled))


def _facing_sheets(points: Points, nb: NeighborIndex) -> tuple[Mask, Mask]:
    """Which rows of ``nb`` hold a second sheet, and which neighbours are on the row's own.

    A facing sheet (the far side of a thin wall) inside the neighbourhood would add the
    wall's thickness to λ0: a row holds one where 15 % of it or more lies off the point's own
    side (:func:`core.features.own_side`). A neighbourhood that holds both sides can tilt its
    plane, so the sides are told apart twice, the second time along the normal of the first
    own-side fit.
    """
    own = own_side(points, nb, local_frames(points, nb).normals)
    own = own_side(points, nb, local_frames(points, nb, own).normals)
    walled: Mask = own.sum(axis=1) < (1.0 - _FACING) * nb.shape[1]
    return walled, own


def resolve_params(params: DenoiseParams, scale: Scale, n_points: int) -> ResolvedParams:
    """Fill every unset length and count of ``params`` from the cloud's scale (a ``Scale``
    without ``radius12`` counts it as twice the spacing, a raster's).

    Lengths that depend on stage 1's output (mean-shift and filter widths) are filled in by
    :func:`denoise` once known. Stage 2's k is a plane fit's (growing with σ̂) or, where the
    cloud allows, K_QUADRIC with ``trilateral_order`` 2; the residual test and the output
    normals keep the plane fit's (``residual_k``).
    """
    ls = params.large_scale
    radius12 = scale.radius12 if scale.radius12 is not None else 2.0 * scale.spacing
    if ls.radius is None:
        # The 12-neighbour radius keeps the median sphere count near 12 or more whatever the
        # sampling (randomly sampled surfaces have far more gaps than a scanner's raster).
        radius = max(
            ls.radius_factor * scale.spacing, ls.noise_radius_factor * scale.noise, radius12
        )
        ls = ls.model_copy(update={"radius": radius})
    # Only a derived threshold follows the surface (a given one is exact).
    local = ls.local_min_neighbors and ls.min_neighbors is None and ls.adaptive_radius
    ls = ls.model_copy(update={"local_min_neighbors": local})
    ss = params.small_scale
    # Grow a plane fit's neighbourhood until it spans about three noise widths: a plane fitted
    # to a neighbourhood thinner than the noise band is noise itself.
    # (the 12-neighbour radius is never below the spacing, even where points coincide)
    growth = (3.0 * scale.noise / max(radius12, scale.spacing)) ** 2
    plane_k = min(
        int(np.clip(round(K_MIN * max(1.0, growth)), K_MIN, ss.k_max)), max(n_points - 1, MIN_K)
    )
    smooth = False  # quadric fits on a shape smooth at their scale: one pass more
    if ss.k is None:
        k = plane_k
        if (
            scale.noise >= _QUADRIC_NOISE * scale.spacing
            and scale.facing is not None  # not measured: the plane fit is the safe side
            and scale.facing < _QUADRIC_FACING
            and ss.trilateral_order in (None, 2)
        ):
            # A quadric has six coefficients to a plane's three: it averages the noise as
            # well only over several times the neighbours, and over so many a plane would
            # cut the curvature. So where the noise is of the order of the spacing and no
            # second sheet lies within K_QUADRIC neighbours, fit quadrics over them.
            k = min(max(plane_k, K_QUADRIC), ss.k_max, max(n_points - 1, MIN_K))
            smooth = scale.facing < _SMOOTH_FACING
            if ss.trilateral_order is None:
                ss = ss.model_copy(update={"trilateral_order": 2})
        ss = ss.model_copy(update={"k": k})
    assert ss.k is not None
    ss = ss.model_copy(update={"residual_k": min(ss.residual_k or plane_k, ss.k)})
    if ss.passes is None:
        passes = 1 + sum(scale.noise >= f * scale.spacing for f in _PASSES) + int(smooth)
        ss = ss.model_copy(update={"passes": passes})
    return ResolvedParams(large_scale=ls, small_scale=ss, output=params.output, scale=scale)


def check_lengths(params: DenoiseParams, scale: Scale, diagonal: float) -> None:
    """Absolute lengths given by the caller must fit the cloud.

    Each must lie within [1e-6 · s̄, 1e6 · diagonal]: beyond that no neighbourhood changes,
    and squares of such lengths overflow or underflow the float range inside the solvers.

    Raises
    ------
    ParameterError
        Naming the field, its value and the accepted range for this cloud.
    """
    low, high = _LENGTH_RANGE[0] * scale.spacing, _LENGTH_RANGE[1] * max(diagonal, scale.spacing)
    given = {
        "large_scale.radius": params.large_scale.radius,
        "small_scale.spatial_bandwidth": params.small_scale.spatial_bandwidth,
        "small_scale.sigma_spatial": params.small_scale.sigma_spatial,
        "small_scale.sigma_offset": params.small_scale.sigma_offset,
        "small_scale.support_radius": params.small_scale.support_radius,
    }
    for name, value in given.items():
        if value is not None and not low <= value <= high:
            raise ParameterError(
                f"{value:g} is outside [{low:.3g}, {high:.3g}], the range that makes sense for "
                f"this cloud (spacing {scale.spacing:.3g}, extent {diagonal:.3g})",
                field=name,
            )


def resolve_widths(
    ss: SmallScaleParams,
    scale: Scale,
    points: Points,
    dist: npt.NDArray[np.float64],
    normals: Normals,
    curvature: npt.NDArray[np.float64],
    idx: NeighborIndex,
    plane_distance: Floats | None = None,
) -> SmallScaleParams:
    """Data-derived mean-shift bandwidths, trilateral widths and order (DESIGN §2), and the
    residual test's support radius (:func:`core.large_scale.surface_support`) from
    ``plane_distance``, every point's distance to its ``residual_k``-th neighbour (default:
    the k-th, ``dist[:, -1]``).

    Lengths are floored at the spacing s̄ (> 0 by construction), so clouds made mostly of
    duplicates still get positive widths. The statistics are per point, so a tiled run
    (:mod:`core.tiling`) gathers them tile by tile and calls :func:`widths_from_statistics`.
    """
    needs_spread = ss.sigma_offset is None or ss.trilateral_order is None
    spread = offset_std_per_point(points, normals, idx) if needs_spread else None
    evidence = None
    if ss.trilateral_order is None:
        assert spread is not None
        evidence = quadric_evidence(points, normals, idx, dist[:, -1], spread)
    return widths_from_statistics(
        ss, scale, dist[:, -1], curvature, spread, evidence, plane_distance
    )


def offset_std_per_point(points: Points, normals: Normals, idx: NeighborIndex) -> Floats:
    """(q,) standard deviation of the offsets h_ij over each row of ``idx`` (the rows of
    ``idx`` and ``normals`` are the first q rows of ``points``; cloud units)."""
    return np.asarray(
        offset_std(
            np.ascontiguousarray(points),
            np.ascontiguousarray(normals),
            np.ascontiguousarray(idx),
        )
    )


def widths_from_statistics(
    ss: SmallScaleParams,
    scale: Scale,
    kth_distance: Floats,
    curvature: Floats,
    offset_spread: Floats | None,
    evidence: Floats | None = None,
    plane_distance: Floats | None = None,
) -> SmallScaleParams:
    """:func:`resolve_widths` from its per-point statistics (any subset of points, any order).

    Parameters
    ----------
    ss : SmallScaleParams
    scale : Scale
    kth_distance : (n,) float64 ndarray
        Distance of every point to its k-th nearest neighbour (itself counted).
    curvature : (n,) float64 ndarray
        PCA curvature λ₀/(λ₀+λ₁+λ₂) of every point's k-neighbourhood.
    offset_spread : (n,) float64 ndarray or None
        :func:`offset_std_per_point` of every point (None when ``ss.sigma_offset`` is set).
    evidence : (n,) float64 ndarray or None
        :func:`core.trilateral.quadric_evidence` of every point (NaN allowed; None when
        ``ss.trilateral_order`` is set).
    plane_distance : (n,) float64 ndarray or None
        Distance of every point to its ``residual_k``-th nearest neighbour (default:
        ``kth_distance``), for the residual test's support radius.
    """
    update: dict[str, float] = {}
    h_s = ss.spatial_bandwidth
    median_kth = float(np.median(kth_distance))
    if h_s is None:
        h_s = ss.spatial_bandwidth_factor * max(median_kth, scale.spacing)
        update["spatial_bandwidth"] = h_s
    spread = float(np.std(curvature))
    if ss.curvature_bandwidth is None:
        update["curvature_bandwidth"] = max(2.0 * spread, 0.02)
    if ss.typical_curvature is None:
        update["typical_curvature"] = float(np.median(curvature)) if len(curvature) else 0.0
    if ss.sigma_spatial is None:
        update["sigma_spatial"] = h_s / 2.0
    if ss.support_radius is None:
        plane = median_kth if plane_distance is None else float(np.median(plane_distance))
        update["support_radius"] = SUPPORT_FACTOR * max(plane, scale.spacing)
    if ss.sigma_offset is None:
        # Twice the typical offset spread, so inliers of the local surface all count and only
        # the far side of a crease is cut off; floor for a perfect plane.
        assert offset_spread is not None
        typical = float(np.median(offset_spread)) if len(offset_spread) else 0.0
        update["sigma_offset"] = max(2.0 * typical, 1e-3 * h_s)
    if ss.sigma_curvature is None:
        update["sigma_curvature"] = max(spread, 0.01)
    if ss.trilateral_order is None:
        assert evidence is not None
        update["trilateral_order"] = default_order(evidence)
    return ss.model_copy(update=update)
