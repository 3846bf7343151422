"""Read and write PLY point clouds without losing anything the file carried.

:func:`read_ply` returns a :class:`PlyCloud`: every element of the file (the vertex table and any
others, e.g. ``face`` or a scanner's ``range_grid``) with every property in file order and its
declared type, plus the comments and ``obj_info`` lines. :func:`write_ply` / :func:`ply_bytes`
write it back in any of the three encodings. Decoding lives in :mod:`core._plyparse`.

Notes
-----
* List properties are held as flat arrays: ``counts`` ``(n,) int64`` and ``values`` (all
  entries in row order, declared dtype); see :class:`core._plyparse.ListProperty`.
* ASCII output is deterministic: one row per line, values separated by one space, ``\\n`` line
  ends; integers in decimal; ``double`` as Python's shortest round-trip ``repr``; ``float`` as
  numpy's shortest round-trip float32 string (``str(np.float32)``), or ``%.9g`` where parsing
  that back through float64 would not give the same float32. Reading back is exact; NaN payloads
  are not kept in ASCII (binary keeps every bit).
* The header is written as ``ply``, ``format``, the comments, the ``obj_info`` lines, then the
  elements; comments that sat between element lines move to the top.
"""

from __future__ import annotations

import contextlib
import io
import mmap
import os
import stat
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt

from scanclean.core._plyascii import decode_ascii
from scanclean.core._plybinary import decode_binary
from scanclean.core._plyparse import (
    CANONICAL_TYPES,
    COLOR_NAMES,
    NORMAL_NAMES,
    PLY_TYPES,
    POSITION_NAMES,
    Buffer,
    Encoding,
    ListProperty,
    PlyElement,
    Property,
    ScalarProperty,
    check_counts,
    check_name,
    find_names,
    read_header,
    vertex_problem,
)
from scanclean.core._plyrefs import INDEX_LISTS, INDEX_SCALARS, RASTER_ELEMENTS, reindex
from scanclean.core._plywrite import PlyWriter, check_encoding, check_list_counts
from scanclean.core._types import Indices, Points

__all__ = [
    "INDEX_LISTS",
    "INDEX_SCALARS",
    "RASTER_ELEMENTS",
    "Encoding",
    "ListProperty",
    "PlyCloud",
    "PlyElement",
    "PlyWriter",
    "ScalarProperty",
    "ply_bytes",
    "read_ply",
    "write_ply",
]


