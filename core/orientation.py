"""A consistent orientation of output normals (Hoppe et al. 1992).

The filters are sign-free: PCA gives each normal up to its sign. Pointing every normal away
from the centroid is right on a convex closed surface and wrong wherever the surface faces its
own centroid: 28.5 % of the bundled torus's output normals pointed into the solid (92 % on the
inner rim), and 17.5 % of a raw single-view bunny scan's pointed away from the scanner. Instead
the sign is propagated along the minimum spanning tree of the k-nearest-neighbour graph
weighted by 1 − |n_i · n_j| (Hoppe, DeRose, Duchamp, McDonald & Stuetzle, "Surface
reconstruction from unorganized points", SIGGRAPH 1992, §3.3; CGAL's ``mst_orient_normals``),
so that neighbours agree across smooth parts. Parts of the graph that continue one surface
across a gap in the sampling (the rings of a LiDAR scan) are joined (:func:`_join_parts`). Each
connected part then takes the sign for which most of its normals face the sensor, when its
position is known (``output.viewpoint``, a PCD's ``VIEWPOINT``), else point away from the
part's centroid: outwards on a closed surface, towards the scanner on a single-view scan whose
surface bulges towards it (the raw bunny scans; a table scene does not, and needs the
viewpoint). A flat part, whose normals split evenly about its own centroid, faces away from the
whole cloud's centroid instead (the two sides of a thin wall).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from scanclean.core._types import Floats, Indices, Normals, Points
from scanclean.core.neighbors import NeighborIndex, build_tree, chunks, knn

#: Neighbours per point in the graph the sign travels along (CGAL's default is 18; with 8
#: and its own neighbour query the orientation peaks at 385 B a point, measured at 10⁶).
GRAPH_K = 8
#: Net share of a part's normals on one side of its centroid below which the part counts as
#: flat (:func:`face_outwards`).
_CLEAR_VOTE = 0.1
#: Added to every edge weight: scipy's graphs read a weight of 0 as no edge.
_EPSILON = 1e-9
#: Joining parts of one surface (:func:`_join_parts`): points sampled per part, neighbours
#: each sample looks through for another part's point, and how parallel their normals and
#: how tangent the step between them must be (|cos| of the normals at least, |sin| of the
#: step's angle to the tangent plane at most).
_JOIN_SAMPLES = 32
_JOIN_K = 256
_JOIN_PARALLEL = 0.87
_JOIN_TANGENT = 0.26
#: Samples per neighbour query: bounds its (rows, _JOIN_K, 3) gathers to ~25 MB.
_JOIN_CHUNK = 4096
#: Samples over all parts (100,000 points in 5,000 parts: 3.4 s for the whole orientation).
_JOIN_BUDGET = 20_000


def orient_consistently(
    points: Points,
    normals: Normals,
    neighbors: NeighborIndex | None = None,
    viewpoint: Sequence[float] | None = None,
) -> Normals:
    """Flip normals so that neighbours agree, each connected part facing ``viewpoint`` or
    outwards on the whole.

    Parameters
    ----------
    points : (m, 3) float64 ndarray
    normals : (m, 3) float64 ndarray
        Unit normals of unknown sign.
    neighbors : (m, j) int32 ndarray, optional
        Each point's nearest others, nearest first (no column for the point itself; -1
        where a neighbour is gone): a graph the caller already has. Default: the
        :data:`GRAPH_K` nearest.
    viewpoint : (3,) sequence of float, optional
        The sensor's position: each part faces it (see :func:`face_outwards`).

    Returns
    -------
    (m, 3) float64 ndarray
        The same normals, some of them negated.
    """
    oriented, part = propagate_orientation(points, normals, neighbors)
    return face_outwards(points, oriented, part, viewpoint)


def propagate_orientation(
    points: Points, normals: Normals, neighbors: NeighborIndex | None = None
) -> tuple[Normals, Indices]:
    """Normals flipped to agree with their neighbours along the tree, and each point's
    connected part; a part's overall sign is still arbitrary (see :func:`face_outwards`).

    Parameters and ``normals`` returned as :func:`orient_consistently`; ``part`` (m,) int64.
    """
    m = len(points)
    if m < 2:
        return normals.copy(), np.zeros(m, dtype=np.int64)
    if neighbors is None:
        _, idx = knn(build_tree(points), points, min(GRAPH_K + 1, m))
        neighbors = idx[:, 1:]
    cols = np.ascontiguousarray(neighbors[:, :GRAPH_K], dtype=np.int32)
    weight = np.zeros(cols.shape)
    for block in chunks(m):  # the (rows, k, 3) gather of neighbour normals, a block at a time
        agree = np.einsum("nd,nkd->nk", normals[block], normals[cols[block]])
        weight[block] = 1.0 - np.abs(agree) + _EPSILON
    present = cols >= 0
    # CSR directly: row i's edges are its present neighbours, in order.
    indptr = np.concatenate([[0], np.cumsum(present.sum(axis=1))])
    graph = csr_matrix((weight[present], cols[present], indptr), shape=(m, m))
    del weight, cols, present

    def relation(child: Indices, parent: Indices) -> Floats:
        agree = np.einsum("nd,nd->n", normals[child], normals[parent])
        return np.where(agree < 0, -1.0, 1.0)

    sign, part = signs_along_tree(graph, relation)
    oriented = normals * sign[:, None]
    if part.max(initial=0) > 0:
        flip, part = _join_parts(points, oriented, part)
        oriented *= flip[:, None]
    return oriented, part


def _join_parts(points: Points, normals: Normals, part: Indices) -> tuple[Floats, Indices]:
    """Parts of the graph that are pieces of one surface, joined: ±1 per point and the
    joined parts (ids 0..Q-1).

    A k-nearest-neighbour graph falls apart where the sampling is far denser along some
    lines than across them: each ring of a LiDAR scan of flat ground was a part of its own,
    and each took its sign by itself (15.6 % of the ground faced down, ring by ring). Two
    parts are one surface where a point of one has, among its nearest, a point of the other
    with a parallel normal (|n_i · n_j| ≥ 0.87) that lies in its tangent plane (the step at
    most 15° off it); two separate objects, or the two sides of a wall, face each other
    across their normals and stay apart. Each such pair is a vote for the parts' relative
    sign (n_i · n_j); the signs travel along the tree of strongest votes
    (:func:`signs_along_tree`). Up to ``_JOIN_SAMPLES`` points of each part (fewer when
    there are more than ``_JOIN_BUDGET / _JOIN_SAMPLES`` parts) look through their
    ``_JOIN_K`` nearest: on 32 rings of 1,800 beams a point's first neighbour from another
    ring was its 31st at the median and its 155th at most.
    """
    m, n_parts = len(points), int(part.max()) + 1
    order = np.argsort(part, kind="stable")
    start = np.searchsorted(part[order], np.arange(n_parts))
    size = np.bincount(part, minlength=n_parts)
    # Evenly spaced members of each part (all of a small one), fewer per part where there
    # are many parts, so the queries stay ~_JOIN_BUDGET whatever the scene.
    per_part = max(1, min(_JOIN_SAMPLES, _JOIN_BUDGET // n_parts))
    step = np.maximum(size // per_part, 1)
    count = np.minimum(size, per_part)
    owner = np.repeat(np.arange(n_parts), count)
    within = np.arange(len(owner)) - np.repeat(np.cumsum(count) - count, count)
    sample = order[start[owner] + within * step[owner]]
    tree, k = build_tree(points), min(_JOIN_K, m)
    pairs = []
    for block in chunks(len(sample), _JOIN_CHUNK):  # (rows, k, 3) gathers a block at a time
        rows = sample[block]
        _, idx = knn(tree, points[rows], k)
        found = idx < m  # knn pads missing slots with m
        idx = np.where(found, idx, 0)
        step_vec = points[idx] - points[rows][:, None, :]
        across = np.abs(np.einsum("sd,skd->sk", normals[rows], step_vec))
        agree = np.einsum("sd,skd->sk", normals[rows], normals[idx])
        joins = (
            found
            & (part[idx] != part[rows][:, None])
            & (np.abs(agree) >= _JOIN_PARALLEL)
            & (across <= _JOIN_TANGENT * np.linalg.norm(step_vec, axis=2))
        )
        r, c = np.nonzero(joins)
        pairs.append((part[rows[r]], part[idx[r, c]], np.sign(agree[r, c])))
    a, b, vote = (np.concatenate(x) for x in zip(*pairs, strict=True))
    if not len(a):
        return np.ones(m), part
    flip, joined = signs_from_votes(a, b, vote, n_parts)
    return flip[part], joined[part]


def signs_from_votes(a: Indices, b: Indices, vote: Floats, n_nodes: int) -> tuple[Floats, Indices]:
    """±1 per node and its connected group, from votes ``vote[i]`` (±1) on the relative sign
    of nodes ``a[i]`` and ``b[i]``: the net vote of every pair, with self-pairs and pairs
    whose votes cancel saying nothing, and the signs travelling along the spanning tree of
    the strongest net votes (:func:`signs_along_tree`). Parts of one tile's graph joined
    (:func:`_join_parts`), and the tiles' parts at the stitch (``core.tiling.stitch``)."""
    votes = coo_matrix(
        (np.concatenate([vote, vote]), (np.concatenate([a, b]), np.concatenate([b, a]))),
        shape=(n_nodes, n_nodes),
    ).tocsr()
    votes.sum_duplicates()
    votes.data[votes.indices == np.repeat(np.arange(n_nodes), np.diff(votes.indptr))] = 0.0
    votes.eliminate_zeros()
    strength = votes.copy()
    strength.data = 1.0 / (1.0 + np.abs(strength.data))  # the strongest votes are the tree's

    def relation(child: Indices, parent: Indices) -> Floats:
        return np.where(np.asarray(votes[child, parent]).ravel() < 0, -1.0, 1.0)

    return signs_along_tree(strength, relation)


