"""Neighbourhood queries: kd-tree k-nearest and capped fixed-radius neighbours, as padded arrays.

Every stage of the denoiser looks at a small neighbourhood of each point. Neighbourhoods are
stored as padded ``(n, k)`` index arrays (``int32``: half the memory of ``int64`` at a million
points) so that later stages gather ``points[idx]`` and work on whole batches at once. Missing
entries of a fixed-radius query point at the sentinel ``n`` and carry ``inf`` distance.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from scanclean.core._kernels import grid_knn as _grid_knn_kernel
from scanclean.core._types import Floats, Indices, Points

#: ``(n, k) int32`` neighbour indices; row ``i`` lists the neighbours of point ``i``.
NeighborIndex = npt.NDArray[np.int32]

#: Rows per chunk for batched neighbourhood work: bounds temporaries to roughly
#: ``CHUNK · k · 3 · 8`` bytes per gathered array (≈ 50 MB at k = 32).
CHUNK = 65_536


def chunks(n: int, size: int = CHUNK) -> Iterator[slice]:
    """Yield consecutive slices covering ``range(n)`` in steps of ``size``."""
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))


def build_tree(points: Points) -> cKDTree:
    """Build the kd-tree over ``points`` ((n, 3) float64); sliding-midpoint splits build fastest."""
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def knn(
    tree: cKDTree, queries: Points, k: int, *, upper_bound: float = np.inf
) -> tuple[Floats, NeighborIndex]:
    """The ``k`` nearest neighbours of every query point, the point itself included.

    Parameters
    ----------
    tree : cKDTree
        Tree over the data points (``tree.n`` of them).
    queries : (q, 3) float64 ndarray
        Query points; when they are the tree's own points, column 0 is the point itself.
    k : int
        Number of neighbours per query; clipped to ``tree.n``.
    upper_bound : float, optional
        Only neighbours closer than this are returned; missing slots hold index ``tree.n``
        and distance ``inf`` (a capped fixed-radius query).

    Returns
    -------
    dist : (q, k) float64 ndarray
        Distances, ascending along each row.
    idx : (q, k) int32 ndarray
        Indices into the tree's points.
    """
    k = min(k, tree.n)
    dist = np.empty((len(queries), k), dtype=np.float64)
    idx = np.empty((len(queries), k), dtype=np.int32)
    for part in chunks(len(queries)):
        d, i = tree.query(queries[part], k=k, distance_upper_bound=upper_bound, workers=-1)
        dist[part] = np.reshape(d, (-1, k))
        idx[part] = np.reshape(i, (-1, k))
    return dist, idx


def median_spacing(tree: cKDTree, points: Points) -> float:
    """Median distance from each point to its nearest other point (s̄, cloud units).

    Duplicates count as distance 0; when more than half the points are duplicated the
    median is 0 and callers must treat the cloud as degenerate.
    """
    dist, _ = knn(tree, points, 2)
    return float(np.median(dist[:, 1])) if dist.shape[1] > 1 else 0.0


#: Below this many points a kd-tree query is as fast as building a grid.
GRID_MIN_POINTS = 4_096
#: Grid cell edge in k-th neighbour distances (estimated); with _FIRST_REACH the first block
#: is 5 × 5 × 5 cells (measured fastest of 1/3, 0.4, 1/2 and 1 at k = 32 and 64).
_CELL_FACTOR = 0.5
#: The first block searched reaches this many estimated k-th neighbour distances past the
#: query's cell, so that it nearly always holds the k nearest (a second block costs as much).
_FIRST_REACH = 1.0
#: At most this many x–y columns of cells per point.
_COLUMNS_PER_POINT = 4
#: A query that would visit more cells than this (a stray far from the cloud) is answered by
#: the kd-tree instead.
_MAX_CELLS = 4_096
#: ... or would compare more than this many points per neighbour sought (a dense clump in
#: a grid stretched by strays).
_MAX_CANDIDATES = 50
#: Largest coordinate magnitude the grid handles; beyond it squared distances may overflow
#: and the kd-tree (which reports such neighbours as missing) answers.
_MAX_COORD = 1e100


@dataclass(frozen=True)
class Grid:
    """A uniform cell grid over ``points`` for exact k-nearest queries (:func:`grid_knn`).

    Only the x–y columns of cells have an array (``starts``); within a column the points are
    sorted by their z cell, so memory grows with the surface, not the bounding volume.

    Attributes
    ----------
    points : (n, 3) float64 ndarray
    origin : (3,) float64 ndarray
        Corner of cell (0, 0, 0) (cloud units).
    cell : float
        Cell edge (cloud units).
    dims : (3,) int64 ndarray
        Cells per axis; points outside the grid belong to its border cells.
    order : (n,) int32 ndarray
        Point indices column by column, by z cell within a column.
    zcell : (n,) int64 ndarray
        The z cell of each entry of ``order``.
    starts : (nx · ny + 1,) int64 ndarray
        Column ``x · ny + y`` holds ``order[starts[c]:starts[c + 1]]``.
    first_ring : int
        Chebyshev radius (cells) of the first block searched around a query's cell.
    fallback : list of cKDTree
        The kd-tree over ``points`` once a query needed it (built at most once per grid).
    """

    points: Points
    origin: Floats
    cell: float
    dims: npt.NDArray[np.int64]
    order: npt.NDArray[np.int32]
    zcell: npt.NDArray[np.int64]
    starts: npt.NDArray[np.int64]
    first_ring: int
    fallback: list[cKDTree] = field(default_factory=list, repr=False, compare=False)


def build_grid(points: Points, k: int) -> Grid | None:
    """A grid for ``k``-nearest queries over ``points``, or None where a kd-tree is better.

    The cell edge is about half the k-th neighbour distance, estimated on a thinned sample
    (a cloud thinned by f has its k-th neighbour where the full one has its k/f-th, for any
    local density); the grid spans the central 98 % of the points along each axis, so a few
    far strays do not inflate it (they go to the border cells).

    Returns None for small clouds, coordinates beyond ``_MAX_COORD`` or a degenerate extent.
    """
    n = len(points)
    if n < GRID_MIN_POINTS or k < 1:
        return None
    with np.errstate(over="ignore", invalid="ignore"):
        if not float(np.max(np.abs(points))) <= _MAX_COORD:
            return None
    # Thin to about 4 points per k-neighbourhood and measure the 4th neighbour there.
    stride = max(1, k // 4)
    sample = points[::stride]
    probe = sample[:: max(1, len(sample) // 2000)]
    kk = min(max(1, round(k / stride)) + 1, len(sample))
    d, _ = cKDTree(sample).query(probe, k=kk)
    reach = float(np.median(np.reshape(d, (len(probe), -1))[:, -1]))
    lo, hi = np.percentile(sample, [1, 99], axis=0)
    extent = hi - lo
    if not (np.isfinite(reach) and reach > 0 and np.all(np.isfinite(extent))):
        return None
    cell = _CELL_FACTOR * reach
    # Cap the column count: a grid of cells far smaller than the extent (an elongated scan)
    # grows the cell edge until it fits.
    while float(np.prod(np.floor(extent[:2] / cell) + 1)) > _COLUMNS_PER_POINT * n:
        cell *= 1.25
    dims = (np.floor(extent / cell) + 1).astype(np.int64)
    inv = 1.0 / cell
    # Same arithmetic as the kernel's _cell_of, so a point's cell is where the kernel looks.
    coords = np.empty((n, 3), dtype=np.int64)
    for axis in range(3):
        f = np.nan_to_num((points[:, axis] - lo[axis]) * inv, nan=0.0)
        coords[:, axis] = np.clip(f, 0, dims[axis] - 1).astype(np.int64)
    column = coords[:, 0] * dims[1] + coords[:, 1]
    order = np.lexsort((coords[:, 2], column)).astype(np.int32)
    starts = np.searchsorted(column[order], np.arange(int(dims[0] * dims[1]) + 1))
    first_ring = max(1, math.ceil(_FIRST_REACH * reach / cell))
    return Grid(
        points,
        lo.astype(np.float64),
        cell,
        dims,
        order,
        np.ascontiguousarray(coords[order, 2]),
        starts.astype(np.int64),
        first_ring,
    )


def grid_knn(
    grid: Grid, queries: Points, k: int, own: Indices | None = None
) -> tuple[Floats, NeighborIndex]:
    """The ``k`` nearest grid points of every query (exact; same contract as :func:`knn`).

    Parameters
    ----------
    grid : Grid
    queries : (q, 3) float64 ndarray
    k : int
        Clipped to the number of points.
    own : (q,) int64 ndarray, optional
        Index of each query among the grid's points (it comes first, at distance 0, even
        when the point has duplicates); -1 or omitted for a point that is not one of them.

    Returns
    -------
    dist : (q, k) float64 ndarray
        Ascending along each row.
    idx : (q, k) int32 ndarray
    """
    n = len(grid.points)
    k = min(k, n)
    own_rows = np.full(len(queries), -1, np.int64) if own is None else own.astype(np.int64)
    dist, idx, failed = _grid_knn_kernel(
        np.ascontiguousarray(grid.points),
        np.ascontiguousarray(queries, dtype=np.float64),
        np.ascontiguousarray(own_rows),
        int(k),
        grid.origin,
        float(grid.cell),
        grid.dims,
        grid.order,
        grid.zcell,
        grid.starts,
        grid.first_ring,
        np.array([_MAX_CELLS, _MAX_CANDIDATES * k + 1000], dtype=np.int64),
    )
    if failed.any():
        # Far strays: the kd-tree finds their neighbours faster than growing rings.
        rows = np.flatnonzero(failed)
        if not grid.fallback:
            # Once per grid: stage 2 queries it chunk by chunk, each with a few strays.
            grid.fallback.append(build_tree(grid.points))
        d, i = knn(grid.fallback[0], queries[rows], k)
        dist[rows], idx[rows] = d, i
        mine = own_rows[rows] >= 0
        if mine.any():
            # The point itself first, as everywhere else.
            fix = rows[mine]
            dist[fix], idx[fix] = _self_first(dist[fix], idx[fix], own_rows[fix])
    return dist, idx


def _self_first(
    dist: Floats, idx: NeighborIndex, own: npt.NDArray[np.int64]
) -> tuple[Floats, NeighborIndex]:
    """Rows reordered so that ``own`` comes first (at distance 0) when a duplicate preceded it."""
    here = idx == own[:, None]
    col = np.where(here.any(axis=1), np.argmax(here, axis=1), idx.shape[1] - 1)
    for r, c in enumerate(col):
        if c > 0:
            idx[r, 1 : c + 1] = idx[r, :c].copy()
            dist[r, 1 : c + 1] = dist[r, :c].copy()
            idx[r, 0], dist[r, 0] = own[r], 0.0
    return dist, idx


def self_knn(
    points: Points, k: int, tree: cKDTree | None = None, *, last_only: bool = False
) -> tuple[Floats, NeighborIndex]:
    """The ``k`` nearest neighbours of every point among ``points``, itself in column 0.

    A grid query (:func:`grid_knn`, compiled; 1.4× faster than the kd-tree at k = 64 on one
    thread) where :func:`build_grid` accepts the cloud, else :func:`knn` on a kd-tree.
    Both are exact; they may order neighbours at exactly equal distances differently.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
    k : int
        Clipped to n.
    tree : cKDTree, optional
        A kd-tree over ``points`` to use where the grid declines (built when needed).
    last_only : bool
        Keep only the k-th distance (column k − 1): stage 2 needs no other, and at a million
        points and k = 64 the full array is 0.5 GB.

    Returns
    -------
    dist : (n, k) float64 ndarray, or (n, 1) with ``last_only``
    idx : (n, k) int32 ndarray
    """
    grid = build_grid(points, k)
    if grid is None:
        dist, idx = knn(tree if tree is not None else build_tree(points), points, k)
        return (dist[:, -1:].copy() if last_only else dist), idx
    if not last_only:
        return grid_knn(grid, points, k, np.arange(len(points), dtype=np.int64))
    k = min(k, len(points))
    last = np.empty((len(points), 1))
    idx = np.empty((len(points), k), dtype=np.int32)
    for part in chunks(len(points)):
        own = np.arange(part.start, part.stop, dtype=np.int64)
        d, idx[part] = grid_knn(grid, points[part], k, own)
        last[part] = d[:, -1:]
    return last, idx
