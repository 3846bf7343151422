"""Receive a multipart upload straight to disk, with a byte cap.

The body is read chunk by chunk from ``request.stream()`` and fed to python-multipart's
streaming parser; the ``scan`` part goes to ``input.ply`` in a fresh folder under
``DATA_DIR/tmp/`` and never sits in memory whole. The cap is checked against
``Content-Length`` before reading and against the bytes received while reading (chunked
bodies). On any failure — too large, malformed, client gone, silent for longer than the
body timeout or trickling below the minimum rate, disk full, cut off by a stopping server
(:mod:`service.cutoff`) — the folder is removed, so a half-received upload leaves nothing
behind. The caller moves a complete folder into
``DATA_DIR/jobs/`` with one rename.

Parsing, hashing and writing run in a worker thread, a megabyte at a time, so a few large
uploads never stall the event loop (``/healthz`` stays fast).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import re
import secrets
import shutil
import time
import unicodedata
from collections import deque
from collections.abc import AsyncGenerator, AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from scanclean.service.cutoff import Cutoff
from scanclean.service.errors import ServiceError, storage_unavailable
from scanclean.service.jobfiles import INPUT, is_disk_full, unwritable

#: Form fields of an upload.
SCAN_FIELD = "scan"
PARAMS_FIELD = "params"
#: Cap on the ``params`` part (JSON text).
MAX_PARAMS_BYTES = 64 * 1024
#: Bytes handed to the parser thread at a time.
_BATCH_BYTES = 1024 * 1024


#: Longest file name most file systems take (bytes of UTF-8); a download's name, suffix
#: included, is kept within it.
MAX_NAME_BYTES = 255
#: Characters dropped from a file name: control and format characters (NUL, newlines, the
#: bidirectional overrides that make "scan\u202eylp.exe" look like "scanexe.ply"), lone
#: surrogates (no UTF-8 for them) and line and paragraph separators. None belongs in a name a
#: browser or a shell saves a file under.
_DROPPED_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Zl", "Zp"})
#: Longest part after a name's last dot that a cut to MAX_NAME_BYTES keeps as an extension.
_MAX_EXTENSION_CHARS = 8


def clean_filename(raw: str) -> str | None:
    """The name a client gave its upload, made safe to echo and to name downloads after.

    The last path component, ``/`` and ``\\`` both taken as separators (a Windows client
    sends ``C:\\scans\\a.ply``; ``..\\..\\x.ply`` kept its ``\\..\\``), without control
    and format characters, without the dots and blanks at its ends (".." became the download
    "...clean.ply"), and at most :data:`MAX_NAME_BYTES` bytes of UTF-8, cut at a character
    before its extension (which names the format). ``None`` when nothing is left.
    """
    name = "".join(c for c in raw if unicodedata.category(c) not in _DROPPED_CATEGORIES)
    name = re.split(r"[/\\]", name)[-1].strip(". ")
    stem, dot, extension = name.rpartition(".")
    if not (dot and stem and len(extension) <= _MAX_EXTENSION_CHARS):
        stem, dot, extension = name, "", ""
    room = MAX_NAME_BYTES - len(f"{dot}{extension}".encode())
    return (fit_bytes(stem, room).rstrip(". ") + dot + extension).strip(". ") or None


def fit_bytes(text: str, limit: int) -> str:
    """The longest prefix of ``text`` whose UTF-8 encoding has at most ``limit`` bytes."""
    encoded = text.encode()
    if len(encoded) <= limit:
        return text
    # errors="ignore" drops the partial character a byte cut may leave at the end
    return encoded[:limit].decode(errors="ignore")


@dataclass
class Upload:
    """A complete upload in its temporary folder."""

    folder: Path
    filename: str | None = None
    content_type: str | None = None  # of the scan part, when the client gave one
    scan_bytes: int = 0
    params_raw: bytes | None = None
    scan_sha256: str = ""

    @property
    def scan_path(self) -> Path:
        """The uploaded scan (any supported format)."""
        return self.folder / INPUT

    def discard(self) -> None:
        """Delete the folder."""
        shutil.rmtree(self.folder, ignore_errors=True)


@dataclass
class _PartState:
    upload: Upload
    header_field: bytearray = field(default_factory=bytearray)
    header_value: bytearray = field(default_factory=bytearray)
    headers: dict[str, str] = field(default_factory=dict)
    target: str | None = None
    file: IO[bytes] | None = None
    params: bytearray = field(default_factory=bytearray)
    seen: set[str] = field(default_factory=set)
    hasher: hashlib._Hash = field(default_factory=hashlib.sha256)
    ended: bool = False

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self.header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self.header_value += data[start:end]

    def on_header_end(self) -> None:
        name = self.header_field.decode("latin-1").strip().lower()
        self.headers[name] = self.header_value.decode("latin-1").strip()
        self.header_field.clear()
        self.header_value.clear()

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self.headers.get("content-disposition", ""))
        name = options.get(b"name", b"").decode("utf-8", errors="replace")
        if name not in (SCAN_FIELD, PARAMS_FIELD):
            raise _bad_form(name or "(unnamed)", "unknown form field; expected 'scan' and 'params'")
        if name in self.seen:
            raise _bad_form(name, "given more than once")
        self.seen.add(name)
        self.target = name
        if name == SCAN_FIELD:
            raw = options.get(b"filename")
            if raw is not None:
                self.upload.filename = clean_filename(raw.decode("utf-8", errors="replace"))
            self.upload.content_type = self.headers.get("content-type")
            self.file = self.upload.scan_path.open("wb")

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self.target == SCAN_FIELD and self.file is not None:
            self.file.write(chunk)
            self.hasher.update(chunk)
            self.upload.scan_bytes += len(chunk)
        elif self.target == PARAMS_FIELD:
            self.params += chunk
            if len(self.params) > MAX_PARAMS_BYTES:
                raise _bad_form(PARAMS_FIELD, f"longer than {MAX_PARAMS_BYTES} bytes")

    def on_part_end(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None
        if self.target == PARAMS_FIELD:
            self.upload.params_raw = bytes(self.params)
        self.target = None
        self.headers = {}

    def on_end(self) -> None:
        self.ended = True

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None


def _bad_form(name: str, message: str) -> ServiceError:
    return ServiceError(
        "invalid-request",
        f"form field '{name}': {message}",
        errors=[{"field": name, "message": message, "type": "form"}],
    )


def _too_large(limit: int) -> ServiceError:
    return ServiceError(
        "upload-too-large", f"the request body exceeds the limit of {limit} bytes", limit=limit
    )


def check_content_length(request: Request, max_bytes: int) -> None:
    """Refuse before reading a body whose declared length exceeds ``max_bytes``.

    Raises
    ------
    ServiceError
        ``upload-too-large``.
    """
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > max_bytes:
        raise _too_large(max_bytes)


def multipart_boundary(request: Request) -> bytes:
    """The boundary of a ``multipart/form-data`` request.

    Raises
    ------
    ServiceError
        ``unsupported-media-type`` for anything else, and for a compressed body
        (``Content-Encoding``: the parts are read as sent, so a gzipped body read as a
        multipart one only said "no boundary found").
    """
    encoding = request.headers.get("content-encoding", "identity").strip().lower()
    if encoding not in ("", "identity"):
        raise ServiceError(
            "unsupported-media-type",
            f"Content-Encoding {encoding!r} is not supported: send the multipart body "
            "uncompressed (a compressed scan format such as LAZ is fine as the file)",
        )
    ctype, options = parse_options_header(request.headers.get("content-type"))
    boundary = options.get(b"boundary")
    if ctype != b"multipart/form-data" or not boundary:
        raise ServiceError(
            "unsupported-media-type",
            "send multipart/form-data with a 'scan' file part and an optional 'params' part "
            f"(got {ctype.decode('latin-1') or 'no content type'!r})",
        )
    return boundary


class _RateFloor:
    """Cut off a body that keeps trickling: after a grace period of ``window_s``, the bytes
    received over the last ``window_s`` (at least) must average ``min_bytes_per_s``.

    The idle timeout alone only bounds the gap between chunks, so a client sending one byte
    every few seconds held its admission slot for ever (17 of them filled a default queue).
    A sliding window, not the average since the start: a fast first megabyte then a trickle
    would otherwise buy an hour. Time counts only while the body is awaited (``wait``), not
    while a batch is parsed and written, so a slow disk is never blamed on the client.
    """

    def __init__(self, min_bytes_per_s: float, window_s: float) -> None:
        self.min_bytes_per_s = min_bytes_per_s
        self.window_s = window_s
        self.clock = 0.0  # seconds spent waiting for the client
        # (clock, bytes received), one each sixteenth of a window at most: about 17 of them
        self._spacing = window_s / 16
        self._marks: deque[tuple[float, int]] = deque([(0.0, 0)])

    def wait(self, seconds: float) -> None:
        """Count ``seconds`` spent waiting for the body."""
        self.clock += seconds

    def check(self, received: int) -> None:
        """Raise ``request-timeout`` when the window's rate is below the floor."""
        if self.min_bytes_per_s <= 0:
            return
        now = self.clock
        if now - self._marks[-1][0] >= self._spacing:
            self._marks.append((now, received))
        # the newest mark at least a window old is the start of the window measured
        while len(self._marks) > 1 and self._marks[1][0] <= now - self.window_s:
            self._marks.popleft()
        since, base = self._marks[0]
        span = now - since
        if span < self.window_s:  # still in the grace period
            return
        rate = (received - base) / span
        if rate < self.min_bytes_per_s:
            raise ServiceError(
                "request-timeout",
                f"the request body arrived at {rate:.0f} bytes/s over the last {span:.0f} s, "
                f"below the service's minimum of {self.min_bytes_per_s:g} bytes/s; the upload "
                "was dropped",
            )