@dataclass(frozen=True, eq=False)
class PlyCloud:
    """A PLY file in memory: a ``vertex`` element with scalar ``x y z``, and anything else.

    Parameters
    ----------
    encoding : {"ascii", "binary_little_endian", "binary_big_endian"}
        The encoding read (and written by default).
    comments, obj_info : tuple of str
        Header ``comment`` / ``obj_info`` texts, in file order, without the keyword.
    elements : tuple of PlyElement
        All elements in file order; exactly one is called ``"vertex"``.

    Raises
    ------
    ValueError
        Unknown encoding, a comment with a line break, no vertex element or no scalar x/y/z.
    """

    encoding: Encoding
    comments: tuple[str, ...]
    obj_info: tuple[str, ...]
    elements: tuple[PlyElement, ...]

    def __post_init__(self) -> None:
        check_encoding(self.encoding)
        for text in (*self.comments, *self.obj_info):
            if "\n" in text or "\r" in text:
                raise ValueError(f"header text {text!r} must not contain a line break")
        names = [e.name for e in self.elements]
        if len(set(names)) != len(names) or "vertex" not in names:
            raise ValueError(f"elements {names} must be unique and include 'vertex'")
        problem = vertex_problem(
            [(p.name, isinstance(p, ListProperty)) for p in self._vertex.properties]
        )
        if problem is not None:
            raise ValueError(problem[0])

    @property
    def _vertex(self) -> PlyElement:
        return next(e for e in self.elements if e.name == "vertex")

    @property
    def vertex_count(self) -> int:
        """Number of vertices (rows of the vertex element)."""
        return self._vertex.count

    @property
    def vertex_property_names(self) -> tuple[str, ...]:
        """Names of the vertex properties, in file order."""
        return tuple(p.name for p in self._vertex.properties)

    def element(self, name: str) -> PlyElement:
        """The element called ``name`` (``KeyError`` if absent)."""
        for e in self.elements:
            if e.name == name:
                return e
        raise KeyError(f"no element {name!r}; the file has {[e.name for e in self.elements]}")

    @property
    def position_names(self) -> tuple[str, str, str]:
        """The coordinate properties: ``("x", "y", "z")`` or a synonym (``X Y Z``)."""
        names = find_names(self.vertex_property_names, POSITION_NAMES)
        assert names is not None  # checked at construction
        return names

    @property
    def normal_names(self) -> tuple[str, str, str] | None:
        """The normal properties (``nx ny nz``, ``normal_x ...``, ``NX ...``), if scalar."""
        return self._scalar_triple(NORMAL_NAMES)

    @property
    def color_names(self) -> tuple[str, str, str] | None:
        """The colour properties (``red green blue``, ``diffuse_red ...``, ``r g b``)."""
        return self._scalar_triple(COLOR_NAMES)

    def points(self) -> Points:
        """``(n, 3) float64`` copy of the coordinates (see :attr:`position_names`)."""
        return self._stack(self.position_names).astype(np.float64)

    def normals(self) -> Points | None:
        """``(n, 3) float64`` copy of the input's normals (:attr:`normal_names`), or ``None``."""
        names = self.normal_names
        return None if names is None else self._stack(names).astype(np.float64)

    def colors(self) -> npt.NDArray[Any] | None:
        """``(n, 3)`` copy of the colours (:attr:`color_names`) in their dtype, or ``None``."""
        names = self.color_names
        return None if names is None else self._stack(names)

    def _stack(self, names: tuple[str, str, str]) -> npt.NDArray[Any]:
        return np.stack([_scalar(self._vertex, name).values for name in names], axis=1)

    def _scalar_triple(
        self, spellings: Sequence[tuple[str, str, str]]
    ) -> tuple[str, str, str] | None:
        scalars = [p.name for p in self._vertex.properties if isinstance(p, ScalarProperty)]
        return find_names(scalars, spellings)

    def vertex_property(self, name: str) -> npt.NDArray[Any]:
        """``(n,)`` copy of scalar vertex property ``name`` in its declared dtype.

        Raises
        ------
        KeyError
            No such property. ``TypeError`` if it is a list property.
        """
        return _scalar(self._vertex, name).values.copy()

    def take_vertices(self, indices: Indices) -> PlyCloud:
        """Keep the vertices ``indices`` (``(m,)`` distinct ints in ``[0, n)``), in that order.

        Every other element's integer properties that refer to vertices are renumbered to the
        new vertex order (:mod:`core._plyrefs`):

        * lists called :data:`INDEX_LISTS` (faces, range grids): entries that pointed at a
          vertex not kept (or at no vertex at all) are dropped, and a row that lost an entry and
          now has fewer than 3 is dropped with all its properties (a face needs 3 corners);
        * ``tristrips`` lists: strips are cut at deleted vertices, keeping every surviving
          triangle with its winding;
        * scalars matching :data:`INDEX_SCALARS` (the spec's ``edge`` with ``vertex1
          vertex2``): a row whose vertex is gone (or was never valid) is dropped.

        ``range_grid`` rows are the scanner's raster and are never dropped (a cell just becomes
        empty; a scalar reference becomes -1). Elements without such properties are unchanged.

        Raises
        ------
        ValueError
            ``indices`` not 1-D integers, or repeated. ``IndexError`` if out of range.
        """
        idx = np.asarray(indices)
        if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
            raise ValueError(f"indices must be a 1-D integer array, got {idx.dtype} {idx.shape}")
        idx = idx.astype(np.int64)
        n = self.vertex_count
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"vertex indices must lie in [0, {n}), got [{idx.min()}, {idx.max()}]")
        new_of_old = np.full(n, -1, np.int64)
        new_of_old[idx] = np.arange(idx.size)
        if np.count_nonzero(new_of_old >= 0) != idx.size:
            raise ValueError("vertex indices must not repeat")
        elements = tuple(
            e.take(idx) if e.name == "vertex" else reindex(e, new_of_old) for e in self.elements
        )
        return replace(self, elements=elements)

    def with_points(self, points: Points) -> PlyCloud:
        """A copy with the coordinates replaced by ``points`` (``(n, 3)``), each kept in its dtype.

        float32 coordinates stay float32 (values rounded), float64 stay float64; integer-typed
        coordinates become ``double`` rather than lose the new values.

        Raises
        ------
        ValueError
            ``points`` is not ``(n, 3)`` for this cloud's ``n``.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape != (self.vertex_count, 3):
            raise ValueError(f"points must have shape ({self.vertex_count}, 3), got {pts.shape}")
        new: dict[str, npt.NDArray[Any]] = {}
        for j, axis in enumerate(self.position_names):
            dt = _scalar(self._vertex, axis).values.dtype
            new[axis] = pts[:, j].astype(dt if dt.kind == "f" else np.float64)
        return self.with_vertex_properties(new)

    def with_vertex_properties(self, props: Mapping[str, npt.ArrayLike]) -> PlyCloud:
        """A copy with scalar vertex properties replaced (in place) or appended (in order).

        Each array's dtype picks the PLY type: int8/uint8/int16/uint16/int32/uint32/float32/
        float64 map to char/uchar/short/ushort/int/uint/float/double; bool becomes uchar;
        int64/uint64 become int/uint when the values fit. A replaced property keeps its type
        spelling when the dtype is unchanged.

        Raises
        ------
        ValueError
            An array that is not ``(n,)``, a bad name, or int64 values beyond int32/uint32.
        TypeError
            A dtype with no PLY type (complex, strings, objects, float16 ...).
        """
        vertex = self._vertex
        columns = list(vertex.properties)
        for name, values in props.items():
            check_name(name, "property")
            prop = _new_scalar(name, np.asarray(values), vertex.count, vertex.property(name))
            where = [i for i, p in enumerate(columns) if p.name == name]
            if where:
                columns[where[0]] = prop
            else:
                columns.append(prop)
        new_vertex = PlyElement("vertex", vertex.count, tuple(columns))
        return replace(
            self, elements=tuple(new_vertex if e is vertex else e for e in self.elements)
        )

    def with_encoding(self, encoding: Encoding) -> PlyCloud:
        """A copy that :func:`write_ply` writes in ``encoding`` by default."""
        return replace(self, encoding=check_encoding(encoding))

    @classmethod
    def from_points(
        cls,
        points: Points,
        *,
        encoding: Encoding = "binary_little_endian",
        comments: Sequence[str] = (),
    ) -> PlyCloud:
        """A cloud of one vertex element with ``double`` x, y, z from ``(n, 3)`` ``points``."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (n, 3), got {pts.shape}")
        props = tuple(ScalarProperty(a, "double", pts[:, j].copy()) for j, a in enumerate("xyz"))
        return cls(encoding, tuple(comments), (), (PlyElement("vertex", len(pts), props),))


