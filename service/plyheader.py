"""A quick look at an upload's header: its format and point count, without reading the body.

The service uses it to refuse, at upload time, files of no known format, formats whose optional
extra is not installed, and files that declare more points than it accepts. The format comes
from the part's content type when that names one, else from the first bytes
(:func:`core.formats.detect_format`). A PLY header is parsed with the core's own header parser
(:func:`core._plyparse.parse_header`), the one the worker's reader uses, so the upload check and
the worker cannot disagree about what a header declares (a comment hiding an ``element`` line
behind a vertical tab, an ``end_header`` inside a comment); the other formats' counts come from
:func:`core.formats.declared_points`.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

from scanclean.core._plyparse import parse_header
from scanclean.core.errors import PlyFormatError
from scanclean.core.formats import (
    HEAD_BYTES,
    CloudFormatError,
    Format,
    MissingExtraError,
    UnknownFormatError,
    declared_points,
    detect_format,
    format_of_media_type,
)

#: A header longer than this is refused (real headers are a few KiB).
MAX_HEADER_BYTES = 1024 * 1024


@dataclass(frozen=True)
class PlyHeader:
    """What the header declares."""

    format: str
    elements: dict[str, int]

    @property
    def vertex_count(self) -> int:
        """Declared vertex count."""
        return self.elements["vertex"]


def read_header(path: Path) -> PlyHeader:
    """Parse the header of the PLY file at ``path`` (reading at most
    :data:`MAX_HEADER_BYTES`).

    Raises
    ------
    PlyFormatError
        Whatever the core's parser refuses (not a PLY file, unknown format, malformed
        ``element`` or ``property`` line, no ``vertex`` element with x/y/z), or no
        ``end_header`` within :data:`MAX_HEADER_BYTES`.
    """
    with path.open("rb") as f:
        head = f.read(MAX_HEADER_BYTES)
    try:
        header = parse_header(head)
    except PlyFormatError as exc:
        if "end_header" in str(exc) and len(head) == MAX_HEADER_BYTES:
            raise PlyFormatError(f"no 'end_header' in the first {MAX_HEADER_BYTES} bytes") from None
        raise
    return PlyHeader(header.encoding, {e.name: e.count for e in header.elements})


#: Modules each format needs beyond the base install: (module, extra, format name).
_EXTRAS: dict[Format, tuple[tuple[str, str, str], ...]] = {
    "las": (("laspy", "las", "LAS"),),
    "laz": (("laspy", "las", "LAZ"), ("lazrs", "las", "LAZ")),
    "e57": (("pye57", "e57", "E57"),),
}


@dataclass(frozen=True)
class ScanHeader:
    """What an upload's start says: its format, the points it declares and how it is encoded."""

    format: Format
    points: int | None
    encoding: str
    """The PLY encoding (``ascii``, ``binary_little_endian`` …); the format's name otherwise."""


def inspect_scan(path: Path, media_type: str | None = None) -> ScanHeader:
    """The format and declared point count of the upload at ``path``.

    Parameters
    ----------
    path : Path
        The uploaded file.
    media_type : str, optional
        The upload's content type; one naming a format (:func:`core.formats.format_of_media_type`)
        skips detection.

    Raises
    ------
    UnknownFormatError
        The first bytes match no format (the message shows them) and the content type names
        none.
    CloudFormatError
        The content type names a format the content is not.
    MissingExtraError
        The format needs an optional extra that is not installed (named in the message).
    PlyFormatError
        A PLY header the core's parser refuses (see :func:`read_header`).
    """
    with path.open("rb") as f:
        head = f.read(HEAD_BYTES)
    fmt = _format(head, media_type)
    if fmt == "ply":
        header = read_header(path)
        return ScanHeader("ply", header.vertex_count, header.format)
    needs = _EXTRAS.get(fmt, ())
    if fmt == "pcd" and b"binary_compressed" in head:
        needs = (("lzf", "pcd", "PCD binary_compressed"),)
    for module, extra, name in needs:
        if importlib.util.find_spec(module) is None:  # find, not import: admission stays cheap
            raise MissingExtraError(name, extra, module)
    return ScanHeader(fmt, declared_points(head, fmt), fmt)


def _format(head: bytes, media_type: str | None) -> Format:
    """The content's format; the one the content type names when the content matches none (a
    text file whose first rows are no numbers). The content wins over a content type naming
    another format, which is refused: a PLY sent as ``application/vnd.las`` is a mistake."""
    named = format_of_media_type(media_type)
    try:
        found = detect_format(head)
    except UnknownFormatError:
        if named is None:
            raise
        return named
    if named is not None and {named, found} not in ({"las", "laz"}, {found}):
        raise CloudFormatError(
            f"the scan part's content type {media_type!r} names {named.upper()}, but the "
            f"content is {found.upper()}; send the right type or application/octet-stream",
            format=named,
        )
    return found