def signs_along_tree(
    graph: csr_matrix, relation: Callable[[Indices, Indices], Floats]
) -> tuple[Floats, Indices]:
    """±1 per node of ``graph`` (n × n, positive weights), relative to its connected part's
    root along the graph's minimum spanning tree, and each node's part.

    ``relation(child, parent)`` gives the sign between tree neighbours (arrays of node ids).
    """
    n = graph.shape[0]
    tree = minimum_spanning_tree(graph).tocoo()
    n_parts, part = connected_components(tree, directed=False)
    # One breadth-first search from an extra node n linked to a root of every connected
    # part gives every node its parent in the tree (the roots' parent is n).
    roots = np.full(n_parts, -1)
    roots[part[::-1]] = np.arange(n)[::-1]  # the first node of each part
    links = coo_matrix(
        (
            np.concatenate([tree.data, np.ones(n_parts)]),
            (np.concatenate([tree.row, np.full(n_parts, n)]), np.concatenate([tree.col, roots])),
        ),
        shape=(n + 1, n + 1),
    ).tocsr()
    _, predecessors = breadth_first_order(links, n, directed=False)
    parent = predecessors.astype(np.int64)
    parent[n] = n
    sign = np.ones(n + 1)
    child = np.flatnonzero(parent[:n] != n)
    if len(child):
        sign[child] = relation(child, parent[child])
    # Pointer jumping turns each node's relation to its parent into its relation to its
    # part's root in log2(depth) vectorised steps.
    up = parent
    while np.any(up != up[up]):
        sign, up = sign * sign[up], up[up]
    return sign[:n], part.astype(np.int64)