def read_ply(source: str | os.PathLike[str] | bytes | BinaryIO) -> PlyCloud:
    """Read a PLY file (a path, its bytes, or a binary stream).

    A path is memory-mapped, not read whole: binary rows are copied from the mapping chunk by
    chunk and ASCII text is parsed in bounded chunks, and each chunk's pages are released once
    decoded, so reading costs about the decoded arrays (≤ the file size for binary) plus a few
    MiB. The file must not be truncated while it is read (a mapped read past its new end is a
    ``SIGBUS``); replacing it (``os.replace``) is safe.

    Raises
    ------
    PlyFormatError
        Any malformed input; ``line`` (header / ASCII), ``element``, ``row``, ``prop`` and
        ``offset`` (binary) say where. A file with zero vertices is not an error.
    OSError
        The path cannot be read.
    """
    if isinstance(source, str | os.PathLike):
        with _mapped(Path(source)) as data:
            return _decode(data)
    if isinstance(source, bytes):
        return _decode(source)
    if isinstance(source, bytearray | memoryview):
        return _decode(bytes(source))
    return _decode(source.read())


@contextmanager
def _mapped(path: Path) -> Iterator[Buffer]:
    """The file at ``path`` as a read-only mapping; a pipe or device (or an empty file, which
    cannot be mapped) is read whole instead."""
    with path.open("rb") as f:
        info = os.fstat(f.fileno())
        if not stat.S_ISREG(info.st_mode) or info.st_size == 0:
            yield f.read()
            return
        data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            yield data
        finally:
            # A traceback may still hold a view of the mapping: then it goes with the view.
            with contextlib.suppress(BufferError):
                data.close()


