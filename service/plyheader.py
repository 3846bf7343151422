"""A quick look at a PLY header: format and element counts, without reading the body.

The service uses it to refuse, at upload time, files that are not PLY at all or that declare
more vertices than it accepts. It parses with the core's own header parser
(:func:`core._plyparse.parse_header`), the one the worker's reader uses, so the upload check and
the worker cannot disagree about what a header declares (a comment hiding an ``element`` line
behind a vertical tab, an ``end_header`` inside a comment).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from scanclean.core._plyparse import parse_header
from scanclean.core.errors import PlyFormatError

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