async def _batches(
    request: Request,
    max_bytes: int,
    idle_timeout_s: float,
    min_bytes_per_s: float = 0.0,
    cutoff: Cutoff | None = None,
) -> AsyncGenerator[bytes, None]:
    """The body in batches of about :data:`_BATCH_BYTES`, enforcing the cap, the idle timeout
    between chunks, the minimum rate over a window of ``idle_timeout_s``
    (:class:`_RateFloor`) and the ``cutoff`` (awaited beside each chunk)."""
    stream = request.stream().__aiter__()
    floor = _RateFloor(min_bytes_per_s, idle_timeout_s)
    stopped = None if cutoff is None else asyncio.ensure_future(cutoff.wait())
    received = 0
    batch = bytearray()
    try:
        while True:
            t0 = time.monotonic()
            chunk = await _next_chunk(stream, idle_timeout_s, stopped)
            if stopped is not None and stopped.done():
                raise _cut_off(stopped.result(), received)
            if chunk is None:
                break
            floor.wait(time.monotonic() - t0)
            received += len(chunk)
            if received > max_bytes:
                raise _too_large(max_bytes)
            floor.check(received)
            batch += chunk
            if len(batch) >= _BATCH_BYTES:
                yield bytes(batch)
                batch.clear()
    finally:
        if stopped is not None:
            stopped.cancel()
    if batch:
        yield bytes(batch)


