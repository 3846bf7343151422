"""PLY wire format, writing side: a streaming writer, and the encoders of rows.

:class:`PlyWriter` writes the header first (with the final row counts) and then the rows of
each element, in file order, as many chunks as the caller likes: the output of a tiled run can
be written tile by tile without ever holding the whole cloud. :func:`core.plyio.write_ply` is
one writer fed each element in chunks of :data:`ROWS_PER_CHUNK` rows, so encoding (ASCII text
above all, which costs tens of bytes per value while it is built) takes bounded memory.
"""

from __future__ import annotations

import os
import types
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np
import numpy.typing as npt

from scanclean.core._plyparse import (
    BYTE_ORDER,
    ENCODINGS,
    PLY_TYPES,
    Encoding,
    ListProperty,
    PlyElement,
    ScalarProperty,
    dtype_of,
    row_ramp,
)
from scanclean.core._types import Indices
from scanclean.core.errors import PlyFormatError

if TYPE_CHECKING:
    from scanclean.core.plyio import PlyCloud

#: Rows encoded at a time by :meth:`PlyWriter.write` (bounds the encoder's temporary memory).
ROWS_PER_CHUNK = 1 << 16


class PlyWriter:
    """Write a PLY file element by element, rows in chunks, after a header with final counts.

    Parameters
    ----------
    target : path or binary stream
        A path is opened (and closed by :meth:`close`); a stream is written and left open.
    layout : PlyCloud
        The file's structure: element names and order, property names, types and order,
        comments and ``obj_info``. Its rows are not written; pass them to :meth:`write`.
    counts : mapping of str to int, optional
        Row counts to declare instead of the layout's (e.g. ``{"vertex": n}`` when the layout
        holds no vertex rows and the vertices arrive tile by tile).
    encoding : {"ascii", "binary_little_endian", "binary_big_endian"}, optional
        Default: ``layout.encoding``.

    Notes
    -----
    Rows go to the elements in file order: :meth:`write` appends to the first element that
    still misses rows, so write every row of an element before the rows of the next one.
    Elements without properties or rows need no call. :meth:`close` (or leaving the ``with``
    block) checks that every element got exactly its declared count; a writer used as a
    context manager skips that check when the block raised, and only closes the file (which is
    then incomplete: write to a temporary name and rename, as the CLI does). Example, a tiled
    run writing its vertices tile by tile and then the faces::

        layout = out_of_first_tile.take_vertices(np.zeros(0, np.int64))  # no rows
        counts = {"vertex": n_kept, "face": faces.count}
        with PlyWriter(path, layout, counts=counts) as writer:
            for tile in tiles:
                writer.write(tile.element("vertex"))  # the layout's properties, in order
            writer.write(faces)                       # re-indexed by the caller

    Raises
    ------
    ValueError
        Unknown encoding or element in ``counts``; from :meth:`write`: rows of the wrong
        element, with other properties or types, or more rows than declared; from
        :meth:`close`: an element short of rows. :class:`~core.errors.PlyFormatError` if a
        list is longer than its count type allows. ``OSError`` from the target.
    """

    def __init__(
        self,
        target: str | os.PathLike[str] | BinaryIO,
        layout: PlyCloud,
        *,
        counts: Mapping[str, int] | None = None,
        encoding: Encoding | None = None,
    ) -> None:
        self.encoding = check_encoding(layout.encoding if encoding is None else encoding)
        declared = {e.name: e.count for e in layout.elements}
        for name, count in (counts or {}).items():
            if name not in declared or count < 0:
                raise ValueError(f"counts: no element {name!r} or a negative count {count}")
            declared[name] = count
        self._elements = [(e, declared[e.name]) for e in layout.elements]
        self._written = [0] * len(self._elements)
        self._current = 0
        head = _header(layout, self.encoding, declared)
        if isinstance(target, str | os.PathLike):
            self._stream: BinaryIO = Path(target).open("wb")  # noqa: SIM115 - closed by close()
            self._owned = True
        else:
            self._stream, self._owned = target, False
        try:
            self._stream.write(head)
        except BaseException:
            self._close_stream()
            raise

    def write(self, rows: PlyElement) -> None:
        """Append ``rows`` (``rows.count`` rows of the current element, its properties)."""
        while self._current < len(self._elements) and self._missing(self._current) == 0:
            self._current += 1
        if self._current == len(self._elements):
            raise ValueError(f"element {rows.name!r}: every element already has its rows")
        layout, _ = self._elements[self._current]
        if rows.name != layout.name:
            raise ValueError(f"rows of element {rows.name!r}, expected {layout.name!r} next")
        if _signature(rows) != _signature(layout):
            raise ValueError(
                f"element {rows.name!r}: properties {_signature(rows)} differ from the "
                f"header's {_signature(layout)}"
            )
        if rows.count > self._missing(self._current):
            raise ValueError(
                f"element {rows.name!r}: {rows.count} rows exceed the "
                f"{self._missing(self._current)} still declared"
            )
        for p in rows.properties:
            if isinstance(p, ListProperty):
                check_list_counts(rows, p)
        for first in range(0, rows.count, ROWS_PER_CHUNK):
            part = row_slice(rows, first, min(rows.count, first + ROWS_PER_CHUNK))
            if self.encoding == "ascii":
                self._stream.write(_ascii_text(part).encode("ascii"))
            else:
                self._stream.write(_binary_bytes(part, BYTE_ORDER[self.encoding]))
        self._written[self._current] += rows.count

    def close(self) -> None:
        """Check every element got its declared rows, then close a target opened by path."""
        try:
            short = [
                f"{e.name!r} has {self._written[i]} of {count} rows"
                for i, (e, count) in enumerate(self._elements)
                if e.properties and self._missing(i)
            ]
            if short:
                raise ValueError("incomplete PLY: element " + ", ".join(short))
        finally:
            self._close_stream()

    def __enter__(self) -> PlyWriter:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        trace: types.TracebackType | None,
    ) -> None:
        if kind is None:
            self.close()
        else:
            self._close_stream()

    def _missing(self, index: int) -> int:
        element, count = self._elements[index]
        return count - self._written[index] if element.properties else 0

    def _close_stream(self) -> None:
        if self._owned:
            self._stream.close()


