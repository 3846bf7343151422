"""The memory model of an untiled run, and the tile size that keeps a job within a budget."""

from __future__ import annotations

from scanclean.core.neighbors import CHUNK
from scanclean.core.params import DenoiseParams

#: Peak bytes of an untiled job: BASE + n · (_PER_POINT + _PER_NEIGHBOUR · k) + min(n, CHUNK)
#: · k · _GATHER, fitted by ``python -m bench.tiling memory`` to the peak RSS of whole
#: processes (numpy, scipy, numba loaded; a torus with 1 % outliers) at 0.1M-4M points and
#: k = 24-256, above every one of them (4M points at k 24: 4,374 MiB; at k 64: 5,223 MiB;
#: 1M at k 256: 2,561 MiB), and to the service's calibration (:mod:`service.budget`: 55k
#: points at k 256, 382 MiB above the idle worker), whose clouds fit in one chunk.
BASE_BYTES = 330 * 2**20
_PER_POINT_BYTES = 960
_PER_NEIGHBOUR_BYTES = 5
#: One gathered (rows, k, 3) float64 array of a chunk of rows (:data:`core.neighbors.CHUNK`):
#: the transient that does not grow with n.
_GATHER_BYTES = 24
#: Bytes per point the driver of a tiled run holds for the whole cloud: the input and stage
#: 1's positions (24 + 24), counts, flags and tile rows (~30), the width statistics (24), the
#: stitched positions, normals and segments (52, and as much again while concatenating).
DRIVER_BYTES = 200
#: Per point, what a program that reads a scan file and writes the result holds besides the
#: driver: the cloud as read (all its properties) and the cloud to write (the kept points
#: and the added properties). The CLI and the service add it to DRIVER_BYTES: without it a
#: 10.1M-point scan under ``--memory-budget 3G`` peaked at 3,782 MiB (bench.tiling big).
CLOUD_BYTES = 120


def estimate_peak_bytes(
    n_points: int, params: DenoiseParams | None = None, *, base_bytes: int = BASE_BYTES
) -> int:
    """Peak memory of an untiled :func:`core.pipeline.denoise` of ``n_points`` points (bytes).

    A model of the process's peak RSS fitted by ``python -m bench.tiling memory``: 960 + 5 k
    bytes a point (the input, its copies in the working orders, the kd-trees, stage 1's
    32-neighbour tables, the ``(n, k)`` graph of stage 2, the orientation tree) and one
    chunk's gather of ``min(n, 65,536) · k · 24`` bytes, over a base of 330 MiB. k is
    ``small_scale.k``, or ``k_max`` when it is automatic (the estimate is then an upper
    bound); it counts 0 with stage 2 off. At k 64: 1.3 KB a point.

    Parameters
    ----------
    n_points : int
    params : DenoiseParams, optional
    base_bytes : int
        The fixed part: a fresh process's libraries and buffers (the default), or less when
        the budget is counted above an idle process that has them loaded (the service's
        workers, :mod:`service.budget`).
    """
    params = params or DenoiseParams()
    k = _neighbours(params)
    return int(base_bytes + _job_bytes(n_points, k))


def _job_bytes(n_points: int, k: int) -> int:
    """Peak bytes of an untiled job of ``n_points`` points above the base (see above)."""
    gather = min(n_points, CHUNK) * k * _GATHER_BYTES
    return n_points * (_PER_POINT_BYTES + _PER_NEIGHBOUR_BYTES * k) + gather


def _neighbours(params: DenoiseParams) -> int:
    """The k the model costs: ``small_scale.k``, ``k_max`` when automatic, 0 without stage 2."""
    ss = params.small_scale
    return (ss.k or ss.k_max) if ss.enabled else 0


def tile_points_for_budget(
    n_points: int,
    budget_bytes: int,
    params: DenoiseParams | None = None,
    *,
    base_bytes: int = BASE_BYTES,
    driver_bytes: int = DRIVER_BYTES,
) -> int | None:
    """Tile size that keeps a job within ``budget_bytes``, or None when it fits untiled.

    The driver holds ``driver_bytes`` per point of the whole cloud; a tile (with its halo,
    taken as doubling it at worst) and one chunk's gather must fit in what is left.

    Parameters
    ----------
    n_points : int
    budget_bytes : int
    params : DenoiseParams, optional
    base_bytes : int
        As :func:`estimate_peak_bytes`.
    driver_bytes : int
        Per point of the whole cloud held by the driver (more when it also holds a cloud
        to write, as the service and the CLI do).

    Raises
    ------
    ValueError
        When the budget cannot hold even the driver's share.
    """
    if estimate_peak_bytes(n_points, params, base_bytes=base_bytes) <= budget_bytes:
        return None
    k = _neighbours(params or DenoiseParams())
    free = budget_bytes - base_bytes - driver_bytes * n_points
    # The largest tile whose doubled job fits (_job_bytes grows with n): within one chunk
    # every point gathers, beyond it only one chunk does.
    tile = free // (2 * (_PER_POINT_BYTES + (_PER_NEIGHBOUR_BYTES + _GATHER_BYTES) * k))
    if 2 * tile > CHUNK:
        tile = (free - CHUNK * k * _GATHER_BYTES) // (
            2 * (_PER_POINT_BYTES + _PER_NEIGHBOUR_BYTES * k)
        )
    if tile < 10_000:
        raise ValueError(
            f"a memory budget of {budget_bytes / 2**20:.0f} MiB is too small for "
            f"{n_points} points (holding the cloud alone takes "
            f"{(base_bytes + driver_bytes * n_points) / 2**20:.0f} MiB)"
        )
    return int(tile)


__all__ = [
    "BASE_BYTES",
    "CLOUD_BYTES",
    "DRIVER_BYTES",
    "estimate_peak_bytes",
    "tile_points_for_budget",
]
