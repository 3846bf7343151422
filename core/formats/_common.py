"""What every format module shares: its errors, the optional-extra guard, the metadata records.

Every reader returns the library's one in-memory model, a :class:`~core.plyio.PlyCloud` whose
``vertex`` element holds ``x y z`` and one scalar property per attribute of the format. What the
format carries besides the points (LAS scales, offsets and VLRs, the PCD viewpoint, E57 poses)
goes into one **format record**: an ``obj_info`` line ``scanclean.<format> <json>``. The record
travels through the pipeline untouched (``take_vertices`` and ``with_vertex_properties`` keep
``obj_info``), so the writer of the same format restores it, even after a PLY round trip.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Mapping
from dataclasses import replace
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt

from scanclean.core.errors import ScancleanError
from scanclean.core.plyio import ListProperty, PlyCloud

#: Prefix of the ``obj_info`` line that holds a format record.
RECORD_PREFIX = "scanclean."


class CloudFormatError(ScancleanError, ValueError):
    """A LAS/LAZ, E57, PCD or XYZ input that cannot be read, or a cloud that cannot be written.

    Parameters
    ----------
    message : str
        What is wrong, in words a user can act on.
    format : str
        The format concerned (``"las"``, ``"pcd"`` ...).
    """

    def __init__(self, message: str, *, format: str) -> None:
        self.message = message
        self.format = format
        super().__init__(f"{format.upper()}: {message}")


class OutputFormatError(CloudFormatError):
    """A valid cloud that the output format asked for cannot hold: the request is at fault,
    not the input (a CLI usage error, the service's ``invalid-params``).

    Parameters
    ----------
    message : str
        What the format cannot hold, and what would.
    format : str
        The output format.
    field : str
        Dotted path of the parameter that chose the impossible output (``"output.format"``,
        ``"output.removed"``, ``"output.las_noise_class"``).
    """

    def __init__(self, message: str, *, format: str, field: str = "output.format") -> None:
        super().__init__(message, format=format)
        self.field = field


class UnknownFormatError(CloudFormatError):
    """The content matches no supported format; the message names what was seen."""

    def __init__(self, message: str) -> None:
        super().__init__(message, format="unknown")
        self.args = (message,)  # no "UNKNOWN: " prefix: the message says it all

    def __str__(self) -> str:
        return self.message


class MissingExtraError(ScancleanError, ImportError):
    """A format needs an optional dependency that is not installed.

    Parameters
    ----------
    format : str
        The format (``"LAS"``, ``"E57"`` ...).
    extra : str
        The pip extra that installs it (``"las"``, ``"e57"``, ``"pcd"``).
    module : str
        The module that failed to import.
    """

    def __init__(self, format: str, extra: str, module: str) -> None:
        self.format = format
        self.extra = extra
        self.module = module
        super().__init__(
            f"{format} support needs the optional '{extra}' extra (module '{module}' is not "
            f"installed): pip install 'scanclean[{extra}]'"
        )


def require(module: str, *, extra: str, format: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtraError` naming ``extra``."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(format, extra, module) from None


# ------------------------------------------------------------------------------ format records


def get_record(cloud: PlyCloud, format: str) -> dict[str, Any] | None:
    """The ``scanclean.<format>`` record of ``cloud`` (the last one), or ``None``."""
    key = f"{RECORD_PREFIX}{format} "
    found = [line[len(key) :] for line in cloud.obj_info if line.startswith(key)]
    if not found:
        return None
    record: dict[str, Any] = json.loads(found[-1])
    return record


def foreign_obj_info(cloud: PlyCloud) -> tuple[str, ...]:
    """``obj_info`` lines that are not format records (kept verbatim by every writer)."""
    return tuple(line for line in cloud.obj_info if not line.startswith(RECORD_PREFIX))


def with_record(cloud: PlyCloud, format: str, record: Mapping[str, Any]) -> PlyCloud:
    """``cloud`` with its ``scanclean.<format>`` record replaced by ``record`` (compact JSON)."""
    key = f"{RECORD_PREFIX}{format} "
    kept = tuple(line for line in cloud.obj_info if not line.startswith(key))
    line = key + json.dumps(record, separators=(",", ":"), sort_keys=True)
    return replace(cloud, obj_info=(*kept, line))


# ------------------------------------------------------------------------------------ columns


def cloud_from_columns(
    columns: Mapping[str, npt.NDArray[Any]],
    *,
    comments: tuple[str, ...] = (),
    obj_info: tuple[str, ...] = (),
) -> PlyCloud:
    """A cloud with one vertex element: ``x y z`` first, then ``columns`` in order.

    Parameters
    ----------
    columns : mapping of str to (n,) ndarray
        Must hold ``x``, ``y``, ``z`` (any float dtype: float32 stays float32). Every dtype must
        have a PLY type (see :meth:`PlyCloud.with_vertex_properties`); int64/uint64 columns
        whose values do not fit 32 bits are stored as ``double``.
    """
    n = len(columns["x"])
    cloud = PlyCloud.from_points(np.zeros((n, 3)), comments=comments)
    cloud = cloud.with_vertex_properties({k: _ply_dtype(v) for k, v in columns.items()})
    return replace(cloud, obj_info=obj_info)


def _ply_dtype(values: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """``values`` in a dtype PLY can hold (64-bit integers narrowed when they fit, else double)."""
    if values.dtype.kind in "iu" and values.dtype.itemsize == 8:
        narrow = np.dtype(np.int32 if values.dtype.kind == "i" else np.uint32)
        info = np.iinfo(narrow)
        if values.size == 0 or (values.min() >= info.min and values.max() <= info.max):
            return values.astype(narrow)
        return values.astype(np.float64)
    return values


def list_properties(cloud: PlyCloud) -> list[str]:
    """Names of the vertex list properties of ``cloud`` (only PLY can write them)."""
    return [p.name for p in cloud.element("vertex").properties if isinstance(p, ListProperty)]


def list_properties_text(names: list[str], format: str) -> str:
    """Why ``format`` cannot hold the vertex list properties ``names``."""
    return (
        f"vertex list properties {names} cannot be written; {format.upper()} holds one value "
        "per attribute and point (PLY holds lists)"
    )


def scalar_columns(cloud: PlyCloud, *, format: str) -> dict[str, npt.NDArray[Any]]:
    """Every vertex property of ``cloud`` as ``name -> (n,)`` array, in file order.

    Raises
    ------
    OutputFormatError
        A vertex list property (``format`` holds one value per attribute and point).
    """
    lists = list_properties(cloud)
    if lists:
        raise OutputFormatError(list_properties_text(lists, format), format=format)
    return {name: cloud.vertex_property(name) for name in cloud.vertex_property_names}
