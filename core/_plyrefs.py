"""Vertex references of other elements: renumbered when vertices are deleted.

:meth:`core.plyio.PlyCloud.take_vertices` keeps some vertices in a new order; every element
that points at vertices must follow, or its rows would join the wrong points (or point past the
last vertex). The forms recognised, by property name (integer typed):

* lists :data:`INDEX_LISTS` (``face``'s ``vertex_indices``, range grids): entries of deleted
  vertices are dropped; a row left with fewer than 3 entries is dropped (a face needs 3);
* lists of :data:`STRIP_ELEMENTS` (``tristrips``: ``vertex_indices`` with ``-1`` between
  strips): a deleted vertex ends its strip, and the strip resumes after it with the winding
  kept (a repeated vertex, a zero-area triangle, restores the parity where needed); strips
  left with fewer than 3 vertices go, and rows left without strips are dropped;
* scalars :data:`INDEX_SCALARS` (the spec's ``edge``: ``vertex1 vertex2``): a row whose
  vertex is gone is dropped.

Rows of :data:`RASTER_ELEMENTS` are never dropped (a cell becomes empty; a scalar becomes -1).
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import numpy.typing as npt

from scanclean.core._plyparse import ListProperty, PlyElement, Property, ScalarProperty
from scanclean.core._types import Indices

#: List properties that hold vertex indices and are re-indexed by :meth:`PlyCloud.take_vertices`
#: (``face``'s ``vertex_indices`` in the PLY spec; ``vertex_index`` in many writers).
INDEX_LISTS = ("vertex_indices", "vertex_index")
#: Scalar properties that hold one vertex index each: the spec's ``edge`` (``vertex1
#: vertex2``, any ``vertex<digits>``), and one-vertex rows (``vertex_index`` as a scalar).
INDEX_SCALARS = re.compile(r"vertex\d+|vertex_index|vertex_indices")
#: Elements whose lists are triangle strips, ``-1`` separating strips (Stanford's ``tristrips``).
STRIP_ELEMENTS = ("tristrips",)
#: Elements whose rows are a raster and are never dropped by :meth:`PlyCloud.take_vertices`.
RASTER_ELEMENTS = ("range_grid",)


def reindex(element: PlyElement, new_of_old: Indices) -> PlyElement:
    """Renumber the vertex references of ``element`` (see the module notes).

    ``new_of_old`` is ``(n,) int64``: each old vertex's new index, -1 if deleted.
    """
    refs = [p for p in element.properties if _refers_to_vertices(p)]
    if not refs:  # nothing to do, and nothing allocated (the element may have huge counts)
        return element
    raster = element.name in RASTER_ELEMENTS
    drop = np.zeros(element.count, np.bool_)
    replaced: dict[str, Property] = {}
    for p in refs:
        new = _renumber(p.values, new_of_old)
        if isinstance(p, ScalarProperty):
            drop |= new < 0
            values = np.where(new < 0, -1, new) if raster else new
            replaced[p.name] = ScalarProperty(p.name, p.type_name, _narrow(values, p.values))
            continue
        if element.name in STRIP_ELEMENTS:
            counts, values = _restrip(p.counts, p.values, new)
            drop |= (counts == 0) & (p.counts > 0)
            replaced[p.name] = ListProperty(
                p.name, p.count_type_name, p.type_name, counts, _narrow(values, p.values)
            )
            continue
        keep = new >= 0
        rows = np.repeat(np.arange(element.count), p.counts)
        counts = np.bincount(rows[keep], minlength=element.count).astype(np.int64)
        drop |= (counts < p.counts) & (counts < 3)
        values = _narrow(new[keep], p.values)
        replaced[p.name] = ListProperty(p.name, p.count_type_name, p.type_name, counts, values)
    props = tuple(replaced.get(p.name, p) for p in element.properties)
    result = PlyElement(element.name, element.count, props)
    if raster or not drop.any():
        return result
    return result.take(np.flatnonzero(~drop))


def _refers_to_vertices(prop: Property) -> bool:
    if prop.values.dtype.kind not in "iu":
        return False
    if isinstance(prop, ListProperty):
        return prop.name in INDEX_LISTS
    return INDEX_SCALARS.fullmatch(prop.name) is not None


def _renumber(old: npt.NDArray[Any], new_of_old: Indices) -> Indices:
    """New index of each old one; -1 where the vertex is gone or never existed."""
    old = old.astype(np.int64)
    valid = (old >= 0) & (old < new_of_old.size)
    new = np.full(old.size, -1, np.int64)
    new[valid] = new_of_old[old[valid]]
    return new


def _narrow(values: Indices, like: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """``values`` in the dtype of ``like`` (-1 in an unsigned raster cell wraps, as written)."""
    return values.astype(like.dtype)


def _restrip(counts: Indices, old: npt.NDArray[Any], new: Indices) -> tuple[Indices, Indices]:
    """Triangle-strip lists after vertex deletion: ``(counts, values)`` of the new rows.

    Strip triangle ``t`` of a strip ``s0 s1 s2 ...`` is ``(s_t, s_t+1, s_t+2)``, its winding
    reversed for odd ``t``. A deleted vertex removes the three triangles that use it; the strip
    resumes after it, and when it resumes at an odd position of the old strip its first vertex
    is repeated, so that every surviving triangle keeps its orientation. Pieces shorter than 3
    vertices hold no triangle and are dropped; pieces of one row are joined by ``-1``.
    """
    n = new.size
    if n == 0:
        return counts.copy(), new
    row = np.repeat(np.arange(counts.size), counts)
    first_of_row = np.ones(n, np.bool_)
    first_of_row[1:] = row[1:] != row[:-1]
    # position of each entry in its old strip (old strips end at a negative marker)
    old_start = first_of_row | np.concatenate([[True], old[:-1] < 0])
    at = np.arange(n)
    old_pos = at - np.maximum.accumulate(np.where(old_start, at, 0))
    # the new pieces: runs of surviving vertices
    valid = new >= 0
    starts = valid & (first_of_row | np.concatenate([[True], ~valid[:-1]]))
    piece = np.cumsum(starts) - 1
    length = np.bincount(piece[valid], minlength=int(starts.sum()))
    kept = valid.copy()
    kept[valid] = length[piece[valid]] >= 3
    entries, entry_piece, entry_row = new[kept], piece[kept], row[kept]
    head = np.flatnonzero(np.diff(entry_piece, prepend=-1))  # first entry of each piece
    odd = old_pos[kept][head] % 2 == 1
    # a -1 before each piece that follows another piece of the same row, then the repeats
    joins = head[1:][entry_row[head[1:]] == entry_row[head[:-1]]]
    repeats = head[odd]
    inserted = np.concatenate([joins, repeats])
    values = np.insert(
        entries, inserted, np.concatenate([np.full(joins.size, -1), entries[repeats]])
    )
    rows_of_values = np.insert(entry_row, inserted, entry_row[inserted])
    return np.bincount(rows_of_values, minlength=counts.size).astype(np.int64), values
