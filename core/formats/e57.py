"""E57 (ASTM E2807) through pye57 (libE57Format): the ``e57`` extra. Read only.

Every scan of the file is read and the scans are concatenated in file order:

* ``x y z`` (``double``) in the file's world frame: each scan's Cartesian points (or its
  spherical ones, converted: x = r cos(el) cos(az), y = r cos(el) sin(az), z = r sin(el))
  moved by its pose (unit quaternion rotation, then translation). Points whose
  ``cartesianInvalidState`` (or ``sphericalInvalidState``) is not 0 get NaN coordinates, so the
  pipeline labels them ``invalid``;
* ``intensity`` (``float``), ``colorRed/Green/Blue`` as ``red green blue`` (``uchar``), and every
  other point field under its E57 name (``rowIndex``, ``columnIndex``, ``cartesianX`` ... the
  scan's own frame, ``timeStamp``, ``returnIndex``, the ``is*Invalid`` flags, extension fields);
* ``scan_index`` (``ushort``) when the file has more than one scan;
* each scan's name, GUID, pose and point count in the ``scanclean.e57`` format record.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import numpy as np
import numpy.typing as npt

from scanclean.core.formats._common import (
    CloudFormatError,
    cloud_from_columns,
    require,
    with_record,
)
from scanclean.core.plyio import PlyCloud

_RENAMED = {"colorRed": "red", "colorGreen": "green", "colorBlue": "blue"}
#: Fields read through pye57's typed buffers; any other field is read as double.
_INTEGER_FIELDS = {"returnIndex": np.int32, "returnCount": np.int32, "isTimeStampInvalid": np.int8,
                   "isIntensityInvalid": np.int8, "isColorInvalid": np.int8}  # fmt: skip


def read_e57(source: bytes | str | os.PathLike[str]) -> PlyCloud:
    """Read an E57 file (a path, or its bytes: those go through a temporary file).

    Raises
    ------
    MissingExtraError
        pye57 is not installed.
    CloudFormatError
        libE57Format cannot read the file, or it has no scan with coordinates.
    """
    pye57 = require("pye57", extra="e57", format="E57")
    if isinstance(source, bytes):
        with tempfile.TemporaryDirectory() as folder:
            path = os.path.join(folder, "scan.e57")
            with open(path, "wb") as f:
                f.write(source)
            return read_e57(path)
    try:
        e57 = pye57.E57(os.fspath(source))
    except Exception as exc:  # libE57Format raises its own E57Exception
        # Its first line says what is wrong; the rest is a debug dump (the file's path on
        # this machine, libE57's source lines) that a client must not see.
        said = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CloudFormatError(f"cannot read the file: {said}", format="e57") from None
    try:
        scans = [_read_scan(pye57, e57, i) for i in range(e57.scan_count)]
    finally:
        e57.close()
    if not scans:
        raise CloudFormatError("the file holds no scan (data3D is empty)", format="e57")
    columns = _concatenate([columns for columns, _ in scans])
    if len(scans) > 1:
        columns["scan_index"] = np.repeat(
            np.arange(len(scans), dtype=np.uint16), [len(c["x"]) for c, _ in scans]
        )
    return with_record(cloud_from_columns(columns), "e57", {"scans": [r for _, r in scans]})


def _read_scan(
    pye57: Any, e57: Any, index: int
) -> tuple[dict[str, npt.NDArray[Any]], dict[str, Any]]:
    header = e57.get_header(index)
    fields = list(header.point_fields)
    n = int(header.point_count)
    raw = _read_fields(pye57, e57, header, fields, n)
    if {"cartesianX", "cartesianY", "cartesianZ"} <= set(raw):
        local = np.stack([raw["cartesianX"], raw["cartesianY"], raw["cartesianZ"]], axis=1)
        state = raw.get("cartesianInvalidState")
    elif {"sphericalRange", "sphericalAzimuth", "sphericalElevation"} <= set(raw):
        r, az, el = raw["sphericalRange"], raw["sphericalAzimuth"], raw["sphericalElevation"]
        local = np.stack(
            [r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1
        )
        state = raw.get("sphericalInvalidState")
    else:
        raise CloudFormatError(f"scan {index} has neither Cartesian nor spherical coordinates "
                               f"(fields {fields})", format="e57")  # fmt: skip
    rotation = (
        np.asarray(header.rotation, dtype=np.float64)
        if header.has_pose()
        else np.array([1.0, 0, 0, 0])
    )
    translation = (
        np.asarray(header.translation, dtype=np.float64) if header.has_pose() else np.zeros(3)
    )
    world = local @ _rotation_matrix(rotation).T + translation
    if state is not None:
        world[np.asarray(state) != 0] = np.nan
    columns: dict[str, npt.NDArray[Any]] = {"x": world[:, 0], "y": world[:, 1], "z": world[:, 2]}
    for name in fields:
        columns[_RENAMED.get(name, name)] = raw[name]
    record = {
        "name": _text(header, "name"),
        "guid": _text(header, "guid"),
        "rotation": rotation.tolist(),
        "translation": translation.tolist(),
        "points": n,
    }
    return columns, record


def _read_fields(
    pye57: Any, e57: Any, header: Any, fields: list[str], n: int
) -> dict[str, npt.NDArray[Any]]:
    """All point fields of one scan: pye57's typed buffers where it has one, else double."""
    supported = pye57.e57.SUPPORTED_POINT_FIELDS
    buffers = pye57.libe57.VectorSourceDestBuffer()
    out: dict[str, npt.NDArray[Any]] = {}
    for name in fields:
        array = np.empty(n, supported.get(name, "d"))
        buffers.append(pye57.libe57.SourceDestBuffer(e57.image_file, name, array, n, True, True))
        out[name] = array
    if n:
        reader = header.points.reader(buffers)
        reader.read()
        reader.close()
    return {k: v.astype(_INTEGER_FIELDS[k]) if k in _INTEGER_FIELDS else v for k, v in out.items()}


def _rotation_matrix(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``(3, 3)`` rotation of the unit quaternion ``q = (w, x, y, z)`` (normalised first)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _text(header: Any, key: str) -> str | None:
    try:
        return str(header[key].value())
    except Exception:  # the node is optional in E57
        return None


def _concatenate(scans: list[dict[str, npt.NDArray[Any]]]) -> dict[str, npt.NDArray[Any]]:
    """One column per field of any scan; a scan lacking a field gets 0 (NaN for floats)."""
    names = list(dict.fromkeys(name for scan in scans for name in scan))
    out = {}
    for name in names:
        dtype = next(scan[name].dtype for scan in scans if name in scan)
        fill = np.nan if dtype.kind == "f" else 0
        out[name] = np.concatenate(
            [scan.get(name, np.full(len(scan["x"]), fill, dtype)) for scan in scans]
        )
    return out
