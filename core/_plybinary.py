"""PLY wire format, binary bodies: fixed-size rows by structured views, lists vectorised.

The body is read straight from the buffer it lies in (``bytes`` or a read-only ``mmap`` of
the file, see :func:`core.plyio.read_ply`); nothing copies the file whole. Variable-length list
rows are located by a pointer-doubling walk over windows of the data (:func:`_walk`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from scanclean.core._plyparse import (
    BYTE_ORDER,
    CHUNK_BYTES,
    PLY_TYPES,
    WHITESPACE,
    Buffer,
    ElementSpec,
    Header,
    ListProperty,
    PlyElement,
    Property,
    ScalarProperty,
    dtype_of,
    release,
    row_ramp,
)
from scanclean.core._types import Indices
from scanclean.core.errors import PlyFormatError, shorten


def decode_binary(data: Buffer, header: Header) -> tuple[PlyElement, ...]:
    """Decode a binary body: fixed-size rows through structured views, lists vectorised.

    ``data`` is the whole file (bytes or a read-only ``mmap``); each element's bytes are
    released from the mapping once decoded (see :func:`release`), so a mapped file costs its
    decoded arrays plus one chunk, not its size twice.

    Raises
    ------
    PlyFormatError
        Too few bytes (with the element, row, property and byte offset), a negative list count,
        a list count running past the data, or bytes other than whitespace after the last
        element.
    """
    order = BYTE_ORDER[header.encoding]
    pos, out = header.body_offset, []
    for spec in header.elements:
        start = pos
        if all(p.count_type is None for p in spec.props):
            element, pos = _binary_scalars(data, pos, spec, order)
        else:
            element, pos = _binary_lists(data, pos, spec, order)
        release(data, start, pos)
        out.append(element)
    extra = _first_non_space(data, pos)
    if extra >= 0:
        raise PlyFormatError(
            f"{len(data) - pos} bytes of extra data after the last element", offset=pos
        )
    return tuple(out)


def _first_non_space(data: Buffer, start: int) -> int:
    """Offset of the first byte at or after ``start`` that is not whitespace, or -1.

    Trailing whitespace (a final newline some writers add) is tolerated, as plyfile and Open3D
    do; anything else is extra data. Scanned in chunks, so a long tail costs no memory.
    """
    for at in range(start, len(data), CHUNK_BYTES):
        tail = np.frombuffer(data, np.uint8, min(CHUNK_BYTES, len(data) - at), at)
        bad = np.flatnonzero(~WHITESPACE[tail])
        if bad.size:
            return at + int(bad[0])
    return -1


def _binary_scalars(
    data: Buffer, pos: int, spec: ElementSpec, order: str
) -> tuple[PlyElement, int]:
    """An element of fixed-size rows: a structured view per chunk of rows, copied by column.

    Chunks of :data:`CHUNK_BYTES` keep the memory of a mapped file to its decoded columns plus
    one chunk (each chunk's pages are released once copied).
    """
    if not spec.props:
        return PlyElement(spec.name, spec.count, ()), pos
    dt = np.dtype([(f"s{j}", order + PLY_TYPES[p.type_name]) for j, p in enumerate(spec.props)])
    available = len(data) - pos
    if available < spec.count * dt.itemsize:
        row, rest = divmod(available, dt.itemsize)
        ends = np.cumsum([dt[j].itemsize for j in range(len(spec.props))])
        prop = spec.props[int(np.searchsorted(ends, rest, side="right"))].name
        raise _truncated(spec, row, prop, pos + row * dt.itemsize)
    columns = [np.empty(spec.count, dtype_of(p.type_name)) for p in spec.props]
    step = max(1, CHUNK_BYTES // dt.itemsize)
    for first in range(0, spec.count, step):  # a loop over chunks, not rows
        last = min(spec.count, first + step)
        at = pos + first * dt.itemsize
        table = np.frombuffer(data, dt, count=last - first, offset=at)
        for j, column in enumerate(columns):
            column[first:last] = table[f"s{j}"]
        release(data, at, at + (last - first) * dt.itemsize)
    props = tuple(
        ScalarProperty(p.name, p.type_name, column)
        for p, column in zip(spec.props, columns, strict=True)
    )
    return PlyElement(spec.name, spec.count, props), pos + spec.count * dt.itemsize


def _truncated(spec: ElementSpec, row: int, prop: str, offset: int) -> PlyFormatError:
    return PlyFormatError(
        f"truncated body: element '{shorten(spec.name)}' is incomplete",
        element=spec.name, row=row, prop=prop, offset=offset,
    )  # fmt: skip


def _binary_lists(data: Buffer, pos: int, spec: ElementSpec, order: str) -> tuple[PlyElement, int]:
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
    data: Buffer, pos: int, spec: ElementSpec, order: str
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


def _binary_row_starts(data: Buffer, pos: int, spec: ElementSpec, order: str) -> Indices:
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


def _row_ends(data: Buffer, start: int, width: int, spec: ElementSpec, order: str) -> Indices:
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
    data: Buffer, q: int, spec: ElementSpec, order: str, row: int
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
