"""PLY wire format, reading side: the type table, the in-memory elements and the header.

The public face is :mod:`core.plyio`. This module parses headers and defines
:class:`PlyElement`; the bodies are decoded by :mod:`core._plyascii` (a stream of bounded chunks)
and :mod:`core._plybinary` (structured views of a memory-mapped file).

List properties are held as two flat arrays, ``counts`` (one ``int64`` per row) and ``values``
(all entries of all rows, concatenated in row order, in the declared value dtype). Row ``i``'s
entries are ``values[offsets[i]:offsets[i + 1]]`` with ``offsets = [0, *cumsum(counts)]``.

Ambiguities of the format and the reading chosen here:

* **ASCII rows are lines.** Each row of each element is one line of text (as in the reference
  ``ply.c`` and in plyfile); blank lines are skipped. A row spread over several lines, or several
  rows on one line, is an error naming the line.
* **ASCII numbers** are parsed as float64 (Python's correctly rounded ``float``), then converted to
  the declared type: integers must be integral and in range, ``float`` values must not overflow
  float32 (an out-of-range token is an error, never a silent ``inf`` or wrap-around).
* **Trailing data** after the last element is an error: ASCII tokens, or binary bytes other
  than whitespace (a final newline after a binary body is accepted, as plyfile and Open3D do).
* **Row counts** must fit the file: each row of an element with properties takes at least its
  fixed-size bytes (binary) or two characters (ASCII), and an element without properties may not
  declare more rows than the file has bytes. An absurd count is a format error before anything
  is allocated.
* **Header**: ``comment`` / ``obj_info`` text is kept verbatim after the keyword and one space;
  ``format`` may appear anywhere before ``end_header`` but only once; only version ``1.0``;
  blank header lines are ignored; element and property names must be unique.
* **Zero rows** (``element vertex 0``) are valid.
"""

from __future__ import annotations

import mmap
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeAlias

import numpy as np
import numpy.typing as npt

from scanclean.core._types import Indices
from scanclean.core.errors import PlyFormatError, shorten

Encoding = Literal["ascii", "binary_little_endian", "binary_big_endian"]
ENCODINGS: tuple[Encoding, ...] = ("ascii", "binary_little_endian", "binary_big_endian")
BYTE_ORDER = {"binary_little_endian": "<", "binary_big_endian": ">"}

#: PLY type name (classic and sized spellings) -> numpy type code.
PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
#: numpy type code -> the PLY type name written for new properties (the classic spelling).
CANONICAL_TYPES: dict[str, str] = {
    "i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
    "i4": "int", "u4": "uint", "f4": "float", "f8": "double",
}  # fmt: skip
WHITESPACE = np.zeros(256, dtype=np.bool_)
WHITESPACE[list(b" \t\n\r\x0b\x0c")] = True  # exactly the bytes ``bytes.split()`` splits on

