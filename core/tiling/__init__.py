"""Big clouds in tiles with halos: plan → stage 1 per tile → widths → stage 2 per tile → stitch.

The denoiser is local except for its scale and a few cloud-wide statistics, and the
segmentation's connected components. A tiled run (DESIGN §6) therefore

1. measures the whole cloud once (:func:`plan_tiles`): the scale (s̄, σ̂) and the parameters
   that depend only on it, exactly as :func:`core.pipeline.denoise` (the same sample of the
   same kd-ordered points), then splits the finite points into tiles of at most
   ``tile_points`` by a kd-split (the widest axis at the median, recursively);
2. runs stage 1 tile by tile (:func:`stage_one_tile`, each tile with a halo of the stage's
   dependence D₁): every owned point's sphere count and fuzzy c-means position. Its
   ``min_neighbors`` threshold is the cloud-wide median count's fraction, so the tiles map
   every point that any threshold could keep (count ≥ 2) and the driver then applies the
   threshold of the *whole cloud's* median count (lowered on sparse flat parts as untiled,
   from what each tile measured: :func:`core.large_scale.count_threshold`): the outliers
   are the untiled ones but where a halo cuts that lowering's median short (the plan's
   docstring);
3. measures the stage-2 widths (:func:`core.defaults.widths_from_statistics`) on the whole
   stage-1 output: per-point statistics gathered tile by tile (:func:`width_statistics_tile`,
   halo 2 ρ_k over stage 1's output), so they are the untiled widths, not a sample's;
4. runs stage 2 and the residual test tile by tile (:func:`stage_two_tile`, through
   :func:`core.pipeline.denoise_after_stage_one`, halo D₂ over stage 1's output) and keeps
   only the points each tile owns;
5. stitches (:func:`stitch`): each point's output comes from its owner; segments that cross a
   tile border are merged by a union-find over the halo correspondences (a halo point near the
   tile's border carries the neighbouring tile's segment of that point), so segment ids are
   global; normals are oriented once, about the whole cloud's centroid.

Every map over the tiles is a plain ``map`` (:data:`TileMap`): arrays in, arrays out, so any
executor (a process pool, Dask) can run the tiles. With stage 2 off, one map runs
:func:`process_tile` (the whole :func:`core.pipeline.denoise` per tile, halo D) after a
counts-only stage-1 map that fixes ``min_neighbors``.

The package's modules, one job each:

* :mod:`core.tiling.memory`: the memory model of an untiled run and the tile size that
  fits a budget (:func:`estimate_peak_bytes`, :func:`tile_points_for_budget`);
* :mod:`core.tiling.plan`: the scale, the kd-split into tiles and their halos (the halo
  derivation is its docstring; :func:`plan_tiles`, :func:`halo_width`);
* :mod:`core.tiling.maps`: the functions mapped over the tiles, arrays in, arrays out;
* :mod:`core.tiling.stitch`: the tiles' outputs into one result (:func:`stitch`);
* :mod:`core.tiling.run`: the driver that runs the maps and applies the cloud-wide
  thresholds and widths between them (:func:`denoise_tiled`, :func:`run_tiles`).

References
----------
.. [1] Ni, H., Gu, X., Wang, X. (2014). Fuzzy c-Means and Mean Shift Algorithm for 3D-Point
       Clouds Denoising.
"""

from __future__ import annotations

from scanclean.core.tiling.maps import (
    StageOneTile,
    TileResult,
    WidthStatistics,
    process_tile,
    stage_one_tile,
    stage_two_tile,
    width_statistics_tile,
)
from scanclean.core.tiling.memory import (
    BASE_BYTES,
    CLOUD_BYTES,
    DRIVER_BYTES,
    estimate_peak_bytes,
    tile_points_for_budget,
)
from scanclean.core.tiling.plan import Tile, TilePlan, halo_width, plan_tiles
from scanclean.core.tiling.run import TileMap, denoise_tiled, run_tiles
from scanclean.core.tiling.stitch import stitch

__all__ = [
    "BASE_BYTES",
    "CLOUD_BYTES",
    "DRIVER_BYTES",
    "StageOneTile",
    "Tile",
    "TileMap",
    "TilePlan",
    "TileResult",
    "WidthStatistics",
    "denoise_tiled",
    "estimate_peak_bytes",
    "halo_width",
    "plan_tiles",
    "process_tile",
    "run_tiles",
    "stage_one_tile",
    "stage_two_tile",
    "stitch",
    "tile_points_for_budget",
    "width_statistics_tile",
]
