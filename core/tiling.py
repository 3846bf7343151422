"""Big clouds in tiles with halos: plan → process tile → stitch (DESIGN §6).

The denoiser is local except for its scale and a few cloud-wide statistics, and the
segmentation's connected components. A tiled run therefore

1. measures the whole cloud once (:func:`plan_tiles`): the scale (s̄, σ̂) on a bounded sample of
   queries against the whole cloud, then the data-derived parameters (``min_neighbors``, the
   stage-2 widths) on a bounded *pilot* of a few spatially compact blocks spread over the
   cloud (processed with their halos, their statistics taken over the blocks alone), so every
   tile runs with the same :class:`~core.params.ResolvedParams`. A cloud no larger than the
   pilot is its own pilot: its parameters are exactly the untiled run's;
2. splits the finite points into tiles of at most ``tile_points`` by a kd-split (the widest
   axis at the median, recursively) and gives each tile the points within ``halo`` of its
   bounding box;
3. denoises each tile with its halo (:func:`process_tile`, arrays in, arrays out: any
   executor can run it) and keeps only the points the tile owns;
4. stitches (:func:`stitch`): each point's output comes from its owner; segments that cross a
   tile border are merged by a union-find over the halo correspondences (a halo point near the
   tile's border carries the neighbouring tile's segment of that point), so segment ids are
   global; normals are oriented once, about the whole cloud's centroid.

The halo
--------
A point's output depends on the input within a distance D, built from hop radii measured on
the scale sample (:func:`halo_width`; ρ_j is the 90th percentile over the sample of the
distance to the j-th nearest neighbour; the top decile is mostly stray points, which stage 1
deletes, and a chain of hops over a surface uses typical radii):

* stage 1 (:func:`core.large_scale.remove_large_scale_noise`): the count and the fuzzy
  c-means mapping of ``p`` use its ``SPHERE_CAP`` = 32 nearest neighbours (the sphere is their
  part within r), and the adaptive sphere uses the nearest-neighbour distance of its 8 nearest:
  D₁ = ρ₃₂ + ρ₁;
* stage 2 (:func:`core.pipeline.denoise`): one k-neighbour graph over stage 1's output
  (one hop: ρ_k); per pass the PCA frame of ``p`` uses its neighbours (1 hop), the mean shift
  climbs over the neighbours' frames (2 hops) and the trilateral filter uses the neighbours'
  modes (3 hops); the next pass starts from the filtered points, so P passes are 3P hops;
* the residual test (:func:`core.large_scale.surface_outliers`): the residual of ``p`` uses
  its neighbours' denoised positions (1 hop), its local noise level the neighbours' residuals
  (2 hops) and the second round the neighbours' limits (3 hops), over the stage-2 graph, or
  over stage 1's 32-neighbour graph when stage 2 is off.

Hence D = D₁ + ρ_k · (3P + 3) (stage 1 on, stage 2 on, residual on), each term dropped with
its stage. Two things stay cloud-wide and are the documented difference from the untiled
run: a segment's size (small segments merge into a neighbour) and the residual test's
cloud-wide σ̂ floor are taken per tile. Their effect is measured in
``tests/core/test_tiling.py`` and ``bench/tiling.py``.

References
----------
.. [1] Ni, H., Gu, X., Wang, X. (2014). Fuzzy c-Means and Mean Shift Algorithm for 3D-Point
       Clouds Denoising.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from scanclean.core._types import Floats, Indices, Normals, Points
from scanclean.core.defaults import check_lengths, measure_scale, resolve_params
from scanclean.core.errors import DegenerateInputError
from scanclean.core.features import orient_outward
from scanclean.core.large_scale import SPHERE_CAP
from scanclean.core.mean_shift import renumber
from scanclean.core.neighbors import build_tree, knn
from scanclean.core.params import DenoiseParams, ResolvedParams
from scanclean.core.pipeline import (
    MIN_POINTS,
    Label,
    Reason,
    Result,
    denoise,
    resolve_stage_params,
)

#: Points the scale and hop radii are measured at (queried against the whole cloud).
_SAMPLE = 20_000
#: Quantile of the hop radii (see the module docstring).
_HOP_QUANTILE = 90.0
#: Points of the pilot that measures min_neighbors and the stage-2 widths, and its blocks.
PILOT_POINTS = 250_000
_PILOT_BLOCKS = 4
#: Hops of stage 2 per pass, and of the residual test (module docstring).
_PASS_HOPS = 3
_RESIDUAL_HOPS = 3
#: Peak bytes of an untiled job: _BASE + n · (_PER_POINT + _PER_NEIGHBOUR · k), fitted to the
#: peak RSS of whole processes (numpy, scipy, numba loaded; a torus with 1 % outliers) by
#: ``python -m bench.tiling --memory``: 100k points at k 24: 405 MB; 400k at k 24: 640 MB,
#: at k 64: 979 MB.
_BASE_BYTES = 330 * 2**20
_PER_POINT_BYTES = 280
_PER_NEIGHBOUR_BYTES = 22
#: Bytes per point the driver of a tiled run holds for the whole cloud (input, owner, results).
_DRIVER_BYTES = 120


@dataclass(frozen=True)
class Tile:
    """One tile: the rows it owns and the rows of its halo (indices into the input cloud).

    Attributes
    ----------
    owned : (m,) int64 ndarray
        Rows whose output this tile gives.
    halo : (h,) int64 ndarray
        Rows within the halo of the owned rows' bounding box, owned by other tiles.
    """

    owned: Indices
    halo: Indices

    @property
    def rows(self) -> Indices:
        """``owned`` then ``halo``: the rows to process, in the order :func:`process_tile`
        expects."""
        return np.concatenate([self.owned, self.halo])


@dataclass(frozen=True)
class TilePlan:
    """How a cloud of ``n_points`` rows is processed in tiles.

    Attributes
    ----------
    tiles : tuple of Tile
        Their ``owned`` rows partition the finite rows.
    params : ResolvedParams
        Every parameter, resolved once for the whole cloud.
    halo : float
        Halo width D (cloud units; module docstring).
    link_depth : float
        Halo points closer than this to the owned box link segments across the border.
    n_points : int
        Rows of the input, finite or not.
    timings_ms : dict[str, float]
        ``scale`` (measurement and pilot) and ``plan`` (kd-split and halos).
    """

    tiles: tuple[Tile, ...]
    params: ResolvedParams
    halo: float
    link_depth: float
    n_points: int
    timings_ms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class TileResult:
    """What :func:`process_tile` returns for one tile of ``m`` owned points, ``q`` kept.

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


