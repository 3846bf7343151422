"""LAS and LAZ (ASPRS LAS 1.0–1.4, LAZ through laspy's ``lazrs`` backend): the ``las`` extra.

Reading keeps everything the file carries:

* ``x y z`` as ``double``, i.e. the stored integers times the header's scale plus its offset;
* every dimension of the point format (``intensity``, the return and flag bit fields, the
  ``classification``, ``scan_angle``, ``gps_time``, ``red green blue``, ``nir`` ...) under
  laspy's names, in the dimension's own dtype (bit fields as ``uchar``);
* every extra-bytes dimension (names with spaces get ``_``; a dimension of ``k`` elements
  becomes ``name_0 .. name_{k-1}``), scaled ones as ``double``;
* the header (version, point format, scales, offsets, global encoding, system identifier,
  generating software, creation date, file source id, GUID) and every VLR and EVLR as raw
  bytes, in the ``scanclean.las`` format record (see :mod:`core.formats._common`).

Writing restores the record: the same version, point format, scales and offsets (so unmoved
points get back their exact integers), VLRs and header fields; properties the point format does
not hold (the pipeline's ``label``, ``reason``, ``segment`` ...) become extra-bytes dimensions.
A cloud without a record (e.g. from a PLY) is written as LAS 1.4 point format 6, 7 (with
``red green blue``) or 8 (with ``nir`` too), 8-bit colours scaled to 16 bits (× 257), with a
scale of the smallest power of ten that holds the extent in 32-bit integers. PLY comments and
foreign ``obj_info`` lines go into a ``scanclean`` VLR and come back on reading.

Removed points kept in the output (``output.removed="keep"``: the pipeline's ``label`` ≠ 0,
with its ``reason`` beside it) get the ASPRS classification ``noise_class`` (7, low noise, by
default; 18, high noise, is defined for point formats 6 and later); kept points keep theirs.
"""

from __future__ import annotations

import base64
import datetime as dt
import io
import json
import uuid
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from scanclean.core.formats._common import (
    CloudFormatError,
    OutputFormatError,
    cloud_from_columns,
    foreign_obj_info,
    get_record,
    require,
    scalar_columns,
    with_record,
)
from scanclean.core.params import OutputParams
from scanclean.core.plyio import PlyCloud

#: ASPRS classification of removed points by default: 7 "low point (noise)".
LOW_NOISE = 7
#: ASPRS classification 18 "high noise" (point formats 6–10 only).
HIGH_NOISE = 18
#: The VLR that carries PLY comments and foreign obj_info lines.
_VLR_USER, _VLR_RECORD = "scanclean", 1
#: The pipeline's pair of output properties (their default names) that marks removed points
#: (a lone label of some other tool's is left alone).
_LABEL, _REASON = OutputParams().label_name, OutputParams().reason_name
_KIND_CODES = {0: "i", 1: "u", 2: "f"}  # laspy DimensionKind: signed, unsigned, floating


def _laspy() -> Any:
    return require("laspy", extra="las", format="LAS")


def is_compressed(head: bytes) -> bool:
    """Whether a LAS header's point-format byte (offset 104) marks LAZ compression."""
    return len(head) > 104 and bool(head[104] & 0xC0)


