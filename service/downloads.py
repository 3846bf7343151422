"""File downloads that a concurrent DELETE cannot cut short.

Starlette's ``FileResponse`` opens its file only after the status line and headers are sent,
so a job deleted in between leaves a client with a truncated body. :func:`open_download`
opens the file *before* the response starts: the client then gets either the whole file (an
open file survives the deletion of its folder) or, when the file is already gone, a problem.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import BinaryIO
from urllib.parse import quote

from fastapi.responses import StreamingResponse

_CHUNK = 256 * 1024


def _chunks(f: BinaryIO) -> Iterator[bytes]:
    try:
        while chunk := f.read(_CHUNK):
            yield chunk
    finally:
        f.close()


def _content_disposition(filename: str) -> str:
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
) -> StreamingResponse:
    """A response streaming ``path`` from a file opened now.

    Raises
    ------
    FileNotFoundError
        The file (or its job folder) is gone.
    """
    f = await asyncio.to_thread(path.open, "rb")
    size = os.fstat(f.fileno()).st_size
    return StreamingResponse(
        _chunks(f),
        media_type=media_type,
        headers={
            **(headers or {}),
            "content-length": str(size),
            "content-disposition": _content_disposition(filename),
        },
    )
