"""XYZ / CSV-like text: one point per line, ``x y z`` then any further columns.

Reading
-------
* Separators: ``,`` if the data holds one, else ``;`` if it holds one, else whitespace;
  spaces around ``,`` / ``;`` are allowed.
* Comment lines start with ``#`` or ``//``. Column names come from a header: a first line that
  is not numeric, or the last comment line before the data when it has one name per column
  (CloudCompare writes ``//X,Y,Z,R,G,B``). Names are lower-cased; ``r g b`` become
  ``red green blue``; the header's own spelling is kept for writing the file back.
* Without names: ``x y z``, then ``red green blue`` for three more integer columns in 0–255
  (the common ``x y z r g b``), else ``intensity`` for one more column, ``intensity red green
  blue`` for four (Leica PTS), else ``field_3 ...``.
* Leica PTS: a file whose first data line is one integer has a count line before the points
  of each scan it holds; the counts must add up to the points read.
* Every column is read as ``double``; colour columns as ``uchar``.
* A header (or a last comment line) naming ``x y z`` first and no point is a cloud of no
  points, as an empty PLY is: the pipeline's "no points" error, not an unknown format.

Writing
-------
A ``# x y z ...`` header line naming every column, then one line per point, each value in the
shortest form that reads back exactly. Values are separated as in the file the cloud was read
from (its ``scanclean.xyz`` record keeps the separator: a station's CSV comes back as CSV), else
by one space. Other elements (faces) are not written.

Leica PTS output (``pts=True``; :func:`core.formats.write_cloud` asks for it for a ``.pts``
path) is a count line, then ``x y z``, ``intensity`` and ``r g b`` where the cloud has them,
and no other column: PTS has no header, so only the layouts a reader recognises by their
width name their columns (see *Reading*); any other column would come back as ``field_k``.
"""

from __future__ import annotations

import io
import re
import warnings
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from scanclean.core.errors import shorten
from scanclean.core.formats._common import (
    CloudFormatError,
    OutputFormatError,
    cloud_from_columns,
    get_record,
    scalar_columns,
    with_record,
)
from scanclean.core.plyio import PlyCloud

_SPLIT = re.compile(r"[\s,;]+")
#: Where a comment starts (numpy's ``comments=("#", "//")``: anywhere in a line).
_COMMENT = re.compile(r"#|//")
#: A line holding one integer: a Leica PTS count line.
_COUNT_LINE = re.compile(r"^[ \t]*(\d+)[ \t]*$", re.MULTILINE)
_ALIASES = {"r": "red", "g": "green", "b": "blue", "//x": "x"}
_COLOURS = ("red", "green", "blue")
#: Separators a written file may use (the ones the reader recognises).
_SEPARATORS = (" ", ",", ";")


def _fail(message: str) -> CloudFormatError:
    return CloudFormatError(message, format="xyz")


