"""Neighbourhood queries: kd-tree k-nearest and capped fixed-radius neighbours, as padded arrays.

Every stage of the denoiser looks at a small neighbourhood of each point. Neighbourhoods are
stored as padded ``(n, k)`` index arrays (``int32``: half the memory of ``int64`` at a million
points) so that later stages gather ``points[idx]`` and work on whole batches at once. Missing
entries of a fixed-radius query point at the sentinel ``n`` and carry ``inf`` distance.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from scanclean.core._types import Floats, Points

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
    workers = -1
    for part in chunks(len(queries)):
        try:
            d, i = tree.query(queries[part], k=k, distance_upper_bound=upper_bound, workers=workers)
        except RuntimeError:
            # "can't start new thread": under an address-space limit (the service's worker
            # budget, RLIMIT_AS) a thread's stack and malloc arena may not fit. Threads are
            # only an optimisation; the query itself needs none.
            workers = 1
            d, i = tree.query(queries[part], k=k, distance_upper_bound=upper_bound, workers=1)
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


def self_knn(
    points: Points, k: int, tree: cKDTree | None = None, *, last_only: bool = False
) -> tuple[Floats, NeighborIndex]:
    """The ``k`` nearest neighbours of every point among ``points`` (column 0: the point
    itself, or a coincident duplicate), from a kd-tree.

    A compiled uniform-grid query was tried in its place (exact, bit-equal distances; commit
    5b47710 and its bench, ``bench.speed --knn`` at a9d6555) and measured no faster than
    cKDTree on all cores: 1.07–1.10× at 100k points, 0.81–0.88× at 1M, k = 32 and 64. The
    well-kept library stays.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
    k : int
        Clipped to n.
    tree : cKDTree, optional
        A kd-tree over ``points`` (built when omitted).
    last_only : bool
        Keep only the k-th distance (column k − 1): stage 2 needs no other, and at a million
        points and k = 64 the full array is 0.5 GB.

    Returns
    -------
    dist : (n, k) float64 ndarray, or (n, 1) with ``last_only``
    idx : (n, k) int32 ndarray
    """
    tree = tree if tree is not None else build_tree(points)
    if not last_only:
        return knn(tree, points, k)
    k = min(k, len(points))
    last = np.empty((len(points), 1))
    idx = np.empty((len(points), k), dtype=np.int32)
    for part in chunks(len(points)):
        d, idx[part] = knn(tree, points[part], k)
        last[part] = d[:, -1:]
    return last, idx
