"""The two-stage denoiser of Ni, Gu & Wang (2014): orchestration and the result.

:func:`denoise` takes an ``(n, 3)`` array, :func:`denoise_cloud` a :class:`~core.plyio.PlyCloud`
(and returns the cloud to write, honouring :class:`~core.params.OutputParams`).

Steps
-----
1. Convert and validate: NaN/Inf rows, and rows beyond ±1e150 (whose squared distances
   overflow float64, :data:`core.duplicates.MAX_COORDINATE`), are labelled ``invalid`` and
   set aside.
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
* fewer finite points than a stage needs (``MIN_POINTS``, 5; stage 2: ``k + 1``):
  :class:`~core.errors.DegenerateInputError` naming the requirement;
* all points coincide (zero spacing): :class:`~core.errors.DegenerateInputError`;
* every point removed (all of them outliers or invalid): not an error; :func:`denoise` returns
  an empty result (``counts["kept"] == 0``) and warns with :class:`EverythingRemovedWarning`;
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
import json
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from scanclean.core._types import Floats, Indices, Mask, Normals, Points
from scanclean.core.defaults import (
    SUPPORT_FACTOR,
    check_lengths,
    measure_scale,
    resolve_params,
    resolve_widths,
)
from scanclean.core.duplicates import MAX_COORDINATE, Distinct, distinct, usable_rows
from scanclean.core.errors import DegenerateInputError, InvalidPointsError, ParameterError
from scanclean.core.features import LocalFrames, crease_normals, local_frames
from scanclean.core.formats._common import get_record
from scanclean.core.large_scale import (
    LargeScaleResult,
    remove_large_scale_noise,
    sampling_sparseness,
    surface_outliers,
    surface_support,
)
from scanclean.core.mean_shift import cluster_modes, mean_shift, renumber
from scanclean.core.neighbors import NeighborIndex, build_tree, chunks, knn, self_knn
from scanclean.core.orientation import orient_consistently, propagate_orientation
from scanclean.core.params import (
    MIN_K,
    DenoiseParams,
    OutputParams,
    ResolvedParams,
    Scale,
    SmallScaleParams,
)
from scanclean.core.plyio import PlyCloud
from scanclean.core.regimes import noise_regimes
from scanclean.core.trilateral import TrilateralWidths, trilateral_filter

#: Smallest cloud :func:`denoise` accepts: stage 2's smallest neighbourhood (``MIN_K``
#: neighbours and the point). A 4-point cloud passed this check with 4 and was then refused by
#: stage 2 ("stage 2 needs at least k + 1 = 5 points, 4 remain"), after the 3-point cloud's
#: error had said that 4 were enough.
MIN_POINTS = MIN_K + 1
#: Floor of the noise level the residual test and stage 1's misfit ramp use, as a fraction
#: of the spacing: on a noise-free cloud the residual test would otherwise delete every point
#: off its plane by a rounding error, and the ramp would hold every point where it is.
_MIN_NOISE = 0.1

#: Noise level, in spacings, below which the residual test also judges each point with
#: crease-aware normals (see _residual_outliers). Up to a spacing the points within 3 σ of a
#: crease keep more of theirs (bench.quality cube-n0.5-o0, σ̂ ≈ 0.8 s̄: 1.29 → 0.39 % deleted;
#: fandisk-n0.2-o0: 3.19 → 0.69 %; with the bound at half a spacing, 3.13 %), at a far-outlier
#: recall 0.0004 lower (cube-n0.5-o10); at 2 % noise with 30 % outliers (σ̂ ≈ 1.6 s̄) the
#: stray points would gain.
_SHARP_NOISE = 1.0

Progress = Callable[[str, float], None]
#: Start of the output comment that echoes ``params.user_data``.
USER_DATA_COMMENT = "scanclean user_data"


class Label(IntEnum):
    """What happened to each input point."""

    KEPT = 0
    OUTLIER = 1
    INVALID = 2


class Reason(IntEnum):
    """Which test removed each input point (``NONE`` for kept points)."""

    NONE = 0
    #: Stage 1: fewer than ``min_neighbors`` neighbours in the sphere (the paper's ``size``).
    COUNT_TEST = 1
    #: After stage 2: farther from the denoised surface than ``residual_threshold`` σ̂.
    RESIDUAL_TEST = 2
    #: NaN/Inf coordinates, or beyond ±1e150 (core.duplicates.MAX_COORDINATE), set aside
    #: before anything.
    INVALID = 3


class EverythingRemovedWarning(UserWarning):
    """Every input point was removed: the result holds no point (a defined outcome)."""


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
    reasons : (n,) uint8 ndarray
        :class:`Reason` of every input point: which test removed it (0 for kept points).
    segments : (m,) int32 ndarray
        Segment id of each kept point (0..S−1); all 0 when stage 2 is off.
    normals : (m, 3) float64 ndarray
        Unit normals of the kept points, consistently oriented (neighbours agree; each
        connected part outwards on the whole, :mod:`core.orientation`).
    params : ResolvedParams
        Every parameter with its absolute value.
    counts : dict[str, int]
        ``input``, ``kept``, ``outlier``, ``invalid``, ``segments``, the outliers split
        by test: ``count_test`` + ``residual_test`` = ``outlier``, and ``duplicates``: the
        input rows that repeat another row's position (each treated as the row it repeats,
        :mod:`core.duplicates`).
    timings_ms : dict[str, float]
        Wall time of ``scale``, ``large_scale``, ``small_scale`` and ``total`` (ms).
    output_names : dict[str, tuple[str, ...]]
        From :func:`denoise_cloud`: the vertex properties written per role (``label``,
        ``source_index``, ``segment``, ``normals``), after any renaming to avoid the input's
        own properties; empty from :func:`denoise`.
    """

    points: Points
    source_index: Indices
    labels: npt.NDArray[np.uint8]
    reasons: npt.NDArray[np.uint8]
    segments: npt.NDArray[np.int32]
    normals: Normals
    params: ResolvedParams
    counts: dict[str, int] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    output_names: dict[str, tuple[str, ...]] = field(default_factory=dict)