def estimate_peak_bytes(n_points: int, params: DenoiseParams | None = None) -> int:
    """Peak memory of an untiled :func:`core.pipeline.denoise` of ``n_points`` points (bytes).

    A linear model of the process's peak RSS fitted by ``python -m bench.tiling --memory``:
    the kd-trees, the ``(n, k)`` neighbour graphs and their batched gathers dominate, so the
    cost per point grows with k (the automatic k is at most ``k_max``, which is used when k
    is unset: the estimate is then an upper bound). Measured: about 280 + 22 · k bytes per
    point over a base of 330 MiB (1.7 KB per point at k 64).
    """
    params = params or DenoiseParams()
    k = params.small_scale.k or params.small_scale.k_max
    return int(_BASE_BYTES + n_points * (_PER_POINT_BYTES + _PER_NEIGHBOUR_BYTES * k))


def tile_points_for_budget(
    n_points: int, budget_bytes: int, params: DenoiseParams | None = None
) -> int | None:
    """Tile size that keeps a job within ``budget_bytes``, or None when it fits untiled.

    The driver holds ``_DRIVER_BYTES`` per point of the whole cloud; a tile (with its halo,
    taken as doubling it at worst) must fit in what is left.

    Raises
    ------
    ValueError
        When the budget cannot hold even the driver's share.
    """
    if estimate_peak_bytes(n_points, params) <= budget_bytes:
        return None
    free = budget_bytes - _BASE_BYTES - _DRIVER_BYTES * n_points
    per_point = estimate_peak_bytes(1, params) - _BASE_BYTES
    tile = free // (2 * per_point)
    if tile < 10_000:
        raise ValueError(
            f"a memory budget of {budget_bytes / 2**20:.0f} MiB is too small for "
            f"{n_points} points (holding the cloud alone takes "
            f"{(_BASE_BYTES + _DRIVER_BYTES * n_points) / 2**20:.0f} MiB)"
        )
    return int(tile)


