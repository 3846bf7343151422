"""PLY wire format, reading side: the type table, the in-memory elements, header and body decoding.

The public face is :mod:`core.plyio`; this module turns bytes into :class:`PlyElement` objects.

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
* **Trailing data** after the last element (ASCII tokens or binary bytes) is an error.
* **Header**: ``comment`` / ``obj_info`` text is kept verbatim after the keyword and one space;
  ``format`` may appear anywhere before ``end_header`` but only once; only version ``1.0``;
  blank header lines are ignored; element and property names must be unique.
* **Zero rows** (``element vertex 0``) are valid.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeAlias

import numpy as np
import numpy.typing as npt

from scanclean.core._types import Indices
from scanclean.core.errors import PlyFormatError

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
_WHITESPACE = np.zeros(256, dtype=np.bool_)
_WHITESPACE[list(b" \t\n\r\x0b\x0c")] = True  # exactly the bytes ``bytes.split()`` splits on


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


def vertex_problem(props: Sequence[tuple[str, bool]]) -> tuple[str, str] | None:
    """Why a vertex element with these ``(name, is_list)`` properties is unusable, or ``None``.

    Returns ``(message, property name)``.
    """
    kinds = dict(props)
    for axis in ("x", "y", "z"):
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

    Raises
    ------
    PlyFormatError
        Bad magic, bad or missing ``format``, unknown type, malformed ``element`` / ``property``
        line, unknown keyword, missing ``end_header``, no vertex element or no scalar x/y/z.
    """
    if not (data.startswith((b"ply\n", b"ply\r\n")) or data.rstrip(b"\r") == b"ply"):
        raise PlyFormatError("not a PLY file: the first line must be 'ply'", line=1)
    encoding: Encoding | None = None
    comments: list[str] = []
    obj_info: list[str] = []
    elements: list[tuple[str, int, list[PropSpec], int]] = []
    pos, lineno = data.find(b"\n") + 1 or len(data), 1
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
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
            elements.append(_parse_element(words, lineno, {e[0] for e in elements}))
        elif keyword == "property":
            if not elements:
                raise PlyFormatError("'property' line before any 'element' line", line=lineno)
            elements[-1][2].append(_parse_property(words, lineno, elements[-1]))
        elif keyword == "end_header":
            break
        elif keyword and b"end_header" not in data:
            raise PlyFormatError("the header has no 'end_header' line", line=lineno)
        elif keyword:
            raise PlyFormatError(f"unknown header keyword '{keyword}'", line=lineno)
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
        raise PlyFormatError(f"unknown format '{words[1]}' (expected {known})", line=lineno)
    if words[2] != "1.0":
        raise PlyFormatError(f"unsupported PLY version '{words[2]}' (only 1.0)", line=lineno)
    encoding: Encoding = words[1]
    return encoding


def _parse_element(
    words: list[str], lineno: int, seen: set[str]
) -> tuple[str, int, list[PropSpec], int]:
    if len(words) != 3:
        raise PlyFormatError(
            "malformed 'element' line: expected 'element <name> <count>'", line=lineno
        )
    if not (words[2].isascii() and words[2].isdigit()):
        raise PlyFormatError(
            f"element count must be a non-negative integer, got '{words[2]}'",
            line=lineno,
            element=words[1],
        )
    if not valid_name(words[1]):
        raise PlyFormatError(f"bad element name '{words[1]}'", line=lineno)
    if words[1] in seen:
        raise PlyFormatError(f"duplicate element '{words[1]}'", line=lineno, element=words[1])
    return words[1], int(words[2]), [], lineno