def _decode(data: Buffer) -> PlyCloud:
    header = read_header(data)
    check_counts(header, len(data))
    decode = decode_ascii if header.encoding == "ascii" else decode_binary
    return PlyCloud(header.encoding, header.comments, header.obj_info, decode(data, header))


def write_ply(
    target: str | os.PathLike[str] | BinaryIO, cloud: PlyCloud, *, encoding: Encoding | None = None
) -> None:
    """Write ``cloud`` to a path or binary stream in ``encoding`` (default ``cloud.encoding``).

    The rows are encoded and written in chunks (:class:`PlyWriter`), never as one big buffer.

    Raises
    ------
    ValueError
        Unknown encoding. ``PlyFormatError`` if a list is longer than its count type allows
        (checked before anything is written).
    OSError
        The path cannot be written.
    """
    for e in cloud.elements:
        for p in e.properties:
            if isinstance(p, ListProperty):
                check_list_counts(e, p)
    with PlyWriter(target, cloud, encoding=encoding) as writer:
        for e in cloud.elements:
            if e.count and e.properties:
                writer.write(e)


def ply_bytes(cloud: PlyCloud, *, encoding: Encoding | None = None) -> bytes:
    """The PLY file of ``cloud`` in ``encoding`` (default ``cloud.encoding``).

    Raises
    ------
    ValueError
        Unknown encoding. ``PlyFormatError`` if a list is longer than its count type allows.
    """
    buffer = io.BytesIO()
    write_ply(buffer, cloud, encoding=encoding)
    return buffer.getvalue()


# ------------------------------------------------------------------------------------- helpers


def _scalar(element: PlyElement, name: str) -> ScalarProperty:
    prop = element.property(name)
    if prop is None:
        raise KeyError(f"no vertex property {name!r}; have {[p.name for p in element.properties]}")
    if not isinstance(prop, ScalarProperty):
        raise TypeError(f"vertex property {name!r} is a list property")
    return prop


def _new_scalar(
    name: str, values: npt.NDArray[Any], n: int, old: Property | None
) -> ScalarProperty:
    """``values`` as a scalar property, choosing its PLY type from the dtype."""
    if values.shape != (n,):
        raise ValueError(f"property {name!r} must have shape ({n},), got {values.shape}")
    if values.dtype == np.bool_:
        values = values.astype(np.uint8)
    elif values.dtype.kind in "iu" and values.dtype.itemsize == 8:
        narrow = np.dtype(np.int32 if values.dtype.kind == "i" else np.uint32)
        info = np.iinfo(narrow)
        if values.size and (values.min() < info.min or values.max() > info.max):
            raise ValueError(f"property {name!r}: int64 values do not fit PLY {narrow}")
        values = values.astype(narrow)
    code = values.dtype.str[1:]
    if code not in CANONICAL_TYPES:
        raise TypeError(f"property {name!r}: dtype {values.dtype} has no PLY type")
    type_name = CANONICAL_TYPES[code]
    if old is not None and PLY_TYPES[old.type_name] == code and isinstance(old, ScalarProperty):
        type_name = old.type_name
    return ScalarProperty(name, type_name, values.astype(values.dtype.newbyteorder("=")))