#: Spellings of the vertex triples scanclean reads, preferred first (x y z are required).
POSITION_NAMES = (("x", "y", "z"), ("X", "Y", "Z"))
NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"), ("NX", "NY", "NZ"))
COLOR_NAMES = (
    ("red", "green", "blue"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ("r", "g", "b"),
)

#: A whole file in memory or mapped: anything ``np.frombuffer``, ``len``, slicing and ``rfind``
#: work on.
Buffer: TypeAlias = bytes | mmap.mmap
#: Bytes decoded per step of a body (bounds the decoders' temporary memory).
CHUNK_BYTES = 1 << 21
_PAGE = mmap.PAGESIZE


def release(data: Buffer, start: int, end: int) -> None:
    """Drop the pages of ``data[start:end]`` from this process if ``data`` is a mapped file.

    Pages of a read-only file mapping count in the process's RSS once touched; after a chunk
    has been decoded they are not needed again (the page cache keeps them for the system).
    """
    if isinstance(data, mmap.mmap) and end > start:
        first = start - start % _PAGE
        data.madvise(mmap.MADV_DONTNEED, first, end - first)


def dtype_of(type_name: str) -> np.dtype[Any]:
    """Native-order numpy dtype of a PLY type name (``"float"`` -> ``float32``)."""
    return np.dtype(PLY_TYPES[type_name])


def check_name(name: str, what: str) -> None:
    """Raise ``ValueError`` unless ``name`` is usable as one header token."""
    if not valid_name(name):
        raise ValueError(f"{what} name {name!r} must be one printable token without whitespace")


def valid_name(name: str) -> bool:
    """Whether ``name`` can stand as one header token."""
    return bool(name) and name.split() == [name] and name.isprintable()


@dataclass(frozen=True, eq=False)
class ScalarProperty:
    """One scalar column of an element.

    Parameters
    ----------
    name : str
        Property name (one header token).
    type_name : str
        PLY type as spelled in the header (``"float"``, ``"uint8"`` ...).
    values : (n,) ndarray
        One value per row, in the native-order dtype of ``type_name``; stored read-only.
    """

    name: str
    type_name: str
    values: npt.NDArray[Any]

    def __post_init__(self) -> None:
        check_name(self.name, "property")
        if self.type_name not in PLY_TYPES or self.values.dtype != dtype_of(self.type_name):
            raise ValueError(
                f"property {self.name!r}: dtype {self.values.dtype} != {self.type_name}"
            )
        if self.values.ndim != 1:
            raise ValueError(f"property {self.name!r}: values must be 1-D")
        _freeze(self, "values")


@dataclass(frozen=True, eq=False)
class ListProperty:
    """One list column of an element, as flat arrays.

    Parameters
    ----------
    name : str
        Property name (``"vertex_indices"`` ...).
    count_type_name, type_name : str
        PLY types of the per-row count and of the entries, as spelled in the header.
    counts : (n,) int64 ndarray
        Number of entries of each row (non-negative).
    values : (counts.sum(),) ndarray
        All entries, row after row, in the native-order dtype of ``type_name``; row ``i`` is
        ``values[offsets[i]:offsets[i + 1]]``. Both arrays are stored read-only.
    """

    name: str
    count_type_name: str
    type_name: str
    counts: Indices
    values: npt.NDArray[Any]

    def __post_init__(self) -> None:
        check_name(self.name, "property")
        if self.count_type_name not in PLY_TYPES or self.type_name not in PLY_TYPES:
            raise ValueError(f"list property {self.name!r}: unknown type")
        if self.values.dtype != dtype_of(self.type_name) or self.counts.dtype != np.int64:
            raise ValueError(f"list property {self.name!r}: wrong dtype")
        if self.counts.ndim != 1 or self.values.ndim != 1 or self.counts.sum() != self.values.size:
            raise ValueError(f"list property {self.name!r}: counts do not match the values")
        if self.counts.size and self.counts.min() < 0:
            raise ValueError(f"list property {self.name!r}: negative counts")
        _freeze(self, "counts")
        _freeze(self, "values")

    @property
    def offsets(self) -> Indices:
        """``(n + 1,) int64`` start of each row's entries in ``values``, then the total."""
        return np.concatenate([np.zeros(1, np.int64), np.cumsum(self.counts)])


Property: TypeAlias = ScalarProperty | ListProperty


@dataclass(frozen=True, eq=False)
class PlyElement:
    """A named table of rows.

    Parameters
    ----------
    name : str
        Element name (``"vertex"``, ``"face"``, ``"range_grid"`` ...).
    count : int
        Number of rows.
    properties : tuple of ScalarProperty or ListProperty
        The columns in file order, each with ``count`` rows.
    """

    name: str
    count: int
    properties: tuple[Property, ...]

    def __post_init__(self) -> None:
        check_name(self.name, "element")
        names = [p.name for p in self.properties]
        if len(set(names)) != len(names):
            raise ValueError(f"element {self.name!r}: duplicate property names {names}")
        for p in self.properties:
            if (p.values if isinstance(p, ScalarProperty) else p.counts).size != self.count:
                raise ValueError(f"element {self.name!r}: property {p.name!r} has the wrong length")

    def property(self, name: str) -> Property | None:
        """The property called ``name``, or ``None``."""
        return next((p for p in self.properties if p.name == name), None)

    def take(self, rows: Indices) -> PlyElement:
        """Keep the rows ``rows`` (``(m,) int64``, in that order) of every property."""
        return PlyElement(
            self.name, int(rows.size), tuple(take_rows(p, rows) for p in self.properties)
        )


def take_rows(prop: Property, rows: Indices) -> Property:
    """``prop`` restricted to ``rows`` (list rows keep their entries)."""
    if isinstance(prop, ScalarProperty):
        return ScalarProperty(prop.name, prop.type_name, prop.values[rows])
    counts = prop.counts[rows]
    starts = np.repeat(prop.offsets[:-1][rows], counts)
    flat = starts + row_ramp(counts)
    return ListProperty(prop.name, prop.count_type_name, prop.type_name, counts, prop.values[flat])


def row_ramp(counts: Indices) -> Indices:
    """``[0..c0-1, 0..c1-1, ...]``: each entry's position inside its row."""
    ends = np.cumsum(counts)
    return np.arange(int(ends[-1]) if ends.size else 0, dtype=np.int64) - np.repeat(
        ends - counts, counts
    )


def _freeze(obj: object, field: str) -> None:
    view = getattr(obj, field).view()
    view.flags.writeable = False
    object.__setattr__(obj, field, view)


def find_names(
    names: Collection[str], spellings: Sequence[tuple[str, str, str]]
) -> tuple[str, str, str] | None:
    """The first spelling of a triple (e.g. :data:`NORMAL_NAMES`) all of whose names are in
    ``names``, or ``None``."""
    return next((s for s in spellings if all(name in names for name in s)), None)


def vertex_problem(props: Sequence[tuple[str, bool]]) -> tuple[str, str] | None:
    """Why a vertex element with these ``(name, is_list)`` properties is unusable, or ``None``.

    It needs scalar coordinates under one of the :data:`POSITION_NAMES` spellings. Returns
    ``(message, property name)``.
    """
    kinds = dict(props)
    spelling = find_names(kinds, POSITION_NAMES) or POSITION_NAMES[0]
    for axis in spelling:
        if axis not in kinds:
            return f"the vertex element has no '{axis}' property", axis
        if kinds[axis]:
            return f"vertex property '{axis}' is a list; coordinates must be scalars", axis
    return None


# ------------------------------------------------------------------------------------- header


@dataclass(frozen=True)
class PropSpec:
    """A ``property`` header line; ``count_type`` is ``None`` for scalars."""

    name: str
    type_name: str
    count_type: str | None
    line: int


@dataclass(frozen=True)
class ElementSpec:
    """An ``element`` header line with its properties."""

    name: str
    count: int
    props: tuple[PropSpec, ...]
    line: int


@dataclass(frozen=True)
class Header:
    """A parsed header; ``body_offset`` is the first body byte, ``n_lines`` the header's lines."""

    encoding: Encoding
    comments: tuple[str, ...]
    obj_info: tuple[str, ...]
    elements: tuple[ElementSpec, ...]
    body_offset: int
    n_lines: int


def parse_header(data: bytes) -> Header:
    """Parse the header at the start of ``data`` and check the vertex element.

    ``data`` may be the whole file or any prefix of it that holds the whole header.

    Raises
    ------
    PlyFormatError
        Bad magic, bad or missing ``format``, unknown type, malformed ``element`` / ``property``
        line, unknown keyword, missing ``end_header``, no vertex element or no scalar x/y/z.
    """
    header = _parse_header(data, partial=False)
    assert header is not None  # only a partial parse stops short
    return header


def read_header(data: Buffer) -> Header:
    """:func:`parse_header` of a whole file (bytes or mapped) without copying more than its
    header: prefixes of 64 KiB, 256 KiB ... are tried until one holds the ``end_header`` line.

    Raises
    ------
    PlyFormatError
        As :func:`parse_header`.
    """
    size = 1 << 16
    while size < len(data):
        cut = data.rfind(b"\n", 0, size) + 1
        header = _parse_header(bytes(data[:cut]), partial=True) if cut else None
        if header is not None:
            return header
        size *= 4
    return parse_header(bytes(data[:]))


def _parse_header(data: bytes, *, partial: bool) -> Header | None:
    """The header; with ``partial``, ``None`` when ``data`` ends before ``end_header``."""
    if not (data.startswith((b"ply\n", b"ply\r\n")) or data.rstrip(b"\r") == b"ply"):
        raise PlyFormatError("not a PLY file: the first line must be 'ply'", line=1)
    encoding: Encoding | None = None
    comments: list[str] = []
    obj_info: list[str] = []
    elements: list[tuple[str, int, list[PropSpec], int]] = []
    # The names so far, kept as lines are read: matching each new name against the list would
    # make a header of n elements (or of one element with n properties) cost O(n²), a cheap
    # denial of service on the service, which parses every upload's header.
    element_names: set[str] = set()
    prop_names: set[str] = set()  # of the last element
    pos, lineno = data.find(b"\n") + 1 or len(data), 1
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            if partial:
                return None
            if pos >= len(data):
                raise PlyFormatError("the header has no 'end_header' line", line=lineno)
            end = len(data)
        raw, pos, lineno = data[pos:end].rstrip(b"\r"), min(end + 1, len(data)), lineno + 1
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise PlyFormatError("header line is not UTF-8 text", line=lineno) from None
        if "\r" in text:
            raise PlyFormatError("stray carriage return in a header line", line=lineno)
        words = text.split()
        keyword = words[0] if words else ""
        if keyword in ("comment", "obj_info"):
            rest = text.lstrip()[len(keyword) :]
            (comments if keyword == "comment" else obj_info).append(rest[1:] if rest else rest)
        elif keyword == "format":
            if encoding is not None:
                raise PlyFormatError("duplicate 'format' line", line=lineno)
            encoding = _parse_format(words, lineno)
        elif keyword == "element":
            elements.append(_parse_element(words, lineno, element_names))
            element_names.add(elements[-1][0])
            prop_names = set()
        elif keyword == "property":
            if not elements:
                raise PlyFormatError("'property' line before any 'element' line", line=lineno)
            prop = _parse_property(words, lineno, elements[-1][0], prop_names)
            elements[-1][2].append(prop)
            prop_names.add(prop.name)
        elif keyword == "end_header":
            break
        elif keyword and b"end_header" not in data:
            if partial:
                return None
            raise PlyFormatError("the header has no 'end_header' line", line=lineno)
        elif keyword:
            raise PlyFormatError(f"unknown header keyword '{shorten(keyword)}'", line=lineno)
    if encoding is None:
        raise PlyFormatError("the header has no 'format' line", line=lineno)
    specs = tuple(ElementSpec(n, c, tuple(p), ln) for n, c, p, ln in elements)
    _check_vertex_spec(specs, lineno)
    return Header(encoding, tuple(comments), tuple(obj_info), specs, pos, lineno)


def _parse_format(words: list[str], lineno: int) -> Encoding:
    if len(words) != 3:
        raise PlyFormatError(
            "malformed 'format' line: expected 'format <encoding> 1.0'", line=lineno
        )
    if words[1] not in ENCODINGS:
        known = ", ".join(ENCODINGS)
        raise PlyFormatError(
            f"unknown format '{shorten(words[1])}' (expected {known})", line=lineno
        )
    if words[2] != "1.0":
        raise PlyFormatError(
            f"unsupported PLY version '{shorten(words[2])}' (only 1.0)", line=lineno
        )
    encoding: Encoding = words[1]
    return encoding


def _parse_element(
    words: list[str], lineno: int, seen: set[str]
) -> tuple[str, int, list[PropSpec], int]:
    """An ``element`` line; ``seen`` holds the names of the elements before it."""
    if len(words) != 3:
        raise PlyFormatError(
            "malformed 'element' line: expected 'element <name> <count>'", line=lineno
        )
    if not (words[2].isascii() and words[2].isdigit()):
        raise PlyFormatError(
            f"element count must be a non-negative integer, got '{shorten(words[2])}'",
            line=lineno,
            element=words[1],
        )
    if not valid_name(words[1]):
        raise PlyFormatError(f"bad element name '{shorten(words[1])}'", line=lineno)
    if words[1] in seen:
        raise PlyFormatError(
            f"duplicate element '{shorten(words[1])}'", line=lineno, element=words[1]
        )
    return words[1], int(words[2]), [], lineno


def _parse_property(words: list[str], lineno: int, element: str, seen: set[str]) -> PropSpec:
    """A ``property`` line of ``element``; ``seen`` holds the names of its properties before
    it."""
    if len(words) == 5 and words[1] == "list":
        types, count_type = words[2:4], words[2]
    elif len(words) == 3 and words[1] != "list":
        types, count_type = words[1:2], None
    else:
        raise PlyFormatError(
            "malformed 'property' line: expected 'property <type> <name>' or "
            "'property list <count type> <value type> <name>'",
            line=lineno,
            element=element,
        )
    name = words[-1]
    if not valid_name(name):
        raise PlyFormatError(f"bad property name '{shorten(name)}'", line=lineno, element=element)
    for t in types:
        if t not in PLY_TYPES:
            raise PlyFormatError(
                f"unknown property type '{shorten(t)}'", line=lineno, element=element, prop=name
            )
    if count_type is not None and dtype_of(count_type).kind == "f":
        raise PlyFormatError(
            f"list count type must be an integer type, got '{count_type}'",
            line=lineno,
            element=element,
            prop=name,
        )
    if name in seen:
        raise PlyFormatError(
            f"duplicate property '{shorten(name)}'", line=lineno, element=element, prop=name
        )
    return PropSpec(name, words[-2], count_type, lineno)


def _check_vertex_spec(specs: tuple[ElementSpec, ...], lineno: int) -> None:
    vertex = next((e for e in specs if e.name == "vertex"), None)
    if vertex is None:
        raise PlyFormatError("the header declares no 'vertex' element", line=lineno)
    problem = vertex_problem([(p.name, p.count_type is not None) for p in vertex.props])
    if problem is not None:
        line = next((p.line for p in vertex.props if p.name == problem[1]), vertex.line)
        raise PlyFormatError(problem[0], element="vertex", prop=problem[1], line=line)


def check_counts(header: Header, size: int) -> None:
    """Refuse row counts that the file of ``size`` bytes cannot hold, before any allocation.

    An element without properties takes no bytes, so any count would fit: more rows than the
    file has bytes is refused as absurd. In ASCII a row takes at least two characters (a value
    and a line end). Binary rows are checked exactly by the decoder, which names the row, the
    property and the offset where the data ends.

    Raises
    ------
    PlyFormatError
        Naming the element, its declared count and what the file can hold.
    """
    body = size - header.body_offset
    need = 0
    for spec in header.elements:
        if not spec.props and spec.count > size:
            raise PlyFormatError(
                f"element '{shorten(spec.name)}' declares {spec.count} rows of no properties, "
                f"more than the file's {size} bytes",
                element=spec.name, line=spec.line,
            )  # fmt: skip
        if spec.props and header.encoding == "ascii":
            need += 2 * spec.count
            if need > body + 1:  # the last line may lack its line end
                raise PlyFormatError(
                    f"element '{shorten(spec.name)}' declares {spec.count} rows; the "
                    f"{body}-byte body cannot hold them (a row takes at least 2 bytes)",
                    element=spec.name, line=spec.line,
                )  # fmt: skip
