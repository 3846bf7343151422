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

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt

from scanclean.core._plyparse import (
    BYTE_ORDER,
    CANONICAL_TYPES,
    ENCODINGS,
    PLY_TYPES,
    Encoding,
    ListProperty,
    PlyElement,
    Property,
    ScalarProperty,
    check_name,
    decode_ascii,
    decode_binary,
    dtype_of,
    parse_header,
    row_ramp,
    vertex_problem,
)
from scanclean.core._types import Indices, Points
from scanclean.core.errors import PlyFormatError

__all__ = [
    "Encoding",
    "ListProperty",
    "PlyCloud",
    "PlyElement",
    "ScalarProperty",
    "ply_bytes",
    "read_ply",
    "write_ply",
]

#: List properties that hold vertex indices and are re-indexed by :meth:`PlyCloud.take_vertices`.
INDEX_LISTS = ("vertex_indices", "vertex_index")
#: Elements whose rows are a raster and are never dropped by :meth:`PlyCloud.take_vertices`.
RASTER_ELEMENTS = ("range_grid",)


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
        _check_encoding(self.encoding)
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

    def points(self) -> Points:
        """``(n, 3) float64`` copy of the x, y, z values."""
        v = self._vertex
        return np.stack([_scalar(v, axis).values for axis in "xyz"], axis=1).astype(np.float64)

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

        Every list property called ``vertex_indices`` or ``vertex_index`` (integer typed) of
        another element is renumbered to the new vertex order; its entries that pointed at a
        vertex not kept (or at no vertex at all) are dropped. A row that lost an entry and now
        has fewer than 3 is dropped with all its properties (a face needs 3 corners), except in
        ``range_grid``, whose rows are the scanner's raster and are never dropped (a cell just
        becomes empty). Other elements are kept unchanged.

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
            e.take(idx) if e.name == "vertex" else _reindex(e, new_of_old) for e in self.elements
        )
        return replace(self, elements=elements)

    def with_points(self, points: Points) -> PlyCloud:
        """A copy with x, y, z replaced by ``points`` (``(n, 3)``), each kept in its dtype.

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
        for j, axis in enumerate("xyz"):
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
        return replace(self, encoding=_check_encoding(encoding))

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

    Raises
    ------
    PlyFormatError
        Any malformed input; ``line`` (header / ASCII), ``element``, ``row``, ``prop`` and
        ``offset`` (binary) say where. A file with zero vertices is not an error.
    OSError
        The path cannot be read.
    """
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
    elif isinstance(source, str | os.PathLike):
        data = Path(source).read_bytes()
    else:
        data = source.read()
    header = parse_header(data)
    decode = decode_ascii if header.encoding == "ascii" else decode_binary
    return PlyCloud(header.encoding, header.comments, header.obj_info, decode(data, header))


def write_ply(
    target: str | os.PathLike[str] | BinaryIO, cloud: PlyCloud, *, encoding: Encoding | None = None
) -> None:
    """Write ``cloud`` to a path or binary stream in ``encoding`` (default ``cloud.encoding``).

    Raises
    ------
    ValueError
        Unknown encoding. ``PlyFormatError`` if a list is longer than its count type allows.
    OSError
        The path cannot be written.
    """
    data = ply_bytes(cloud, encoding=encoding)
    if isinstance(target, str | os.PathLike):
        Path(target).write_bytes(data)
    else:
        target.write(data)


def ply_bytes(cloud: PlyCloud, *, encoding: Encoding | None = None) -> bytes:
    """The PLY file of ``cloud`` in ``encoding`` (default ``cloud.encoding``).

    Raises
    ------
    ValueError
        Unknown encoding. ``PlyFormatError`` if a list is longer than its count type allows.
    """
    enc = cloud.encoding if encoding is None else _check_encoding(encoding)
    lines = ["ply", f"format {enc} 1.0"]
    lines += [f"comment {c}" if c else "comment" for c in cloud.comments]
    lines += [f"obj_info {c}" if c else "obj_info" for c in cloud.obj_info]
    for e in cloud.elements:
        lines.append(f"element {e.name} {e.count}")
        for p in e.properties:
            if isinstance(p, ListProperty):
                _check_counts(e, p)
                lines.append(f"property list {p.count_type_name} {p.type_name} {p.name}")
            else:
                lines.append(f"property {p.type_name} {p.name}")
    head = ("\n".join(lines) + "\nend_header\n").encode("utf-8")
    if enc == "ascii":
        return head + "".join(_ascii_text(e) for e in cloud.elements).encode("ascii")
    return head + b"".join(_binary_bytes(e, BYTE_ORDER[enc]) for e in cloud.elements)


# ------------------------------------------------------------------------------------- helpers


def _check_encoding(encoding: str) -> Encoding:
    for known in ENCODINGS:
        if encoding == known:
            return known
    raise ValueError(f"unknown PLY encoding {encoding!r}; expected one of {ENCODINGS}")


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


