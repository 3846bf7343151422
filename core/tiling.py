"""Big clouds in tiles with halos: plan → stage 1 per tile → widths → stage 2 per tile → stitch.

The denoiser is local except for its scale and a few cloud-wide statistics, and the
segmentation's connected components. A tiled run (DESIGN §6) therefore

1. measures the whole cloud once (:func:`plan_tiles`): the scale (s̄, σ̂) and the parameters
   that depend only on it, exactly as :func:`core.pipeline.denoise` (the same sample of the
   same kd-ordered points), then splits the finite points into tiles of at most
   ``tile_points`` by a kd-split (the widest axis at the median, recursively);
2. runs stage 1 tile by tile (:func:`stage_one_tile`, each tile with a halo of the stage's
   dependence D₁): every owned point's sphere count and fuzzy c-means position. Its
   ``min_neighbors`` threshold is the cloud-wide median count's fraction, so the tiles map
   every point that any threshold could keep (count ≥ 2) and the driver then applies the
   threshold of the *whole cloud's* median count: the outliers are exactly the untiled ones;
3. measures the stage-2 widths (:func:`core.defaults.widths_from_statistics`) on the whole
   stage-1 output: per-point statistics gathered tile by tile (:func:`width_statistics_tile`,
   halo 2 ρ_k over stage 1's output), so they are the untiled widths, not a sample's;
4. runs stage 2 and the residual test tile by tile (:func:`stage_two_tile`, through
   :func:`core.pipeline.denoise_after_stage_one`, halo D₂ over stage 1's output) and keeps
   only the points each tile owns;
5. stitches (:func:`stitch`): each point's output comes from its owner; segments that cross a
   tile border are merged by a union-find over the halo correspondences (a halo point near the
   tile's border carries the neighbouring tile's segment of that point), so segment ids are
   global; normals are oriented once, about the whole cloud's centroid.

Every map over the tiles is a plain ``map`` (:data:`TileMap`): arrays in, arrays out, so any
executor (a process pool, Dask) can run the tiles. With stage 2 off, one map runs
:func:`process_tile` (the whole :func:`core.pipeline.denoise` per tile, halo D) after a
counts-only stage-1 map that fixes ``min_neighbors``.

The halos
---------
A point's output depends on the input within a distance, built from hop radii measured on
the scale sample (ρ_j is the 90th percentile over the sample of the distance to the j-th
nearest neighbour; the top decile is mostly stray points, which stage 1 deletes, and a chain
of hops over a surface uses typical radii):

* stage 1 (:func:`core.large_scale.remove_large_scale_noise`): the count and the fuzzy
  c-means mapping of ``p`` use its ``SPHERE_CAP`` = 32 nearest neighbours (the sphere is their
  part within r), and the adaptive sphere uses the nearest-neighbour distance of its 8 nearest:
  D₁ = ρ₃₂ + ρ₁ (over the input). A stray point far from the surface can depend on more: its
  32 nearest reach far, and a flat-looking set of them widens its sphere; near a border its
  count and position may differ from the untiled ones (a few per 10k points; most of them
  are deleted either way);
* the widths: the k-neighbourhood of ``p`` (1 hop: ρ_k, doubled for the points whose k-th
  neighbour lies beyond the 90th percentile), over stage 1's output;
* stage 2 (:func:`core.pipeline.denoise`): one k-neighbour graph over stage 1's output
  (one hop: ρ_k); per pass the PCA frame of ``p`` uses its neighbours (1 hop), the mean shift
  climbs over the neighbours' frames (2 hops) and the trilateral filter uses the neighbours'
  modes (3 hops); the next pass starts from the filtered points, so P passes are 3P hops;
* the residual test (:func:`core.large_scale.surface_outliers`): the residual of ``p`` uses
  its neighbours' denoised positions (1 hop), its local noise level the neighbours' residuals
  (2 hops) and the second round the neighbours' limits (3 hops), over the stage-2 graph, or
  over stage 1's 32-neighbour graph when stage 2 is off.

Hence D₂ = ρ_k · (3P + 3) (residual on) over stage 1's output, and for a one-map run
D = D₁ + D₂ (each term dropped with its stage; :func:`halo_width`). Two things stay per tile
and are the documented difference from the untiled run: a segment's size (small segments
merge into a neighbour, and a segment cut by a border is small in each tile) and the residual
test's cloud-wide σ̂ floor (a median residual, taken over the tile). Their effect is measured
by :mod:`core.tile_agreement` in ``tests/core/test_tiling.py`` and ``bench/tiling.py``.

References
----------
.. [1] Ni, H., Gu, X., Wang, X. (2014). Fuzzy c-Means and Mean Shift Algorithm for 3D-Point
       Clouds Denoising.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from scanclean.core._types import Floats, Indices, Normals, Points
from scanclean.core.defaults import (
    check_lengths,
    measure_scale,
    offset_std_per_point,
    resolve_params,
    widths_from_statistics,
)
from scanclean.core.errors import DegenerateInputError
from scanclean.core.features import local_frames, orient_outward
from scanclean.core.large_scale import SPHERE_CAP
from scanclean.core.mean_shift import renumber
from scanclean.core.neighbors import build_tree, knn
from scanclean.core.params import DenoiseParams, ResolvedParams
from scanclean.core.pipeline import (
    MIN_POINTS,
    Label,
    Reason,
    Result,
    _stage_one,  # stage 1 with the pipeline's own parameter mapping (one source of truth)
    denoise,
    denoise_after_stage_one,
)

#: Points the hop radii are measured at (queried against the whole cloud).
_SAMPLE = 20_000
#: Quantile of the hop radii (see the module docstring).
_HOP_QUANTILE = 90.0
#: Hops of stage 2 per pass, and of the residual test (module docstring).
_PASS_HOPS = 3
_RESIDUAL_HOPS = 3
#: Halo of the width statistics, in ρ_k (module docstring).
_WIDTH_HOPS = 2
#: Lowest threshold stage 1's count test can have (core.large_scale: max(2, ...)): a tile maps
#: every point with at least this many neighbours, whatever the cloud-wide threshold.
_LEAST_THRESHOLD = 2
#: Peak bytes of an untiled job: BASE + n · (_PER_POINT + _PER_NEIGHBOUR · k), fitted to the
#: peak RSS of whole processes (numpy, scipy, numba loaded; a torus with 1 % outliers) by
#: ``python -m bench.tiling memory``: 100k points at k 24: 405 MB; 400k at k 24: 640 MB,
#: at k 64: 979 MB; and to the service's calibration (service.budget: 55k points at k 256,
#: 397 MiB above the idle worker), so that it bounds both from above.
BASE_BYTES = 330 * 2**20
_PER_POINT_BYTES = 280
_PER_NEIGHBOUR_BYTES = 27
#: Bytes per point the driver of a tiled run holds for the whole cloud: the input and stage
#: 1's positions (24 + 24), counts, flags and tile rows (~30), the width statistics (24), the
#: stitched positions, normals and segments (52, and as much again while concatenating).
DRIVER_BYTES = 200

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class Tile:
    """One tile: the rows it owns and the rows of its halo (indices into the input cloud).

    Attributes
    ----------
    owned : (m,) int64 ndarray
        Rows whose output this tile gives (ascending).
    halo : (h,) int64 ndarray
        Rows within the halo of the owned rows' bounding box, owned by other tiles.
    """

    owned: Indices
    halo: Indices

    @property
    def rows(self) -> Indices:
        """``owned`` then ``halo``: the rows to process, in the order the tile functions
        expect."""
        return np.concatenate([self.owned, self.halo])


@dataclass(frozen=True)
class TilePlan:
    """How a cloud of ``n_points`` rows is processed in tiles.

    Attributes
    ----------
    tiles : tuple of Tile
        Their ``owned`` rows partition the finite rows; their halos are stage 1's (D₁), or
        the whole pipeline's (D) when stage 2 is off.
    params : ResolvedParams
        The scale and the parameters that depend only on it, resolved once for the whole
        cloud (:func:`run_tiles` fills ``min_neighbors`` and the widths).
    halo : float
        Width of the tiles' halos (cloud units; module docstring).
    link_depth : float
        Halo points closer than this to the owned box link segments across the border.
    n_points : int
        Rows of the input, finite or not.
    timings_ms : dict[str, float]
        ``scale`` (measurement) and ``plan`` (kd-split and halos).
    stage_two_halo : float
        D₂, the halo of stage 2 and the residual test over stage 1's output.
    width_halo : float
        The halo of the width statistics over stage 1's output.
    """

    tiles: tuple[Tile, ...]
    params: ResolvedParams
    halo: float
    link_depth: float
    n_points: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    stage_two_halo: float = 0.0
    width_halo: float = 0.0

    @property
    def two_phase(self) -> bool:
        """Stage 2 is on: stage 1, the widths and stage 2 run as separate maps."""
        return bool(self.params.small_scale.enabled)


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
    timings_ms : dict[str, float]
    """

    counts: npt.NDArray[np.int32]
    outlier: npt.NDArray[np.bool_]
    mapped: Points
    timings_ms: dict[str, float]