def plan_tiles(
    points: npt.ArrayLike,
    params: DenoiseParams | None = None,
    *,
    tile_points: int,
    pilot_points: int = PILOT_POINTS,
) -> TilePlan:
    """Measure the cloud, resolve every parameter once, and split it into tiles with halos.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The whole cloud; NaN/Inf rows belong to no tile (they are ``invalid``).
    params : DenoiseParams, optional
    tile_points : int
        Most points a tile owns (≥ 1000).
    pilot_points : int
        Points of the pilot blocks that measure ``min_neighbors`` and the stage-2 widths
        (the whole cloud when it is smaller: then they are exactly the untiled ones).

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
    sample = work[:: -(-len(work) // _SAMPLE)]
    assert resolved.small_scale.k is not None
    k = resolved.small_scale.k
    dist, _ = knn(tree, sample, max(SPHERE_CAP, k))
    del tree
    radii = np.percentile(dist, _HOP_QUANTILE, axis=0)
    halo = halo_width(resolved, nearest=radii[1], sphere=radii[SPHERE_CAP - 1], hop=radii[k - 1])

    # 2. The pilot: min_neighbors and the stage-2 widths, on a few blocks with their halos.
    pilot_size = max(pilot_points // _PILOT_BLOCKS, 1000)
    blocks = _kd_split(work, np.arange(len(work)), pilot_size)
    chosen = np.linspace(0, len(blocks) - 1, min(_PILOT_BLOCKS, len(blocks))).round()
    pilot = np.unique(np.concatenate([_within(work, work[blocks[int(i)]], halo) for i in chosen]))
    inner = np.isin(pilot, np.concatenate([blocks[int(i)] for i in chosen]))
    resolved = resolve_stage_params(work[pilot], resolved, inner)
    timings = {"scale": _ms(clock)}

    # 3. Tiles: a kd-split of the finite rows, each with its halo.
    start = time.perf_counter()
    tiles = []
    for owned in _kd_split(work, np.arange(len(work)), tile_points):
        near = _within(work, work[owned], halo)
        is_owned = np.zeros(len(work), dtype=bool)
        is_owned[owned] = True
        tiles.append(Tile(np.sort(finite[owned]), finite[near[~is_owned[near]]]))
    timings["plan"] = _ms(start)
    return TilePlan(tuple(tiles), resolved, halo, radii[k - 1], len(arr), timings)


def halo_width(resolved: ResolvedParams, *, nearest: float, sphere: float, hop: float) -> float:
    """Halo width D of the module docstring (cloud units).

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


def process_tile(
    points: npt.ArrayLike, n_owned: int, params: ResolvedParams, link_depth: float
) -> TileResult:
    """Denoise one tile with its halo and return what its owned points get.

    Parameters
    ----------
    points : (t, 3) array_like of float
        The tile's owned points (first ``n_owned`` rows) then its halo (finite points).
    n_owned : int
    params : ResolvedParams
        The plan's parameters (:attr:`TilePlan.params`), the same for every tile.
    link_depth : float
        Halo points within this distance of the owned points' bounding box report their
        segment, for :func:`stitch` (:attr:`TilePlan.link_depth`).

    Returns
    -------
    TileResult
    """
    arr = np.asarray(points, dtype=np.float64)
    result = denoise(arr, params)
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