def face_outwards(
    points: Points, normals: Normals, part: Indices, viewpoint: Sequence[float] | None = None
) -> Normals:
    """``normals`` with each part's sign chosen so that most of its normals face the
    ``viewpoint`` when given, else point away from the part's centroid (``part``: (m,) ids
    0..P-1).

    A part whose normals split almost evenly about its own centroid (under
    :data:`_CLEAR_VOTE` of them net) is flat: a sheet's normals stand across the plane that
    holds its centroid. It takes the side away from the whole cloud's centroid instead, so
    the two sides of a thin wall face apart (with their own centroids they faced the same way).
    """
    if not len(points):
        return normals.copy()
    n_parts = int(part.max(initial=-1)) + 1
    size = np.maximum(np.bincount(part, minlength=n_parts), 1)
    if viewpoint is not None:
        towards = np.sign(np.einsum("nd,nd->n", normals, np.asarray(viewpoint) - points))
        vote = np.bincount(part, weights=towards, minlength=n_parts)
    else:
        centre = np.zeros((n_parts, 3))
        np.add.at(centre, part, points)
        centre /= size[:, None]
        outward = np.sign(np.einsum("nd,nd->n", normals, points - centre[part]))
        vote = np.bincount(part, weights=outward, minlength=n_parts)
        whole = np.sign(np.einsum("nd,nd->n", normals, points - points.mean(axis=0)))
        flat = np.abs(vote) < _CLEAR_VOTE * size
        vote = np.where(flat, np.bincount(part, weights=whole, minlength=n_parts), vote)
    return np.asarray(np.where((vote < 0)[part, None], -normals, normals))