@dataclass(frozen=True)
class WidthStatistics:
    """Per-point statistics of :func:`core.defaults.widths_from_statistics` for ``m`` owned
    points (:func:`width_statistics_tile`): the k-th neighbour distance, the PCA curvature
    and the offset spread, each (m,) float64."""

    kth_distance: Floats
    curvature: Floats
    offset_spread: Floats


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
        Their denoised positions and (unoriented) normals.
    segments : (q,) int32 ndarray
        Their segment ids, local to the tile.
    link_rows : (l,) int64 ndarray
        Halo rows (0..h−1, into :attr:`Tile.halo`) near the border and kept in this tile.
    link_segments : (l,) int32 ndarray
        This tile's segment of each of them.
    timings_ms : dict[str, float]
        Per stage, as :attr:`core.pipeline.Result.timings_ms`.
    """

    labels: npt.NDArray[np.uint8]
    reasons: npt.NDArray[np.uint8]
    kept: Indices
    points: Points
    normals: Normals
    segments: npt.NDArray[np.int32]
    link_rows: Indices
    link_segments: npt.NDArray[np.int32]
    timings_ms: dict[str, float]


def estimate_peak_bytes(
    n_points: int, params: DenoiseParams | None = None, *, base_bytes: int = BASE_BYTES
) -> int:
    """Peak memory of an untiled :func:`core.pipeline.denoise` of ``n_points`` points (bytes).

    A linear model of the process's peak RSS fitted by ``python -m bench.tiling memory``:
    the kd-trees, the ``(n, k)`` neighbour graphs and their batched gathers dominate, so the
    cost per point grows with k (the automatic k is at most ``k_max``, which is used when k
    is unset: the estimate is then an upper bound; k counts 0 with stage 2 off). Measured:
    about 280 + 27 · k bytes per point over a base of 330 MiB (2 KB per point at k 64).

    Parameters
    ----------
    n_points : int
    params : DenoiseParams, optional
    base_bytes : int
        The fixed part: a fresh process's libraries and buffers (the default), or less when
        the budget is counted above an idle process that has them loaded (the service's
        workers, :mod:`service.budget`).
    """
    params = params or DenoiseParams()
    ss = params.small_scale
    k = (ss.k or ss.k_max) if ss.enabled else 0
    return int(base_bytes + n_points * (_PER_POINT_BYTES + _PER_NEIGHBOUR_BYTES * k))


def tile_points_for_budget(
    n_points: int,
    budget_bytes: int,
    params: DenoiseParams | None = None,
    *,
    base_bytes: int = BASE_BYTES,
    driver_bytes: int = DRIVER_BYTES,
) -> int | None:
    """Tile size that keeps a job within ``budget_bytes``, or None when it fits untiled.

    The driver holds ``driver_bytes`` per point of the whole cloud; a tile (with its halo,
    taken as doubling it at worst) must fit in what is left.

    Parameters
    ----------
    n_points : int
    budget_bytes : int
    params : DenoiseParams, optional
    base_bytes : int
        As :func:`estimate_peak_bytes`.
    driver_bytes : int
        Per point of the whole cloud held by the driver (more when it also holds a cloud
        to write, as the service and the CLI do).

    Raises
    ------
    ValueError
        When the budget cannot hold even the driver's share.
    """
    if estimate_peak_bytes(n_points, params, base_bytes=base_bytes) <= budget_bytes:
        return None
    free = budget_bytes - base_bytes - driver_bytes * n_points
    per_point = estimate_peak_bytes(1, params, base_bytes=0)
    tile = free // (2 * per_point)
    if tile < 10_000:
        raise ValueError(
            f"a memory budget of {budget_bytes / 2**20:.0f} MiB is too small for "
            f"{n_points} points (holding the cloud alone takes "
            f"{(base_bytes + driver_bytes * n_points) / 2**20:.0f} MiB)"
        )
    return int(tile)


def plan_tiles(
    points: npt.ArrayLike, params: DenoiseParams | None = None, *, tile_points: int
) -> TilePlan:
    """Measure the cloud, resolve the scale-derived parameters once, and split it into tiles.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The whole cloud; NaN/Inf rows belong to no tile (they are ``invalid``).
    params : DenoiseParams, optional
    tile_points : int
        Most points a tile owns (≥ 1000).

    Returns
    -------
    TilePlan

    Raises
    ------
    ValueError
        ``points`` is not (n, 3) or ``tile_points`` < 1000.
    DegenerateInputError, ParameterError
        As :func:`core.pipeline.denoise`.
    """
    # Convert and validate.
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {arr.shape}")
    if tile_points < 1000:
        raise ValueError(f"tile_points must be at least 1000, got {tile_points}")
    params = params or DenoiseParams()
    finite = np.flatnonzero(np.isfinite(arr).all(axis=1))
    if len(finite) < MIN_POINTS:
        raise DegenerateInputError(
            f"the cloud has {len(finite)} finite points; at least {MIN_POINTS} are needed",
            n_points=len(finite),
            required=MIN_POINTS,
        )
    clock = time.perf_counter()

    # 1. Scale and input-derived parameters, measured against the whole cloud, in kd-tree
    # order as core.pipeline.denoise does (so the scale sample is the same points).
    finite = finite[build_tree(arr[finite]).indices]
    work = arr[finite]
    tree = build_tree(work)
    scale, radius12 = measure_scale(work, tree)
    check_lengths(params, scale, float(np.linalg.norm(np.ptp(work, axis=0))))
    resolved = resolve_params(params, scale, radius12, len(work))
    resolved = resolved.model_copy(update={"user_data": params.user_data})
    sample = work[:: -(-len(work) // _SAMPLE)]
    assert resolved.small_scale.k is not None
    k = resolved.small_scale.k
    dist, _ = knn(tree, sample, max(SPHERE_CAP, k))
    del tree
    radii = np.percentile(dist, _HOP_QUANTILE, axis=0)
    nearest, sphere, hop = radii[1], radii[SPHERE_CAP - 1], radii[k - 1]
    ls, ss = resolved.large_scale, resolved.small_scale
    assert ss.passes is not None
    residual = ls.enabled and ls.residual_threshold is not None
    stage_two = hop * (_PASS_HOPS * ss.passes + (_RESIDUAL_HOPS if residual else 0))
    if ss.enabled:
        halo = float(sphere + nearest) if ls.enabled else 0.0
    else:
        halo = halo_width(resolved, nearest=nearest, sphere=sphere, hop=hop)
    timings = {"scale": _ms(clock)}

    # 2. Tiles: a kd-split of the finite rows, each with its halo.
    start = time.perf_counter()
    tiles = []
    for owned in _kd_split(work, np.arange(len(work)), tile_points):
        near = _within(work, work[owned], halo)
        is_owned = np.zeros(len(work), dtype=bool)
        is_owned[owned] = True
        tiles.append(Tile(np.sort(finite[owned]), finite[near[~is_owned[near]]]))
    timings["plan"] = _ms(start)
    return TilePlan(
        tuple(tiles), resolved, halo, float(hop), len(arr), timings,
        stage_two_halo=float(stage_two), width_halo=float(_WIDTH_HOPS * hop),
    )  # fmt: skip


def halo_width(resolved: ResolvedParams, *, nearest: float, sphere: float, hop: float) -> float:
    """Halo width D of a one-map run (the whole pipeline per tile; module docstring).

    Parameters
    ----------
    resolved : ResolvedParams
    nearest, sphere, hop : float
        Hop radii ρ₁, ρ₃₂ and ρ_k (cloud units).
    """
    ls, ss = resolved.large_scale, resolved.small_scale
    assert ss.passes is not None
    residual = ls.enabled and ls.residual_threshold is not None
    width = sphere + nearest if ls.enabled else 0.0
    if ss.enabled:
        width += hop * (_PASS_HOPS * ss.passes + (_RESIDUAL_HOPS if residual else 0))
    elif residual:
        width += sphere * _RESIDUAL_HOPS
    return float(width)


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
    threshold = ls.min_neighbors
    if counts_only:
        threshold = SPHERE_CAP  # above every count: everything an outlier, no FCM
    elif threshold is None:
        threshold = _LEAST_THRESHOLD
    probe = params.model_copy(
        update={"large_scale": ls.model_copy(update={"min_neighbors": threshold})}
    )
    mapped, outlier, _, _, counts = _stage_one(work, build_tree(work), probe)
    own = np.empty(len(arr), dtype=np.int64)
    own[order] = np.arange(len(arr))  # working row of every input row
    rows = own[:n_owned]
    return StageOneTile(
        counts=counts[rows].astype(np.int32),
        outlier=outlier[rows],
        mapped=np.zeros((0, 3)) if counts_only else mapped[rows],
        timings_ms={"large_scale": _ms(start)},
    )


def width_statistics_tile(points: npt.ArrayLike, n_owned: int, k: int) -> WidthStatistics:
    """The width statistics of the owned points of one tile of stage 1's output.

    Parameters
    ----------
    points : (t, 3) array_like of float
        Stage-1 positions of the tile's kept owned points (first ``n_owned`` rows), then of
        the kept points within the plan's ``width_halo``.
    n_owned : int
    k : int
        The resolved ``small_scale.k``.
    """
    arr = np.asarray(points, dtype=np.float64)
    work = arr[_owned_first_kd_order(arr, n_owned)]
    dist, idx = knn(build_tree(work), work[:n_owned], k)
    frames = local_frames(work, idx)
    spread = offset_std_per_point(work, frames.normals, idx)
    return WidthStatistics(dist[:, -1].copy(), np.asarray(frames.curvature), spread)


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
    return _tile_result(arr, n_owned, denoise_after_stage_one(start, arr, params), link_depth)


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


def _tile_result(arr: Points, n_owned: int, result: Result, link_depth: float) -> TileResult:
    """The owned points' share of a tile's ``result`` and its segment links."""
    rows = result.source_index
    own = rows < n_owned
    low, high = arr[:n_owned].min(axis=0), arr[:n_owned].max(axis=0)
    outside = np.maximum(np.maximum(low - arr[rows], arr[rows] - high), 0.0)
    link = ~own & (np.linalg.norm(outside, axis=1) <= link_depth)
    return TileResult(
        labels=result.labels[:n_owned],
        reasons=result.reasons[:n_owned],
        kept=rows[own],
        points=result.points[own],
        normals=result.normals[own],
        segments=result.segments[own],
        link_rows=rows[link] - n_owned,
        link_segments=result.segments[link],
        timings_ms=result.timings_ms,
    )


def stitch(
    plan: TilePlan,
    results: Sequence[TileResult],
    *,
    tiles: Sequence[Tile] | None = None,
    labels: npt.NDArray[np.uint8] | None = None,
    reasons: npt.NDArray[np.uint8] | None = None,
    params: ResolvedParams | None = None,
    timings_ms: dict[str, float] | None = None,
) -> Result:
    """Assemble the tiles' outputs into one :class:`~core.pipeline.Result`, as untiled.

    Segments are merged across borders: the connected components of the graph whose nodes
    are (tile, local segment) and whose edges join a halo point's segment in one tile to the
    same point's segment in its owner.

    Parameters
    ----------
    plan : TilePlan
    results : sequence of TileResult
        One per tile of ``tiles``.
    tiles : sequence of Tile, optional
        The tiles the results are for (default ``plan.tiles``; stage 2's tiles own only the
        points stage 1 kept).
    labels, reasons : (n,) uint8 ndarray, optional
        Labels and reasons of the rows no tile owns (default: ``invalid``).
    params : ResolvedParams, optional
        The parameters to report (default ``plan.params``).
    timings_ms : dict, optional
        Stage times so far (default ``plan.timings_ms``); the tiles' are added.
    """
    start = time.perf_counter()
    tiles = plan.tiles if tiles is None else tiles
    labels = np.full(plan.n_points, Label.INVALID, np.uint8) if labels is None else labels
    reasons = np.full(plan.n_points, Reason.INVALID, np.uint8) if reasons is None else reasons
    # Node ids of each tile's local segments (a segment may appear only among its halo links).
    sizes = [max(r.segments.max(initial=-1), r.link_segments.max(initial=-1)) + 1 for r in results]
    offsets = np.cumsum([0, *(int(size) for size in sizes)])
    segment_of = np.full(plan.n_points, -1, dtype=np.int64)  # global node of each kept row
    for tile, res, offset in zip(tiles, results, offsets, strict=False):
        labels[tile.owned] = res.labels
        reasons[tile.owned] = res.reasons
        segment_of[tile.owned[res.kept]] = res.segments + offset
    # One edge per kept halo correspondence (the node's own id is a self-loop for the rest).
    here = [r.link_segments + o for r, o in zip(results, offsets, strict=False)]
    there = [segment_of[t.halo[r.link_rows]] for t, r in zip(tiles, results, strict=True)]
    a, b = np.concatenate(here), np.concatenate(there)
    ok = b >= 0
    n_nodes = int(offsets[-1])
    graph = coo_matrix((np.ones(int(ok.sum())), (a[ok], b[ok])), shape=(n_nodes, n_nodes))
    _, component = connected_components(graph, directed=False)

    # Every kept row's place in the output (input order), then each tile's share written
    # straight there (no concatenated copy of the whole cloud's points and normals).
    is_kept = np.zeros(plan.n_points, dtype=bool)
    for tile, res in zip(tiles, results, strict=True):
        is_kept[tile.owned[res.kept]] = True
    kept = np.flatnonzero(is_kept)
    del is_kept
    points, normals = np.empty((len(kept), 3)), np.empty((len(kept), 3))
    for tile, res in zip(tiles, results, strict=True):
        at = np.searchsorted(kept, tile.owned[res.kept])
        points[at], normals[at] = res.points, res.normals
    segments = renumber(component[segment_of[kept]])
    timings = dict(plan.timings_ms if timings_ms is None else timings_ms)
    for stage in ("large_scale", "small_scale"):
        summed = sum(r.timings_ms.get(stage, 0.0) for r in results)
        timings[stage] = round(timings.get(stage, 0.0) + summed, 3)
    timings["stitch"] = _ms(start)
    counts = {
        "input": plan.n_points,
        "kept": len(kept),
        "outlier": int((labels == Label.OUTLIER).sum()),
        "invalid": int((labels == Label.INVALID).sum()),
        "segments": int(segments.max()) + 1 if len(segments) else 0,
        "count_test": int(np.count_nonzero(reasons == Reason.COUNT_TEST)),
        "residual_test": int(np.count_nonzero(reasons == Reason.RESIDUAL_TEST)),
        "tiles": len(plan.tiles),
    }
    return Result(
        points=points,
        source_index=kept.astype(np.int64),
        labels=labels,
        reasons=reasons,
        segments=segments,
        normals=orient_outward(points, normals),
        params=plan.params if params is None else params,
        counts=counts,
        timings_ms=timings,
    )


#: ``map``-like: applies a tile function to argument iterables, one result per tile, in
#: order (the builtin, an executor's map). Results may be yielded as they finish.
TileMap = Callable[..., Iterable[Any]]


def denoise_tiled(
    points: npt.ArrayLike,
    params: DenoiseParams | None = None,
    *,
    tile_points: int,
    map_tiles: TileMap = map,
    progress: Progress | None = None,
) -> Result:
    """:func:`core.pipeline.denoise` in tiles: plan, run the tile maps, stitch.

    Parameters
    ----------
    points : (n, 3) array_like of float
    params : DenoiseParams, optional
    tile_points : int
        Most points a tile owns.
    map_tiles : callable, optional
        Called like the builtin :func:`map` (the default, one tile after the other) with a
        tile function of this module and its argument iterables; an executor's ``map``
        runs the tiles in parallel.
    progress : callable(stage, fraction), optional
        As :func:`core.pipeline.denoise`: "scale" around the plan, "large_scale" with each
        stage-1 tile, "small_scale" with each width and stage-2 tile.

    Returns
    -------
    Result
        ``counts`` also has ``tiles``; ``timings_ms`` has ``plan``, ``widths`` and
        ``stitch``, and the stage times summed over tiles.
    """
    clock = time.perf_counter()
    report: Progress = progress or (lambda stage, fraction: None)
    arr = np.asarray(points, dtype=np.float64)
    report("scale", 0.0)
    plan = plan_tiles(arr, params, tile_points=tile_points)
    report("scale", 1.0)
    result = run_tiles(arr, plan, map_tiles, progress=report)
    result.timings_ms["total"] = _ms(clock)
    return result


def run_tiles(
    points: Points,
    plan: TilePlan,
    map_tiles: TileMap = map,
    *,
    progress: Progress | None = None,
) -> Result:
    """Run the tile maps of ``plan`` with ``map_tiles`` (see :func:`denoise_tiled`), stitch.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        The cloud the plan was made for.
    plan : TilePlan
    map_tiles : callable, optional
    progress : callable(stage, fraction), optional
    """
    report: Progress = progress or (lambda stage, fraction: None)
    n_tiles = len(plan.tiles)
    params = plan.params
    ls, ss = params.large_scale, params.small_scale
    timings = dict(plan.timings_ms)
    labels = np.full(plan.n_points, Label.INVALID, dtype=np.uint8)
    reasons = np.full(plan.n_points, Reason.INVALID, dtype=np.uint8)
    owned = np.concatenate([t.owned for t in plan.tiles])
    labels[owned], reasons[owned] = Label.KEPT, Reason.NONE
    mapped = points

    # Stage 1 per tile, then the cloud-wide threshold (exact: every count is the untiled one).
    # Each tile's results go straight into the cloud-wide arrays (no list of them: memory).
    if ls.enabled and (plan.two_phase or ls.min_neighbors is None):
        counts_only = not plan.two_phase
        counts = np.zeros(len(owned), dtype=np.int32)  # in the order of `owned`
        outlier = np.zeros(len(owned), dtype=bool)
        if plan.two_phase:
            mapped = np.full_like(points, np.nan)
        report("large_scale", 0.0)
        spent, at = 0.0, 0
        done = map_tiles(
            stage_one_tile,
            (points[t.rows] for t in plan.tiles),
            [len(t.owned) for t in plan.tiles],
            [params] * n_tiles,
            [counts_only] * n_tiles,
        )
        for i, (tile, one) in enumerate(zip(plan.tiles, done, strict=True), start=1):
            counts[at : at + len(tile.owned)] = one.counts
            outlier[at : at + len(tile.owned)] = one.outlier
            if plan.two_phase:
                mapped[tile.owned] = one.mapped
            at += len(tile.owned)
            spent += one.timings_ms["large_scale"]
            report("large_scale", i / n_tiles)
        threshold = ls.min_neighbors
        if threshold is None:
            median = float(np.median(counts))
            threshold = max(_LEAST_THRESHOLD, int(ls.min_neighbors_fraction * median))
        ls = ls.model_copy(update={"min_neighbors": threshold})
        params = params.model_copy(update={"large_scale": ls})
        timings["large_scale"] = round(spent, 3)
        if plan.two_phase:
            outlier |= counts < threshold
            labels[owned[outlier]] = Label.OUTLIER
            reasons[owned[outlier]] = Reason.COUNT_TEST
        del counts, outlier
    del owned

    if not plan.two_phase:
        report("small_scale", 0.0)
        results = _collect(
            map_tiles(
                process_tile,
                (points[t.rows] for t in plan.tiles),
                [len(t.owned) for t in plan.tiles],
                [params] * n_tiles,
                [plan.link_depth] * n_tiles,
            ),
            n_tiles,
            lambda i: report("small_scale", i / n_tiles),
        )
        return stitch(plan, results, params=params, timings_ms=timings)

    # The tiles of stage 2: each tile's kept points, with halos over stage 1's output.
    start = time.perf_counter()
    kept = np.flatnonzero(labels == Label.KEPT)
    surface = mapped[kept]
    tiles, widths = [], []
    for tile in plan.tiles:
        own = tile.owned[labels[tile.owned] == Label.KEPT]
        if not len(own):  # every owned point an outlier: nothing left for stage 2 here
            continue
        mine = np.searchsorted(kept, own)
        gap = _box_gap(surface, surface[mine])
        gap[mine] = np.inf
        near = np.flatnonzero(gap <= plan.stage_two_halo)
        tiles.append(Tile(own, kept[near]))
        widths.append(kept[near[gap[near] <= plan.width_halo]])
        del gap
    del surface, kept
    timings["plan"] = round(timings.get("plan", 0.0) + _ms(start), 3)

    n_tiles = len(tiles)
    if not n_tiles:  # stage 1 removed everything (core.pipeline: an empty result)
        empty = Tile(np.zeros(0, np.int64), np.zeros(0, np.int64))
        nothing = TileResult(
            labels=np.zeros(0, np.uint8), reasons=np.zeros(0, np.uint8),
            kept=np.zeros(0, np.int64), points=np.zeros((0, 3)), normals=np.zeros((0, 3)),
            segments=np.zeros(0, np.int32), link_rows=np.zeros(0, np.int64),
            link_segments=np.zeros(0, np.int32), timings_ms={},
        )  # fmt: skip
        return stitch(plan, [nothing], tiles=[empty], labels=labels, reasons=reasons,
                      params=params, timings_ms=timings)  # fmt: skip

    # The widths, from per-point statistics over the whole of stage 1's output.
    start = time.perf_counter()
    assert ss.k is not None
    needed = [ss.spatial_bandwidth, ss.curvature_bandwidth, ss.sigma_spatial,
              ss.sigma_offset, ss.sigma_curvature]  # fmt: skip
    if any(value is None for value in needed):
        report("small_scale", 0.0)
        total = sum(len(t.owned) for t in tiles)
        kth, curvature, spread = np.empty(total), np.empty(total), np.empty(total)
        done = map_tiles(
            width_statistics_tile,
            (mapped[np.concatenate([t.owned, w])] for t, w in zip(tiles, widths, strict=True)),
            [len(t.owned) for t in tiles],
            [ss.k] * n_tiles,
        )
        at = 0
        for i, (tile, stat) in enumerate(zip(tiles, done, strict=True), start=1):
            rows = slice(at, at + len(tile.owned))
            kth[rows], curvature[rows] = stat.kth_distance, stat.curvature
            spread[rows] = stat.offset_spread
            at += len(tile.owned)
            report("small_scale", 0.1 * i / n_tiles)
        ss = widths_from_statistics(ss, params.scale, kth, curvature, spread)
        params = params.model_copy(update={"small_scale": ss})
        del kth, curvature, spread
    timings["widths"] = _ms(start)
    del widths

    # Stage 2 and the residual test per tile.
    results = _collect(
        map_tiles(
            stage_two_tile,
            (points[t.rows] for t in tiles),
            (mapped[t.rows] for t in tiles),
            [len(t.owned) for t in tiles],
            [params] * n_tiles,
            [plan.link_depth] * n_tiles,
        ),
        n_tiles,
        lambda i: report("small_scale", 0.1 + 0.9 * i / n_tiles),
    )
    del mapped
    return stitch(
        plan, results, tiles=tiles, labels=labels, reasons=reasons, params=params,
        timings_ms=timings,
    )  # fmt: skip


def _collect(results: Iterable[Any], n: int, done: Callable[[int], None]) -> list[Any]:
    """The ``n`` results of a tile map as a list, calling ``done(i)`` after the i-th."""
    out = []
    for i, result in enumerate(results, start=1):
        out.append(result)
        done(i)
    if len(out) != n:
        raise RuntimeError(f"the tile map returned {len(out)} results for {n} tiles")
    return out


def _owned_first_kd_order(points: Points, n_owned: int) -> Indices:
    """A permutation of the rows: the first ``n_owned`` first, each part in kd-tree order."""
    order = build_tree(points).indices.astype(np.int64)
    return order[np.argsort(order >= n_owned, kind="stable")]


def _box_gap(points: Points, block: Points) -> Floats:
    """Distance of every row of ``points`` to the bounding box of ``block`` (0 inside)."""
    low, high = block.min(axis=0), block.max(axis=0)
    outside = np.maximum(np.maximum(low - points, points - high), 0.0)
    return np.asarray(np.sqrt(np.einsum("ij,ij->i", outside, outside)))


def _kd_split(points: Points, rows: Indices, size: int) -> list[Indices]:
    """Split ``rows`` into ⌈n / size⌉ blocks of at most ``size``: the widest axis cut in
    proportion to the blocks on each side, recursively (a loop over blocks, not points). Blocks
    come in kd order (neighbours in the list are near)."""
    out: list[Indices] = []
    stack = [rows]
    while stack:
        block = stack.pop()
        if len(block) <= size:
            out.append(block)
            continue
        coords = points[block]
        axis = int(np.argmax(np.ptp(coords, axis=0)))
        # Cut where the parts come out even: ceil(m / size) blocks of about m / parts each
        # (halving would give 2^j blocks, up to twice as many as needed, and more halo).
        parts = -(-len(block) // size)
        cut = len(block) * (parts // 2) // parts
        split = np.argpartition(coords[:, axis], cut)
        stack += [block[split[cut:]], block[split[:cut]]]
    return out


def _within(points: Points, block: Points, margin: float) -> Indices:
    """Rows of ``points`` inside the bounding box of ``block`` grown by ``margin``."""
    low, high = block.min(axis=0) - margin, block.max(axis=0) + margin
    inside = np.all((points >= low) & (points <= high), axis=1)
    return np.flatnonzero(inside)


def _ms(start: float) -> float:
    return round((time.perf_counter() - start) * 1000.0, 3)


__all__ = [
    "BASE_BYTES",
    "DRIVER_BYTES",
    "StageOneTile",
    "Tile",
    "TileMap",
    "TilePlan",
    "TileResult",
    "WidthStatistics",
    "denoise_tiled",
    "estimate_peak_bytes",
    "halo_width",
    "plan_tiles",
    "process_tile",
    "run_tiles",
    "stage_one_tile",
    "stage_two_tile",
    "stitch",
    "tile_points_for_budget",
    "width_statistics_tile",
]
