"""What a job will cost, estimated from its PLY header and params before it runs.

The service refuses jobs whose memory estimate exceeds a worker's budget
(``SCANCLEAN_WORKER_MEMORY_BYTES``, 413 ``over-memory-budget``) and jobs whose outputs would not
fit on the data disk (507 ``insufficient-storage``). The worker's hard limit (``RLIMIT_AS``, see
:mod:`service.worker`) backs the estimate up: an estimate that is too low fails that job as
``out-of-memory``, never the machine.

Calibration (``python bench/service.py --calibrate-memory`` prints the table): peak RSS of
``denoise`` on noisy tori with 10 % outliers, one BLAS thread, minus the process's RSS before
the job, on this project's CI machine:

==========  ============================  ==========  ===============  ==========
points      params                        peak MiB    bytes per point  estimate
==========  ============================  ==========  ===============  ==========
55,000      defaults (k auto, ≤ 128)      195         3,718            1.62 ×
220,000     defaults                      483         2,302            1.28 ×
220,000     small_scale.k = 24            317         1,511            1.11 ×
55,000      small_scale.k = 256           381         7,264            1.34 ×
55,000      k = 64, passes = 5            128         2,440            1.70 ×
55,000      large_scale.radius_factor=10  205         3,908            1.54 ×
==========  ============================  ==========  ===============  ==========

(measured 2026-12-24; "estimate" is this module's estimate over the measured peak; the model
before then, 280 + 27 k bytes a point, put the k = 24 row at 0.90 ×).
So memory grows with ``n · k`` (the neighbour tables of stage 2, and below 65,536 points the
gathers of a whole chunk), not with the number of passes (each pass frees the previous one's
tables) nor with the sphere radius (stage 1 works in chunks). The estimate is the core's
(:func:`core.tiling.estimate_peak_bytes`, one model for the library, the CLI and the service)
over this fixed cost instead of a fresh process's (the idle worker has the libraries loaded),
plus the cost of the cloud as read and the cloud to write, and of reading the file. It lies
above every row of the table (an automatic k is costed at ``k_max``, 128; the cloud's own k is
only known once its noise is measured).

A job over the budget is not refused when it fits in tiles: the worker runs it tiled
(:func:`tile_points_for_job`), and admission refuses only a job whose tiled run would not fit
either (``over-memory-budget``). Admission has only the header: it refuses a job with an
automatic k only if it would not fit even at the smallest k (:func:`smallest_k`). The worker
has the cloud, and costs the k its measured noise gives (:func:`tile_points_for_cloud`):
most clouds need far less than ``k_max``, and costing them at it would tile them for
nothing.
"""

from __future__ import annotations

from scanclean.core._types import Points
from scanclean.core.defaults import K_MIN
from scanclean.core.params import DenoiseParams
from scanclean.core.tiling import CLOUD_BYTES, estimate_peak_bytes, tile_points_for_budget

#: Fixed cost of a job beyond the idle worker (kd-trees' overhead, kernels' buffers).
FIXED_BYTES = 64 * 2**20
#: Per point, beyond the core's estimate: the cloud as read (all its properties) and the
#: cloud to write (the kept points and the added properties).
CLOUD_BYTES_PER_POINT = CLOUD_BYTES
#: Peak memory of reading the input, per byte of the file: a binary body is memory-mapped
#: and copied once into the cloud; an ASCII body is parsed in a stream (the core's target
#: is at most 3x the file).
READ_BYTES_PER_FILE_BYTE = {"ascii": 3.0, "binary_little_endian": 1.0, "binary_big_endian": 1.0}
#: Bytes per vertex the worker adds to the result (label, source_index, segment, nx ny nz),
#: written as ASCII text at worst, plus one byte per label in labels.npy.
OUTPUT_BYTES_PER_POINT = 64


def _reading_bytes(encoding: str, input_bytes: int) -> int:
    return int(READ_BYTES_PER_FILE_BYTE.get(encoding, 3.0) * input_bytes)


