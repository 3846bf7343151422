"""The driver of a tiled run: plan, the tile maps with the cloud-wide steps between them, stitch."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import numpy.typing as npt

from scanclean.core._types import Floats, Points
from scanclean.core.defaults import widths_from_statistics
from scanclean.core.duplicates import distinct
from scanclean.core.large_scale import count_threshold
from scanclean.core.params import DenoiseParams
from scanclean.core.pipeline import Label, Reason, Result, restore_repeats, validate_points
from scanclean.core.tiling._common import _ms
from scanclean.core.tiling.maps import (
    _LEAST_THRESHOLD,
    TileResult,
    process_tile,
    stage_one_tile,
    stage_two_tile,
    width_statistics_tile,
)
from scanclean.core.tiling.plan import Tile, TilePlan, _box_gap, check_tile_points, plan_tiles
from scanclean.core.tiling.stitch import stitch

Progress = Callable[[str, float], None]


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
        tile function of :mod:`core.tiling.maps` and its argument iterables; an executor's
        ``map`` runs the tiles in parallel.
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
    check_tile_points(tile_points)
    arr, _ = validate_points(points)  # denoise's errors, before any work
    report("scale", 0.0)
    rows = distinct(arr)  # repeats are one point, as untiled
    plan = plan_tiles(rows.points, params, tile_points=tile_points)
    report("scale", 1.0)
    result = restore_repeats(run_tiles(rows.points, plan, map_tiles, progress=report), rows)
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
        # What lowers the threshold on sparse flat parts (float32: 8 bytes a point).
        surface_count = np.zeros(len(owned), dtype=np.float32)
        flatness = np.zeros(len(owned), dtype=np.float32)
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
            surface_count[at : at + len(tile.owned)] = one.surface_count
            flatness[at : at + len(tile.owned)] = one.flatness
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
            least: int | Floats = threshold
            if ls.local_min_neighbors:  # as untiled (core.large_scale.count_threshold)
                fraction = ls.min_neighbors_fraction
                least = count_threshold(threshold, fraction, surface_count, flatness)
            outlier |= counts < least
            labels[owned[outlier]] = Label.OUTLIER
            reasons[owned[outlier]] = Reason.COUNT_TEST
        del counts, outlier, surface_count, flatness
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
            segments=np.zeros(0, np.int32), parts=np.zeros(0, np.int64),
            link_rows=np.zeros(0, np.int64), link_segments=np.zeros(0, np.int32),
            link_parts=np.zeros(0, np.int64), link_normals=np.zeros((0, 3)), timings_ms={},
        )  # fmt: skip
        return stitch(plan, [nothing], tiles=[empty], labels=labels, reasons=reasons,
                      params=params, timings_ms=timings)  # fmt: skip

    # The widths, from per-point statistics over the whole of stage 1's output.
    start = time.perf_counter()
    assert ss.k is not None
    needed = [ss.spatial_bandwidth, ss.curvature_bandwidth, ss.sigma_spatial,
              ss.sigma_offset, ss.sigma_curvature, ss.typical_curvature,
              ss.trilateral_order, ss.support_radius]  # fmt: skip
    if any(value is None for value in needed):
        report("small_scale", 0.0)
        total = sum(len(t.owned) for t in tiles)
        kth, curvature, spread, evidence, plane = (np.empty(total) for _ in range(5))
        done = map_tiles(
            width_statistics_tile,
            (mapped[np.concatenate([t.owned, w])] for t, w in zip(tiles, widths, strict=True)),
            [len(t.owned) for t in tiles],
            [ss.k] * n_tiles,
            [ss.residual_k] * n_tiles,
        )
        at = 0
        for i, (tile, stat) in enumerate(zip(tiles, done, strict=True), start=1):
            rows = slice(at, at + len(tile.owned))
            kth[rows], curvature[rows] = stat.kth_distance, stat.curvature
            spread[rows] = stat.offset_spread
            evidence[rows], plane[rows] = stat.quadric_evidence, stat.plane_distance
            at += len(tile.owned)
            report("small_scale", 0.1 * i / n_tiles)
        ss = widths_from_statistics(ss, params.scale, kth, curvature, spread, evidence, plane)
        params = params.model_copy(update={"small_scale": ss})
        del kth, curvature, spread, evidence, plane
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


__all__ = ["Progress", "TileMap", "denoise_tiled", "run_tiles"]