def _reindex(element: PlyElement, new_of_old: Indices) -> PlyElement:
    """Renumber the vertex-index lists of ``element``; drop rows per :meth:`take_vertices`."""
    drop = np.zeros(element.count, np.bool_)
    props: list[Property] = []
    for p in element.properties:
        if not (
            isinstance(p, ListProperty) and p.name in INDEX_LISTS and p.values.dtype.kind in "iu"
        ):
            props.append(p)
            continue
        old = p.values.astype(np.int64)
        valid = (old >= 0) & (old < new_of_old.size)
        new = np.full(old.size, -1, np.int64)
        new[valid] = new_of_old[old[valid]]
        keep = new >= 0
        rows = np.repeat(np.arange(element.count), p.counts)
        counts = np.bincount(rows[keep], minlength=element.count).astype(np.int64)
        drop |= (counts < p.counts) & (counts < 3)
        values = new[keep].astype(p.values.dtype)
        props.append(ListProperty(p.name, p.count_type_name, p.type_name, counts, values))
    result = PlyElement(element.name, element.count, tuple(props))
    if element.name in RASTER_ELEMENTS or not drop.any():
        return result
    return result.take(np.flatnonzero(~drop))


def _check_counts(element: PlyElement, prop: ListProperty) -> None:
    limit = np.iinfo(dtype_of(prop.count_type_name)).max
    over = np.flatnonzero(prop.counts > limit)
    if over.size:
        raise PlyFormatError(
            f"a list of {prop.counts[over[0]]} entries does not fit count type "
            f"{prop.count_type_name}",
            element=element.name,
            row=int(over[0]),
            prop=prop.name,
        )


def _ascii_text(element: PlyElement) -> str:
    """The element's rows as text lines (vectorised: strings placed by computed positions)."""
    if not element.count or not element.properties:
        return ""
    widths = [
        p.counts + 1 if isinstance(p, ListProperty) else np.ones(element.count, np.int64)
        for p in element.properties
    ]
    row_len = np.sum(widths, axis=0)
    row_start = np.cumsum(row_len) - row_len
    tokens = np.empty(int(row_len.sum()), dtype=object)
    at = row_start.copy()
    for p, width in zip(element.properties, widths, strict=True):
        if isinstance(p, ListProperty):
            tokens[at] = _format(p.counts)
            tokens[np.repeat(at + 1, p.counts) + row_ramp(p.counts)] = _format(p.values)
        else:
            tokens[at] = _format(p.values)
        at += width
    separators = np.full(tokens.size, " ", dtype=object)
    separators[row_start + row_len - 1] = "\n"
    text = np.empty(2 * tokens.size, dtype=object)
    text[0::2], text[1::2] = tokens, separators
    return "".join(text.tolist())


def _format(values: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """Decimal strings (object array) that read back exactly; see the module notes."""
    if values.dtype.kind in "iu":
        strings = list(map(str, values.tolist()))
    elif values.dtype == np.float64:
        strings = list(map(repr, values.tolist()))
    else:
        with np.printoptions(legacy=False):
            strings = list(map(str, values))
        back = np.fromiter(map(float, strings), np.float64, count=len(strings)).astype(np.float32)
        for i in np.flatnonzero((back != values) & ~np.isnan(values)).tolist():
            strings[i] = f"{float(values[i]):.9g}"
    out = np.empty(len(strings), dtype=object)
    out[:] = strings
    return out


def _binary_bytes(element: PlyElement, order: str) -> bytes:
    """The element's rows packed in byte order ``order`` (``"<"`` or ``">"``)."""
    if all(isinstance(p, ScalarProperty) for p in element.properties):
        dt = np.dtype(
            [(f"s{j}", order + PLY_TYPES[p.type_name]) for j, p in enumerate(element.properties)]
        )
        table = np.empty(element.count, dt)
        for j, p in enumerate(element.properties):
            table[f"s{j}"] = p.values
        return table.tobytes()
    sizes = [
        dtype_of(p.count_type_name).itemsize + p.counts * dtype_of(p.type_name).itemsize
        if isinstance(p, ListProperty)
        else np.full(element.count, dtype_of(p.type_name).itemsize, np.int64)
        for p in element.properties
    ]
    row_size = np.sum(sizes, axis=0)
    buf = np.empty(int(row_size.sum()), np.uint8)
    at = np.cumsum(row_size) - row_size
    for p, size in zip(element.properties, sizes, strict=True):
        if isinstance(p, ListProperty):
            width = dtype_of(p.count_type_name).itemsize
            _scatter(buf, at, p.counts.astype(order + PLY_TYPES[p.count_type_name]))
            item = dtype_of(p.type_name).itemsize
            starts = np.repeat(at + width, p.counts) + row_ramp(p.counts) * item
            _scatter(buf, starts, p.values.astype(order + PLY_TYPES[p.type_name]))
        else:
            _scatter(buf, at, p.values.astype(order + PLY_TYPES[p.type_name]))
        at += size
    return buf.tobytes()


def _scatter(buf: npt.NDArray[np.uint8], starts: Indices, values: npt.NDArray[Any]) -> None:
    """Store ``values[i]``'s bytes at ``buf[starts[i]:]``."""
    raw = values.reshape(-1, 1).view(np.uint8)
    buf[starts[:, None] + np.arange(values.dtype.itemsize)] = raw
