"""Point-cloud file formats: one entry point for PLY, LAS/LAZ, E57, PCD and XYZ/CSV text.

:func:`read_cloud` detects the format from the file's content (its magic bytes; never from the
extension alone) and returns the library's one in-memory model, a
:class:`~core.plyio.PlyCloud` — so :func:`core.pipeline.denoise_cloud` and every writer take
any format. :func:`write_cloud` writes PLY, LAS, LAZ, PCD or XYZ.

======  ========================  =========  ===========================================
format  detected by               extra      module
======  ========================  =========  ===========================================
ply     ``ply`` first line        —          :mod:`core.plyio` (read and write)
las     ``LASF``                  ``las``    :mod:`core.formats.las` (read and write)
laz     ``LASF`` + compressed id  ``las``    :mod:`core.formats.las` (read and write)
e57     ``ASTM-E57``              ``e57``    :mod:`core.formats.e57` (read only)
pcd     PCD header keywords       (``pcd``)  :mod:`core.formats.pcd` (read and write;
                                             ``pcd`` only for binary_compressed)
xyz     text rows of ≥ 3 numbers  —          :mod:`core.formats.xyz` (read and write)
======  ========================  =========  ===========================================

What a format carries besides its columns is kept in a format record (see
:mod:`core.formats._common`), so writing back to the same format restores it.
"""

from __future__ import annotations

import io
import os
import re
import struct
from pathlib import Path
from typing import BinaryIO, Literal, get_args

import numpy as np

from scanclean.core.formats._common import (
    CloudFormatError,
    MissingExtraError,
    OutputFormatError,
    UnknownFormatError,
    get_record,
    list_properties,
    list_properties_text,
)
from scanclean.core.plyio import PlyCloud, read_ply, write_ply

__all__ = [
    "FORMATS",
    "CloudFormatError",
    "Format",
    "MissingExtraError",
    "OutputFormatError",
    "UnknownFormatError",
    "declared_points",
    "detect_format",
    "format_conflict",
    "format_of_media_type",
    "format_of_path",
    "is_pts_path",
    "kept_rows_conflict",
    "output_format",
    "read_cloud",
    "source_format",
    "write_cloud",
]  # also MEDIA_TYPES, SUFFIXES, WRITABLE

Format = Literal["ply", "las", "laz", "e57", "pcd", "xyz"]
FORMATS: tuple[Format, ...] = get_args(Format)
#: Formats :func:`write_cloud` writes.
WRITABLE: tuple[Format, ...] = ("ply", "las", "laz", "pcd", "xyz")
#: File extensions (lower case) -> format, used for output paths only.
EXTENSIONS: dict[str, Format] = {
    ".ply": "ply", ".las": "las", ".laz": "laz", ".e57": "e57", ".pcd": "pcd",
    ".xyz": "xyz", ".txt": "xyz", ".csv": "xyz", ".pts": "xyz", ".asc": "xyz",
}  # fmt: skip
#: The extension written for each format (e.g. a service's result file name).
SUFFIXES: dict[Format, str] = {
    "ply": ".ply", "las": ".las", "laz": ".laz", "e57": ".e57", "pcd": ".pcd", "xyz": ".xyz",
}  # fmt: skip
#: Media types: the registered ones for LAS, LAZ and E57, generic ones for the rest.
MEDIA_TYPES: dict[Format, str] = {
    "ply": "application/octet-stream", "las": "application/vnd.las",
    "laz": "application/vnd.laszip", "e57": "model/e57",
    "pcd": "application/octet-stream", "xyz": "text/plain",
}  # fmt: skip
#: Media types that name a format on input (anything else: detect from the content).
_MEDIA_INPUT: dict[str, Format] = {
    "application/vnd.las": "las", "application/vnd.laszip": "laz", "model/e57": "e57",
    "application/ply": "ply", "model/ply": "ply", "text/csv": "xyz",
}  # fmt: skip
#: Bytes of the file's start that detection looks at.
HEAD_BYTES = 4096

Source = str | os.PathLike[str] | bytes | BinaryIO


def detect_format(head: bytes, *, name: str | None = None) -> Format:
    """The format of a file from its first bytes (:data:`HEAD_BYTES` are enough).

    Parameters
    ----------
    head : bytes
        The start of the file.
    name : str, optional
        The file's name, only to make the error message useful.

    Raises
    ------
    UnknownFormatError
        No format matches; the message shows the first bytes seen.
    """
    from scanclean.core.formats.las import is_compressed
    from scanclean.core.formats.pcd import looks_like_pcd
    from scanclean.core.formats.xyz import looks_like_xyz

    if head.startswith(b"ply") and head[3:4] in (b"\n", b"\r", b""):
        return "ply"
    if head.startswith(b"LASF"):
        return "laz" if is_compressed(head) else "las"
    if head.startswith(b"ASTM-E57"):
        return "e57"
    if looks_like_pcd(head):
        return "pcd"
    if looks_like_xyz(head):
        return "xyz"
    where = f" {name!r}" if name else ""
    seen = repr(head[:24]) if head else "an empty file"
    raise UnknownFormatError(
        f"unrecognised point-cloud file{where}: it starts with {seen}; expected PLY ('ply'), "
        "LAS/LAZ ('LASF'), E57 ('ASTM-E57'), PCD ('# .PCD' / 'VERSION' / 'FIELDS') or "
        "XYZ/CSV text (rows of at least three numbers)"
    )