def _numeric(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def data_line(text: str) -> tuple[int, list[str]] | None:
    """Index and tokens of the first non-comment, non-blank line of ``text``, or ``None``."""
    for i, line in enumerate(text.splitlines()):
        stripped = line.strip()
        if stripped and not stripped.startswith(("#", "//")):
            return i, [t for t in _SPLIT.split(stripped) if t]
    return None


def looks_like_xyz(head: bytes) -> bool:
    """Whether ``head`` is text whose first data line (or the one after a header) holds three
    or more numbers."""
    if b"\x00" in head:
        return False
    text = head.decode("utf-8-sig", "replace")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if len(lines) > 2 and not head.endswith(b"\n"):
        lines = lines[:-1]  # the head may end inside a line
    rows = [
        [t for t in _SPLIT.split(ln.strip()) if t]
        for ln in lines
        if not ln.lstrip().startswith(("#", "//"))
    ]
    if any(len(row) >= 3 and all(_numeric(t) for t in row) for row in rows[:2]):
        return True
    # No point at all, only names: the header of an empty scan (ours too: an empty cloud is
    # written as "# x y z"). The reader makes it a cloud of no points, which the pipeline
    # refuses as it refuses any empty scan; unknown content would be the wrong error.
    if len(rows) > 1:
        return False
    names = rows[0] if rows else _last_comment(lines)
    return names is not None and _names_xyz([_name(t) for t in names])


def _names_xyz(names: list[str]) -> bool:
    """Whether ``names`` can be an XYZ header: three or more, each once, ``x y z`` first."""
    return names[:3] == ["x", "y", "z"] and len(set(names)) == len(names)


def read_xyz(data: bytes) -> PlyCloud:
    """Read XYZ/CSV text.

    Raises
    ------
    CloudFormatError
        Not UTF-8 text, no data line, fewer than three columns, a non-numeric value or a
        line whose number of columns differs (with the line number), or PTS counts that do
        not add up.
    """
    try:
        # utf-8-sig: spreadsheets start their CSV exports with a byte-order mark, which made
        # the header's first name '\ufeffx'.
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise _fail(f"not UTF-8 text (byte {exc.start})") from None
    first = data_line(text)
    declared: int | None = None
    if first is not None and len(first[1]) == 1 and first[1][0].isdigit():
        # Leica PTS. The count lines become blank lines, so errors keep their line numbers.
        declared = sum(int(count) for count in _COUNT_LINE.findall(text))
        text = _COUNT_LINE.sub("", text)
        first = data_line(text)
    lines = text.splitlines()
    header: list[str] | None = None
    if first is None:  # only comments: the "# x y z" header of an empty scan, perhaps
        header, at = _last_comment(lines), len(lines)
        if header is None or not _names_xyz([_name(t) for t in header]):
            raise _fail("no data line (only blank or comment lines)")
    elif not all(_numeric(t) for t in first[1]):
        header, at = first[1], first[0] + 1
    else:
        at, tokens = first
        comment = _last_comment(lines[:at])
        if comment is not None and len(comment) == len(tokens):
            header = comment
    names = [_name(t) for t in header] if header is not None else None
    body = "\n".join(lines[at:])
    # A header and no point is a cloud of no points with the header's columns, as an empty
    # PLY is (the pipeline then says "the cloud has no points"), when the names can be ours.
    if names is not None and data_line(body) is None and not _names_xyz(names):
        raise _fail(f"no data line after the header {names}")
    delimiter = "," if "," in body else ";" if ";" in body else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # numpy warns on empty input
        try:
            table = np.loadtxt(
                io.StringIO(body), dtype=np.float64, delimiter=delimiter,
                comments=("#", "//"), ndmin=2,
            )  # fmt: skip
        except ValueError:
            # numpy's message counts data rows from the body's start, not file lines, and
            # advises on its own arguments (usecols): find the line ourselves.
            raise _bad_line(lines, at, delimiter) from None
    if table.shape[0] == 0:
        if names is None:
            raise _fail("no data line")
        table = np.zeros((0, len(names)))
    if table.shape[1] < 3:
        raise _fail(f"a point needs x y z; the lines have {table.shape[1]} columns")
    if declared is not None and declared != table.shape[0]:
        raise _fail(
            f"the PTS count lines declare {declared} points, the file holds {table.shape[0]}"
        )
    names = names or _default_names(table)
    if (
        len(names) != table.shape[1]
        or len(set(names)) != len(names)
        or names[:3] != ["x", "y", "z"]
    ):
        raise _fail(
            f"the header {names} must name each of the {table.shape[1]} columns once, x y z first"
        )
    columns: dict[str, npt.NDArray[Any]] = {}
    for j, name in enumerate(names):
        column = table[:, j]
        if name in _COLOURS and _bytes(column):
            columns[name] = column.astype(np.uint8)
        else:
            columns[name] = column.copy()
    record: dict[str, Any] = {"separator": delimiter or " "}
    pairs = zip(names, header, strict=True) if header is not None else ()
    spelled = {n: t.strip().strip("\"'") for n, t in pairs}
    spelled = {n: t for n, t in spelled.items() if t and not _SPLIT.search(t)}  # one token
    if any(n != t for n, t in spelled.items()):  # X,Y,Z,Intensity comes back as written
        record["names"] = spelled
    return with_record(cloud_from_columns(columns), "xyz", record)


def _bad_line(lines: list[str], start: int, delimiter: str | None) -> CloudFormatError:
    """The error for the first of ``lines[start:]`` that numpy could not read: a value that is
    not a number, or a number of values other than the first row's, named by its 1-based
    line in the file (as PLY errors are; PTS count lines were blanked, so the count holds)."""
    width: int | None = None
    for index in range(start, len(lines)):
        text = _COMMENT.split(lines[index], maxsplit=1)[0]  # numpy drops comments the same way
        if not text.strip():
            continue
        values = text.split(delimiter)
        for column, value in enumerate(values, start=1):
            # numpy's parser takes no digit separators ("1_000"), which float() does.
            if "_" in value or not _numeric(value):
                token, where = value.strip(), f"line {index + 1}, column {column}"
                if delimiter is not None and _SPLIT.search(token):  # "1 2 3" in a CSV
                    where += f"; the values are separated by {delimiter!r}"
                what = f"non-numeric value {shorten(token)!r}" if token else "empty value"
                return _fail(f"{what} ({where})")
        if width is None:
            width = len(values)
        elif len(values) != width:
            return _fail(
                f"{len(values)} values where the rows before have {width} (line {index + 1})"
            )
    return _fail(f"the rows from line {start + 1} on cannot be read as numbers")


def _last_comment(lines: list[str]) -> list[str] | None:
    for line in reversed(lines):
        stripped = line.strip()
        if stripped.startswith(("#", "//")):
            rest = stripped.lstrip("#/").strip()
            return [t for t in _SPLIT.split(rest) if t]
    return None


def _name(token: str) -> str:
    name = token.strip().strip("\"'").lower()
    name = _ALIASES.get(name, name)
    return re.sub(r"\s", "_", name) or "field"


def _bytes(column: npt.NDArray[np.float64]) -> bool:
    return bool(np.all((column >= 0) & (column <= 255) & (column == np.round(column))))


def _default_names(table: npt.NDArray[np.float64]) -> list[str]:
    k = table.shape[1]
    if k == 6 and all(_bytes(table[:, j]) for j in range(3, 6)):
        return ["x", "y", "z", *_COLOURS]
    if k == 4:
        return ["x", "y", "z", "intensity"]
    if k == 7 and all(_bytes(table[:, j]) for j in range(4, 7)):
        return ["x", "y", "z", "intensity", *_COLOURS]
    return ["x", "y", "z", *(f"field_{j}" for j in range(3, k))]


def write_xyz(target: IO[bytes], cloud: PlyCloud, *, pts: bool = False) -> None:
    """Write ``cloud`` as text with a ``# names`` header line, separated as it was read.

    Parameters
    ----------
    target : binary file object
    cloud : PlyCloud
    pts : bool
        Leica PTS instead: a count line, then only ``x y z``, ``intensity`` and ``red green
        blue`` (those the cloud has), separated by one space.

    Raises
    ------
    OutputFormatError
        A vertex list property; for PTS, colours that are not 8- or 16-bit integers.
    """
    if pts:
        columns = _pts_columns(cloud)
        target.write(f"{cloud.vertex_count}\n".encode())
        target.write(text_rows(list(columns.values())).encode("ascii"))
        return
    record = get_record(cloud, "xyz") or {}
    separator = record.get("separator", " ")
    if separator not in _SEPARATORS:
        separator = " "  # a hand-edited record must not corrupt the file
    columns = scalar_columns(cloud, format="xyz")
    spelled = record.get("names")
    spelled = spelled if isinstance(spelled, dict) else {}
    names = [str(spelled.get(name, name)) for name in columns]
    target.write(("# " + separator.join(names) + "\n").encode("utf-8"))
    target.write(text_rows(list(columns.values()), separator).encode("ascii"))


def _pts_columns(cloud: PlyCloud) -> dict[str, npt.NDArray[Any]]:
    """The columns a PTS file holds: ``x y z``, then ``intensity`` and ``red green blue`` when
    the cloud has them, colours as 0-255 (PTS colours are bytes; 16-bit ones, as LAS has, are
    scaled down), so that the reader's guess by width names them again."""
    names = set(cloud.vertex_property_names)
    columns = {axis: cloud.vertex_property(axis) for axis in ("x", "y", "z")}
    if "intensity" in names:
        columns["intensity"] = cloud.vertex_property("intensity")
    if set(_COLOURS) <= names:
        for name in _COLOURS:
            values = cloud.vertex_property(name)
            if values.dtype == np.uint16:
                values = np.round(values / 257.0).astype(np.uint8)
            elif not _bytes(values.astype(np.float64)):
                raise OutputFormatError(
                    f"PTS colours are integers 0-255; {name!r} holds {values.dtype} values "
                    "beyond them",
                    format="xyz",
                )
            columns[name] = values.astype(np.uint8)
    return columns


def text_rows(values: list[npt.NDArray[Any]], separator: str = " ") -> str:
    """Rows of ``values`` (``k`` arrays of ``(n,)``) joined by ``separator``, ``\\n``-terminated,
    each value in the shortest decimal form that reads back exactly in its dtype."""
    if not values or not len(values[0]):
        return ""
    strings = [_strings(v) for v in values]
    return "\n".join(map(separator.join, zip(*strings, strict=True))) + "\n"


def _strings(values: npt.NDArray[Any]) -> list[str]:
    if values.dtype.kind in "iu" or values.dtype == np.float64:
        return list(map(repr if values.dtype.kind == "f" else str, values.tolist()))
    return list(map(str, values))  # numpy scalars: shortest repr of the float32 itself
