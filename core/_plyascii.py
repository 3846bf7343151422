"""PLY wire format, ASCII bodies: parsed as a stream of bounded chunks.

The body is cut into chunks of about :data:`~core._plyparse.CHUNK_BYTES` that end at a line
end. Each chunk is tokenised with a byte table (exactly the whitespace ``bytes.split`` splits
on), its numbers are parsed by numpy's C parser, and its lines are handed to the element they
belong to, which converts them into preallocated columns. Memory is the decoded arrays plus a
few times one chunk, whatever the size of the file: no Python token list, no array of every
number of the body.

Numbers are read as float64, correctly rounded (the reference is Python's ``float``). The fast
path (``np.fromstring``) runs only on chunks made of the characters of decimal numbers, ``inf``
and ``nan``, and is trusted only when it parsed exactly one number per token without stopping;
any other chunk is re-parsed token by token with ``float``, which also names the bad token.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
import numpy.typing as npt

from scanclean.core._plyparse import (
    CHUNK_BYTES,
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

#: Bytes the fast number parser may see: digits, sign, point, exponent, inf/infinity/nan, space.
_NUMERIC = WHITESPACE.copy()
_NUMERIC[list(b"0123456789+-.eEnNaAiIfFtTyY")] = True


def decode_ascii(data: Buffer, header: Header) -> tuple[PlyElement, ...]:
    """Decode an ASCII body chunk by chunk; each row of each element is one line.

    Raises
    ------
    PlyFormatError
        Non-numeric token, a line with the wrong number of values, a bad list count, a value out
        of its type's range, too few lines for the declared rows, or lines left over.
    """
    builders = [_ElementBuilder(spec) for spec in header.elements]
    current = 0  # the element the next line belongs to
    line_base = last_line = header.n_lines
    for at, end in _chunks(data, header.body_offset):
        chunk = bytes(data[at:end])
        starts, lengths, lines, n_tokens = _lines(chunk, line_base)
        values, bad = _numbers(chunk, n_tokens)
        if bad >= 0:
            index = int(np.searchsorted(starts, bad, side="right")) - 1
            element, row = _place(builders, current, index)
            token = shorten(chunk.split()[bad].decode("utf-8", "replace"))
            # A file cut off in the middle of a number ("… 0.25 -") is a truncated file, not
            # a bad value: its last token, with no line end after it.
            cut = end == len(data) and bad == n_tokens - 1 and not chunk.endswith(b"\n")
            what = "truncated body: the file ends inside a value" if cut else "non-numeric value"
            raise PlyFormatError(
                f"{what} '{token}'", line=int(lines[index]), element=element, row=row
            )
        done = 0
        while done < starts.size:
            while current < len(builders) and builders[current].full:
                current += 1
            if current == len(builders):
                raise PlyFormatError("extra data after the last element", line=int(lines[done]))
            take = slice(done, done + min(builders[current].missing, starts.size - done))
            builders[current].add(values, starts[take], lengths[take], lines[take])
            done = take.stop
        line_base += chunk.count(b"\n")
        last_line = int(lines[-1]) if lines.size else last_line
        release(data, at, end)
    for b in builders:
        if not b.full:
            raise PlyFormatError(
                f"truncated body: element '{shorten(b.spec.name)}' declares {b.spec.count} rows, "
                f"the file has {b.filled}",
                element=b.spec.name, row=b.filled, line=last_line + 1,
            )  # fmt: skip
    return tuple(b.finish() for b in builders)


def _chunks(data: Buffer, start: int) -> Iterator[tuple[int, int]]:
    """``(start, end)`` byte ranges of about :data:`CHUNK_BYTES` each ending after a ``\\n``.

    A line longer than a chunk widens that chunk until it holds the line.
    """
    at, size = start, len(data)
    while at < size:
        width = CHUNK_BYTES
        while True:
            end = min(size, at + width)
            cut = end if end == size else data.rfind(b"\n", at, end) + 1
            if cut > at:
                break
            width *= 2
        yield at, cut
        at = cut


def _lines(chunk: bytes, line_base: int) -> tuple[Indices, Indices, Indices, int]:
    """First token, token count and 1-based file line of every non-blank line of ``chunk``.

    Also the number of tokens. ``line_base`` is the file line just before the chunk.
    """
    chars = np.frombuffer(chunk, np.uint8)
    space = WHITESPACE[chars]
    first = ~space
    first[1:] &= space[:-1]
    token_pos = np.flatnonzero(first)
    token_line = np.searchsorted(np.flatnonzero(chars == 10), token_pos, side="right")
    starts = np.flatnonzero(np.diff(token_line, prepend=-1)).astype(np.int64)
    lengths = np.diff(np.append(starts, token_pos.size)).astype(np.int64)
    lines = token_line[starts].astype(np.int64) + line_base + 1
    return starts, lengths, lines, int(token_pos.size)


def _numbers(chunk: bytes, n_tokens: int) -> tuple[npt.NDArray[np.float64], int]:
    """Every token of ``chunk`` as float64, and the index of the first non-numeric one (or -1)."""
    if n_tokens == 0:  # np.fromstring reads a blank string as [-1.0]
        return np.zeros(0), -1
    if _NUMERIC[np.frombuffer(chunk, np.uint8)].all():
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)
            try:
                values = np.fromstring(chunk, dtype=np.float64, sep=" ")
            except (ValueError, DeprecationWarning):  # stopped at a token it cannot read
                values = np.zeros(0)
        if values.size == n_tokens:  # then every token was read whole, as one number
            return values, -1
    tokens = chunk.split()
    out = np.empty(len(tokens))
    for i, token in enumerate(tokens):  # the exact reference, on this chunk only
        number = _float(token)
        if number is None:
            return out, i
        out[i] = number
    return out, -1


def _float(token: bytes) -> float | None:
    """``float(token)``, or ``None`` if it is not a PLY number (Python's ``1_000`` is not)."""
    if b"_" in token:
        return None
    try:
        return float(token)
    except ValueError:
        return None


def _place(builders: list[_ElementBuilder], current: int, ahead: int) -> tuple[str | None, int]:
    """Element and row of the line ``ahead`` lines after the next one to be read."""
    for b in builders[current:]:
        if ahead < b.missing:
            return b.spec.name, b.filled + ahead
        ahead -= b.missing
    return None, ahead


class _ElementBuilder:
    """Collects an element's rows, chunk after chunk; scalar columns are preallocated."""

    def __init__(self, spec: ElementSpec) -> None:
        self.spec = spec
        self.filled = 0
        self.rows = spec.count if spec.props else 0  # rows of no properties take no line
        self.scalars = {
            p.name: np.empty(self.rows, dtype_of(p.type_name))
            for p in spec.props
            if p.count_type is None
        }
        self.lists: dict[str, list[tuple[Indices, npt.NDArray[Any]]]] = {
            p.name: [] for p in spec.props if p.count_type is not None
        }

    @property
    def missing(self) -> int:
        """Rows still to come."""
        return self.rows - self.filled

    @property
    def full(self) -> bool:
        """Whether every declared row has been read."""
        return self.filled == self.rows

    def add(
        self,
        values: npt.NDArray[np.float64],
        starts: Indices,
        lengths: Indices,
        lines: Indices,
    ) -> None:
        """Read the next rows: line ``i`` is ``values[starts[i]:starts[i] + lengths[i]]``."""
        spec, base = self.spec, self.filled

        def fail(message: str, row: int, prop: str | None = None) -> PlyFormatError:
            return PlyFormatError(
                message, element=spec.name, row=base + row, prop=prop, line=int(lines[row])
            )

        ends = starts + lengths
        ptr = starts.copy()
        for p in spec.props:
            short = np.flatnonzero(ptr >= ends)
            if short.size:
                r = int(short[0])
                missing = f"no '{shorten(p.name)}'"
                raise fail(f"too few values on the line ({lengths[r]}): {missing}", r, p.name)
            head = values[ptr]
            if p.count_type is None:
                column, bad, message = convert(head, p.type_name)
                if bad >= 0:
                    raise fail(message, bad, p.name)
                self.scalars[p.name][base : base + starts.size] = column
                ptr = ptr + 1
                continue
            negative = np.flatnonzero(head < 0)
            if negative.size:
                r = int(negative[0])
                raise fail(f"negative list count {head[r]:g}", r, p.name)
            raw_counts, bad, message = convert(head, p.count_type)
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
            entries, bad, message = convert(
                values[np.repeat(ptr + 1, counts) + row_ramp(counts)], p.type_name
            )
            if bad >= 0:
                row = int(np.searchsorted(np.cumsum(counts), bad, side="right"))
                raise fail(message, row, p.name)
            self.lists[p.name].append((counts, entries))
            ptr = ptr + 1 + counts
        extra = np.flatnonzero(ptr != ends)
        if extra.size:
            r = int(extra[0])
            raise fail(
                f"too many values on the line ({lengths[r]}; the row has {ptr[r] - starts[r]})", r
            )
        self.filled += int(starts.size)

    def finish(self) -> PlyElement:
        """The element read (every row must have been added)."""
        props: list[Property] = []
        for p in self.spec.props:
            if p.count_type is None:
                props.append(ScalarProperty(p.name, p.type_name, self.scalars.pop(p.name)))
                continue
            parts = self.lists.pop(p.name)
            counts = np.concatenate([c for c, _ in parts]) if parts else np.zeros(0, np.int64)
            entries = (
                np.concatenate([e for _, e in parts])
                if parts
                else np.zeros(0, dtype_of(p.type_name))
            )
            props.append(ListProperty(p.name, p.count_type, p.type_name, counts, entries))
        return PlyElement(self.spec.name, self.spec.count, tuple(props))


def convert(values: npt.NDArray[np.float64], type_name: str) -> tuple[npt.NDArray[Any], int, str]:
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