def stitch(plan: TilePlan, results: Sequence[TileResult]) -> Result:
    """Assemble the tiles' outputs into one :class:`~core.pipeline.Result`, as untiled.

    Segments are merged across borders: the connected components of the graph whose nodes
    are (tile, local segment) and whose edges join a halo point's segment in one tile to the
    same point's segment in its owner.
    """
    start = time.perf_counter()
    labels = np.full(plan.n_points, Label.INVALID, dtype=np.uint8)
    reasons = np.full(plan.n_points, Reason.INVALID, dtype=np.uint8)
    # Node ids of each tile's local segments (a segment may appear only among its halo links).
    sizes = [max(r.segments.max(initial=-1), r.link_segments.max(initial=-1)) + 1 for r in results]
    offsets = np.cumsum([0, *(int(size) for size in sizes)])
    segment_of = np.full(plan.n_points, -1, dtype=np.int64)  # global node of each kept row
    for tile, res, offset in zip(plan.tiles, results, offsets, strict=False):
        labels[tile.owned] = res.labels
        reasons[tile.owned] = res.reasons
        segment_of[tile.owned[res.kept]] = res.segments + offset
    # One edge per kept halo correspondence (the node's own id is a self-loop for the rest).
    here = [r.link_segments + o for r, o in zip(results, offsets, strict=False)]
    there = [segment_of[t.halo[r.link_rows]] for t, r in zip(plan.tiles, results, strict=True)]
    a, b = np.concatenate(here), np.concatenate(there)
    ok = b >= 0
    n_nodes = int(offsets[-1])
    graph = coo_matrix((np.ones(int(ok.sum())), (a[ok], b[ok])), shape=(n_nodes, n_nodes))
    _, component = connected_components(graph, directed=False)

    kept = np.concatenate([t.owned[r.kept] for t, r in zip(plan.tiles, results, strict=True)])
    order = np.argsort(kept, kind="stable")
    kept = kept[order]
    points = np.concatenate([r.points for r in results])[order]
    normals = np.concatenate([r.normals for r in results])[order]
    segments = renumber(component[segment_of[kept]])
    timings = dict(plan.timings_ms)
    for stage in ("large_scale", "small_scale"):
        timings[stage] = round(sum(r.timings_ms.get(stage, 0.0) for r in results), 3)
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
        params=plan.params,
        counts=counts,
        timings_ms=timings,
    )


#: ``map``-like: applies process_tile to argument tuples (the builtin, an executor's map).
TileMap = Callable[..., Iterable[TileResult]]


def denoise_tiled(
    points: npt.ArrayLike,
    params: DenoiseParams | None = None,
    *,
    tile_points: int,
    map_tiles: TileMap = map,
    pilot_points: int = PILOT_POINTS,
) -> Result:
    """:func:`core.pipeline.denoise` in tiles: plan, process every tile, stitch.

    Parameters
    ----------
    points : (n, 3) array_like of float
    params : DenoiseParams, optional
    tile_points : int
        Most points a tile owns.
    map_tiles : callable, optional
        Called as ``map_tiles(process_tile, tile_points_iter, n_owned_iter, params_iter,
        depth_iter)`` like the builtin :func:`map` (the default, one tile after the other);
        an executor's ``map`` runs them in parallel.
    pilot_points : int
        See :func:`plan_tiles`.

    Returns
    -------
    Result
        ``counts`` also has ``tiles``; ``timings_ms`` has ``plan`` and ``stitch``, and the
        stage times summed over tiles.
    """
    clock = time.perf_counter()
    arr = np.asarray(points, dtype=np.float64)
    plan = plan_tiles(arr, params, tile_points=tile_points, pilot_points=pilot_points)
    result = run_tiles(arr, plan, map_tiles)
    result.timings_ms["total"] = _ms(clock)
    return result


def run_tiles(points: Points, plan: TilePlan, map_tiles: TileMap = map) -> Result:
    """Process every tile of ``plan`` with ``map_tiles`` (see :func:`denoise_tiled`) and stitch.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        The cloud the plan was made for.
    plan : TilePlan
    map_tiles : callable, optional
    """
    n = len(plan.tiles)
    results = list(
        map_tiles(
            process_tile,
            (points[t.rows] for t in plan.tiles),
            (len(t.owned) for t in plan.tiles),
            [plan.params] * n,
            [plan.link_depth] * n,
        )
    )
    return stitch(plan, results)