def estimate_job_bytes(
    vertex_count: int,
    params: DenoiseParams,
    *,
    encoding: str = "binary_little_endian",
    input_bytes: int = 0,
) -> int:
    """Peak memory of one untiled job above an idle worker, in bytes.

    Parameters
    ----------
    vertex_count : int
        Vertices declared in the header.
    params : DenoiseParams
        The job's parameters; ``small_scale.k`` (or ``k_max`` when automatic) sets the size
        of the neighbour tables.
    encoding : str, optional
        The PLY format of the input (``ascii`` costs more to read).
    input_bytes : int, optional
        Size of the input file.

    Returns
    -------
    int
        :func:`core.tiling.estimate_peak_bytes` over :data:`FIXED_BYTES`, plus the clouds
        and the reading (an upper bound on the calibration runs).
    """
    work = estimate_peak_bytes(vertex_count, params, base_bytes=FIXED_BYTES)
    return int(work + CLOUD_BYTES_PER_POINT * vertex_count + _reading_bytes(encoding, input_bytes))


def tile_points_for_job(
    vertex_count: int,
    params: DenoiseParams,
    budget_bytes: int,
    *,
    encoding: str = "binary_little_endian",
    input_bytes: int = 0,
) -> int | None:
    """Tile size that keeps the job within ``budget_bytes`` (above an idle worker), or None
    when it fits untiled, i.e. when :func:`estimate_job_bytes` is within the budget
    (:func:`core.tiling.tile_points_for_budget` on what the reading and the clouds leave).

    Raises
    ------
    ValueError
        Not even a tiled run fits.
    """
    if budget_bytes <= 0:
        return None
    # The reading and the clouds come off the budget; the rest is the core's to split.
    clouds = CLOUD_BYTES_PER_POINT * vertex_count + _reading_bytes(encoding, input_bytes)
    return tile_points_for_budget(
        vertex_count, budget_bytes - clouds, params, base_bytes=FIXED_BYTES
    )


def tile_points_for_cloud(
    points: Points,
    params: DenoiseParams,
    budget_bytes: int,
    *,
    encoding: str = "binary_little_endian",
    input_bytes: int = 0,
) -> int | None:
    """:func:`tile_points_for_job` for a cloud in hand, as the worker has it.

    Admission has only the header: its estimate costs an automatic k at ``k_max``. Where that
    does not fit, the worker costs the k the cloud's measured noise gives instead
    (:func:`core.pipeline.automatic_k`, about 2 s per million points). Most clouds need
    far less than ``k_max``: only those noisy for their spacing grow k that far.

    Raises
    ------
    ValueError
        Not even a tiled run fits at the cloud's own k.
    """
    from scanclean.core.pipeline import automatic_k  # the worker's side: numba is loaded

    n = len(points)
    try:
        tiles = tile_points_for_job(
            n, params, budget_bytes, encoding=encoding, input_bytes=input_bytes
        )
        if tiles is None:
            return None
    except ValueError:
        pass  # perhaps at the cloud's own k
    ss = params.small_scale
    k = automatic_k(points, params) if ss.enabled and ss.k is None else None
    if k is not None:
        params = params.model_copy(update={"small_scale": ss.model_copy(update={"k": k})})
    return tile_points_for_job(n, params, budget_bytes, encoding=encoding, input_bytes=input_bytes)


def smallest_k(params: DenoiseParams) -> DenoiseParams:
    """``params`` with an automatic k at the smallest it resolves to (``core.defaults.K_MIN``,
    or ``k_max`` below it): admission refuses only what cannot fit whatever the cloud's noise;
    the worker costs the k it measures (:func:`tile_points_for_cloud`)."""
    ss = params.small_scale
    if ss.k is not None or not ss.enabled:
        return params
    k = min(K_MIN, ss.k_max)
    return params.model_copy(update={"small_scale": ss.model_copy(update={"k": k})})


def estimate_output_bytes(input_bytes: int, vertex_count: int) -> int:
    """Disk space the job's outputs take at most: a result as large as the input plus the
    added properties, and the labels."""
    return int(input_bytes + OUTPUT_BYTES_PER_POINT * vertex_count + 64 * 1024)
