"""PCD, the Point Cloud Library's format (v0.7, and v0.5/v0.6 headers): ascii, binary and
binary_compressed (LZF; the ``pcd`` extra, ``python-lzf``).

Reading keeps every field with its type (``I``/``U``/``F`` of 1–8 bytes): a field of ``COUNT``
k > 1 becomes ``name_0 .. name_{k-1}``; PCL's packed colour (a 4-byte ``rgb`` or ``rgba``
field, float or integer) is unpacked to ``red green blue`` (and ``alpha``) ``uchar``; ``_``
padding fields are skipped. ``NaN`` coordinates (an organized cloud's empty pixels) stay
``NaN``, so the pipeline labels those points ``invalid``. The header's ``VERSION``, ``WIDTH``,
``HEIGHT``, ``VIEWPOINT``, ``DATA`` and the packed-colour field go into the ``scanclean.pcd``
format record; ``#`` lines after the first become comments.

Writing packs ``red green blue`` (``uchar``) back into the field they came from (``rgb`` float,
PCL's convention, for a foreign cloud), writes every other property as one field of its type,
and keeps ``WIDTH`` × ``HEIGHT`` when the point count still matches (else ``WIDTH`` = n,
``HEIGHT`` = 1: an unorganized cloud).

Ambiguities and the reading chosen: binary data are little-endian (PCL writes the host order,
which is little-endian on every platform PCL supports); ``POINTS`` is the point count, and
``WIDTH`` × ``HEIGHT`` only stands in when ``POINTS`` is absent (v0.5 headers); an ASCII body
must hold exactly that many values, a binary one at least that many bytes (trailing bytes,
e.g. a final newline, are ignored).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from scanclean.core.formats._common import (
    CloudFormatError,
    cloud_from_columns,
    get_record,
    require,
    scalar_columns,
    with_record,
)
from scanclean.core.plyio import PlyCloud

_MAGIC_COMMENT = "# .PCD v0.7 - Point Cloud Data file format"
_KEYWORDS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS")
_CODES = {"I": "i", "U": "u", "F": "f"}
_DATA = ("ascii", "binary", "binary_compressed")
_COLOURS = ("red", "green", "blue", "alpha")
#: LZF expands at most ~88× (a 3-byte back-reference copies 264 bytes): a larger claim is a
#: corrupt or hostile header, refused before the buffer is allocated.
_MAX_LZF_RATIO = 100
_DEFAULT_VIEWPOINT = ["0", "0", "0", "1", "0", "0", "0"]  # origin, identity quaternion


@dataclass(frozen=True)
class _Field:
    name: str
    dtype: np.dtype[Any]
    count: int


def _fail(message: str) -> CloudFormatError:
    return CloudFormatError(message, format="pcd")


def looks_like_pcd(head: bytes) -> bool:
    """Whether ``head`` starts like a PCD header (``#`` lines, then a PCD keyword): the first
    line that is neither a comment nor blank decides, however many comments come first (a
    cap of 12 lines refused a PCL file with a long comment block as no known format)."""
    for raw in head.split(b"\n"):
        line = raw.strip()
        if line.startswith(b"#") or not line:
            continue
        return line.split(maxsplit=1)[0].decode("ascii", "replace") in _KEYWORDS
    return False


def read_pcd(data: bytes) -> PlyCloud:
    """Read a PCD file's bytes.

    Raises
    ------
    CloudFormatError
        A malformed header (with the line), a truncated or oversized body, bad ASCII values.
    MissingExtraError
        ``binary_compressed`` data without ``python-lzf``.
    """
    header, comments, body_at = _parse_header(data)
    fields = _fields(header)
    n = (
        _int(header, "POINTS")
        if "POINTS" in header
        else _int(header, "WIDTH") * _int(header, "HEIGHT")
    )
    encoding = header["DATA"][0].lower()
    body = data[body_at:]
    if encoding == "ascii":
        table = _ascii(body, fields, n)
    elif encoding == "binary":
        table = _binary(body, fields, n)
    else:
        table = _compressed(body, fields, n)
    columns, packed = _columns(fields, table)
    for axis in "xyz":
        if axis not in columns:
            raise _fail(f"the file has no '{axis}' field (FIELDS {' '.join(header['FIELDS'])})")
    record = {
        "version": header.get("VERSION", [".7"])[0],
        "width": _int(header, "WIDTH") if "WIDTH" in header else n,
        "height": _int(header, "HEIGHT") if "HEIGHT" in header else 1,
        "viewpoint": [
            float(v) for v in header.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])
        ],
        "data": encoding,
        "packed_colour": packed,
        "counts": {f.name: f.count for f in fields if f.count > 1 and f.name != "_"},
    }
    return with_record(cloud_from_columns(columns, comments=comments), "pcd", record)


def _parse_header(data: bytes) -> tuple[dict[str, list[str]], tuple[str, ...], int]:
    header: dict[str, list[str]] = {}
    comments: list[str] = []
    pos, lineno = 0, 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise _fail(f"the header has no DATA line (read {lineno} lines)")
        lineno += 1
        text = data[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if text.startswith("#"):
            if lineno > 1 or text != _MAGIC_COMMENT:
                comments.append(text[1:].strip())
            continue
        if not text:
            continue
        key, *values = text.split()
        if key == "DATA":
            if len(values) != 1 or values[0].lower() not in _DATA:
                raise _fail(f"line {lineno}: DATA must be one of {', '.join(_DATA)}, got {text!r}")
            header[key] = values
            return header, tuple(comments), pos
        if key not in _KEYWORDS:
            raise _fail(f"line {lineno}: unknown header keyword {key!r}")
        header[key] = values


def _int(header: dict[str, list[str]], key: str) -> int:
    values = header.get(key, [])
    if len(values) != 1 or not values[0].isdigit():
        raise _fail(f"{key} must be one non-negative integer, got {' '.join(values)!r}")
    return int(values[0])


def _fields(header: dict[str, list[str]]) -> list[_Field]:
    names = header.get("FIELDS", [])
    sizes = header.get("SIZE", [])
    types = header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(names))
    if not names or not len(names) == len(sizes) == len(types) == len(counts):
        raise _fail(
            f"FIELDS ({len(names)}), SIZE ({len(sizes)}), TYPE ({len(types)}) and COUNT "
            f"({len(counts)}) must name the same number of fields"
        )
    fields = []
    for name, size, code, count in zip(names, sizes, types, counts, strict=True):
        kind = _CODES.get(code.upper())
        if kind is None or size not in ("1", "2", "4", "8") or (kind == "f" and size in "12"):
            raise _fail(f"field {name!r}: unsupported TYPE {code} SIZE {size}")
        if not count.isdigit() or int(count) < 1:
            raise _fail(f"field {name!r}: COUNT must be a positive integer, got {count!r}")
        fields.append(_Field(name, np.dtype(f"<{kind}{size}"), int(count)))
    return fields


def _record_dtype(fields: list[_Field]) -> np.dtype[Any]:
    return np.dtype(
        [
            (f"f{j}", f.dtype, (f.count,)) if f.count > 1 else (f"f{j}", f.dtype)
            for j, f in enumerate(fields)
        ]
    )


def _ascii(body: bytes, fields: list[_Field], n: int) -> dict[int, npt.NDArray[Any]]:
    width = sum(f.count for f in fields)
    try:
        values = np.array(body.split(), dtype=np.float64)
    except ValueError as exc:
        raise _fail(f"ascii data: {exc}") from None
    if values.size != n * width:
        raise _fail(f"ascii data has {values.size} values; {n} points × {width} need {n * width}")
    grid = values.reshape(n, width)
    out, at = {}, 0
    for j, f in enumerate(fields):
        block = grid[:, at : at + f.count]
        out[j] = (block[:, 0] if f.count == 1 else block).astype(f.dtype)
        at += f.count
    return out


def _binary(body: bytes, fields: list[_Field], n: int) -> dict[int, npt.NDArray[Any]]:
    dt = _record_dtype(fields)
    if len(body) < n * dt.itemsize:
        raise _fail(f"binary data is truncated: {len(body)} bytes for {n} points of {dt.itemsize}")
    if len(body) >= (n + 1) * dt.itemsize:  # less than a record more: padding, not points
        raise _fail(
            f"binary data holds {len(body) // dt.itemsize} points of {dt.itemsize} bytes; "
            f"POINTS says {n}"
        )
    table = np.frombuffer(body, dt, count=n)
    return {j: table[f"f{j}"].astype(f.dtype.newbyteorder("=")) for j, f in enumerate(fields)}


def _compressed(body: bytes, fields: list[_Field], n: int) -> dict[int, npt.NDArray[Any]]:
    """binary_compressed: two uint32 sizes, then LZF data holding each field's column in turn."""
    lzf = require("lzf", extra="pcd", format="PCD binary_compressed")
    if len(body) < 8:
        raise _fail("binary_compressed data is truncated (no size words)")
    packed, size = struct.unpack("<II", body[:8])
    expected = n * sum(f.dtype.itemsize * f.count for f in fields)
    if size != expected or len(body) < 8 + packed or size > _MAX_LZF_RATIO * packed + 64:
        raise _fail(
            f"binary_compressed sizes do not match: {size} bytes uncompressed for {expected} "
            f"expected, {packed} compressed with {len(body) - 8} present"
        )
    raw = lzf.decompress(body[8 : 8 + packed], size) if size else b""
    if raw is None or len(raw) != size:
        raise _fail("binary_compressed data does not decompress (corrupt LZF stream)")
    out, at = {}, 0
    for j, f in enumerate(fields):
        column = np.frombuffer(raw, f.dtype, count=n * f.count, offset=at)
        out[j] = (column if f.count == 1 else column.reshape(n, f.count)).astype(
            f.dtype.newbyteorder("=")
        )
        at += column.nbytes
    return out


def _columns(
    fields: list[_Field], table: dict[int, npt.NDArray[Any]]
) -> tuple[dict[str, npt.NDArray[Any]], dict[str, str] | None]:
    """Named columns; a packed colour field unpacked. Returns the columns and the packed field."""
    columns: dict[str, npt.NDArray[Any]] = {}
    packed = None
    for j, f in enumerate(fields):
        values = table[j]
        if f.name == "_":
            continue
        if f.name in ("rgb", "rgba") and f.count == 1 and f.dtype.itemsize == 4 and packed is None:
            word = values.view(np.uint32)
            for k, colour in enumerate(_COLOURS[: 3 if f.name == "rgb" else 4]):
                shift = 24 if colour == "alpha" else 16 - 8 * k
                columns[colour] = ((word >> shift) & 0xFF).astype(np.uint8)
            packed = {"name": f.name, "type": f.dtype.str[1:]}
        elif f.count == 1:
            columns[f.name] = values
        else:
            for k in range(f.count):
                columns[f"{f.name}_{k}"] = values[:, k].copy()
    return columns, packed


def write_pcd(target: IO[bytes], cloud: PlyCloud, *, data: str | None = None) -> None:
    """Write ``cloud`` as PCD v0.7.

    Parameters
    ----------
    data : {"ascii", "binary", "binary_compressed"}, optional
        Default: the record's (what was read), else ``binary``.

    Raises
    ------
    CloudFormatError
        Unknown ``data``; :class:`OutputFormatError` for a vertex list property.
    MissingExtraError
        ``binary_compressed`` without ``python-lzf``.
    """
    columns = scalar_columns(cloud, format="pcd")
    record = get_record(cloud, "pcd") or {}
    encoding = data or record.get("data", "binary")
    if encoding not in _DATA:
        raise _fail(f"unknown PCD data encoding {encoding!r}; expected one of {', '.join(_DATA)}")
    n = cloud.vertex_count
    fields = _pcd_fields(columns, record, n)
    width, height = record.get("width", n), record.get("height", 1)
    if width * height != n:
        width, height = n, 1
    viewpoint = " ".join(repr(float(v)) for v in record.get("viewpoint", [0, 0, 0, 1, 0, 0, 0]))
    lines = [_MAGIC_COMMENT, *(f"# {c}" for c in cloud.comments)]
    lines += [
        "VERSION 0.7",
        "FIELDS " + " ".join(name for name, _ in fields),
        "SIZE " + " ".join(str(v.dtype.itemsize) for _, v in fields),
        "TYPE " + " ".join({"i": "I", "u": "U", "f": "F"}[v.dtype.kind] for _, v in fields),
        "COUNT " + " ".join(str(v.shape[1] if v.ndim == 2 else 1) for _, v in fields),
        f"WIDTH {width}",
        f"HEIGHT {height}",
        f"VIEWPOINT {viewpoint}",
        f"POINTS {n}",
        f"DATA {encoding}",
    ]
    target.write(("\n".join(lines) + "\n").encode("utf-8"))
    target.write(_body(encoding, [v for _, v in fields], n))


def _pcd_fields(
    columns: dict[str, npt.NDArray[Any]], record: dict[str, Any], n: int
) -> list[tuple[str, npt.NDArray[Any]]]:
    """The fields to write, ``(name, (n,) or (n, k) values)``: the colour packed into the field
    it was read from (``rgb`` float for a foreign cloud), ``name_0 .. name_{k-1}`` grouped back
    into one field of ``COUNT`` k where the source had it, every other column as it is."""
    packed = record.get("packed_colour") or {"name": "rgb", "type": "f4"}
    colours = list(_COLOURS[: 3 if packed["name"] == "rgb" else 4])
    if not all(c in columns and columns[c].dtype == np.uint8 for c in colours):
        colours = []
    groups = {
        f"{name}_0": [f"{name}_{k}" for k in range(count)]
        for name, count in record.get("counts", {}).items()
    }
    fields: list[tuple[str, npt.NDArray[Any]]] = []
    done: set[str] = set()
    for name, values in columns.items():
        if name in done:
            continue
        if name in colours:
            word = np.zeros(n, np.uint32)
            for k, c in enumerate(colours):
                shift = 24 if c == "alpha" else 16 - 8 * k
                word |= columns[c].astype(np.uint32) << np.uint32(shift)
            fields.append((packed["name"], word.view(np.dtype(packed["type"]))))
            done |= set(colours)
            continue
        parts = groups.get(name, [])
        if parts and all(p in columns and columns[p].dtype == values.dtype for p in parts):
            fields.append((name[:-2], np.stack([columns[p] for p in parts], axis=1)))
            done |= set(parts)
            continue
        fields.append((name, values))
    return fields


def _body(encoding: str, values: list[npt.NDArray[Any]], n: int) -> bytes:
    if encoding == "binary_compressed":
        lzf = require("lzf", extra="pcd", format="PCD binary_compressed")
        raw = b"".join(v.astype(v.dtype.newbyteorder("<")).tobytes() for v in values)
        packed = lzf.compress(raw) if raw else b""
        if packed is None:  # incompressible: LZF refuses to expand, so store a larger buffer
            packed = lzf.compress(raw, len(raw) + len(raw) // 16 + 64)
        return struct.pack("<II", len(packed), len(raw)) + packed
    if encoding == "binary":
        table = np.empty(
            n,
            np.dtype(
                [(f"f{j}", v.dtype.newbyteorder("<"), v.shape[1:]) for j, v in enumerate(values)]
            ),
        )
        for j, v in enumerate(values):
            table[f"f{j}"] = v
        return table.tobytes()
    from scanclean.core.formats.xyz import text_rows

    flat = [
        v if v.ndim == 1 else v[:, k] for v in values for k in range(max(v.shape[1:], default=1))
    ]
    return text_rows(flat).encode("ascii")