def read_las(data: bytes) -> PlyCloud:
    """Read a LAS or LAZ file's bytes.

    Raises
    ------
    MissingExtraError
        laspy (or, for LAZ, lazrs) is not installed.
    CloudFormatError
        laspy cannot parse the file.
    """
    laspy = _laspy()
    unreadable: tuple[type[Exception], ...] = (laspy.errors.LaspyException, ValueError, EOFError)
    if is_compressed(data):
        # A truncated or corrupt LAZ fails in the decompressor, with lazrs's own error.
        unreadable += (require("lazrs", extra="las", format="LAZ").LazrsError,)
    try:
        las = laspy.read(io.BytesIO(data))
    except unreadable as exc:
        raise CloudFormatError(f"cannot read the file: {exc}", format="las") from None
    header = las.header
    if len(las.points) != header.point_count:
        raise CloudFormatError(
            f"truncated: the header declares {header.point_count} points, the file holds "
            f"{len(las.points)}",
            format="las",
        )
    columns: dict[str, npt.NDArray[Any]] = {
        axis: np.asarray(getattr(las, axis), dtype=np.float64) for axis in "xyz"
    }
    extra_bytes = []
    for dim in las.point_format.dimensions:
        if dim.name in ("X", "Y", "Z"):
            continue
        values = np.asarray(las[dim.name])
        base = dim.name.replace(" ", "_")
        names = [base] if values.ndim == 1 else [f"{base}_{i}" for i in range(values.shape[1])]
        for j, name in enumerate(names):
            columns[name] = values if values.ndim == 1 else values[:, j].copy()
        if not dim.is_standard:
            extra_bytes.append(_extra_record(dim, names))
    carried, vlrs = _split_vlrs(header.vlrs)
    record = {
        "version": str(header.version),
        "point_format": int(header.point_format.id),
        "compressed": bool(header.are_points_compressed),
        "scales": [float(s) for s in header.scales],
        "offsets": [float(o) for o in header.offsets],
        "global_encoding": int(header.global_encoding.value),
        "system_identifier": header.system_identifier,
        "generating_software": header.generating_software,
        "creation_date": header.creation_date.isoformat() if header.creation_date else None,
        "file_source_id": int(header.file_source_id),
        "uuid": str(header.uuid),
        "extra_bytes": extra_bytes,
        "vlrs": vlrs,
        "evlrs": _split_vlrs(header.evlrs or [])[1],
    }
    cloud = cloud_from_columns(
        columns,
        comments=tuple(carried.get("comments", ())),
        obj_info=tuple(carried.get("obj_info", ())),
    )
    return with_record(cloud, "las", record)


def _extra_record(dim: Any, names: list[str]) -> dict[str, Any]:
    """How to re-create one extra-bytes dimension (laspy ``ExtraBytesParams``)."""
    size = dim.num_bits // 8 // dim.num_elements
    code = f"{_KIND_CODES[dim.kind.value]}{size}"

    def listed(values: Any) -> list[float] | None:
        return None if values is None else [float(v) for v in np.atleast_1d(values)]

    return {
        "name": dim.name,
        "columns": names,
        "type": code if dim.num_elements == 1 else f"{dim.num_elements}{code}",
        "description": dim.description,
        "scales": listed(dim.scales),
        "offsets": listed(dim.offsets),
        "no_data": listed(dim.no_data),
    }