def format_of_media_type(media_type: str | None) -> Format | None:
    """The format a request's ``Content-Type`` names, or ``None`` (then detect from content).

    Generic types (``application/octet-stream``, ``text/plain``) name none.
    """
    if not media_type:
        return None
    return _MEDIA_INPUT.get(media_type.split(";")[0].strip().lower())


def declared_points(head: bytes, format: Format) -> int | None:
    """The point count a file's header declares, from its first :data:`HEAD_BYTES`, or ``None``.

    Cheap (no body is read), for refusing an oversized upload before reading it: PLY's
    ``element vertex N``, LAS/LAZ's point count (the 64-bit one of LAS 1.4, else the legacy
    32-bit one), PCD's ``POINTS`` (or ``WIDTH`` × ``HEIGHT``). E57 and XYZ declare none here.
    """
    if format == "ply":
        match = re.search(rb"^element\s+vertex\s+(\d+)\s*$", head, re.MULTILINE)
        return int(match.group(1)) if match else None
    if format in ("las", "laz") and len(head) >= 111:
        legacy = int(struct.unpack_from("<I", head, 107)[0])
        if head[25] >= 4 and len(head) >= 255:  # LAS 1.4: uint64 count at byte 247
            return max(legacy, int(struct.unpack_from("<Q", head, 247)[0]))
        return legacy
    if format == "pcd":
        text = head.decode("ascii", "replace")
        points = re.search(r"^POINTS\s+(\d+)\s*$", text, re.MULTILINE)
        if points:
            return int(points.group(1))
        size = [re.search(rf"^{k}\s+(\d+)\s*$", text, re.MULTILINE) for k in ("WIDTH", "HEIGHT")]
        return int(size[0].group(1)) * int(size[1].group(1)) if size[0] and size[1] else None
    return None


def format_of_path(path: str | os.PathLike[str]) -> Format | None:
    """The format an output path's extension names, or ``None``."""
    return EXTENSIONS.get(Path(path).suffix.lower())


def is_pts_path(path: str | os.PathLike[str]) -> bool:
    """Whether an output path asks for Leica PTS (``.pts``), XYZ text's header-less variant."""
    return Path(path).suffix.lower() == ".pts"


def source_format(cloud: PlyCloud) -> Format:
    """The format ``cloud`` was read from (from its format record; ``"ply"`` if none)."""
    las = get_record(cloud, "las")
    if las is not None:
        return "laz" if las.get("compressed") else "las"
    recorded: tuple[Format, ...] = ("e57", "pcd", "xyz")
    for fmt in recorded:
        if get_record(cloud, fmt) is not None:
            return fmt
    return "ply"


def read_cloud(source: Source, *, format: Format | None = None) -> PlyCloud:
    """Read a point cloud of any supported format (a path, its bytes or a binary stream).

    Parameters
    ----------
    source : path, bytes or binary file object
    format : {"ply", "las", "laz", "e57", "pcd", "xyz"}, optional
        Skip detection (e.g. a service told by the content type).

    Raises
    ------
    UnknownFormatError
        The content matches no format.
    MissingExtraError
        The format needs an optional extra that is not installed (named in the message).
    PlyFormatError, CloudFormatError
        The file is malformed (the message says where).
    OSError
        The path cannot be read.
    """
    origin: Path | bytes
    if isinstance(source, str | os.PathLike):
        origin = Path(source)
        with origin.open("rb") as f:
            head = f.read(HEAD_BYTES)
    else:
        raw = source if isinstance(source, bytes | bytearray | memoryview) else source.read()
        origin = bytes(raw)
        head = origin[:HEAD_BYTES]
    name = str(origin) if isinstance(origin, Path) else None
    fmt = format or detect_format(head, name=name)
    if fmt == "ply":
        return read_ply(origin)  # a path stays a path: the PLY reader streams it
    if fmt == "e57":
        from scanclean.core.formats.e57 import read_e57

        return read_e57(origin)
    data = origin.read_bytes() if isinstance(origin, Path) else origin
    if fmt in ("las", "laz"):
        from scanclean.core.formats.las import read_las

        return read_las(data)
    if fmt == "pcd":
        from scanclean.core.formats.pcd import read_pcd

        return read_pcd(data)
    if fmt == "xyz":
        from scanclean.core.formats.xyz import read_xyz

        return read_xyz(data)
    raise ValueError(f"unknown format {fmt!r}; expected one of {FORMATS}")