@dataclass(frozen=True)
class Agreement:
    """How a tiled result compares with the untiled one (:func:`agreement`).

    Attributes
    ----------
    labels : float
        Fraction of input points with the same label.
    positions : float
        Fraction of points kept by both whose positions differ by at most ``tolerance``.
    worst : float
        Largest position difference (in spacings s̄).
    worst_border : float
        Distance of that point to the nearest tile border (spacings s̄).
    label_border : float
        Median distance of the points with different labels to the nearest border (s̄; inf
        when none differ).
    segments : tuple of int
        Segment counts (untiled, tiled).
    """

    labels: float
    positions: float
    worst: float
    worst_border: float
    label_border: float
    segments: tuple[int, int]


def agreement(
    border: Floats, untiled: Result, tiled: Result, *, tolerance: float = 0.01
) -> Agreement:
    """Compare a tiled run with the untiled one (issue targets: ≥ 99.9 % equal labels and
    ≥ 99.9 % of positions within ``tolerance`` · s̄).

    Parameters
    ----------
    border : (n,) float64 ndarray
        Distance of every input point to the nearest tile border (:func:`border_distance`).
    untiled, tiled : Result
    tolerance : float
        In spacings s̄.
    """
    spacing = untiled.params.scale.spacing
    both = np.intersect1d(untiled.source_index, tiled.source_index)
    moved = np.full((len(border), 3), np.nan)
    moved[untiled.source_index] = untiled.points
    moved[tiled.source_index] -= tiled.points
    offset = np.linalg.norm(moved[both], axis=1) / spacing
    border = border / spacing
    differ = np.flatnonzero(untiled.labels != tiled.labels)
    worst = int(np.argmax(offset)) if len(offset) else 0
    return Agreement(
        labels=float(np.mean(untiled.labels == tiled.labels)),
        positions=float(np.mean(offset <= tolerance)) if len(offset) else 1.0,
        worst=float(offset[worst]) if len(offset) else 0.0,
        worst_border=float(border[both[worst]]) if len(offset) else np.inf,
        label_border=float(np.median(border[differ])) if len(differ) else np.inf,
        segments=(untiled.counts["segments"], tiled.counts["segments"]),
    )


def border_distance(points: Points, plan: TilePlan) -> Floats:
    """Distance of every owned point to the nearest face of its tile's box that has a
    neighbouring tile (the cloud's own bounding box is no border); inf for invalid rows."""
    out = np.full(len(points), np.inf)
    every = np.concatenate([t.owned for t in plan.tiles])
    outer_low, outer_high = points[every].min(axis=0), points[every].max(axis=0)
    for tile in plan.tiles:
        own = points[tile.owned]
        low, high = own.min(axis=0), own.max(axis=0)
        gaps = np.concatenate(
            [
                np.where(low > outer_low, own - low, np.inf),
                np.where(high < outer_high, high - own, np.inf),
            ],
            axis=1,
        )
        out[tile.owned] = gaps.min(axis=1)
    return out


def _kd_split(points: Points, rows: Indices, size: int) -> list[Indices]:
    """Split ``rows`` into blocks of at most ``size``: the widest axis at the median, recursively
    (a loop over blocks, not points). Blocks come in kd order (neighbours in the list are near)."""
    out: list[Indices] = []
    stack = [rows]
    while stack:
        block = stack.pop()
        if len(block) <= size:
            out.append(block)
            continue
        coords = points[block]
        axis = int(np.argmax(np.ptp(coords, axis=0)))
        half = len(block) // 2
        split = np.argpartition(coords[:, axis], half)
        stack += [block[split[half:]], block[split[:half]]]
    return out


def _within(points: Points, block: Points, margin: float) -> Indices:
    """Rows of ``points`` inside the bounding box of ``block`` grown by ``margin``."""
    low, high = block.min(axis=0) - margin, block.max(axis=0) + margin
    inside = np.all((points >= low) & (points <= high), axis=1)
    return np.flatnonzero(inside)


def _ms(start: float) -> float:
    return round((time.perf_counter() - start) * 1000.0, 3)


__all__ = [
    "PILOT_POINTS",
    "Agreement",
    "Tile",
    "TilePlan",
    "TileResult",
    "agreement",
    "border_distance",
    "denoise_tiled",
    "estimate_peak_bytes",
    "halo_width",
    "plan_tiles",
    "process_tile",
    "run_tiles",
    "stitch",
    "tile_points_for_budget",
]