def outcome_counts(
    labels: npt.NDArray[np.uint8], reasons: npt.NDArray[np.uint8], segments: int | None = None
) -> dict[str, int]:
    """The counts of :attr:`Result.counts` that follow from the labels and reasons of all
    ``n`` input points: ``input``, ``kept``, ``outlier``, ``invalid``, ``segments`` (when
    given) and the outliers by test, ``count_test`` and ``residual_test``."""
    counts = {
        "input": len(labels),
        "kept": int(np.count_nonzero(labels == Label.KEPT)),
        "outlier": int(np.count_nonzero(labels == Label.OUTLIER)),
        "invalid": int(np.count_nonzero(labels == Label.INVALID)),
    }
    if segments is not None:
        counts["segments"] = segments
    counts["count_test"] = int(np.count_nonzero(reasons == Reason.COUNT_TEST))
    counts["residual_test"] = int(np.count_nonzero(reasons == Reason.RESIDUAL_TEST))
    return counts


def restore_repeats(result: Result, rows: Distinct) -> Result:
    """A result over the distinct rows of a cloud (:func:`core.duplicates.distinct`) as one
    over all its rows: every row as the distinct row it repeats, in input order (and
    ``counts["duplicates"]``)."""
    labels, reasons = result.labels[rows.of_row], result.reasons[rows.of_row]
    kept = np.flatnonzero(labels == Label.KEPT)
    slot = np.empty(len(rows.rows), dtype=np.int64)
    slot[result.source_index] = np.arange(len(result.source_index))
    take = slot[rows.of_row[kept]]
    counts = {**result.counts, **outcome_counts(labels, reasons), "duplicates": rows.repeats}
    return replace(
        result,
        points=result.points[take],
        source_index=kept.astype(np.int64),
        labels=labels,
        reasons=reasons,
        segments=renumber(result.segments[take]),
        normals=result.normals[take],
        counts=counts,
    )


def _working_order(arr: Points, finite: npt.NDArray[np.bool_]) -> tuple[Indices, Points]:
    """The finite rows in kd-tree order: ``source`` (input row of every working row) and the
    working points.

    Neighbours then sit close together in memory, which makes the neighbourhood gathers of a
    million-point cloud several times faster. :func:`denoise` returns everything in input
    order at the end.
    """
    source = np.flatnonzero(finite)
    source = source[build_tree(arr[source]).indices]
    return source, arr[source]


def _noise_floor(scale: Scale) -> float:
    """The least noise level the tests assume, ``_MIN_NOISE`` · s̄ (cloud units)."""
    return _MIN_NOISE * scale.spacing


def measure(points: npt.ArrayLike) -> Scale:
    """The cloud's spacing and noise level as :func:`denoise` measures them first (in its
    working order, on which the sampled noise estimate depends: ``scanclean info`` measured
    in input order and printed figures ~0.5 % off those of the run).

    Parameters
    ----------
    points : (n, 3) array_like of float

    Raises
    ------
    DegenerateInputError
        Too few finite points, or none spread out.
    """
    arr, _ = validate_points(points)
    rows = distinct(arr)
    _, work = _working_order(rows.points, rows.finite)
    return measure_scale(work, build_tree(work))


def automatic_k(points: npt.ArrayLike, params: DenoiseParams | None = None) -> int | None:
    """The ``small_scale.k`` that :func:`denoise` will resolve for this cloud.

    For costing a job before it runs (the automatic k grows with the noise level, up to
    ``k_max``; memory grows with k): the same measurement as :func:`denoise`'s first step,
    1.9–2.1 s for 1.1 million points (two busy cores, 2026-12-22).

    Parameters
    ----------
    points : (n, 3) array_like of float
    params : DenoiseParams, optional

    Returns
    -------
    int or None
        ``params.small_scale.k`` when it is given; None when the cloud is too degenerate to
        measure (then :func:`denoise` raises).
    """
    params = params or DenoiseParams()
    if params.small_scale.k is not None:
        return params.small_scale.k
    try:
        arr, finite = validate_points(points)
        _, work = _working_order(arr, finite)
        scale = measure_scale(work, build_tree(work))
    except (DegenerateInputError, ValueError):
        return None
    return resolve_params(params, scale, len(work)).small_scale.k


