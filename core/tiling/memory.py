"""The memory model of an untiled run, and the tile size that keeps a job within a budget."""

from __future__ import annotations

from scanclean.core.params import DenoiseParams

#: Peak bytes of an untiled job: BASE + n · (_PER_POINT + _PER_NEIGHBOUR · k), fitted to the
#: peak RSS of whole processes (numpy, scipy, numba loaded; a torus with 1 % outliers) by
#: ``python -m bench.tiling memory``: 100k points at k 24: 405 MB; 400k at k 24: 640 MB,
#: at k 64: 979 MB; and to the service's calibration (service.budget: 55k points at k 256,
#: 397 MiB above the idle worker), so that it bounds both from above.
BASE_BYTES = 330 * 2**20
_PER_POINT_BYTES = 280
_PER_NEIGHBOUR_BYTES = 27
#: Bytes per point the driver of a tiled run holds for the whole cloud: the input and stage
#: 1's positions (24 + 24), counts, flags and tile rows (~30), the width statistics (24), the
#: stitched positions, normals and segments (52, and as much again while concatenating).
DRIVER_BYTES = 200


def estimate_peak_bytes(
    n_points: int, params: DenoiseParams | None = None, *, base_bytes: int = BASE_BYTES
) -> int:
    """Peak memory of an untiled :func:`core.pipeline.denoise` of ``n_points`` points (bytes).

    A linear model of the process's peak RSS fitted by ``python -m bench.tiling memory``:
    the kd-trees, the ``(n, k)`` neighbour graphs and their batched gathers dominate, so the
    cost per point grows with k (the automatic k is at most ``k_max``, which is used when k
    is unset: the estimate is then an upper bound; k counts 0 with stage 2 off). Measured:
    about 280 + 27 · k bytes per point over a base of 330 MiB (2 KB per point at k 64).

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
    ss = params.small_scale
    k = (ss.k or ss.k_max) if ss.enabled else 0
    return int(base_bytes + n_points * (_PER_POINT_BYTES + _PER_NEIGHBOUR_BYTES * k))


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
    taken as doubling it at worst) must fit in what is left.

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
    free = budget_bytes - base_bytes - driver_bytes * n_points
    per_point = estimate_peak_bytes(1, params, base_bytes=0)
    tile = free // (2 * per_point)
    if tile < 10_000:
        raise ValueError(
            f"a memory budget of {budget_bytes / 2**20:.0f} MiB is too small for "
            f"{n_points} points (holding the cloud alone takes "
            f"{(base_bytes + driver_bytes * n_points) / 2**20:.0f} MiB)"
        )
    return int(tile)


__all__ = ["BASE_BYTES", "DRIVER_BYTES", "estimate_peak_bytes", "tile_points_for_budget"]
