"""Stitching a tiled run: the tiles' outputs into one result, segments merged across borders."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from scanclean.core._types import Indices, Normals, Points
from scanclean.core.mean_shift import renumber
from scanclean.core.orientation import face_outwards, signs_from_votes
from scanclean.core.params import ResolvedParams
from scanclean.core.pipeline import Label, Reason, Result, outcome_counts
from scanclean.core.tiling._common import _ms
from scanclean.core.tiling.maps import TileResult
from scanclean.core.tiling.plan import Tile, TilePlan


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
    resolved = plan.params if params is None else params
    normals = _orient(plan, tiles, results, kept, points, normals, resolved.output.viewpoint)
    timings = dict(plan.timings_ms if timings_ms is None else timings_ms)
    for stage in ("large_scale", "small_scale"):
        summed = sum(r.timings_ms.get(stage, 0.0) for r in results)
        timings[stage] = round(timings.get(stage, 0.0) + summed, 3)
    timings["stitch"] = _ms(start)
    n_segments = int(segments.max()) + 1 if len(segments) else 0
    counts = {**outcome_counts(labels, reasons, n_segments), "tiles": len(plan.tiles)}
    return Result(
        points=points,
        source_index=kept.astype(np.int64),
        labels=labels,
        reasons=reasons,
        segments=segments,
        normals=normals,
        params=plan.params if params is None else params,
        counts=counts,
        timings_ms=timings,
    )


def _orient(
    plan: TilePlan,
    tiles: Sequence[Tile],
    results: Sequence[TileResult],
    kept: Indices,
    points: Points,
    normals: Normals,
    viewpoint: Sequence[float] | None,
) -> Normals:
    """The tiles' normals with one sign per (tile, connected part), as untiled.

    Each tile's parts agree within themselves (``core.tiling.maps._tile_result``); a halo
    point's normal in one tile against the same point's in its owner is a vote on the two
    parts' relative sign. The signs travel along the maximum-vote spanning tree of the
    parts (:func:`core.orientation.signs_from_votes`), and each connected group of parts
    then faces outwards on the whole (:func:`core.orientation.face_outwards`).
    """
    offsets = np.cumsum([0, *(int(r.parts.max(initial=-1)) + 1 for r in results)])
    n_nodes = int(offsets[-1])
    node_of = np.full(plan.n_points, -1, dtype=np.int64)  # (tile, part) node of each kept row
    for tile, res, offset in zip(tiles, results, offsets, strict=False):
        node_of[tile.owned[res.kept]] = res.parts + offset
    here, there, vote = [], [], []
    for tile, res, offset in zip(tiles, results, offsets, strict=False):
        rows = tile.halo[res.link_rows]
        owner = node_of[rows]
        ok = owner >= 0  # kept by its owner too
        at = np.searchsorted(kept, rows[ok])
        agree = np.einsum("nd,nd->n", res.link_normals[ok], normals[at])
        here.append(res.link_parts[ok] + offset)
        there.append(owner[ok])
        vote.append(np.where(agree < 0, -1.0, 1.0))
    a, b, v = np.concatenate(here), np.concatenate(there), np.concatenate(vote)
    sign, group = signs_from_votes(a, b, v, n_nodes)
    node = node_of[kept]
    return face_outwards(points, normals * sign[node][:, None], group[node], viewpoint)


__all__ = ["stitch"]