async def _next_chunk(
    stream: AsyncIterator[bytes], timeout_s: float, stopped: asyncio.Future[ServiceError] | None
) -> bytes | None:
    """The next chunk of the body, waiting at most ``timeout_s`` and not past ``stopped``;
    ``None`` at the end of the body or once ``stopped`` is done (the chunk asked for is then
    not read).

    Raises
    ------
    ServiceError
        ``request-timeout``.
    """
    pending = asyncio.ensure_future(anext(stream))
    waited: set[asyncio.Future[Any]] = {pending} if stopped is None else {pending, stopped}
    try:
        await asyncio.wait(waited, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
    finally:  # timed out, stopped or cancelled from outside: stop reading
        if not pending.done():
            pending.cancel()
            await asyncio.wait({pending})
    if stopped is not None and stopped.done():
        return None
    if pending.cancelled():
        raise ServiceError(
            "request-timeout",
            f"the request body sent nothing for {timeout_s:g} s; the upload was dropped",
        )
    try:
        return pending.result()
    except StopAsyncIteration:
        return None


def _cut_off(error: ServiceError, received: int) -> ServiceError:
    """``error`` (of a :class:`~service.cutoff.Cutoff`) for an upload stopped after
    ``received`` body bytes: the detail says so, and the connection is closed after the answer
    (the rest of the body is not read)."""
    return ServiceError(
        error.slug,
        f"{error.detail} (the upload was stopped after {received} bytes of its body; nothing "
        "of it was kept)",
        job_id=error.job_id,
        headers={**error.headers, "Connection": "close"},
        **error.extra,
    )


async def receive_upload(
    request: Request,
    *,
    tmp_root: Path,
    max_bytes: int,
    idle_timeout_s: float = 30.0,
    min_bytes_per_s: float = 0.0,
    cutoff: Cutoff | None = None,
) -> Upload:
    """Stream the multipart body of ``request`` into a new folder under ``tmp_root``, until
    its end or until ``cutoff`` is tripped.

    Raises
    ------
    ServiceError
        ``unsupported-media-type``, ``upload-too-large`` (declared or received),
        ``request-timeout`` (no body bytes for ``idle_timeout_s``, or fewer than
        ``min_bytes_per_s`` a second over the last ``idle_timeout_s`` once that long has
        passed), ``insufficient-storage``
        (the disk filled up), ``invalid-request`` (malformed multipart, missing ``scan``,
        unknown field, client disconnected), or the ``cutoff``'s problem (with
        ``Connection: close``: the rest of the body is not read). The folder is removed in
        every case.
    """
    check_content_length(request, max_bytes)
    boundary = multipart_boundary(request)
    folder = tmp_root / secrets.token_urlsafe(12)
    try:
        await asyncio.to_thread(folder.mkdir, parents=True)
    except OSError as exc:
        raise _disk_error(exc) from None
    upload = Upload(folder)
    state = _PartState(upload)
    try:
        parser = MultipartParser(
            boundary,
            {
                "on_header_field": state.on_header_field,
                "on_header_value": state.on_header_value,
                "on_header_end": state.on_header_end,
                "on_headers_finished": state.on_headers_finished,
                "on_part_data": state.on_part_data,
                "on_part_end": state.on_part_end,
                "on_end": state.on_end,
            },
        )
        batches = _batches(request, max_bytes, idle_timeout_s, min_bytes_per_s, cutoff)
        try:
            async with contextlib.aclosing(batches):  # its cut-off waiter ends with it
                async for batch in batches:
                    await asyncio.to_thread(parser.write, batch)
            await asyncio.to_thread(parser.finalize)
        except FormParserError as exc:
            raise ServiceError("invalid-request", f"malformed multipart body: {exc}") from None
        except OSError as exc:
            raise _disk_error(exc) from None
        except ClientDisconnect:
            raise ServiceError(
                "invalid-request", "the client disconnected before the upload ended"
            ) from None
        if not state.ended:
            raise ServiceError("invalid-request", "the multipart body ended before its last part")
        if SCAN_FIELD not in state.seen:
            raise ServiceError(
                "invalid-request",
                "form field 'scan' (the PLY file) is required",
                errors=[{"field": SCAN_FIELD, "message": "required", "type": "missing"}],
            )
        upload.scan_sha256 = state.hasher.hexdigest()
        return upload
    except BaseException:
        state.close()
        await asyncio.to_thread(upload.discard)
        raise
    finally:
        state.close()


def _disk_error(exc: OSError) -> Exception:
    """A full or unwritable data disk as a problem; any other OSError unchanged."""
    if is_disk_full(exc):
        return ServiceError(
            "insufficient-storage",
            "the data disk filled up while receiving the upload; nothing was kept",
            headers={"Retry-After": "60"},
        )
    cause = unwritable(exc)
    if cause is not None:
        return storage_unavailable(cause, "the upload could not be stored")
    return exc
