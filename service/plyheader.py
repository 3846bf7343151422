"""A quick look at a PLY header: format and element counts, without reading the body.

The service uses it to refuse, at upload time, files that are not PLY at all or that declare
more vertices than it accepts; everything else about the file is the worker's (the core's
reader's) business.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from scanclean.core.errors import PlyFormatError

#: A header longer than this is refused (real headers are a few KiB).
MAX_HEADER_BYTES = 1024 * 1024
_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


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
    """Parse the header of the PLY file at ``path``.

    Raises
    ------
    PlyFormatError
        Not a PLY file, unknown format, malformed ``element`` line, no ``vertex`` element or
        no ``end_header`` within :data:`MAX_HEADER_BYTES`.
    """
    with path.open("rb") as f:
        head = f.read(MAX_HEADER_BYTES)
    end = head.find(b"end_header")
    if not head.startswith(b"ply"):
        raise PlyFormatError("not a PLY file: it must start with 'ply'", line=1)
    if end < 0:
        raise PlyFormatError(f"no 'end_header' in the first {MAX_HEADER_BYTES} bytes")
    lines = head[:end].decode("ascii", errors="replace").splitlines()
    fmt: str | None = None
    elements: dict[str, int] = {}
    for number, raw in enumerate(lines, start=1):
        words = raw.split()
        if not words or number == 1 or words[0] in ("comment", "obj_info", "property"):
            continue
        if words[0] == "format":
            if len(words) != 3 or words[1] not in _FORMATS or words[2] != "1.0":
                expected = f"format <{'|'.join(_FORMATS)}> 1.0"
                raise PlyFormatError(
                    f"bad format line {raw.strip()!r}: expected '{expected}'",
                    line=number,
                )
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise PlyFormatError(
                    f"bad element line {raw.strip()!r}: expected 'element <name> <count>'",
                    line=number,
                )
            elements[words[1]] = int(words[2])
        else:
            raise PlyFormatError(f"unknown header keyword {words[0]!r}", line=number)
    if fmt is None:
        raise PlyFormatError("the header has no 'format' line", line=2)
    if "vertex" not in elements:
        raise PlyFormatError("the header declares no 'vertex' element", element="vertex")
    return PlyHeader(fmt, elements)
