"""File downloads that a concurrent DELETE cannot cut short.

Starlette's ``FileResponse`` opens its file only after the status line and headers are sent,
so a job deleted in between leaves a client with a truncated body. :func:`open_download`
opens the file *before* the response starts: the client then gets either the whole file (an
open file survives the deletion of its folder) or, when the file is already gone, a problem.

A download answers one byte range (RFC 9110 §14: ``Range: bytes=a-b``, ``a-`` or ``-n``) with
206, so a station on a flaky link resumes a large result instead of starting again; several
ranges, or a malformed header, get the whole file (a server may ignore ``Range``), and so does
an ``If-Range`` that is not the file's current ``ETag``.
"""

from __future__ import annotations

import asyncio
import os
import re
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import BinaryIO
from urllib.parse import quote

from fastapi.responses import StreamingResponse

from scanclean.service.errors import ServiceError

_CHUNK = 256 * 1024
_RANGE = re.compile(r"bytes=([0-9]*)-([0-9]*)")  # ASCII digits only: \d matches any script's


def _chunks(f: BinaryIO, length: int) -> Iterator[bytes]:
    try:
        while length > 0 and (chunk := f.read(min(_CHUNK, length))):
            length -= len(chunk)
            yield chunk
    finally:
        f.close()


def byte_range(header: str | None, size: int, job_id: str | None = None) -> tuple[int, int] | None:
    """The first and last byte (inclusive) that a ``Range`` header asks of a ``size``-byte
    file; ``None`` for the whole file (no header, several ranges, or one malformed).
    ``job_id`` names the job in the problem.

    Raises
    ------
    ServiceError
        ``range-not-satisfiable`` (416, with ``Content-Range: bytes */size``): the range
        starts at or past the end, or asks for the last 0 bytes.
    """
    match = _RANGE.fullmatch((header or "").strip())
    if match is None or match.group(1) == match.group(2) == "":
        return None
    first, last = match.group(1), match.group(2)
    if first == "":  # the last n bytes ("-0" asks for none: unsatisfiable)
        n = _position(last, size)
        start = size - n if n else size
    elif last and _magnitude(last) < _magnitude(first):
        return None  # a last byte before the first: malformed, so ignored
    else:
        start = _position(first, size)
    end = min(_position(last, size), size - 1) if first and last else size - 1
    if start >= size:
        raise ServiceError(
            "range-not-satisfiable",
            f"the range {header!r} lies outside the {size}-byte file",
            job_id=job_id,
            headers={"Content-Range": f"bytes */{size}"},
        )
    return start, end


def _magnitude(digits: str) -> tuple[int, str]:
    """A key that orders decimal digit strings by value, of any length (no ``int``)."""
    significant = digits.lstrip("0")
    return len(significant), significant


def _position(digits: str, size: int) -> int:
    """The byte position ``digits`` names, capped at ``size``.

    The cap comes before ``int``: a number of more than 4,300 digits raised ValueError
    (Python's limit on converting long strings to int), a 500 for ``Range: bytes=0-999…``.
    Any number longer than ``size``'s is past the end anyway.
    """
    if _magnitude(digits)[0] > len(str(size)):
        return size
    return min(int(digits), size)


def content_disposition(filename: str) -> str:
    """``Content-Disposition: attachment`` naming ``filename`` (RFC 6266; UTF-8 when needed)."""
    quoted = quote(filename)
    if quoted != filename:
        return f"attachment; filename*=utf-8''{quoted}"
    return f'attachment; filename="{filename}"'


async def open_download(
    path: Path,
    *,
    filename: str,
    media_type: str = "application/octet-stream",
    headers: Mapping[str, str] | None = None,
    request_headers: Mapping[str, str] | None = None,
    job_id: str | None = None,
) -> StreamingResponse:
    """A response streaming ``path`` from a file opened now: all of it (200), or the byte
    range that ``request_headers`` ask for (206; see the module docstring). ``job_id``
    names the job in a problem.

    Raises
    ------
    FileNotFoundError
        The file (or its job folder) is gone.
    ServiceError
        ``range-not-satisfiable``.
    """
    f = await asyncio.to_thread(path.open, "rb")
    try:
        stat = os.fstat(f.fileno())
        size = stat.st_size
        etag = f'"{stat.st_mtime_ns:x}-{size:x}"'
        asked = request_headers or {}
        if_range = asked.get("if-range")
        span = byte_range(asked.get("range"), size, job_id) if if_range in (None, etag) else None
        start, end = span or (0, size - 1)
        if start:
            f.seek(start)
    except BaseException:
        f.close()
        raise
    length = end - start + 1
    range_headers = {"content-range": f"bytes {start}-{end}/{size}"} if span else {}
    return StreamingResponse(
        _chunks(f, length),
        status_code=206 if span else 200,
        media_type=media_type,
        headers={
            **(headers or {}),
            **range_headers,
            "content-length": str(length),
            "accept-ranges": "bytes",
            "etag": etag,
            "content-disposition": content_disposition(filename),
        },
    )
