"""core.tiling: the plan partitions the cloud, halos cover the dependence, and a tiled run
agrees with the untiled one (issue 8 §2: labels equal on ≥ 99.9 % of points, positions within
0.01 s̄ on ≥ 99.9 %), segments crossing borders are merged, and the memory estimate grows.

The agreement test uses 40k points in tiles of 8k (the issue asks for ~200k; that takes about
a minute on two shared cores, so the same criterion is checked on a smaller cloud; the 1M row
is ``python -m bench.tiling``).
"""

from __future__ import annotations

import numpy as np
import pytest

from scanclean.core.errors import InvalidPointsError, ParameterError
from scanclean.core.params import DenoiseParams
from scanclean.core.pipeline import Label, denoise
from scanclean.core.synthetic import make_scan
from scanclean.core.tile_agreement import agreement, border_distance
from scanclean.core.tiling import (
    denoise_tiled,
    estimate_peak_bytes,
    plan_tiles,
    run_tiles,
    tile_points_for_budget,
)


def test_tiled_run_agrees_with_untiled(rng: np.random.Generator) -> None:
    scan = make_scan("torus", 40_000, noise=0.0005, outliers=0.01, rng=rng)
    plan = plan_tiles(scan.points, tile_points=8_000)
    assert len(plan.tiles) >= 5
    tiled = run_tiles(scan.points, plan)
    untiled = denoise(scan.points)
    found = agreement(border_distance(scan.points, plan), untiled, tiled)
    assert found.labels >= 0.999, found
    assert found.positions >= 0.999, found
    # Segments crossing tile borders are merged: as many as untiled (the torus is one or a
    # few smooth pieces, and no tile border may cut one into two).
    assert found.segments[1] == found.segments[0], found
    # Every parameter is the whole cloud's, as untiled: min_neighbors exactly, the widths up
    # to the few stray points near a border whose stage-1 fate differs (core.tiling, halos).
    assert tiled.params.large_scale == untiled.params.large_scale
    mine, theirs = tiled.params.small_scale, untiled.params.small_scale
    widths = ("spatial_bandwidth", "curvature_bandwidth", "sigma_offset", "sigma_curvature",
              "typical_curvature")  # fmt: skip
    for name in widths:
        assert getattr(mine, name) == pytest.approx(getattr(theirs, name), rel=1e-3), name
    assert tiled.counts["kept"] + tiled.counts["outlier"] == len(scan.points)
    # The normals are oriented as untiled: one sign per tile part, matched across the
    # borders through the halo links, then the whole torus outwards.
    _, here, there = np.intersect1d(tiled.source_index, untiled.source_index, return_indices=True)
    agree = np.einsum("nd,nd->n", tiled.normals[here], untiled.normals[there])
    assert np.mean(agree > 0) >= 0.999, np.mean(agree > 0)


def test_plan_partitions_the_finite_rows_and_halos_cover_the_margin(
    rng: np.random.Generator,
) -> None:
    points = rng.uniform(0, 1, size=(12_000, 3))
    points[:, 2] *= 0.01  # a thin slab: a surface-like cloud
    points[[5, 77]] = np.nan
    plan = plan_tiles(points, DenoiseParams(small_scale={"k": 12}), tile_points=2_000)
    owned = np.concatenate([t.owned for t in plan.tiles])
    assert np.array_equal(np.sort(owned), np.setdiff1d(np.arange(12_000), [5, 77]))
    assert all(len(t.owned) <= 2_000 for t in plan.tiles)
    for tile in plan.tiles:
        assert not np.intersect1d(tile.owned, tile.halo).size
        # Every finite point within the halo width of an owned point is in the tile.
        mine = np.union1d(tile.owned, tile.halo)
        others = np.setdiff1d(owned, mine)
        gap = np.min(
            np.linalg.norm(points[others][:, None] - points[tile.owned][None, ::7], axis=2)
        )
        assert gap > plan.halo


def test_segments_are_global_across_tiles(rng: np.random.Generator) -> None:
    # A gently noisy plane is one segment untiled; cut into tiles, the union-find over the
    # halo correspondences must give one segment again.
    xy = rng.uniform(0, 1, size=(20_000, 2))
    points = np.column_stack([xy, 0.0005 * rng.standard_normal(20_000)])
    result = denoise_tiled(points, tile_points=3_000)
    assert result.counts["tiles"] >= 6
    assert np.unique(result.segments).size == denoise(points).counts["segments"]


def test_invalid_rows_are_labelled_and_everything_else_owned(rng: np.random.Generator) -> None:
    points = make_scan("sphere", 6_000, noise=0.002, rng=rng).points
    points[[0, 10, 20]] = [np.inf, 0, 0]
    result = denoise_tiled(points, tile_points=2_000)
    assert np.all(result.labels[[0, 10, 20]] == Label.INVALID)
    assert result.counts["invalid"] == 3
    assert np.all(np.diff(result.source_index) > 0)
    assert np.all(np.isfinite(result.points))
    assert np.allclose(np.linalg.norm(result.normals, axis=1), 1.0)