def _parse_property(
    words: list[str], lineno: int, element: tuple[str, int, list[PropSpec], int]
) -> PropSpec:
    if len(words) == 5 and words[1] == "list":
        types, count_type = words[2:4], words[2]
    elif len(words) == 3 and words[1] != "list":
        types, count_type = words[1:2], None
    else:
        raise PlyFormatError(
            "malformed 'property' line: expected 'property <type> <name>' or "
            "'property list <count type> <value type> <name>'",
            line=lineno,
            element=element[0],
        )
    name = words[-1]
    if not valid_name(name):
        raise PlyFormatError(f"bad property name '{name}'", line=lineno, element=element[0])
    for t in types:
        if t not in PLY_TYPES:
            raise PlyFormatError(
                f"unknown property type '{t}'", line=lineno, element=element[0], prop=name
            )
    if count_type is not None and dtype_of(count_type).kind == "f":
        raise PlyFormatError(
            f"list count type must be an integer type, got '{count_type}'",
            line=lineno,
            element=element[0],
            prop=name,
        )
    if any(p.name == name for p in element[2]):
        raise PlyFormatError(
            f"duplicate property '{name}'", line=lineno, element=element[0], prop=name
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


# ---------------------------------------------------------------------------------- ASCII body


def decode_ascii(data: bytes, header: Header) -> tuple[PlyElement, ...]:
    """Decode an ASCII body: tokenise once, split into lines, then each element vectorised.

    Raises
    ------
    PlyFormatError
        Non-numeric token, a line with the wrong number of values, a bad list count, a value out
        of its type's range, too few lines for the declared rows, or lines left over.
    """
    body = data[header.body_offset :]
    tokens = body.split()
    starts, lengths, lines = _ascii_rows(body, len(tokens), header.n_lines)
    values = _ascii_numbers(tokens, body, header, starts, lines)
    out, row = [], 0
    for spec in header.elements:
        n = spec.count if spec.props else 0
        if row + n > starts.size:
            last = int(lines[-1]) if lines.size else header.n_lines
            raise PlyFormatError(
                f"truncated body: element '{spec.name}' declares {spec.count} rows, "
                f"the file has {starts.size - row}",
                element=spec.name, row=starts.size - row, line=last + 1,
            )  # fmt: skip
        rows = slice(row, row + n)
        out.append(_ascii_element(spec, values, starts[rows], lengths[rows], lines[rows]))
        row += n
    if row < starts.size:
        raise PlyFormatError("extra data after the last element", line=int(lines[row]))
    return tuple(out)


def _ascii_rows(body: bytes, n_tokens: int, n_header: int) -> tuple[Indices, Indices, Indices]:
    """First token, token count and 1-based file line of every non-blank body line."""
    chars = np.frombuffer(body, np.uint8)
    space = _WHITESPACE[chars]
    first = ~space
    first[1:] &= space[:-1]
    token_pos = np.flatnonzero(first)
    if token_pos.size != n_tokens:  # pragma: no cover - the whitespace table matches split()
        raise PlyFormatError("cannot tokenise the ASCII body", line=n_header + 1)
    token_line = np.searchsorted(np.flatnonzero(chars == 10), token_pos, side="right")
    starts = np.flatnonzero(np.diff(token_line, prepend=-1)).astype(np.int64)
    lengths = np.diff(np.append(starts, n_tokens)).astype(np.int64)
    return starts, lengths, token_line[starts].astype(np.int64) + n_header + 1


def _ascii_numbers(
    tokens: list[bytes], body: bytes, header: Header, starts: Indices, lines: Indices
) -> npt.NDArray[np.float64]:
    """All tokens as float64; a non-numeric one is reported with its line, element and row."""
    try:
        if b"_" in body:  # Python's float() accepts '1_000'; PLY does not
            raise ValueError
        return np.fromiter(map(float, tokens), np.float64, count=len(tokens))
    except ValueError:
        bad = next(i for i, t in enumerate(tokens) if b"_" in t or not _is_number(t))
    line_idx = int(np.searchsorted(starts, bad, side="right")) - 1
    element, row, left = None, None, line_idx
    for spec in header.elements:
        n = spec.count if spec.props else 0
        if left < n:
            element, row = spec.name, left
            break
        left -= n
    token = tokens[bad].decode("utf-8", "replace")
    raise PlyFormatError(
        f"non-numeric value '{token}'", line=int(lines[line_idx]), element=element, row=row
    )


def _is_number(token: bytes) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _ascii_element(
    spec: ElementSpec,
    values: npt.NDArray[np.float64],
    starts: Indices,
    lengths: Indices,
    lines: Indices,
) -> PlyElement:
    """One element from its lines (``starts``/``lengths`` index ``values``), walked per property."""

    def fail(message: str, row: int, prop: str | None = None) -> PlyFormatError:
        return PlyFormatError(message, element=spec.name, row=row, prop=prop, line=int(lines[row]))

    if not spec.props:
        return PlyElement(spec.name, spec.count, ())
    ends = starts + lengths
    ptr = starts.copy()
    props: list[Property] = []
    for p in spec.props:
        short = np.flatnonzero(ptr >= ends)
        if short.size:
            r = int(short[0])
            raise fail(f"too few values on the line ({lengths[r]}): no '{p.name}'", r, p.name)
        head = values[ptr]
        if p.count_type is None:
            column, bad, message = _convert(head, p.type_name)
            if bad >= 0:
                raise fail(message, bad, p.name)
            props.append(ScalarProperty(p.name, p.type_name, column))
            ptr = ptr + 1
            continue
        negative = np.flatnonzero(head < 0)
        if negative.size:
            r = int(negative[0])
            raise fail(f"negative list count {head[r]:g}", r, p.name)
        raw_counts, bad, message = _convert(head, p.count_type)
        if bad >= 0:
            raise fail(f"bad list count: {message}", bad, p.name)
        counts = raw_counts.astype(np.int64)
        past = np.flatnonzero(ptr + 1 + counts > ends)
        if past.size:
            r = int(past[0])
            raise fail(
                f"list count {counts[r]} runs past the end of the line ({lengths[r]} values)",
                r,
                p.name,
            )
        entries, bad, message = _convert(
            values[np.repeat(ptr + 1, counts) + row_ramp(counts)], p.type_name
        )
        if bad >= 0:
            raise fail(message, int(np.searchsorted(np.cumsum(counts), bad, side="right")), p.name)
        props.append(ListProperty(p.name, p.count_type, p.type_name, counts, entries))
        ptr = ptr + 1 + counts
    extra = np.flatnonzero(ptr != ends)
    if extra.size:
        r = int(extra[0])
        raise fail(
            f"too many values on the line ({lengths[r]}; the row has {ptr[r] - starts[r]})", r
        )
    return PlyElement(spec.name, spec.count, tuple(props))


def _convert(values: npt.NDArray[np.float64], type_name: str) -> tuple[npt.NDArray[Any], int, str]:
    """ASCII values (float64) in the declared type; also the first bad index (or -1) and why."""
    dt = dtype_of(type_name)
    if dt.kind == "f":
        with np.errstate(over="ignore"):
            out = values.astype(dt)
        bad = np.flatnonzero(np.isinf(out) & np.isfinite(values))
        if bad.size:
            return out, int(bad[0]), f"value {values[bad[0]]:g} out of range for {type_name}"
        return out, -1, ""
    info = np.iinfo(dt)
    ok = (values >= info.min) & (values <= info.max) & (values == np.floor(values))
    if ok.all():
        return values.astype(dt), -1, ""
    i = int(np.flatnonzero(~ok)[0])
    v = float(values[i])
    if v == np.floor(v):
        return values, i, f"value {v:.0f} out of range for {type_name} [{info.min}, {info.max}]"
    return values, i, f"value {v!r} is not an integer ({type_name})"


# --------------------------------------------------------------------------------- binary body


def decode_binary(data: bytes, header: Header) -> tuple[PlyElement, ...]:
    """Decode a binary body: fixed-size elements with one ``np.frombuffer``, lists vectorised.

    Raises
    ------
    PlyFormatError
        Too few bytes (with the element, row, property and byte offset), a negative list count,
        a list count running past the data, or bytes left after the last element.
    """
    order = BYTE_ORDER[header.encoding]
    pos, out = header.body_offset, []
    for spec in header.elements:
        if all(p.count_type is None for p in spec.props):
            element, pos = _binary_scalars(data, pos, spec, order)
        else:
            element, pos = _binary_lists(data, pos, spec, order)
        out.append(element)
    if pos != len(data):
        raise PlyFormatError(
            f"{len(data) - pos} bytes of extra data after the last element", offset=pos
        )
    return tuple(out)


def _binary_scalars(data: bytes, pos: int, spec: ElementSpec, order: str) -> tuple[PlyElement, int]:
    if not spec.props:
        return PlyElement(spec.name, spec.count, ()), pos
    dt = np.dtype([(p.name, order + PLY_TYPES[p.type_name]) for p in spec.props])
    available = len(data) - pos
    if available < spec.count * dt.itemsize:
        row, rest = divmod(available, dt.itemsize)
        ends = np.cumsum([dt[p.name].itemsize for p in spec.props])
        prop = spec.props[int(np.searchsorted(ends, rest, side="right"))].name
        raise _truncated(spec, row, prop, pos + row * dt.itemsize)
    table = np.frombuffer(data, dt, count=spec.count, offset=pos)
    props = tuple(
        ScalarProperty(p.name, p.type_name, table[p.name].astype(dtype_of(p.type_name)))
        for p in spec.props
    )
    return PlyElement(spec.name, spec.count, props), pos + spec.count * dt.itemsize


def _truncated(spec: ElementSpec, row: int, prop: str, offset: int) -> PlyFormatError:
    return PlyFormatError(
        f"truncated body: element '{spec.name}' is incomplete",
        element=spec.name, row=row, prop=prop, offset=offset,
    )  # fmt: skip


def _binary_lists(data: bytes, pos: int, spec: ElementSpec, order: str) -> tuple[PlyElement, int]:
    """An element with list properties: the fixed-count fast path, else a pointer-doubling walk."""
    fixed = _binary_fixed_counts(data, pos, spec, order)
    if fixed is not None:
        return fixed
    steps = _binary_row_starts(data, pos, spec, order)
    n_ok = steps.size - 1
    buf = np.frombuffer(data, np.uint8)
    ptr = steps[:n_ok] + pos
    props: list[Property] = []
    for p in spec.props:
        if p.count_type is None:
            props.append(ScalarProperty(p.name, p.type_name, _gather(buf, ptr, order, p.type_name)))
            ptr = ptr + dtype_of(p.type_name).itemsize
            continue
        counts = _gather(buf, ptr, order, p.count_type).astype(np.int64)
        negative = np.flatnonzero(counts < 0)
        if negative.size:
            r = int(negative[0])
            raise _negative(spec, r, p.name, int(counts[r]), int(ptr[r]))
        size = dtype_of(p.type_name).itemsize
        first = ptr + dtype_of(p.count_type).itemsize
        entries = _gather(
            buf, np.repeat(first, counts) + row_ramp(counts) * size, order, p.type_name
        )
        props.append(ListProperty(p.name, p.count_type, p.type_name, counts, entries))
        ptr = first + counts * size
    if n_ok < spec.count:
        raise _binary_row_error(data, pos + int(steps[n_ok]), spec, order, n_ok)
    return PlyElement(spec.name, spec.count, tuple(props)), pos + int(steps[-1])


def _negative(spec: ElementSpec, row: int, prop: str, count: int, offset: int) -> PlyFormatError:
    return PlyFormatError(
        f"negative list count {count}", element=spec.name, row=row, prop=prop, offset=offset
    )


def _binary_fixed_counts(
    data: bytes, pos: int, spec: ElementSpec, order: str
) -> tuple[PlyElement, int] | None:
    """Read the element as fixed-size rows if every row's counts equal row 0's, else ``None``."""
    fields: list[tuple[str, str] | tuple[str, str, tuple[int]]] = []
    first: dict[int, int] = {}
    q = pos
    for j, p in enumerate(spec.props):
        if p.count_type is None:
            fields.append((f"s{j}", order + PLY_TYPES[p.type_name]))
            q += dtype_of(p.type_name).itemsize
            continue
        code = order + PLY_TYPES[p.count_type]
        if q + np.dtype(code).itemsize > len(data):
            return None
        first[j] = int(np.frombuffer(data, code, 1, q)[0])
        if first[j] < 0:
            return None
        fields += [(f"c{j}", code), (f"v{j}", order + PLY_TYPES[p.type_name], (first[j],))]
        q += np.dtype(code).itemsize + first[j] * dtype_of(p.type_name).itemsize
        if q > len(data):
            return None
    dt = np.dtype(fields)
    if spec.count * dt.itemsize > len(data) - pos:
        return None
    table = np.frombuffer(data, dt, count=spec.count, offset=pos)
    if not all(bool(np.all(table[f"c{j}"] == c)) for j, c in first.items()):
        return None
    props: list[Property] = []
    for j, p in enumerate(spec.props):
        if p.count_type is None:
            column = table[f"s{j}"].astype(dtype_of(p.type_name))
            props.append(ScalarProperty(p.name, p.type_name, column))
        else:
            counts = np.full(spec.count, first[j], np.int64)
            entries = table[f"v{j}"].reshape(-1).astype(dtype_of(p.type_name))
            props.append(ListProperty(p.name, p.count_type, p.type_name, counts, entries))
    return PlyElement(spec.name, spec.count, tuple(props)), pos + spec.count * dt.itemsize


def _binary_row_starts(data: bytes, pos: int, spec: ElementSpec, order: str) -> Indices:
    """Byte offsets (relative to ``pos``) of the rows that fit in the data, then their end.

    Returns ``(k + 1,) int64`` with ``k <= spec.count``; ``k < spec.count`` means row ``k``
    (starting at the last offset) runs past the data. The data is walked in windows of
    :data:`_WINDOW` bytes (wider if one row needs it); see :func:`_walk`.
    """
    size, window = len(data) - pos, _WINDOW
    found, at, rows = [np.zeros(1, np.int64)], 0, 0
    while rows < spec.count:
        width = min(window, size - at)
        steps = _walk(_row_ends(data, pos + at, width, spec, order), spec.count - rows)
        if steps.size == 1:  # not even one row fits in this window
            if at + width == size:
                break
            window *= 2
            continue
        found.append(steps[1:] + at)
        rows += steps.size - 1
        at += int(steps[-1])
    return np.concatenate(found)


_WINDOW = 1 << 21


def _row_ends(data: bytes, start: int, width: int, spec: ElementSpec, order: str) -> Indices:
    """``(width + 2,)``: where a row beginning at each byte of the window would end.

    Offsets are relative to ``start``; ``width + 1`` stands for "past the window".
    """
    beyond = width + 1
    ends = np.arange(width + 2, dtype=np.int64)
    for p in spec.props:
        if p.count_type is None:
            ends = ends + dtype_of(p.type_name).itemsize
        else:
            code = order + PLY_TYPES[p.count_type]
            size = np.dtype(code).itemsize
            readable = ends <= width - size
            at = np.ndarray(
                (max(width - size + 1, 0),), code, buffer=data, offset=start, strides=(1,)
            )
            counts = np.zeros(ends.size, np.int64)
            counts[readable] = np.maximum(at[ends[readable]], 0)
            step = ends + size + counts * dtype_of(p.type_name).itemsize
            ends = np.where(readable, step, beyond)
        np.minimum(ends, beyond, out=ends)
    return ends


def _walk(ends: Indices, limit: int) -> Indices:
    """Row starts ``0, ends[0], ends[ends[0]], ...`` (at most ``limit + 1``) inside the window.

    Pointer doubling: with ``jump = ends`` composed with itself ``2^k`` times, the starts of
    rows ``2^k .. 2^(k+1) - 1`` are ``jump[starts of rows 0 .. 2^k - 1]``; so ``log2(limit)``
    vectorised steps instead of a Python loop over rows. Stops at the first row past the window.
    """
    beyond = ends.size - 1
    steps, jump = np.zeros(1, np.int64), ends
    while steps.size < limit + 1:
        more = jump[steps]
        steps = np.concatenate([steps, more])
        if more[-1] >= beyond:
            break
        jump = jump[jump]
    return steps[: min(limit + 1, int(np.searchsorted(steps, beyond)))]


def _gather(
    buf: npt.NDArray[np.uint8], starts: Indices, order: str, type_name: str
) -> npt.NDArray[Any]:
    """Values of ``type_name`` stored at byte offsets ``starts`` of ``buf``, native order."""
    dt = np.dtype(order + PLY_TYPES[type_name])
    raw: npt.NDArray[Any] = buf[starts[:, None] + np.arange(dt.itemsize)].view(dt)
    return raw.reshape(-1).astype(dtype_of(type_name))


def _binary_row_error(
    data: bytes, q: int, spec: ElementSpec, order: str, row: int
) -> PlyFormatError:
    """Why row ``row`` (starting at byte ``q``) does not fit in the data: walk it in Python."""
    for p in spec.props:
        if p.count_type is None:
            if q + dtype_of(p.type_name).itemsize > len(data):
                return _truncated(spec, row, p.name, q)
            q += dtype_of(p.type_name).itemsize
            continue
        code = order + PLY_TYPES[p.count_type]
        if q + np.dtype(code).itemsize > len(data):
            return _truncated(spec, row, p.name, q)
        count = int(np.frombuffer(data, code, 1, q)[0])
        if count < 0:
            return _negative(spec, row, p.name, count, q)
        end = q + np.dtype(code).itemsize + count * dtype_of(p.type_name).itemsize
        if end > len(data):
            return PlyFormatError(
                f"list count {count} runs past the end of the data",
                element=spec.name, row=row, prop=p.name, offset=q,
            )  # fmt: skip
        q = end
    return _truncated(spec, row, spec.props[-1].name, q)  # pragma: no cover - walk disagrees
