"""The upload of a scan from its file: a multipart body read from the file as it is sent.

A scan given as bytes goes to httpx as ``files=`` (httpx frames it); a scan given as a path is
never read whole: :func:`upload_request` frames it as httpx would (the same part headers, the
same ``Content-Type`` and an exact ``Content-Length``) and :class:`ScanBody` reads it a chunk at
a time while the request is sent, from the event loop's thread pool under ``AsyncClient``. Each
request opens the file again, so a retried upload sends it whole again.
"""

from __future__ import annotations

import asyncio
import errno
import os
from collections.abc import AsyncIterator, Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import httpx

#: Bytes of the scan read (and handed to the connection) at a time.
READ_BYTES = 1 << 20


class ScanBody(httpx.SyncByteStream, httpx.AsyncByteStream):
    """``head``, the ``size`` bytes of the file at ``path``, ``tail``: the body of one request,
    read as it is sent (by ``httpx.Client`` or ``httpx.AsyncClient``).

    Raises
    ------
    OSError
        While it is sent: the file cannot be read, or its size is no longer ``size`` (the
        request declared that length); ``filename`` is ``path``.
    """

    def __init__(self, head: bytes, path: Path, size: int, tail: bytes) -> None:
        self.head, self.path, self.size, self.tail = head, path, size, tail

    def __iter__(self) -> Iterator[bytes]:
        yield self.head
        with open(self.path, "rb") as file:
            sent = 0
            while chunk := self._next(file, sent):
                yield chunk
                sent += len(chunk)
        yield self.tail

    async def __aiter__(self) -> AsyncIterator[bytes]:
        # Reads may block on the disk: in threads, never in the event loop's.
        yield self.head
        file = await asyncio.to_thread(open, self.path, "rb")
        try:
            sent = 0
            while chunk := await asyncio.to_thread(self._next, file, sent):
                yield chunk
                sent += len(chunk)
        finally:
            file.close()
        yield self.tail

    def _next(self, file: BinaryIO, sent: int) -> bytes:
        """The scan's next chunk, ``sent`` bytes of it sent; ``b""`` at its end. One byte
        past the declared size is asked for at the end, to see a file that grew."""
        chunk = file.read(min(READ_BYTES, self.size - sent + 1))
        if sent + len(chunk) > self.size or (not chunk and sent < self.size):
            raise OSError(
                errno.EIO,
                f"changed size while it was being sent ({self.size} bytes when the upload began)",
                os.fspath(self.path),
            )
        return chunk


def upload_request(
    url: str, headers: Mapping[str, str], path: Path, filename: str, params: str | None
) -> httpx.Request:
    """``POST url``: a form with the part ``scan`` (the file at ``path``, sent as
    ``filename``) and, when given, ``params`` (JSON text), whose scan is read as it is sent.

    Raises
    ------
    OSError
        ``path`` cannot be looked at (its size is the request's ``Content-Length``).
    """
    size = os.stat(path).st_size
    # httpx frames the form with an empty scan: the scan's bytes go where it has none, right
    # after the first blank line (that of the scan part's headers, which hold no line break:
    # httpx escapes those of a file name).
    files: dict[str, Any] = {"scan": (filename, b"", "application/octet-stream")}
    if params is not None:
        files["params"] = (None, params, "application/json")
    framed = httpx.Request("POST", url, headers=headers, files=files)
    head, blank, tail = framed.read().partition(b"\r\n\r\n")
    if not blank:  # httpx always ends a part's headers with one
        raise AssertionError("httpx framed a form part without a blank line")
    head += blank
    sent_headers = dict(framed.headers) | {"content-length": str(len(head) + size + len(tail))}
    return httpx.Request("POST", url, headers=sent_headers, stream=ScanBody(head, path, size, tail))