def test_memory_estimate_and_budget() -> None:
    small, big = estimate_peak_bytes(10**6), estimate_peak_bytes(10**7)
    assert big > 5 * small
    assert estimate_peak_bytes(10**6, DenoiseParams(small_scale={"k": 64})) > estimate_peak_bytes(
        10**6, DenoiseParams(small_scale={"k": 24})
    )
    assert tile_points_for_budget(10**5, 2**32) is None
    tile = tile_points_for_budget(10**7, 3 * 2**30)
    assert tile is not None
    assert 10**5 < tile < 10**7
    assert estimate_peak_bytes(2 * tile) <= 3 * 2**30
    with pytest.raises(ValueError, match="too small"):
        tile_points_for_budget(10**8, 2**30)


def test_bad_arguments() -> None:
    with pytest.raises(InvalidPointsError, match=r"shape \(n, 3\)"):
        plan_tiles(np.zeros((10, 2)), tile_points=1000)
    with pytest.raises(ParameterError, match="at least 1000") as info:
        plan_tiles(np.zeros((10, 3)), tile_points=10)
    assert info.value.field == "tile_points"
    # A float reached numpy's partition: "TypeError: Partition index must be integer".
    for value in (2000.0, np.float64(2000), float("nan"), True):
        with pytest.raises(ParameterError, match="must be an integer"):
            denoise_tiled(np.zeros((10, 3)), tile_points=value)  # type: ignore[arg-type]


def test_stitch_links_segments_seen_only_in_a_halo() -> None:
    # Two tiles of two points each. Tile 0 sees tile 1's first point in its halo as a segment
    # of its own (id 1) that none of its owned points has; tile 1 links its halo copy of tile
    # 0's point 1 to its own segment 0. Point 1 and point 2 are one segment: all four points
    # join, through node ids beyond tile 0's owned segments.
    from scanclean.core.params import ResolvedParams, Scale
    from scanclean.core.tiling import Tile, TilePlan, TileResult, stitch

    def result(segments: list[int], link_rows: list[int], links: list[int]) -> TileResult:
        return TileResult(
            labels=np.zeros(2, np.uint8), reasons=np.zeros(2, np.uint8), kept=np.arange(2),
            points=np.zeros((2, 3)),
            normals=np.tile([0.0, 0.0, 1.0], (2, 1)), segments=np.array(segments, np.int32),
            parts=np.zeros(2, np.int64),
            link_rows=np.array(link_rows, np.int64), link_segments=np.array(links, np.int32),
            link_parts=np.zeros(len(links), np.int64),
            link_normals=np.tile([0.0, 0.0, 1.0], (len(links), 1)),
            timings_ms={},
        )  # fmt: skip

    params = ResolvedParams(scale=Scale(spacing=1.0, noise=0.1))
    tiles = (Tile(np.array([0, 1]), np.array([2])), Tile(np.array([2, 3]), np.array([1])))
    plan = TilePlan(tiles, params, halo=1.0, link_depth=1.0, n_points=4)
    joined = stitch(plan, [result([0, 0], [0], [1]), result([0, 0], [0], [0])])
    assert joined.counts["segments"] == 1
    apart = stitch(plan, [result([0, 1], [], []), result([0, 0], [], [])])
    assert apart.counts["segments"] == 3


@pytest.mark.parametrize(
    "params",
    [
        DenoiseParams(small_scale={"enabled": False}),  # one map of process_tile
        DenoiseParams(large_scale={"enabled": False}),  # stage 2 alone, on the input
        DenoiseParams(large_scale={"min_neighbors": 3}),  # a threshold given, not derived
    ],
    ids=["stage-2-off", "stage-1-off", "threshold-given"],
)
def test_every_stage_combination_agrees(params: DenoiseParams, rng: np.random.Generator) -> None:
    xy = rng.uniform(0, 1, size=(12_000, 2))
    points = np.column_stack([xy, 0.001 * rng.standard_normal(12_000)])
    points[:60] = rng.uniform(-0.5, 1.5, size=(60, 3))  # stray points
    tiled = denoise_tiled(points, params, tile_points=3_000)
    untiled = denoise(points, params)
    assert tiled.counts["tiles"] >= 4
    assert np.mean(tiled.labels == untiled.labels) >= 0.999
    assert tiled.params.large_scale.min_neighbors == untiled.params.large_scale.min_neighbors


def test_everything_removed_in_tiles_is_an_empty_result(rng: np.random.Generator) -> None:
    points = rng.uniform(0, 1, size=(5_000, 3))  # a sparse volume: nobody has 40 neighbours
    result = denoise_tiled(points, DenoiseParams(large_scale={"min_neighbors": 40}),
                           tile_points=1_000)  # fmt: skip
    assert result.counts["kept"] == 0
    assert result.counts["count_test"] == 5_000
    assert result.counts["tiles"] == 5
    assert result.points.shape == (0, 3)


def test_the_default_trilateral_order_is_the_whole_clouds_choice(rng: np.random.Generator) -> None:
    # The evidence of core.trilateral.quadric_evidence is per point, so the tiles gather the
    # untiled values and the cloud-wide median picks the same order (2 on this sparse torus).
    scan = make_scan("torus", 12_000, noise=0.002, outliers=0.01, rng=rng)
    tiled = denoise_tiled(scan.points, tile_points=3_000)
    untiled = denoise(scan.points)
    assert tiled.counts["tiles"] >= 4
    assert tiled.params.small_scale.trilateral_order == 2
    assert untiled.params.small_scale.trilateral_order == 2
    assert np.mean(tiled.labels == untiled.labels) >= 0.999