def _split_vlrs(vlrs: Any) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The scanclean VLR's content, and every other VLR as raw bytes (extra bytes excluded:
    laspy writes that one from the dimensions)."""
    carried: dict[str, Any] = {}
    out = []
    for vlr in vlrs:
        if (vlr.user_id, vlr.record_id) == ("LASF_Spec", 4):
            continue
        data = bytes(vlr.record_data_bytes())
        if (vlr.user_id, vlr.record_id) == (_VLR_USER, _VLR_RECORD):
            carried = json.loads(data.decode("utf-8"))
            continue
        out.append(
            {
                "user_id": vlr.user_id,
                "record_id": int(vlr.record_id),
                "description": vlr.description,
                "data": base64.b64encode(data).decode("ascii"),
            }
        )
    return carried, out


def write_las(
    target: IO[bytes], cloud: PlyCloud, *, compress: bool, noise_class: int = LOW_NOISE
) -> None:
    """Write ``cloud`` as LAS (``compress=False``) or LAZ to a binary stream.

    Parameters
    ----------
    target : binary file object
    cloud : PlyCloud
        Scalar vertex properties only; other elements (faces) are not written.
    compress : bool
        LAZ (needs ``lazrs``) instead of LAS.
    noise_class : int
        ASPRS classification given to points whose ``label`` is not 0 (kept), when the cloud
        has the pipeline's ``label`` and ``reason``; 0–31 for point formats 0–5, 0–255 for 6–10.

    Raises
    ------
    MissingExtraError
        laspy, or lazrs for LAZ, is not installed.
    OutputFormatError
        NaN/Inf coordinates, coordinates beyond the 32-bit range of the scale and offset, a
        value a dimension cannot hold, a vertex list property, or a ``noise_class`` the point
        format cannot hold (its ``field`` names the parameter to change).
    """
    laspy = _laspy()
    if compress:
        require("lazrs", extra="las", format="LAZ")
    columns = scalar_columns(cloud, format="las")
    points = cloud.points()
    bad = int(np.count_nonzero(~np.isfinite(points).all(axis=1)))
    if bad:
        raise OutputFormatError(
            f"{bad} points have NaN/Inf coordinates, which LAS cannot store; drop them "
            "(output.removed='drop') or write PLY",
            format="las",
            field="output.removed",
        )
    record = get_record(cloud, "las")
    header = _header(laspy, record, points, _point_format(columns))
    standard = set(header.point_format.standard_dimension_names) - {"X", "Y", "Z"}
    extras = _extras(record, columns, standard)
    if extras:
        header.add_extra_dims([_extra_params(laspy, e) for e in extras])
    carried = {"comments": list(cloud.comments), "obj_info": list(foreign_obj_info(cloud))}
    if any(carried.values()):
        text = json.dumps(carried, separators=(",", ":")).encode("utf-8")
        header.vlrs.append(laspy.VLR(_VLR_USER, _VLR_RECORD, "PLY comments, obj_info", text))
    _check_noise_class(noise_class, header.point_format.id, {_LABEL, _REASON} <= set(columns))
    las = laspy.LasData(
        header, points=laspy.ScaleAwarePointRecord.zeros(len(points), header=header)
    )
    _check_range(points, header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    for name in sorted(standard & set(columns)):
        _assign(las, name, _standard_values(name, columns[name], record is None))
    for e in extras:
        values = [columns[c] for c in e["columns"]]
        _assign(las, e["name"], values[0] if len(values) == 1 else np.stack(values, axis=1))
    if {_LABEL, _REASON} <= set(columns):
        classification = np.array(las.classification)
        classification[columns[_LABEL] != 0] = noise_class
        las.classification = classification
    if record is not None and record["evlrs"]:
        las.evlrs = laspy.vlrs.vlrlist.VLRList(_vlrs(laspy, record["evlrs"]))
    try:
        las.write(target, do_compress=compress)
    except (laspy.errors.LaspyException, ValueError) as exc:
        raise OutputFormatError(f"cannot write the file: {exc}", format="las") from None


def _header(
    laspy: Any, record: dict[str, Any] | None, points: npt.NDArray[np.float64], point_format: int
) -> Any:
    """The LAS header of the record, or a new LAS 1.4 one fitted to ``points``."""
    if record is None:
        header = laspy.LasHeader(point_format=point_format, version="1.4")
        header.offsets, header.scales = _scale_offset(points)
        header.generating_software = "scanclean"
        return header
    header = laspy.LasHeader(point_format=record["point_format"], version=record["version"])
    header.scales = np.array(record["scales"])
    header.offsets = np.array(record["offsets"])
    header.global_encoding.value = record["global_encoding"]
    header.system_identifier = record["system_identifier"]
    header.generating_software = record["generating_software"]
    if record["creation_date"]:
        header.creation_date = dt.date.fromisoformat(record["creation_date"])
    header.file_source_id = record["file_source_id"]
    header.uuid = uuid.UUID(record["uuid"])
    header.vlrs.extend(_vlrs(laspy, record["vlrs"]))
    return header


def _vlrs(laspy: Any, records: list[dict[str, Any]]) -> list[Any]:
    """laspy VLRs from their records (raw bytes, base64)."""
    return [
        laspy.VLR(v["user_id"], v["record_id"], v["description"], base64.b64decode(v["data"]))
        for v in records
    ]


def _point_format(columns: dict[str, npt.NDArray[Any]]) -> int:
    """LAS 1.4 point format for a cloud without a record: 6, 7 with colour, 8 with nir."""
    if not {"red", "green", "blue"} <= set(columns):
        return 6
    return 8 if "nir" in columns else 7


def _scale_offset(
    points: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Offset (the box centre) and per-axis scale for a cloud without a LAS record.

    The scale is the smallest power of ten that holds the half extent in a 32-bit integer with
    room to spare (a 100 m scan gets 1e-7 m), but no finer than a few units in the last place
    of the coordinates' doubles (finer steps would only quantise rounding noise).
    """
    if len(points) == 0:
        return np.zeros(3), np.full(3, 1e-3)
    low, high = points.min(axis=0), points.max(axis=0)
    centre = low / 2 + high / 2  # halves first: no overflow near the float64 limit
    half = high / 2 - low / 2
    magnitude = np.maximum(np.abs(low), np.abs(high))
    needed = np.maximum(half / 2.0e9, magnitude * 2.0**-50)
    needed = np.where(needed > 0, needed, 1e-3)  # every point at the origin
    return centre, 10.0 ** np.ceil(np.log10(needed))