def output_format(
    cloud: PlyCloud, requested: Format | None = None, *, path: str | os.PathLike[str] | None = None
) -> Format:
    """The format :func:`write_cloud` writes: ``requested``, else ``path``'s extension, else the
    format ``cloud`` was read from (E57, read only, gives PLY), else PLY.

    Raises
    ------
    ValueError
        ``requested`` cannot be written (E57) or is no format.
    """
    fmt = requested or (format_of_path(path) if path is not None else None)
    if fmt is None:
        fmt = source_format(cloud)
        fmt = "ply" if fmt == "e57" else fmt
    if fmt not in WRITABLE:
        raise ValueError(f"cannot write {fmt!r}; writable formats: {', '.join(WRITABLE)}")
    return fmt


def kept_rows_conflict(cloud: PlyCloud, fmt: Format, removed: str) -> str | None:
    """Why ``cloud`` cannot be written as ``fmt`` with ``output.removed = removed``, known
    before the work: LAS/LAZ hold no NaN/Inf coordinate, and ``keep`` writes the input's
    invalid points as they are. ``None`` when it can (the writer may still refuse values
    beyond the format's range)."""
    if fmt not in ("las", "laz") or removed != "keep":
        return None
    bad = int(np.count_nonzero(~np.isfinite(cloud.points()).all(axis=1)))
    if not bad:
        return None
    return (
        f"{bad} points have NaN/Inf coordinates, which {fmt.upper()} cannot store, and "
        "output.removed='keep' would write them; use output.removed='drop' or another format"
    )


def format_conflict(cloud: PlyCloud, fmt: Format) -> str | None:
    """Why ``cloud`` cannot be written as ``fmt`` whatever the parameters, known before the
    work (the writer would raise :class:`OutputFormatError` only after it): LAS/LAZ, PCD and
    XYZ hold no vertex list property. ``None`` when it can (as with
    :func:`kept_rows_conflict`, the writer may still refuse values beyond the format's range).
    The request's ``output.format`` is at fault, not the scan."""
    lists = list_properties(cloud) if fmt != "ply" else []
    return list_properties_text(lists, fmt) if lists else None


def write_cloud(
    target: str | os.PathLike[str] | BinaryIO,
    cloud: PlyCloud,
    *,
    format: Format | None = None,
    noise_class: int = 7,
    pcd_data: str | None = None,
    pts: bool | None = None,
) -> Format:
    """Write ``cloud`` in ``format``; returns the format written.

    Parameters
    ----------
    target : path or binary file object
    cloud : PlyCloud
    format : {"ply", "las", "laz", "pcd", "xyz"}, optional
        Default (:func:`output_format`): the target path's extension (``.ply``, ``.las``,
        ``.laz``, ``.pcd``, ``.xyz``/``.txt``/``.csv``), else the format the cloud was read
        from (its format record), else PLY. E57 is read only: an E57 source defaults to PLY.
    noise_class : int
        LAS/LAZ: ASPRS classification of points whose ``label`` is not 0 (7 low noise;
        18 high noise needs point format 6+).
    pcd_data : {"ascii", "binary", "binary_compressed"}, optional
        PCD: the data encoding (default: the source's, else binary).
    pts : bool, optional
        XYZ: write Leica PTS (a count line, then only ``x y z``, ``intensity`` and ``red green
        blue``: the columns PTS can name). Default: when the target path ends in ``.pts``;
        a caller writing into a buffer for a ``.pts`` file says so.

    Raises
    ------
    ValueError
        A format that cannot be written.
    OutputFormatError
        ``format`` cannot hold ``cloud`` (see :func:`format_conflict`, :func:`kept_rows_conflict`).
    MissingExtraError, CloudFormatError, PlyFormatError
        See the format modules.
    """
    path = target if isinstance(target, str | os.PathLike) else None
    fmt = output_format(cloud, format, path=path)
    if fmt == "ply":
        write_ply(target, cloud)
        return fmt
    buffer = io.BytesIO()
    if fmt in ("las", "laz"):
        from scanclean.core.formats.las import write_las

        write_las(buffer, cloud, compress=fmt == "laz", noise_class=noise_class)
    elif fmt == "pcd":
        from scanclean.core.formats.pcd import write_pcd

        write_pcd(buffer, cloud, data=pcd_data)
    else:
        from scanclean.core.formats.xyz import write_xyz

        if pts is None:
            pts = path is not None and is_pts_path(path)
        write_xyz(buffer, cloud, pts=pts)
    if isinstance(target, str | os.PathLike):
        Path(target).write_bytes(buffer.getvalue())
    else:
        target.write(buffer.getvalue())
    return fmt