def check_encoding(encoding: str) -> Encoding:
    """``encoding`` if it is a PLY encoding, else ``ValueError``."""
    for known in ENCODINGS:
        if encoding == known:
            return known
    raise ValueError(f"unknown PLY encoding {encoding!r}; expected one of {ENCODINGS}")


def row_slice(element: PlyElement, first: int, last: int) -> PlyElement:
    """Rows ``first:last`` of ``element`` as views (list entries sliced by their offsets)."""
    props: list[ScalarProperty | ListProperty] = []
    for p in element.properties:
        if isinstance(p, ScalarProperty):
            props.append(ScalarProperty(p.name, p.type_name, p.values[first:last]))
        else:
            offsets = p.offsets
            values = p.values[offsets[first] : offsets[last]]
            counts = p.counts[first:last]
            props.append(ListProperty(p.name, p.count_type_name, p.type_name, counts, values))
    return PlyElement(element.name, last - first, tuple(props))


def _signature(element: PlyElement) -> list[tuple[str, ...]]:
    return [
        (p.name, p.count_type_name, p.type_name)
        if isinstance(p, ListProperty)
        else (p.name, p.type_name)
        for p in element.properties
    ]


def _header(layout: PlyCloud, encoding: Encoding, counts: Mapping[str, int]) -> bytes:
    lines = ["ply", f"format {encoding} 1.0"]
    lines += [f"comment {c}" if c else "comment" for c in layout.comments]
    lines += [f"obj_info {c}" if c else "obj_info" for c in layout.obj_info]
    for e in layout.elements:
        lines.append(f"element {e.name} {counts[e.name]}")
        for p in e.properties:
            if isinstance(p, ListProperty):
                lines.append(f"property list {p.count_type_name} {p.type_name} {p.name}")
            else:
                lines.append(f"property {p.type_name} {p.name}")
    return ("\n".join(lines) + "\nend_header\n").encode("utf-8")


def check_list_counts(element: PlyElement, prop: ListProperty) -> None:
    """Raise :class:`PlyFormatError` if a row of ``prop`` has more entries than its count type
    can say."""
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