def validate_points(points: npt.ArrayLike) -> tuple[Points, npt.NDArray[np.bool_]]:
    """``points`` as ``(n, 3)`` float64 and its usable rows (finite, within ±1e150:
    :func:`core.duplicates.usable_rows`).

    Raises
    ------
    InvalidPointsError
        Not ``(n, 3)`` real numbers. Converting straight to float64 let numpy's own messages
        through (a ragged list, strings) and dropped the imaginary part of complex values
        after a bare ComplexWarning, so the dtype is checked before converting.
    DegenerateInputError
        No points (``[]`` too), no usable point, fewer than ``MIN_POINTS``.
    """
    try:
        given = np.asarray(points)
    except ValueError:  # numpy refuses nested sequences of unequal lengths
        raise InvalidPointsError(
            "points must be an (n, 3) array of numbers; got a ragged sequence (rows of "
            "different lengths)"
        ) from None
    kind: str = given.dtype.kind
    dtype, shape = str(given.dtype), tuple(given.shape)
    if kind == "O":  # Python objects: real numbers convert, complex ones and text do not
        try:
            given = given.astype(np.float64)
        except (TypeError, ValueError):
            kind = "?"
    if kind not in "biufO":
        what = {"c": f"complex dtype {dtype}", "?": "dtype object holding other values"}.get(
            kind, f"non-numeric dtype {dtype}"
        )
        raise InvalidPointsError(
            f"points must be real numbers; got {what} (shape {shape})",
            shape=shape,
            dtype=dtype,
        )
    # [] is an empty cloud, as a (0, 3) array is: "no points" below, not a shape error.
    if shape != (0,) and (len(shape) != 2 or shape[1] != 3):
        raise InvalidPointsError(
            f"points must have shape (n, 3): one row of x y z per point; got shape {shape}",
            shape=shape,
            dtype=dtype,
        )
    arr = np.asarray(given, dtype=np.float64)  # no copy of a float64 array
    if len(arr) == 0:
        raise DegenerateInputError("the cloud has no points", n_points=0, required=MIN_POINTS)
    finite = usable_rows(arr)
    n_finite = int(finite.sum())
    if n_finite == 0 and not np.isfinite(arr).all(axis=1).any():
        raise DegenerateInputError(
            "the cloud has no finite point (all NaN/Inf)", n_points=0, required=MIN_POINTS
        )
    if n_finite == 0:
        raise DegenerateInputError(
            f"every finite point lies beyond ±{MAX_COORDINATE:g}, where squared distances "
            "between points overflow float64; rescale the coordinates (e.g. to millimetres "
            "or metres)",
            n_points=0,
            required=MIN_POINTS,
        )
    if n_finite < MIN_POINTS:
        raise DegenerateInputError(
            f"too few usable points ({n_finite}; NaN/Inf rows and rows beyond "
            f"±{MAX_COORDINATE:g} do not count); at least {MIN_POINTS} are needed",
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
        Coordinates in any unit; rows with NaN/Inf, or beyond ±1e150, are labelled
        ``invalid``. Rows that repeat a position are denoised as one point, and the order of
        the rows does not change the result (:mod:`core.duplicates`).
    params : DenoiseParams, optional
        Defaults derived from the cloud's own spacing when omitted. A
        :class:`~core.params.ResolvedParams` is used as it is, scale included, without
        measuring (every tile of :mod:`core.tiling` runs with the whole cloud's parameters).
    progress : callable(stage, fraction), optional
        Called with ``stage`` in {"scale", "large_scale", "small_scale", "residual"} (in that
        order; disabled stages are skipped) and the completed fraction of that stage, in
        [0, 1] and non-decreasing within a stage: "large_scale" advances with the FCM batches,
        "small_scale" with each pass and its parts (normals, mean shift, segmentation,
        filter), "residual" with the residual test's two rounds. A cloud denoised in noise
        regimes (``params.noise_regimes``) runs through the stages once per part, each
        fraction over the whole cloud.

    Returns
    -------
    Result

    Raises
    ------
    InvalidPointsError
        ``points`` is not (n, 3) real numbers (a ``ValueError`` too).
    DegenerateInputError
        See the module docstring.
    """
    clock = time.perf_counter()
    arr, finite = validate_points(points)
    # Repeats of a position are one point to the denoiser (core.duplicates).
    rows = distinct(arr)
    collapsed = _ms(clock)
    n_finite, n_distinct = int(finite.sum()), rows.n_finite
    if n_distinct < MIN_POINTS:
        raise DegenerateInputError(
            f"the {n_finite} finite points coincide at {n_distinct} position(s); at least "
            f"{MIN_POINTS} distinct positions are needed",
            n_points=n_finite,
            required=MIN_POINTS,
        )
    result = restore_repeats(_denoise_distinct(rows, params, progress), rows)
    # The collapse is part of measuring the cloud; the total is the whole call's.
    result.timings_ms["scale"] = round(result.timings_ms.get("scale", 0.0) + collapsed, 3)
    result.timings_ms["total"] = _ms(clock)
    if not result.counts["kept"]:
        counts = result.counts
        warnings.warn(
            EverythingRemovedWarning(
                f"every one of the {len(arr)} points was removed ({counts['count_test']} by "
                f"the count test, {counts['residual_test']} by the residual test, "
                f"{counts['invalid']} invalid): the result is empty"
            ),
            stacklevel=2,
        )
    return result


def _denoise_distinct(
    rows: Distinct, params: DenoiseParams | None, progress: Progress | None
) -> Result:
    """:func:`denoise` of a cloud's distinct rows (``rows.points``, already validated), in
    their order."""
    params = params or DenoiseParams()
    report: Progress = progress or (lambda stage, fraction: None)
    clock = time.perf_counter()
    timings: dict[str, float] = {}

    # 1. Work in kd-tree order (see _working_order); denoise validated the input.
    arr, finite = rows.points, rows.finite
    source, work = _working_order(arr, finite)

    # 2. Measure; resolve the defaults that depend only on the input. A tile of a tiled run
    # (core.tiling) comes with parameters resolved on the whole cloud, and keeps them.
    report("scale", 0.0)
    # One kd-tree serves the measurement and stage 1.
    tree = build_tree(work)
    report("scale", 0.3)
    auto_k = not isinstance(params, ResolvedParams) and params.small_scale.k is None
    if isinstance(params, ResolvedParams):
        resolved = params
    else:
        scale = measure_scale(work, tree)
        check_lengths(params, scale, float(np.linalg.norm(np.ptp(work, axis=0))))
        resolved = resolve_params(params, scale, len(work))
        resolved = resolved.model_copy(update={"user_data": params.user_data})
        regime = noise_regimes(work, tree) if params.noise_regimes else None
        if regime is not None:
            return _denoise_in_regimes(rows, source, regime, params, report, clock)
    report("scale", 1.0)
    scale = resolved.scale
    timings["scale"] = _ms(clock)

    # 3. Stage 1: count test and FCM mapping.
    start = time.perf_counter()
    original = work
    outlier = np.zeros(len(work), dtype=bool)
    stage_one_idx = None
    if resolved.large_scale.enabled:
        report("large_scale", 0.0)
        one, resolved = _stage_one(work, tree, resolved, functools.partial(report, "large_scale"))
        work, outlier, stage_one_idx = one.points, one.outlier, one.neighbors
        del one  # its per-point arrays (mapped points, counts) would outlive `work` below
        report("large_scale", 1.0)
    timings["large_scale"] = _ms(start) if resolved.large_scale.enabled else 0.0

    # 4. Stage 2, on the kept points (none left: everything was removed, see the docstring).
    kept = np.flatnonzero(~outlier)
    residual = np.zeros(len(original), dtype=bool)
    work = work[kept]
    if auto_k:
        resolved = _fit_k(resolved, len(work))
    start = time.perf_counter()
    segments = np.zeros(len(work), dtype=np.int32)
    normals = np.zeros_like(work)
    stage_two_idx = None
    removed = np.zeros(len(work), dtype=bool)  # by the residual test, of stage 2's points
    if resolved.small_scale.enabled and len(work):
        two = _stage_two(work, resolved, report)
        work, normals, segments, resolved = two.points, two.normals, two.segments, two.resolved
        stage_two_idx = two.idx
    timings["small_scale"] = _ms(start) if resolved.small_scale.enabled else 0.0

    # 5. Residual test against the denoised surface (part of the large-scale stage).
    start = time.perf_counter()
    threshold = resolved.large_scale.residual_threshold
    if resolved.large_scale.enabled and threshold is not None and len(kept):
        report("residual", 0.0)
        rounds = functools.partial(report, "residual")
        if stage_two_idx is not None:
            far = _residual_outliers(original[kept], two, rounds)
        else:
            assert stage_one_idx is not None
            far_all, _, _ = surface_outliers(
                original,
                _scatter(work, kept, original),
                stage_one_idx,
                threshold,
                ~outlier,
                _noise_floor(scale),
                progress=rounds,
            )
            far = far_all[kept]
        outlier[kept[far]] = True
        residual[kept[far]] = True
        removed = far
        kept, work, normals = kept[~far], work[~far], normals[~far]
        segments = segments[~far]
        timings["large_scale"] += _ms(start)
    graph: NeighborIndex | None = None  # the output normals' neighbourhoods, when fitted
    if stage_two_idx is not None and len(work) > stage_two_idx.shape[1]:
        # After the residual test, which judges faces by the mode normals (with these it
        # deleted 3 % of fandisk's surface at 2 % noise instead of 0.7 %), and without the
        # points it removed. Timed as part of stage 2, whose output they are.
        start = time.perf_counter()
        normals, graph = _final_normals(work, normals, two.plane_graph, removed, scale.noise)
        timings["small_scale"] += _ms(start)
    if not resolved.small_scale.enabled and len(work) >= MIN_POINTS:
        normals = local_frames(work, knn(build_tree(work), work, 12)[1]).normals
    start = time.perf_counter()
    normals = orient_consistently(work, normals, graph, resolved.output.viewpoint)
    if resolved.small_scale.enabled:  # the output normals are stage 2's
        timings["small_scale"] += _ms(start)
    timings["total"] = _ms(clock)

    # Back to input order.
    back = np.argsort(source[kept], kind="stable")
    kept_source = source[kept][back].astype(np.int64)
    work, normals = work[back], normals[back]
    segments = renumber(segments[back])
    labels = np.full(len(arr), Label.INVALID, dtype=np.uint8)
    labels[source] = Label.OUTLIER
    labels[kept_source] = Label.KEPT
    reasons = np.full(len(arr), Reason.INVALID, dtype=np.uint8)
    reasons[source] = np.where(residual, Reason.RESIDUAL_TEST, Reason.COUNT_TEST)
    reasons[kept_source] = Reason.NONE
    counts = outcome_counts(labels, reasons, int(segments.max()) + 1 if len(segments) else 0)
    return Result(
        points=work,
        source_index=kept_source,
        labels=labels,
        reasons=reasons,
        segments=segments,
        normals=normals,
        params=resolved,
        counts=counts,
        timings_ms=timings,
    )


def _denoise_in_regimes(
    rows: Distinct,
    source: Indices,
    regime: Indices,
    params: DenoiseParams,
    report: Progress,
    clock: float,
) -> Result:
    """:func:`_denoise_distinct` of a cloud whose noise level varies severalfold: each noise
    regime (:func:`core.regimes.noise_regimes`) denoised as a cloud of its own.

    Parameters
    ----------
    rows : Distinct
        The cloud's distinct rows.
    source : (m,) int64 ndarray
        Row of ``rows.points`` of each working point (:func:`_working_order`).
    regime : (m,) int64 ndarray
        Regime of each working point, 0..R−1.
    params, report, clock
        As in :func:`_denoise_distinct` (``clock``: its start).

    Notes
    -----
    Each regime is denoised without the others: its border is a border of the scan to it
    (measured on the two-regime plane of :mod:`core.regimes`, each half alone lost 0.2-0.6 %
    of its points, as a whole plane of either noise does). The normals are oriented once
    more over the whole output, so that the regimes agree. Progress runs through the
    stages once per regime, each fraction over the whole cloud.
    """
    arr = rows.points
    own = params.model_copy(update={"noise_regimes": False})
    labels = np.full(len(arr), Label.INVALID, dtype=np.uint8)
    reasons = np.full(len(arr), Reason.INVALID, dtype=np.uint8)
    kept_rows, points, normals, segments = [], [], [], []
    timings = {"scale": _ms(clock), "large_scale": 0.0, "small_scale": 0.0}
    largest: tuple[int, ResolvedParams | None] = (0, None)
    offset, done = 0, 0.0
    for members in (np.sort(source[regime == g]) for g in range(int(regime.max()) + 1)):
        share = len(members) / len(source)
        part = Distinct(
            points=arr[members],
            rows=np.arange(len(members)),
            of_row=np.arange(len(members)),
            n_finite=len(members),
        )
        result = _denoise_distinct(part, own, _share_of(report, done, share))
        done += share
        labels[members], reasons[members] = result.labels, result.reasons
        kept_rows.append(members[result.source_index])
        points.append(result.points)
        normals.append(result.normals)
        segments.append(result.segments + offset)
        offset += result.counts["segments"]
        for stage in ("scale", "large_scale", "small_scale"):
            timings[stage] += result.timings_ms.get(stage, 0.0)
        if len(members) > largest[0]:
            largest = (len(members), result.params)
    order = np.argsort(np.concatenate(kept_rows), kind="stable")
    kept = np.concatenate(kept_rows)[order]
    assert largest[1] is not None
    work = np.concatenate(points)[order]
    oriented = orient_consistently(
        work, np.concatenate(normals)[order], None, largest[1].output.viewpoint
    )
    timings["total"] = _ms(clock)
    counts = {**outcome_counts(labels, reasons, offset), "noise_regimes": int(regime.max()) + 1}
    return Result(
        points=work,
        source_index=kept.astype(np.int64),
        labels=labels,
        reasons=reasons,
        segments=renumber(np.concatenate(segments)[order]),
        normals=oriented,
        params=largest[1],
        counts=counts,
        timings_ms=timings,
    )


def _share_of(report: Progress, done: float, share: float) -> Progress:
    """``report`` for a part of the cloud: its fractions scaled to ``share``, after
    ``done``."""
    return lambda stage, fraction: report(stage, done + share * fraction)


def denoise_after_stage_one(
    original: Points,
    mapped: Points,
    params: ResolvedParams,
    *,
    progress: Progress | None = None,
) -> tuple[Result, Indices]:
    """Stage 2 and the residual test of :func:`denoise` on points stage 1 already kept.

    The second phase of a tiled run (:mod:`core.tiling`): stage 1 runs tile by tile first,
    the stage-2 widths are measured on its whole output, and this runs the rest of
    :func:`denoise` on each tile's share, exactly as :func:`denoise` would after stage 1.

    Parameters
    ----------
    original : (m, 3) float64 ndarray
        Input positions of the points stage 1 kept (finite).
    mapped : (m, 3) float64 ndarray
        Their stage-1 (fuzzy c-means) positions, same rows.
    params : ResolvedParams
        Every parameter resolved (stage-2 widths included, or they are measured here);
        ``small_scale.enabled`` must be true.
    progress : callable(stage, fraction), optional
        As :func:`denoise` ("small_scale", then "residual").

    Returns
    -------
    result : Result
        Over the m rows: ``labels`` KEPT or OUTLIER (``reasons`` RESIDUAL_TEST), the kept
        rows' ``points``, ``segments`` and ``normals``: those of :func:`denoise`, their signs
        agreeing within each connected part of the normals' graph, as :func:`denoise`'s do
        before each part is turned to face outwards (the caller chooses the parts' signs).
    parts : (q,) int64 ndarray
        The connected part of each kept row (:func:`core.orientation.propagate_orientation`).
    """
    report: Progress = progress or (lambda stage, fraction: None)
    clock = time.perf_counter()
    resolved = params
    # kd-tree order, as denoise (the neighbourhood gathers are then cache friendly).
    source = build_tree(mapped).indices.astype(np.int64)
    start_points, work = original[source], mapped[source]
    two = _stage_two(work, resolved, report)
    work, normals, segments, idx, resolved = (
        two.points,
        two.normals,
        two.segments,
        two.idx,
        two.resolved,
    )
    timings = {"small_scale": _ms(clock)}
    far = np.zeros(len(work), dtype=bool)
    threshold = resolved.large_scale.residual_threshold
    if resolved.large_scale.enabled and threshold is not None:
        start = time.perf_counter()
        report("residual", 0.0)
        far = _residual_outliers(start_points, two, functools.partial(report, "residual"))
        timings["large_scale"] = _ms(start)
    kept = np.flatnonzero(~far)
    start = time.perf_counter()
    graph: NeighborIndex | None = None
    if len(kept) > idx.shape[1]:  # the output's normals, as denoise
        normals[kept], graph = _final_normals(
            work[kept], normals[kept], two.plane_graph, far, resolved.scale.noise
        )
    # Along the normals' own graph, as denoise orients them, not a fresh 8-neighbour query's
    # (2.6 µs a point of a 300,000-point tile).
    oriented, parts = propagate_orientation(work[kept], normals[kept], graph)
    timings["small_scale"] += _ms(start)
    back = np.argsort(source[kept], kind="stable")
    rows = source[kept][back]
    labels = np.full(len(original), Label.KEPT, dtype=np.uint8)
    labels[source[far]] = Label.OUTLIER
    reasons = np.where(labels == Label.OUTLIER, Reason.RESIDUAL_TEST, Reason.NONE)
    result = Result(
        points=work[kept][back],
        source_index=rows,
        labels=labels,
        reasons=reasons.astype(np.uint8),
        segments=segments[kept][back],
        normals=oriented[back],
        params=resolved,
        counts={"input": len(original), "kept": len(rows), "residual_test": int(far.sum())},
        timings_ms=timings,
    )
    return result, parts[back]


def resolve_stage_params(
    points: Points, resolved: ResolvedParams, judged: npt.NDArray[np.bool_] | None = None
) -> ResolvedParams:
    """Fill the parameters :func:`denoise` derives from stage 1's output, measured on ``points``.

    These are ``large_scale.min_neighbors`` (from the median sphere count) and the stage-2
    widths of :func:`core.defaults.resolve_widths` (from the first pass's neighbourhoods);
    :mod:`core.tiling` measures them once, on a sample of the cloud, for every tile.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Finite points, n ≥ MIN_POINTS.
    resolved : ResolvedParams
        Scale and input-derived parameters already filled (:func:`core.defaults.resolve_params`).
    judged : (n,) bool ndarray, optional
        Rows whose statistics count (default all): a sample's blocks without the margin
        around them, whose neighbourhoods are cut short.

    Returns
    -------
    ResolvedParams
        ``resolved`` with those fields filled (stages that are off are left as they are).
    """
    judged = np.ones(len(points), dtype=bool) if judged is None else judged
    ls = resolved.large_scale
    if ls.enabled:
        tree = build_tree(points)
        if ls.min_neighbors is None:
            # The sphere counts alone (no fuzzy c-means). Same rule as the stage's own.
            counts = _stage_one(points, tree, resolved, counts_only=True)[0].neighbor_count
            size = max(2, int(ls.min_neighbors_fraction * float(np.median(counts[judged]))))
            ls = ls.model_copy(update={"min_neighbors": size})
            resolved = resolved.model_copy(update={"large_scale": ls})
        one, resolved = _stage_one(points, tree, resolved)
        points, judged = one.points[~one.outlier], judged[~one.outlier]
        del one  # the (n, 32) neighbour table and the mapped points: not needed below
    ss = resolved.small_scale
    assert ss.k is not None  # filled by resolve_params
    if ss.enabled and len(points) > ss.k:
        # Judged rows first, so the statistics run over them (their neighbours over all).
        order = np.concatenate([np.flatnonzero(judged), np.flatnonzero(~judged)])
        points = points[order]
        dist, idx = knn(build_tree(points), points[: int(judged.sum())], ss.k)
        frames = local_frames(points, idx)
        assert ss.residual_k is not None
        ss = resolve_widths(
            ss, resolved.scale, points, dist, frames.normals, frames.curvature, idx,
            dist[:, ss.residual_k - 1],
        )  # fmt: skip
    return resolved.model_copy(update={"small_scale": ss})


def _scatter(values: Points, rows: Indices, like: Points) -> Points:
    """``like`` with ``values`` written into ``rows``."""
    out = like.copy()
    out[rows] = values
    return out


def _fit_k(resolved: ResolvedParams, n_points: int) -> ResolvedParams:
    """``resolved`` with an automatic stage-2 k lowered to ``n_points - 1`` where stage 1 left
    fewer points than it needs.

    resolve_params caps the automatic k at the input's size, and stage 1 may delete a few
    points after that: an 80-point cloud got k = 79, lost two points to the count test and
    was refused ("stage 2 needs at least k + 1 = 80 points, 78 remain").
    """
    ss = resolved.small_scale
    assert ss.k is not None
    if ss.k + 1 <= n_points or n_points - 1 < MIN_K:
        return resolved  # enough points, or too few for any k (stage 2 says so)
    k = n_points - 1
    ss = ss.model_copy(update={"k": k, "residual_k": min(ss.residual_k or k, k)})
    return resolved.model_copy(update={"small_scale": ss})


def _stage_one(
    points: Points,
    tree: cKDTree | None,
    resolved: ResolvedParams,
    progress: Callable[[float], None] | None = None,
    *,
    counts_only: bool = False,
) -> tuple[LargeScaleResult, ResolvedParams]:
    """Run stage 1 (:func:`core.large_scale.remove_large_scale_noise`); the parameters with
    ``min_neighbors`` filled in when it was derived."""
    ls = resolved.large_scale
    assert ls.radius is not None  # filled by resolve_params
    result = remove_large_scale_noise(
        points,
        tree,
        radius=ls.radius,
        min_neighbors=ls.min_neighbors,
        min_neighbors_fraction=ls.min_neighbors_fraction,
        local_factor=ls.radius_factor if ls.adaptive_radius else 0.0,
        spacing=resolved.scale.spacing,
        clusters=ls.clusters,
        fuzziness=ls.fuzziness,
        gamma=ls.gamma,
        mapping=ls.mapping,
        move=ls.move,
        max_iterations=ls.max_iterations,
        tolerance=ls.tolerance,
        progress=progress,
        counts_only=counts_only,
        local_threshold=bool(ls.local_min_neighbors),
        noise=max(resolved.scale.noise, _noise_floor(resolved.scale)),
    )
    ls = ls.model_copy(update={"min_neighbors": result.min_neighbors})
    return result, resolved.model_copy(update={"large_scale": ls})


@dataclass(frozen=True)
class _StageTwo:
    """What :func:`_stage_two` returns for its ``m`` points (see there)."""

    points: Points
    normals: Normals
    segments: npt.NDArray[np.int32]
    idx: NeighborIndex
    resolved: ResolvedParams
    reference: Points
    support: Mask
    plane_graph: NeighborIndex
    sparseness: Floats


def _residual_outliers(
    original: Points, two: _StageTwo, progress: Callable[[float], None]
) -> npt.NDArray[np.bool_]:
    """The residual test (:func:`core.large_scale.surface_outliers`) on stage 2's points:
    which of them lie too far off the surface stage 2 made.

    ``original`` holds their input positions, in the rows of ``two``. Each neighbourhood's
    faces are told apart by the mode normals; where the noise is below ``_SHARP_NOISE``
    spacings a point must also fail with crease-aware normals of the filtered points
    (:func:`core.features.crease_normals`, as the output's). There a neighbourhood is many σ̂
    wide, and near a crease its mode normals lie between the faces: at 0.05 % noise
    (bench.quality cube-n0.05-o0, fandisk-n0.05-o0) the test deleted 55 % / 35 % of the points
    within 3 σ of a crease (the cube: 25 % of those 3-10 σ off), with the mode normals 30-60°
    off the true ones; judged by the true normals, 0-3 %. Only there: at 2 % noise with 30 %
    outliers the stray points' thick neighbourhoods get shifted normals too, and that second
    chance cost far-outlier recall (cube 0.942 → 0.932).
    """
    resolved = two.resolved
    threshold = resolved.large_scale.residual_threshold
    assert threshold is not None
    scale = resolved.scale

    def judged_by(normals: Normals, report: Callable[[float], None] | None) -> Mask:
        outlier, _, _ = surface_outliers(
            original,
            two.reference,
            two.plane_graph,
            threshold,
            min_noise=_noise_floor(scale),
            normals=normals,
            progress=report,
            support=two.support,
            sparseness=two.sparseness,
        )
        return outlier

    far = judged_by(two.normals, progress)
    sharp = scale.noise < _SHARP_NOISE * scale.spacing
    if sharp and far.any() and len(two.points) > two.plane_graph.shape[1]:
        none = np.zeros(len(two.points), dtype=bool)
        crease, _ = _final_normals(two.points, two.normals, two.plane_graph, none, scale.noise)
        far &= judged_by(crease, None)
    return far


def _stage_two(points: Points, resolved: ResolvedParams, report: Progress) -> _StageTwo:
    """Run stage 2 ``passes`` times; widths are resolved on the first pass and then kept.

    Returns the filtered points, their mode normals, segments, the neighbour graph, the
    parameters with the widths resolved, the surface the residual test judges against, the rows
    that support it (:func:`core.large_scale.surface_support`, from the first pass's
    neighbourhoods, which are stage 1's output), the ``residual_k`` nearest of the graph
    (contiguous, copied once for the residual test and the output normals), and how sparsely
    each row is sampled (:func:`core.large_scale.sampling_sparseness`, for the residual test).
    The surface is the last pass with its plane estimate (Eq. 8's mean offset) wherever
    ``order=2`` moved the points by the quadric's. The quadric fit follows each point's own
    noise more than the mean does (six coefficients from the same ~k_eff weighted neighbours),
    so it shrinks the residuals of well-weighted points, not of the down-weighted ones far off,
    and the residual test's σ̂ with them: on a 5,000-point torus (0.5 % noise) σ̂/σ = 0.83–0.87
    against 0.97–1.00 with order 1, and the test deleted points 1.6–2.5 σ off (surface loss
    0.44–0.86 % against 0.30–0.50 %; 0.36–0.68 % judged against the plane estimate).
    Over K_QUADRIC neighbours (``k`` > ``residual_k``) the quadric does not follow the
    noise, while the mean offset of so wide a neighbourhood sinks into a curved surface: there
    the surface is the last pass itself (a 5,000-point sphere, 0.5 % noise, 10 % outliers:
    far-outlier recall 0.96–0.97 against the plane estimate, 0.995–1.0 against the quadric's,
    surface loss 0.12–0.18 %).
    """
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
    # Only the k-th distance is needed (resolve_widths): the (n, k) distances are not kept.
    dist, idx = self_knn(points, ss.k, last_only=True)
    assert ss.passes is not None  # filled by resolve_params
    # Each pass is a 1/passes share of the stage: neighbours (first pass) and normals, mean
    # shift, segmentation and the filter at roughly their share of the time.
    step, last = 1.0 / ss.passes, ss.passes - 1
    for p in range(ss.passes):
        report("small_scale", step * (p + 0.05))
        frames = local_frames(points, idx)
        if p == 0:
            plane_dist, plane_curvature = _plane_statistics(points, idx, frames, ss)
            ss = resolve_widths(
                ss,
                resolved.scale,
                points,
                dist,
                frames.normals,
                frames.curvature,
                idx,
                plane_dist,
            )
            assert ss.support_radius is not None
            support = surface_support(plane_dist, plane_curvature, ss.support_radius)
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
            typical_curvature=ss.typical_curvature,
        )
        assert ss.sigma_spatial is not None
        assert ss.sigma_offset is not None
        assert ss.sigma_curvature is not None
        assert ss.trilateral_order is not None
        widths = TrilateralWidths(ss.sigma_spatial, ss.sigma_offset, ss.sigma_curvature)
        report("small_scale", step * (p + 0.75))
        filtered, _, plane = trilateral_filter(
            points,
            modes,
            segments,
            idx,
            widths,
            normal_bandwidth=ss.normal_bandwidth,
            curvature_bandwidth=ss.curvature_bandwidth,
            kernel=ss.kernel,
            order=ss.trilateral_order,
        )
        # Degenerate neighbourhoods (collinear, coincident) stay where they are.
        valid, before = frames.valid[:, None], points
        points = np.where(valid, filtered, points)
        reference = points  # the residual test's surface (see the docstring): the last pass's
        if ss.trilateral_order == 2 and p == last and ss.k == ss.residual_k:  # see above
            reference = np.where(valid, before + plane[:, None] * modes.normals, before)
        normals = modes.normals
        report("small_scale", step * (p + 1))
    resolved = resolved.model_copy(update={"small_scale": ss})
    plane_graph = np.ascontiguousarray(idx[:, : ss.residual_k])
    # Against the support radius's median k-th distance, which a tiled run measures once on
    # the whole cloud, so every tile's sparseness is the untiled run's.
    assert ss.support_radius is not None
    sparseness = sampling_sparseness(plane_dist, plane_graph, ss.support_radius / SUPPORT_FACTOR)
    return _StageTwo(
        points, normals, segments, idx, resolved, reference, support, plane_graph, sparseness
    )


def _plane_statistics(
    points: Points, idx: NeighborIndex, frames: LocalFrames, ss: SmallScaleParams
) -> tuple[Floats, Floats]:
    """(n,) distance to the ``residual_k``-th neighbour and PCA curvature of that
    neighbourhood, for every row of ``idx`` (the residual test's support)."""
    assert ss.residual_k is not None
    if ss.residual_k == idx.shape[1]:
        last = idx[:, -1]
        curvature = frames.curvature
    else:
        last = idx[:, ss.residual_k - 1]
        curvature = local_frames(points, idx[:, : ss.residual_k]).curvature
    return np.linalg.norm(points[last] - points[: len(idx)], axis=1), curvature


def _final_normals(
    points: Points, fallback: Normals, graph: NeighborIndex, removed: Mask, noise: float
) -> tuple[Normals, NeighborIndex]:
    """Normals of the filtered points: PCA over their k nearest, crease-aware (the output's);
    and the neighbours they were fitted over (-1 where removed; without the point itself),
    along which :func:`core.orientation.orient_consistently` orients them.

    The last pass's mode normals describe the surface before its filter moved the points, and
    near a crease they average both faces (measured on a noisy cube: 35° mean error within 2.5
    spacings of an edge, more than the raw input's PCA normals, 28°). A plane fit to the
    filtered positions does better everywhere, and near creases
    :func:`core.features.crease_normals` takes the plane of a neighbourhood on the point's own
    face (16–17° there; on a sphere and a torus equal to plain PCA). The neighbourhoods are
    stage 2's graph without the points the residual test removed: the filter moved every
    point by about the noise level, far less than a neighbourhood's radius, so a new k-NN
    query (over a third of the k-NN time of a run, ``bench.profile``) would find nearly the same
    sets. Candidates of the thick rows are their 2k nearest filtered points; points whose
    neighbourhood is degenerate keep ``fallback``.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Filtered positions of the points kept, n > k.
    fallback : (n, 3) float64 ndarray
        Normals kept where the neighbourhood is degenerate (the mode normals).
    graph : (m, k') int32 ndarray, C-contiguous
        Stage 2's neighbours (itself first) over the m points it ran on: their nearest
        k' = ``residual_k``, a plane fit's neighbourhood (over all K_QUADRIC, the error near a
        cube's creases was 37.3° against raw PCA's 36.4° at that k).
    removed : (m,) bool ndarray
        Which of those the residual test removed; the others are ``points``, in order.
    noise : float
        The cloud's noise level σ̂ (cloud units).
    """
    neighbors: NeighborIndex = graph
    mask: Mask | None = None
    if removed.any():
        # Renumber into the kept rows; the removed points' slots get weight 0.
        keep = ~removed
        neighbors = graph[keep]
        renumbered = (np.cumsum(keep) - 1).astype(np.int32)
        mask = np.empty(neighbors.shape, dtype=bool)
        for part in chunks(len(neighbors)):  # in place: no second (n, k) table
            rows = neighbors[part]
            mask[part] = keep[rows]
            neighbors[part] = renumbered[rows]
    tree = build_tree(points)
    k = graph.shape[1]

    def candidates(rows: npt.NDArray[np.intp]) -> NeighborIndex:
        return knn(tree, points[rows], min(2 * k, len(points)))[1]

    normals, valid = crease_normals(points, neighbors, candidates, noise, mask=mask)
    others = neighbors[:, 1:] if mask is None else np.where(mask[:, 1:], neighbors[:, 1:], -1)
    return np.where(valid[:, None], normals, fallback), others


def denoise_cloud(
    cloud: PlyCloud,
    params: DenoiseParams | None = None,
    *,
    progress: Progress | None = None,
) -> tuple[PlyCloud, Result]:
    """Denoise a PLY cloud and build the cloud to write back (see :class:`OutputParams`).

    The output keeps every vertex property of the kept points and every other element
    (vertex references re-indexed), and adds the label (uint8), the source index (int32), the
    segment (int32, when ``output.segments``) and the normals (when ``output.normals``), named
    by ``output.*_name``. Normals go into the input's own normal properties when it has them
    (in their dtype; the points moved, so the old normals no longer describe the surface), else
    into new float32 ones. No other input property is ever overwritten: a name already taken is
    renamed (``output.on_clash``) and ``result.output_names`` says what was written. The
    reason (uint8, :class:`Reason`) goes beside the label; ``params.user_data``, when given,
    is added as the comment ``scanclean user_data <compact JSON>``.

    Parameters
    ----------
    cloud : PlyCloud
    params : DenoiseParams, optional
    progress : callable(stage, fraction), optional

    Returns
    -------
    out : PlyCloud
    result : Result

    Raises
    ------
    ParameterError
        ``output.on_clash`` is "error" and an added property's name is an input property, or
        two added properties share a name.
    """
    params = with_scan_viewpoint(cloud, params or DenoiseParams())
    names = output_names(cloud, params.output)  # a name clash fails before the work
    result = denoise(cloud.points(), params, progress=progress)
    return cloud_output(cloud, result, params.output), replace(result, output_names=names)


def with_scan_viewpoint(cloud: PlyCloud, params: DenoiseParams) -> DenoiseParams:
    """``params`` with ``output.viewpoint`` set to the sensor position the scan records (a
    PCD's ``VIEWPOINT``), unless it is set already, the scan records none, or it lies inside
    the cloud's bounding box.

    A sensor sees its scene from outside. Every PCD has a viewpoint (the format's default is
    the origin), and a model saved in its own frame has the origin inside it: facing that
    point would turn a closed surface's normals inwards.
    """
    record = get_record(cloud, "pcd")
    if params.output.viewpoint is not None or record is None or "viewpoint" not in record:
        return params
    origin = np.asarray([float(v) for v in record["viewpoint"][:3]])
    points = cloud.points()
    points = points[usable_rows(points)]  # an invalid point's box would hold any viewpoint
    if not len(points) or np.all((points.min(axis=0) <= origin) & (origin <= points.max(axis=0))):
        return params
    output = params.output.model_copy(update={"viewpoint": tuple(origin.tolist())})
    return params.model_copy(update={"output": output})


def cloud_output(cloud: PlyCloud, result: Result, out_params: OutputParams) -> PlyCloud:
    """The cloud to write for ``result`` (see :func:`denoise_cloud`), from :func:`denoise` or a
    tiled run (:func:`core.tiling.denoise_tiled`) of ``cloud.points()``."""
    names = output_names(cloud, out_params)
    n = cloud.vertex_count
    if out_params.removed == "drop":
        out = cloud.take_vertices(result.source_index).with_points(result.points)
        rows = result.source_index
        labels = result.labels[rows]
        reasons = result.reasons[rows]
        segment = result.segments
        normals = result.normals
    else:
        positions = cloud.points()
        positions[result.source_index] = result.points
        if len(cloud.elements) > 1:
            # Every vertex stays, but references past the last vertex go as they do when the
            # removed points are dropped: written as read, they made an invalid file.
            cloud = cloud.take_vertices(np.arange(n))
        out = cloud.with_points(positions)
        rows = np.arange(n)
        labels = result.labels
        reasons = result.reasons
        segment = np.full(n, -1, dtype=np.int32)
        segment[result.source_index] = result.segments
        normals = np.zeros((n, 3))
        normals[result.source_index] = result.normals
    extra: dict[str, np.ndarray] = {
        names["label"][0]: labels,
        names["reason"][0]: reasons,
        names["source_index"][0]: rows.astype(np.int32),
    }
    if out_params.segments:
        extra[names["segment"][0]] = segment.astype(np.int32)
    if out_params.normals:
        vertex = cloud.element("vertex")
        for axis, name in enumerate(names["normals"]):
            prop = vertex.property(name)  # the input's own normals keep a float dtype
            dtype = prop.values.dtype if prop is not None else np.dtype(np.float32)
            extra[name] = normals[:, axis].astype(dtype if dtype.kind == "f" else np.float32)
    out = out.with_vertex_properties(extra)
    if out_params.encoding != "same":
        out = out.with_encoding(out_params.encoding)
    user_data = result.params.user_data
    if user_data is not None:
        text = json.dumps(user_data, separators=(",", ":"), sort_keys=True)
        out = replace(out, comments=(*out.comments, f"{USER_DATA_COMMENT} {text}"))
    return out


def output_names(cloud: PlyCloud, output: OutputParams) -> dict[str, tuple[str, ...]]:
    """The vertex properties :func:`denoise_cloud` adds, by role, none of them the input's.

    A requested name that the input already has becomes ``<name>_1`` (``_2`` ...; the three
    normals share a suffix) or, with ``on_clash="error"``, a :class:`ParameterError`. The input's
    own normals (any spelling) are the exception: they are updated, not clashed with.
    """
    own_normals = cloud.normal_names
    wanted: dict[str, tuple[str, ...]] = {
        "label": (output.label_name,),
        "reason": (output.reason_name,),
        "source_index": (output.source_index_name,),
    }
    if output.segments:
        wanted["segment"] = (output.segment_name,)
    update_normals = (
        output.normals
        and own_normals is not None
        and output.normal_names
        in (
            None,
            own_normals,
        )
    )
    if output.normals and not update_normals:
        wanted["normals"] = output.normal_names or ("nx", "ny", "nz")
    requested = [name for names in wanted.values() for name in names]
    if len(set(requested)) != len(requested):
        raise ParameterError(f"the added properties need distinct names, got {requested}",
                             field="output")  # fmt: skip
    taken = set(cloud.vertex_property_names)
    resolved: dict[str, tuple[str, ...]] = {}
    for role, names in wanted.items():
        clash = [name for name in names if name in taken]
        if clash and output.on_clash == "error":
            param = "normal_names" if role == "normals" else f"{role}_name"
            raise ParameterError(
                f"the input already has a vertex property '{clash[0]}'; choose another name "
                "or set output.on_clash to 'rename'",
                field=f"output.{param}",
            )
        suffix = 0
        while any(name in taken for name in names):
            suffix += 1
            names = tuple(f"{name}_{suffix}" for name in wanted[role])
        taken.update(names)
        resolved[role] = names
    if update_normals and own_normals is not None:
        resolved["normals"] = own_normals
    return resolved


def _ms(start: float) -> float:
    return round((time.perf_counter() - start) * 1000.0, 3)