def _extras(
    record: dict[str, Any] | None, columns: dict[str, npt.NDArray[Any]], standard: set[str]
) -> list[dict[str, Any]]:
    """The extra-bytes dimensions to write: the record's (where all their columns are still
    there), then one per remaining column that is neither a coordinate nor a standard dimension."""
    taken = {"x", "y", "z"} | standard
    out = []
    for e in (record or {}).get("extra_bytes", []):
        if set(e["columns"]) <= set(columns) - taken:
            out.append(e)
            taken |= set(e["columns"])
    for name, values in columns.items():
        if name not in taken:
            if len(name) > 32:
                raise OutputFormatError(
                    f"property name {name!r} is longer than the 32 characters of a LAS "
                    "extra-bytes name",
                    format="las",
                )
            out.append({"name": name, "columns": [name], "type": values.dtype.str[1:]})
    return out


def _extra_params(laspy: Any, e: dict[str, Any]) -> Any:
    def array(key: str) -> npt.NDArray[np.float64] | None:
        return None if e.get(key) is None else np.array(e[key])

    return laspy.ExtraBytesParams(
        name=e["name"],
        type=e["type"],
        description=e.get("description", ""),
        scales=array("scales"),
        offsets=array("offsets"),
        no_data=array("no_data"),
    )


def _check_noise_class(noise_class: int, point_format: int, has_labels: bool) -> None:
    limit = 255 if point_format >= 6 else 31
    if has_labels and not 0 <= noise_class <= limit:
        raise OutputFormatError(
            f"noise class {noise_class} does not fit LAS point format {point_format} "
            f"(classification 0-{limit}; 18 'high noise' needs point format 6 or later)",
            format="las",
            field="output.las_noise_class",
        )


def _check_range(points: npt.NDArray[np.float64], header: Any) -> None:
    raw = np.round((points - header.offsets) / header.scales) if len(points) else points
    info = np.iinfo(np.int32)
    for j, axis in enumerate("xyz"):
        if raw.size and (raw[:, j].min() < info.min or raw[:, j].max() > info.max):
            raise OutputFormatError(
                f"{axis} coordinates do not fit 32-bit integers with scale {header.scales[j]} "
                f"and offset {header.offsets[j]}",
                format="las",
            )


def _standard_values(name: str, values: npt.NDArray[Any], convert: bool) -> npt.NDArray[Any]:
    """A standard dimension's values; 8-bit colours of a foreign cloud scaled to 16 bits."""
    if convert and name in ("red", "green", "blue", "nir") and values.dtype == np.uint8:
        return values.astype(np.uint16) * np.uint16(257)
    return values


def _assign(las: Any, name: str, values: npt.NDArray[Any]) -> None:
    try:
        las[name] = values
    except (OverflowError, ValueError, TypeError) as exc:
        raise OutputFormatError(f"cannot store property {name!r}: {exc}", format="las") from None
