"""The plan of a tiled run: the cloud's scale, a kd-split into tiles, and the tiles' halos.

The halos
---------
A point's output depends on the input within a distance, built from hop radii measured on
the scale sample (ρ_j is the 90th percentile over the sample of the distance to the j-th
nearest neighbour; the top decile is mostly stray points, which stage 1 deletes, and a chain
of hops over a surface uses typical radii):

* stage 1 (:func:`core.large_scale.remove_large_scale_noise`): the count and the fuzzy
  c-means mapping of ``p`` use its ``SPHERE_CAP`` = 32 nearest neighbours (the sphere is their
  part within r), and the adaptive sphere uses the nearest-neighbour distance of its 8 nearest:
  D₁ = ρ₃₂ + ρ₁ (over the input). A stray point far from the surface can depend on more: its
  32 nearest reach far, and a flat-looking set of them widens its sphere; near a border its
  count and position may differ from the untiled ones (a few per 10k points; most of them
  are deleted either way). The curvature correction of the move also takes the median
  evidence of the sphere's members, whose own spheres reach a ρ₃₂ further: left out of the
  halo (a median, and a weight that is 0 but where a surface curves strongly within the
  spheres), and so is the share of the move its members' moves decide
  (:func:`core.large_scale._bias_share`: a mean of up to 31 moves, 1 − 3 % off 1 on a plane).
  So is the count threshold of a point on a flat part, lowered to a fraction of
  the median count of the flat points among its 32 nearest
  (:func:`core.large_scale.count_threshold`), whose spheres reach ρ₃₂ + ρ₁ further: a
  median of up to 31 counts, which near a border may count a few cut-short spheres;
* the widths: the k-neighbourhood of ``p`` (1 hop: ρ_k, doubled for the points whose k-th
  neighbour lies beyond the 90th percentile), over stage 1's output;
* stage 2 (:func:`core.pipeline.denoise`): one k-neighbour graph over stage 1's output
  (one hop: ρ_k); per pass the PCA frame of ``p`` uses its neighbours (1 hop), the mean shift
  climbs over the neighbours' frames (2 hops) and the trilateral filter uses the neighbours'
  modes (3 hops); the next pass starts from the filtered points, so P passes are 3P hops;
* the residual test (:func:`core.large_scale.surface_outliers`): the residual of ``p`` uses
  its neighbours' denoised positions (1 hop), its local noise level the neighbours' residuals
  (2 hops) and the second round the neighbours' limits (3 hops), over the ``residual_k``
  nearest of the stage-2 graph (hop ρ_k', k' = ``residual_k``), or over stage 1's
  32-neighbour graph when stage 2 is off. The second round's noise level (the
  neighbours' residuals and their noise estimates) and the third round reach 8 hops; those
  5 are left out of the halo (it would grow by 5/12 at P = 3): they act through medians and
  means of the neighbours' values. On a 40k torus with 1 % noise and 10 % outliers in tiles
  of 8k, 99.989 % of the labels agree with the untiled run with the halo as it is (as many
  as with the two rounds before), 100 % with all 8 hops;
* the output normals (:func:`core.pipeline.denoise`, after the residual test): a plane fit over
  the stage-2 graph without the points that test removed, near creases over a neighbour's
  neighbourhood: 2 hops more, left out of the halo (it would grow by a sixth at P = 3). Within
  2 ρ_k of a border a normal may differ from the untiled one: on a 100k torus in tiles of 30k,
  99.996 % of the output normals are within 1° of the untiled ones.

Hence D₂ = 3P · ρ_k + 3 ρ_k' (residual on) over stage 1's output, and for a one-map run
D = D₁ + D₂ (each term dropped with its stage; :func:`halo_width`). Two things stay per tile
and are the documented difference from the untiled run: a segment's size (small segments
merge into a neighbour, and a segment cut by a border is small in each tile) and the residual
test's cloud-wide σ̂ floor (a median residual, taken over the tile). Their effect is measured
by :mod:`core.tile_agreement` in ``tests/core/test_tiling.py`` and ``bench/tiling.py``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from scanclean.core._types import Floats, Indices, Points
from scanclean.core.defaults import check_lengths, measure_scale, resolve_params
from scanclean.core.duplicates import canonical_order
from scanclean.core.errors import ParameterError
from scanclean.core.large_scale import SPHERE_CAP
from scanclean.core.neighbors import build_tree, knn
from scanclean.core.params import DenoiseParams, ResolvedParams
from scanclean.core.pipeline import validate_points
from scanclean.core.tiling._common import _ms

#: Points the hop radii are measured at (queried against the whole cloud).
_SAMPLE = 20_000
#: Quantile of the hop radii (see the module docstring).
_HOP_QUANTILE = 90.0
#: Hops of stage 2 per pass, and of the residual test (module docstring).
_PASS_HOPS = 3
_RESIDUAL_HOPS = 3
#: Halo of the width statistics, in ρ_k (module docstring).
_WIDTH_HOPS = 2


@dataclass(frozen=True)
class Tile:
    """One tile: the rows it owns and the rows of its halo (indices into the input cloud).

    Attributes
    ----------
    owned : (m,) int64 ndarray
        Rows whose output this tile gives (ascending).
    halo : (h,) int64 ndarray
        Rows within the halo of the owned rows' bounding box, owned by other tiles.
    """

    owned: Indices
    halo: Indices

    @property
    def rows(self) -> Indices:
        """``owned`` then ``halo``: the rows to process, in the order the tile functions
        expect."""
        return np.concatenate([self.owned, self.halo])


@dataclass(frozen=True)
class TilePlan:
    """How a cloud of ``n_points`` rows is processed in tiles.

    Attributes
    ----------
    tiles : tuple of Tile
        Their ``owned`` rows partition the finite rows; their halos are stage 1's (D₁), or
        the whole pipeline's (D) when stage 2 is off.
    params : ResolvedParams
        The scale and the parameters that depend only on it, resolved once for the whole
        cloud (:func:`run_tiles` fills ``min_neighbors`` and the widths).
    halo : float
        Width of the tiles' halos (cloud units; module docstring).
    link_depth : float
        Halo points closer than this to the owned box link segments across the border.
    n_points : int
        Rows of the input, finite or not.
    timings_ms : dict[str, float]
        ``scale`` (measurement) and ``plan`` (kd-split and halos).
    stage_two_halo : float
        D₂, the halo of stage 2 and the residual test over stage 1's output.
    width_halo : float
        The halo of the width statistics over stage 1's output.
    """

    tiles: tuple[Tile, ...]
    params: ResolvedParams
    halo: float
    link_depth: float
    n_points: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    stage_two_halo: float = 0.0
    width_halo: float = 0.0

    @property
    def two_phase(self) -> bool:
        """Stage 2 is on: stage 1, the widths and stage 2 run as separate maps."""
        return bool(self.params.small_scale.enabled)


#: Fewest points a tile may own: below it the halo outweighs the tile.
MIN_TILE_POINTS = 1000


def check_tile_points(tile_points: object) -> None:
    """Refuse a ``tile_points`` that is not an integer of at least 1000 (``bool`` is not one).

    Raises
    ------
    ParameterError
        With ``field="tile_points"``. A float reached numpy's partition ("Partition index
        must be integer").
    """
    if isinstance(tile_points, bool) or not isinstance(tile_points, int | np.integer):
        raise ParameterError(f"must be an integer, got {tile_points!r}", field="tile_points")
    if tile_points < MIN_TILE_POINTS:
        raise ParameterError(
            f"must be at least {MIN_TILE_POINTS}, got {tile_points}",
            field="tile_points",
        )


def plan_tiles(
    points: npt.ArrayLike, params: DenoiseParams | None = None, *, tile_points: int
) -> TilePlan:
    """Measure the cloud, resolve the scale-derived parameters once, and split it into tiles.

    Parameters
    ----------
    points : (n, 3) array_like of float
        The whole cloud; NaN/Inf rows, and rows beyond ±1e150, belong to no tile (they are
        ``invalid``).
    params : DenoiseParams, optional
    tile_points : int
        Most points a tile owns (≥ 1000).

    Returns
    -------
    TilePlan

    Raises
    ------
    ParameterError
        ``tile_points`` is not an integer of at least 1000 (:func:`check_tile_points`), or as
        :func:`core.pipeline.denoise`.
    InvalidPointsError, DegenerateInputError
        As :func:`core.pipeline.denoise`.
    """
    check_tile_points(tile_points)
    arr, finite_rows = validate_points(points)
    params = params or DenoiseParams()
    finite = np.flatnonzero(finite_rows)
    clock = time.perf_counter()

    # 1. Scale and input-derived parameters, measured against the whole cloud, in kd-tree
    # order of the canonical order as core.pipeline.denoise does (so the scale sample is
    # the same points).
    finite = finite[canonical_order(arr[finite])]
    finite = finite[build_tree(arr[finite]).indices]
    work = arr[finite]
    tree = build_tree(work)
    scale = measure_scale(work, tree)
    check_lengths(params, scale, float(np.linalg.norm(np.ptp(work, axis=0))))
    resolved = resolve_params(params, scale, len(work))
    resolved = resolved.model_copy(update={"user_data": params.user_data})
    sample = work[:: -(-len(work) // _SAMPLE)]
    assert resolved.small_scale.k is not None
    k = resolved.small_scale.k
    dist, _ = knn(tree, sample, max(SPHERE_CAP, k))
    del tree
    radii = np.percentile(dist, _HOP_QUANTILE, axis=0)
    nearest, sphere, hop = radii[1], radii[SPHERE_CAP - 1], radii[k - 1]
    ls, ss = resolved.large_scale, resolved.small_scale
    assert ss.passes is not None
    assert ss.residual_k is not None
    plane_hop = radii[ss.residual_k - 1]  # the residual test's graph (residual_k nearest)
    residual = ls.enabled and ls.residual_threshold is not None
    stage_two = hop * _PASS_HOPS * ss.passes + (plane_hop * _RESIDUAL_HOPS if residual else 0)
    if ss.enabled:
        halo = float(sphere + nearest) if ls.enabled else 0.0
    else:
        halo = halo_width(resolved, nearest=nearest, sphere=sphere, hop=hop, plane_hop=plane_hop)
    timings = {"scale": _ms(clock)}

    # 2. Tiles: a kd-split of the finite rows, each with its halo.
    start = time.perf_counter()
    tiles = []
    for owned in _kd_split(work, np.arange(len(work)), tile_points):
        near = _within(work, work[owned], halo)
        is_owned = np.zeros(len(work), dtype=bool)
        is_owned[owned] = True
        tiles.append(Tile(np.sort(finite[owned]), finite[near[~is_owned[near]]]))
    timings["plan"] = _ms(start)
    return TilePlan(
        tuple(tiles), resolved, halo, float(hop), len(arr), timings,
        stage_two_halo=float(stage_two), width_halo=float(_WIDTH_HOPS * hop),
    )  # fmt: skip


def halo_width(
    resolved: ResolvedParams,
    *,
    nearest: float,
    sphere: float,
    hop: float,
    plane_hop: float | None = None,
) -> float:
    """Halo width D of a one-map run (the whole pipeline per tile; module docstring).

    Parameters
    ----------
    resolved : ResolvedParams
    nearest, sphere, hop, plane_hop : float
        Hop radii ρ₁, ρ₃₂, ρ_k and ρ_k' (k' = ``residual_k``; default ρ_k) (cloud units).
    """
    plane_hop = hop if plane_hop is None else plane_hop
    ls, ss = resolved.large_scale, resolved.small_scale
    assert ss.passes is not None
    residual = ls.enabled and ls.residual_threshold is not None
    width = sphere + nearest if ls.enabled else 0.0
    if ss.enabled:
        width += hop * _PASS_HOPS * ss.passes + (plane_hop * _RESIDUAL_HOPS if residual else 0)
    elif residual:
        width += sphere * _RESIDUAL_HOPS
    return float(width)


def _box_gap(points: Points, block: Points) -> Floats:
    """Distance of every row of ``points`` to the bounding box of ``block`` (0 inside)."""
    low, high = block.min(axis=0), block.max(axis=0)
    outside = np.maximum(np.maximum(low - points, points - high), 0.0)
    return np.asarray(np.sqrt(np.einsum("ij,ij->i", outside, outside)))


def _kd_split(points: Points, rows: Indices, size: int) -> list[Indices]:
    """Split ``rows`` into ⌈n / size⌉ blocks of at most ``size``: the widest axis cut in
    proportion to the blocks on each side, recursively (a loop over blocks, not points). Blocks
    come in kd order (neighbours in the list are near)."""
    out: list[Indices] = []
    stack = [rows]
    while stack:
        block = stack.pop()
        if len(block) <= size:
            out.append(block)
            continue
        coords = points[block]
        axis = int(np.argmax(np.ptp(coords, axis=0)))
        # Cut where the parts come out even: ceil(m / size) blocks of about m / parts each
        # (halving would give 2^j blocks, up to twice as many as needed, and more halo).
        parts = -(-len(block) // size)
        cut = len(block) * (parts // 2) // parts
        split = np.argpartition(coords[:, axis], cut)
        stack += [block[split[cut:]], block[split[:cut]]]
    return out


def _within(points: Points, block: Points, margin: float) -> Indices:
    """Rows of ``points`` inside the bounding box of ``block`` grown by ``margin``."""
    low, high = block.min(axis=0) - margin, block.max(axis=0) + margin
    inside = np.all((points >= low) & (points <= high), axis=1)
    return np.flatnonzero(inside)


__all__ = ["Tile", "TilePlan", "halo_width", "plan_tiles"]
