"""Stage 1: large-scale noise — radius-count deletion and fuzzy c-means mapping.

Sec. 3.1 and Fig. 1 of Ni, Gu & Wang (2014): for every point ``p`` count the other points
inside the sphere of radius ``r`` around it. With fewer than ``size`` (``min_neighbors``) the
point is an outlier and deleted; otherwise fuzzy c-means clusters the sphere's points and ``p``
is replaced by its cluster centre (:mod:`core.fuzzy`).

One addition, :func:`surface_outliers` (``residual_threshold``): a stray point close to the
surface has plenty of neighbours and survives the count test, yet sits several noise widths off
the surface. Once the cloud is denoised, the pipeline measures each input point's offset from
the plane through its neighbours' *denoised* positions (which lie on the surface, unlike the
sphere's own mean, which is pulled towards ``p``) and deletes points whose offset exceeds
``residual_threshold · σ̂``, σ̂ being the robust spread of those offsets around the point
(between once and four times their spread over the whole cloud: real scans are noisier in some
parts than in others).

Among many stray points at high noise (2 % noise, 30 % outliers) the stray points around a
point outnumber the surface in its neighbourhood, and stage 2 smooths them into a local sheet
of their own, off which the point lies by little. So only *supporting* points define the
surface (:func:`surface_support`): those whose neighbourhood after stage 1 is about as dense
as the cloud's or is flat. A stray point then meets the real surface's plane or, with no
supporting point near, no plane at all. And since a stray point's neighbourhood is centred
off the surface, the spread of its own neighbours' offsets overstates the noise there: σ̂
comes from its neighbours' estimates instead (:func:`_surface_noise`). Where the plane of a
whole neighbourhood cuts a curved surface (inside a thin tube it passes near the axis), the
tangent planes of the nearest neighbours also judge the point. Where a face lies farther
from its plane than the noise and a quadric explains it (a thin pole, whose neighbourhood
wraps a third of the way round it), the quadric judges the point too, and the nearer of the
two counts; so does the quadric of the neighbourhood's two faces together, which the normals
may split across a pole, and that of the point's twelve nearest neighbours, whatever their
faces (where a pole meets the ground, or ends). With planes alone, the test deleted 70-82 % of
a 5 cm pole sampled every 2.5 cm on a grid (1.2-2.9 % with the faces' quadrics).

Also beyond the paper: where a scan thins out, the sphere of a point on a flat neighbourhood
widens to ``radius_factor`` local spacings (``adaptive_radius``), and a derived count threshold
follows the median count of the flat points round it where that is lower than the cloud's
(:func:`count_threshold`, ``local_min_neighbors``: a denser part raises the cloud's median).
And where the surface curves within a sphere: a cluster centre is a mean, which lies inside a
curved patch (by κρ²/8 for a sphere of radius ρ), so moving each point towards it shrinks
whatever is thin compared with the sphere (a 5 cm pole in the 96 mm spheres of a ground sampled
every 5 cm came out of the stage at 35.8 mm). With ``move="normal"`` each point's move is
corrected by the difference between a quadric's value at the point and its sphere's mean offset
(:func:`core.fuzzy.curvature_offset`), as far as its neighbourhood shows evidence of curvature
beyond the noise (:func:`_bend_weight`). Where that quadric leaves offsets of several σ̂, no one
smooth surface runs through the sphere (a junction far sharper than the noise and the sphere,
as where a thin pole meets the ground): its centres lie between the surfaces, and the point
stays where it is (:func:`_move_share`). And where the sphere is wider than the surface's radius
of curvature (a sphere that wraps a thin cable), neither the centre nor the quadric is near the
surface: what is left of the bias then shows in the moves of the sphere's members, which share it
while their noise averages out, and each point moves by the share of its move that the noise
explains (:func:`_bias_share`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from scanclean.core._kernels import (
    face_residuals,
    masked_row_mean,
    masked_row_median,
    row_median,
)
from scanclean.core._types import Counts, Floats, Mask, Normals, Points
from scanclean.core.features import local_frames
from scanclean.core.fuzzy import curvature_offset, fuzzy_c_means, initial_centres
from scanclean.core.neighbors import NeighborIndex, chunks, self_knn

#: Spheres per FCM batch: bounds the (b, K, 3) gathers to tens of MB.
_FCM_CHUNK = 65_536
#: Fewest points of a sphere whose quadric measures how far its FCM centre lies off a curved
#: surface (core.fuzzy.curvature_offset). Six coefficients from few points follow the noise:
#: on four raw bunny scans (spheres of 10-18 points, 10th-90th percentile) stage 1 came out
#: 0.5-1.0 % farther from the reference mesh than uncorrected with 6, 0.2-0.8 % with 12; a
#: 5 cm pole in 48 mm spheres (12 points on average) at 48.6 and 48.2 mm.
_BEND_LEAST = 12
#: Median evidence z² over a sphere from which its points' curvature corrections count, in
#: part: the weight is max(0, 1 − _BEND_EVIDENCE / z̄²), see _bend_weight.
_BEND_EVIDENCE = 9.0
#: Robust scale of a sphere's offsets about its quadric (1.4826 · their median, in units of
#: the cloud's σ̂) from which stage 1's move shrinks, and at which it is none (a ramp
#: between). Beyond it no one smooth surface runs through the sphere (a crease or a junction
#: much sharper than the noise and the sphere): its FCM centres lie between the surfaces, and
#: moving a point to them cuts the corner. Where a 5 cm pole meets ground sampled every 5 cm
#: (bench.quality poles-g5), stage 1 took the pole's lowest 5 cm from 0.73 σ off the true
#: surface to 3.5 σ (median), and the output stayed at 3.0 σ (now 1.0 σ). The scale stays
#: below 3 σ̂ at every surface point of the cube (0.5 % noise; 2 % with 30 % outliers), the
#: torus (2 %, 30 %) and wall-g3, at all but one of fandisk's (0.5 %, 10 % outliers) and at
#: 99.87-99.98 % of three raw bunny scans' (bench.quality's cases): there a crease is within
#: the noise of a sphere.
_UNEXPLAINED = (3.0, 5.0)
#: Longest stage-1 move, in σ̂ (move="normal"). A sphere many σ̂ wide rounds every crease it
#: straddles: its FCM centres lie inside the corner, a few tenths of the sphere's radius off both
#: faces, and the quadric misfit does not show it (a sphere at a cube's edge left 1.0-2.2 σ̂ at the
#: median at 0.2-0.05 % noise, below the misfit ramp's 3). At 0.05 % noise (bench.quality
#: cube-n0.05-o0, spheres of a 30 σ̂ radius) stage 1 moved the points within 3 σ of the cube's edges
#: by 6.8-8.5 σ (median; elsewhere 0.65 σ), they came out 3.8 σ off the true surface, and the
#: residual test deleted 55 % of them. Noise moves a point by about σ̂, and one farther off than the
#: residual test allows is judged by its input position anyway, so a longer move only bends the
#: surface.
_MOVE_CAP = 2.0
#: Part of (b/σ̂)², b the move a sphere's members share, that stage 1 counts as shared noise rather
#: than bias (_bias_share). bench.quality's mean distance with the share and the local spacing from
#: 12th neighbours (in the cloud's unit then), against the code before both, on the raw bunny scans
#: bun000-o10, chin-o10, ear_back and ear_back-o10, on cube-n0.05-o0 and poles-g2.5, and the
#: output's distance from a cable of radius 3 u with σ 0.1 u over a plane (input 0.080-0.082 u;
#: 0.098-0.100 u before): τ = 0 +0.8 / +0.7 / +1.6 / +2.1 %, −14 %, −15 %, 0.071 u; τ = 0.5 +0.2 /
#: −0.5 / +0.4 / +1.0 %, −9 %, −7 %, 0.080 u; τ = 1 −0.1 / −0.8 / 0.0 / +0.6 %, −9 %, −1 %, 0.092 u.
#: With the local spacing in its neighbourhood's unit and τ = 0.5: +0.5 / +0.1 / +0.4 / +0.5 %,
#: −14 %, −8 %, 0.079-0.080 u.
_SHARED_NOISE = 0.5
#: Nearest neighbours queried per point: the sphere is their part within r, and the residual
#: test fits a plane to all of them.
SPHERE_CAP = 32
#: The residual test's local noise level may exceed the cloud-wide one by this factor at most.
_LOCAL_NOISE = 4.0
#: Neighbours whose spacing defines a point's local spacing.
_LOCAL = 8
#: The neighbour whose distance measures a neighbour's spacing (see remove_large_scale_noise).
_LOCAL_RANK = 12
#: Neighbours of the flatness test, and the surface variation below which a neighbourhood is
#: a piece of surface and above which it is not, with a linear ramp between (a volumetric
#: scatter has about 1/3, a noisy plane well under 0.1).
_LOCAL_PCA = SPHERE_CAP - 1
_FLAT = (0.07, 0.13)
#: Surface variation below which a neighbourhood supports the surface however sparse it is
#: (the middle of the _FLAT ramp): a sparse flat part of a scan is surface, a sparse
#: volumetric scatter is not.
_FLAT_SUPPORT = 0.5 * (_FLAT[0] + _FLAT[1])
#: Rounds of the residual test: the first against every supporting neighbour, the others
#: against the surface-like ones of the round before.
_ROUNDS = 3
#: Nearest members of a face whose tangent planes also judge a point (face_residuals), in
#: graphs of at least _TANGENT_GRAPH neighbours. Only wide neighbourhoods (~2 % noise: 82-93
#: neighbours) reach across a curved surface; in narrow ones (0.5-1 % noise: 24-70) tangent
#: planes cost recall (cube, 10 % outliers: at 1 % noise 0.981 → 0.970, at 0.5 % 0.985 →
#: 0.974), perhaps through the normals' tilt times the members' lateral distance.
_TANGENT = 16
_TANGENT_GRAPH = 72
#: A face is also judged by its quadric (where it curves beyond its scatter, and the nearer
#: counts) from this many times the cloud's σ̂ rms off its plane on (the later rounds; the
#: first, which measures σ̂, keeps planes). Where a face's curvature is within the noise, its
#: plane judges it as well as its quadric does, and σ̂, measured from plane residuals, keeps
#: its meaning: with quadrics on every curved face the cloud's σ̂ fell by 29 % on the raw
#: bunny scan bunny-chin and the test deleted 0.84 % of it instead of 0.61 %.
_BEND = 1.0
#: Share of a row's neighbours that may be not surface-like for its residual to count
#: towards the second round's cloud-wide σ̂ (see surface_outliers).
_STRAY_FREE = 0.02
#: Fewest such rows for that σ̂ to replace the first round's.
_STRAY_FREE_ROWS = 1000
#: MAD → σ for a Gaussian.
_MAD_TO_SIGMA = 1.4826
#: Mean absolute deviation → σ for a Gaussian (√(π/2)).
_MEAN_TO_SIGMA = 1.2533


@dataclass(frozen=True)
class LargeScaleResult:
    """Outcome of stage 1 for ``n`` input points.

    Attributes
    ----------
    points : (n, 3) float64 ndarray
        Mapped positions (cluster centres, or the normal part of the move to them: see
        ``move`` of :func:`remove_large_scale_noise`); outliers keep their input position.
    outlier : (n,) bool ndarray
        Points deleted by the count test.
    neighbor_count : (n,) int64 ndarray
        Points other than ``p`` inside its sphere (saturates at ``SPHERE_CAP − 1``).
    neighbors : (n, SPHERE_CAP) int32 ndarray
        The k-nearest query the stage used (itself first).
    min_neighbors : int
        The ``size`` used (given or derived), before :func:`count_threshold` lowers it on
        sparse flat parts.
    surface_count, flatness : (n,) float64 ndarray
        What :func:`count_threshold` took: the median count of the flat points round each
        point (NaN where none is flat, and everywhere without ``local_threshold``) and how
        flat its neighbourhood is.
    """

    points: Points
    outlier: Mask
    neighbor_count: Counts
    neighbors: NeighborIndex
    min_neighbors: int
    surface_count: Floats
    flatness: Floats


def remove_large_scale_noise(
    points: Points,
    tree: cKDTree | None,
    *,
    radius: float,
    min_neighbors: int | None,
    min_neighbors_fraction: float = 0.25,
    local_factor: float = 0.0,
    spacing: float = 0.0,
    clusters: int,
    fuzziness: float,
    gamma: float,
    mapping: Literal["soft", "hard"],
    move: Literal["normal", "free"] = "normal",
    max_iterations: int,
    tolerance: float,
    progress: Callable[[float], None] | None = None,
    counts_only: bool = False,
    local_threshold: bool = False,
    noise: float = 0.0,
) -> LargeScaleResult:
    """Stage 1 of the denoiser (Sec. 3.1).

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Finite input points.
    tree : cKDTree or None
        A kd-tree over ``points``; None builds one.
    radius : float
        Sphere radius r (cloud units).
    min_neighbors : int or None
        The paper's ``size``; None derives max(2, ⌊min_neighbors_fraction · median count⌋).
    min_neighbors_fraction : float
    local_factor : float
        When positive, the sphere of a point on a flat neighbourhood is at least this many
        *local* spacings wide (see the code comment); 0 keeps one radius for all.
    spacing : float
        The cloud's median spacing s̄ (cloud units). When positive, with ``local_factor``,
        the sphere of a point on a flat neighbourhood is also at least r · (local spacing /
        s̄) wide: as many points as r holds where the density is the median's.
    clusters, fuzziness, gamma, max_iterations : see :func:`core.fuzzy.fuzzy_c_means`.
    mapping : {"soft", "hard"}
        "soft": the membership-weighted mean of the centres (weights u^m of ``p``);
        "hard": the centre of ``p``'s highest-membership cluster.
    move : {"normal", "free"}
        "normal": ``p`` moves only along its sphere's PCA normal (the normal part of the way
        to its target), corrected where the surface curves within the sphere (Notes);
        "free": ``p`` becomes the target (the paper's reading, uncorrected).
    tolerance : float
        FCM convergence, relative to ``radius``.
    progress : callable(fraction), optional
        Called with the completed fraction of the stage (after the neighbour query, then
        after each FCM batch).
    counts_only : bool
        Stop after the count test: no fuzzy c-means, ``points`` returned as they are (what a
        tiled run's first map needs).
    local_threshold : bool
        With ``local_factor``, lower ``min_neighbors`` on sparse flat parts
        (:func:`count_threshold`; the parameter ``local_min_neighbors``).
    noise : float
        The cloud's σ̂ (cloud units). Where positive, with ``move="normal"``, no point moves
        farther than ``_MOVE_CAP`` σ̂, and a point whose sphere no quadric explains to within
        a few σ̂ moves less, or not at all (:func:`_move_share`); 0 moves every point as far
        as its centre (and curvature correction) says.

    Returns
    -------
    LargeScaleResult

    Notes
    -----
    One k-nearest query of ``SPHERE_CAP`` neighbours serves the whole stage: the sphere is
    the part of it within ``radius``, so counts saturate at ``SPHERE_CAP − 1`` (far above any
    sensible ``min_neighbors``) and a denser sphere is clustered on its nearest points.

    The move along the normal is a weighted mean of the sphere's offsets from ``p``: a plane
    estimate, which sinks into a curved surface by about κρ²/8 (sphere radius ρ, curvature
    κ across it). Each sphere of at least ``_BEND_LEAST`` points also gets a quadric height
    field, whose value at ``p`` does not sink; their difference d
    (:func:`core.fuzzy.curvature_offset`) is added to the move with the weight
    max(0, 1 − 9 / z̄²), z̄² the median evidence of the sphere's members (:func:`_bend_weight`):
    0 on a plane, so only a neighbourhood curved well beyond the noise is corrected. A 5 cm
    pole with 2 mm noise, sampled every 2.5 cm, on ground sampled every 5 or 2.5 cm (spheres
    of 96 or 48 mm) came out of the stage at 35.8 and 44.3 mm, now 49.8 and 48.2 mm; on
    ``bench.quality`` the synthetic shapes and walls came out as before (walls to 1e-5 in
    mean distance) and the raw bunny scans 0.0-0.7 % farther from the reference in mean
    distance after the whole pipeline. With
    the weight's median, each point depends on its sphere's members' spheres: two
    ``SPHERE_CAP`` hops, not one (a tile's halo covers one; the gate is a median, and off
    nearly everywhere).

    The same quadric shows where a sphere holds no one smooth surface: where it leaves
    offsets of several σ̂, the whole move (towards the centre, and its correction) shrinks
    by :func:`_move_share`, and stage 2, whose filter keeps to a segment, smooths the point
    instead. And no point moves farther than ``_MOVE_CAP`` σ̂: a sphere much wider than the
    noise rounds a crease by more (its centres lie inside the corner), which no quadric shows.
    Last, the whole move shrinks by σ̂² / (σ̂² + max(0, b² − σ̂²/2)), b the part of it that the
    sphere's members share (:func:`_bias_share`): noise moves the members apart, a bias that the
    correction leaves moves them alike. Like the weight's median, b takes two hops.
    """
    report = progress or (lambda fraction: None)
    dist, idx = self_knn(points, SPHERE_CAP, tree)
    # Distances to a point near the float64 limit (1e308) overflow to inf, and the tree reports
    # such neighbours as missing (index n). Point those slots at the point itself (their
    # distance stays inf, so they are never inside a sphere); a point with no finite
    # neighbour at all is as far from the cloud as a point can be: an outlier.
    missing = idx >= len(points)
    unreachable = missing[:, 1] if idx.shape[1] > 1 else np.zeros(len(points), np.bool_)
    if missing.any():
        idx = np.where(missing, np.arange(len(points), dtype=idx.dtype)[:, None], idx)
    report(0.1)
    if local_factor > 0:
        # Where a scan thins out (a stereo or ToF scan far from the sensor) the sphere widens
        # to local_factor local spacings, but only where the neighbourhood is a piece of
        # surface (flat PCA): a sparse cloud of stray points is as thin, yet volumetric, and
        # keeps r. The local spacing is the median over the 8 nearest neighbours of their
        # distance to their own 12th neighbour, in units of the neighbourhood's (the median
        # over all SPHERE_CAP − 1 of their nearest-neighbour distance over that of their 12th):
        # the median of the 8 neighbours' nearest-neighbour distances, which it was, varies
        # far more on a randomly sampled surface, and close pairs pull it down. Beside a half
        # 4 / 10 times as dense, a plane sampled at random lost 1.4 / 2.9 % of its interior to
        # the count test with it, 0.5 / 0.8 % with this (alone, 0.2 %). A cloud-wide unit (the
        # cloud's median ratio) did better there, 0.2 / 0.1 %, but mixes sampling patterns:
        # nine poles sampled more densely than their ground raised it, the ground's spheres
        # shrank and bench.quality's poles-g5 came out 2.7 % farther from its surface.
        nearest = dist[:, 1]
        rank = min(_LOCAL_RANK, idx.shape[1] - 1)
        reach = np.ascontiguousarray(dist[:, rank])
        unit = row_median(nearest, idx, 1, idx.shape[1]) / np.maximum(
            row_median(reach, idx, 1, idx.shape[1]), 1e-300
        )
        local = unit * row_median(reach, idx, 1, min(_LOCAL + 1, idx.shape[1]))
        # A ramp rather than a cut, so that rounding cannot flip a point's sphere.
        curvature, offset = _flatness(points, idx[:, : _LOCAL_PCA + 1])
        flat = np.clip((_FLAT[1] - curvature) / (_FLAT[1] - _FLAT[0]), 0.0, 1.0)
        # The point must also belong to that piece of surface. A stray point inside a closed
        # surface has a flat neighbourhood too (a cap of the surface, reached past a few other
        # stray points): its own 8 neighbours are strays, far sparser than the rest of its
        # neighbourhood, where a scan that thins out is about as sparse throughout (ramp from
        # twice to three times the neighbourhood's median spacing); and it may sit off the
        # cap's plane (ramp from one to two sphere widths).
        sparser = local / np.maximum(np.median(nearest[idx[:, 1:]], axis=1), 1e-300)
        flat *= np.clip(3.0 - sparser, 0.0, 1.0)
        flat *= np.clip(2.0 - offset / np.maximum(radius, local), 0.0, 1.0)
        wide = np.maximum(radius, local_factor * local)
        if spacing > 0:
            # local_factor spacings hold fewer points than r does wherever r is set by the
            # 12-neighbour radius (randomly sampled surfaces): a plane of a tenth of the
            # cloud's density, 100 units from the rest, lost 31 % of its points to the
            # count test (alone, 0.2 %). Scaled with the local spacing, r holds as many
            # points there as at the median density.
            wide = np.maximum(wide, radius * local / spacing)
        inside = dist <= (radius + flat * (wide - radius))[:, None]
    else:
        flat = np.zeros(len(points))
        inside = dist <= radius
    counts = inside.sum(axis=1).astype(np.int64) - 1
    if min_neighbors is None:
        min_neighbors = max(2, int(min_neighbors_fraction * float(np.median(counts))))
    least: int | Floats = min_neighbors
    surface = np.full(len(points), np.nan)  # only measured where it lowers the threshold
    if local_threshold:
        surface = _surface_count(counts, idx, flat)
        least = count_threshold(min_neighbors, min_neighbors_fraction, surface, flat)
    outlier = (counts < least) | unreachable
    if counts_only:
        report(1.0)
        return LargeScaleResult(points, outlier, counts, idx, min_neighbors, surface, flat)
    kept = np.flatnonzero(~outlier)
    mapped = points.copy()
    # With move="normal": each kept point's curvature correction (a vector along its normal)
    # and the evidence for it, applied once every sphere has its evidence (see the Notes).
    bend = np.zeros((len(kept), 3))
    sphere_normals = np.zeros((len(kept), 3))
    evidence = np.full(len(points), np.nan)
    misfit = np.full(len(kept), np.nan)
    report(0.2)
    for part in chunks(len(kept), _FCM_CHUNK):
        rows = kept[part]
        mask, sel = inside[rows], idx[rows]
        nb = points[sel]
        frames = local_frames(points, sel, mask)
        fcm = fuzzy_c_means(
            nb,
            mask,
            initial_centres(nb, mask, frames.axes, clusters),
            fuzziness=fuzziness,
            gamma=gamma,
            max_iterations=max_iterations,
            tolerance=tolerance * radius,
        )
        own = fcm.memberships[:, 0, :]  # slot 0 is p itself (distance 0)
        if mapping == "soft":
            w = own**fuzziness
            target = np.einsum("bc,bcd->bd", w, fcm.centres) / w.sum(axis=1)[:, None]
        else:
            target = fcm.centres[np.arange(len(rows)), np.argmax(own, axis=1)]
        if move == "normal":
            # Only the part of the move across the surface; degenerate spheres stay put.
            along = np.einsum("bd,bd->b", target - points[rows], frames.normals)
            along = np.where(frames.valid, along, 0.0)
            target = points[rows] + along[:, None] * frames.normals
            normals = np.where(frames.valid[:, None], frames.normals, 0.0)
            fit = curvature_offset(nb, mask, normals, least=_BEND_LEAST)
            evidence[rows], misfit[part] = fit.evidence, fit.misfit
            bend[part] = np.where(np.isnan(fit.offset), 0.0, fit.offset)[:, None] * normals
            sphere_normals[part] = normals
        mapped[rows] = target
        report(0.2 + 0.8 * (part.stop / max(len(kept), 1)))
    if move == "normal" and len(kept):
        weight = _bend_weight(evidence, idx, inside)[kept]
        plain = mapped[kept] - points[kept]
        mapped[kept] += weight[:, None] * bend
        if noise > 0:
            move_by = mapped[kept] - points[kept]
            length = np.linalg.norm(move_by, axis=1)
            capped = np.minimum(1.0, _MOVE_CAP * noise / np.maximum(length, 1e-300))
            share = _move_share(misfit, noise) * capped
            # Where the surface curves more within the sphere than a quadric corrects (a
            # sphere that wraps a thin cable or pole, a crease), the move's bias is shared by
            # the sphere's members, its noise is not: see _bias_share.
            bias = _shared_move(plain, weight, bend, sphere_normals, kept, idx, inside)
            share = share * _bias_share(bias, noise)
            mapped[kept] = points[kept] + share[:, None] * move_by
    report(1.0)
    return LargeScaleResult(mapped, outlier, counts, idx, min_neighbors, surface, flat)


def _shared_move(
    plain: Points,
    weight: Floats,
    bend: Points,
    normals: Normals,
    kept: npt.NDArray[np.intp],
    idx: NeighborIndex,
    inside: Mask,
) -> Floats:
    """(b,) the part of each kept point's stage-1 move that its sphere's members share.

    Parameters
    ----------
    plain : (b, 3) float64 ndarray
        Each kept point's move towards its FCM target along its sphere's normal (cloud
        units), in the rows of ``kept``.
    weight : (b,) float64 ndarray
        Each kept point's curvature-correction weight (:func:`_bend_weight`).
    bend : (b, 3) float64 ndarray
        Each kept point's unweighted curvature correction (a vector along its normal, cloud
        units; 0 without a fit).
    normals : (b, 3) float64 ndarray
        Each kept point's sphere normal (0 where its sphere is degenerate).
    kept : (b,) int ndarray
        Rows of the kept points among the ``n`` points.
    idx : (n, k) int32 ndarray
        Neighbours of every point, itself first.
    inside : (n, k) bool ndarray
        Which of them lie in the point's sphere.

    Returns
    -------
    (b,) float64 ndarray
        n_p · the mean over the kept members j ≠ p of p's sphere of (plain_j + w_p bend_j),
        cloud units: the members' moves corrected as p's is (by p's weight, so that the
        value depends on the members' spheres alone, two hops as the weight's median; 0
        where no member is kept).
    """
    n = len(idx)
    # Per coordinate, so that no (b, k, 3) gather is built (a numba row mean over the members;
    # row n: the slot of the members outside a sphere, never usable).
    moves = np.zeros((3, n + 1))
    corrections = np.zeros((3, n + 1))
    moves[:, kept], corrections[:, kept] = plain.T, bend.T
    usable = np.zeros(n + 1, dtype=bool)
    usable[kept] = True
    shared = np.zeros(len(kept))
    for part in chunks(len(kept)):
        rows = kept[part]
        members = np.where(inside[rows], idx[rows], n).astype(idx.dtype)
        for d in range(3):
            move, _ = masked_row_mean(moves[d], members, usable)
            correction, _ = masked_row_mean(corrections[d], members, usable)
            shared[part] += normals[part, d] * (move + weight[part] * correction)
    return shared


def _bias_share(bias: Floats, noise: float) -> Floats:
    """(b,) share of its stage-1 move each point makes for the bias its sphere's members share,
    in (0, 1]: σ̂² / (σ̂² + max(0, b² − τ σ̂²)), b the shared move (:func:`_shared_move`, cloud
    units), σ̂ ``noise`` (cloud units) and τ ``_SHARED_NOISE``.

    Notes
    -----
    A point's move along its normal is −e + b: its noise offset e undone (about σ̂), plus a bias
    b that the surface's curvature within the sphere puts into every member's move alike (the
    sphere's centre lies inside a curved patch by about κρ²/8, less what the quadric
    correction undoes). Moving by t times that leaves an error of (1 − t) e + t b, whose mean
    square (1 − t)² σ² + t² b² is least at t = σ² / (σ² + b²). The members' moves estimate b:
    their noise parts average out over the sphere (on a plane, median |b| = 0.10 σ̂), their
    bias does not. But a real scan's noise is correlated between neighbours, and part of it is
    shared: on the raw bunny scans the median (b/σ̂)² is 0.11-0.15, on bench.quality's synthetic
    shapes 0.01-0.04. The share therefore takes only the part of (b/σ̂)² beyond τ
    (``_SHARED_NOISE``) for bias.

    A cable of radius 1 sampled once per unit area (spheres of 1.93, which wrap it) with σ =
    0.05 has a median |b| of 2.7 σ̂ (FCM move of −7.9 σ̂ at the median, its quadric correction
    gated off at 84 % of the points), and the stage took its radius to 0.969 (0.904 at σ =
    0.1) with the moves capped at 2 σ̂; with this share and τ = 0, 1.000 (0.977). It rounds
    creases less, whose members all move into the corner: on ``bench.quality`` the mean
    distance fell by 14 % / 19 % at 0.05 % noise (cube / fandisk).
    """
    excess = np.maximum((bias / noise) ** 2 - _SHARED_NOISE, 0.0)
    return np.asarray(1.0 / (1.0 + excess))


def count_threshold(
    min_neighbors: int,
    fraction: float,
    surface_count: npt.NDArray[np.floating[Any]],
    flatness: npt.NDArray[np.floating[Any]],
) -> Floats:
    """(n,) the count test's threshold of every point: a point with fewer neighbours in its
    sphere is an outlier.

    ``min_neighbors`` everywhere, but on a flat neighbourhood (``flatness`` 1, a ramp to 0)
    at most ``fraction`` times the median count of the flat points round it (never below 2):
    a sparse part of a scan is judged against its own surface, not against the cloud's
    median count, which a denser part can raise. Nine 5 cm poles sampled every 2.5 cm on a
    ground sampled every 5 cm raised the median count from the ground's 15 to 22, and the
    count test deleted 0.82 % of the ground far from the poles (``bench.quality``'s
    poles-g5; now 0.13 %). A sphere widened on a sparse flat part (see
    :func:`remove_large_scale_noise`) holds about as many points as r does at the median
    density, but spheres only widen: a denser part's keep r and hold more. Where the
    neighbourhood is not flat (a scatter of stray points) the cloud's ``min_neighbors``
    stays: with the lowering there too, at 1 % noise and 30 % outliers fandisk's far-outlier
    recall fell from 0.994 to 0.972.

    Parameters
    ----------
    min_neighbors : int
        The cloud's threshold (the paper's ``size``).
    fraction : float
        ``min_neighbors_fraction``.
    surface_count : (n,) float ndarray
        Median sphere count of the flat points among each point's neighbours (NaN where none
        is flat; :func:`remove_large_scale_noise`).
    flatness : (n,) float64 ndarray
        How flat each point's neighbourhood is, in [0, 1] (0 without ``adaptive_radius``).
    """
    own = np.floor(fraction * np.nan_to_num(surface_count, nan=np.inf))
    lowered = np.minimum(np.maximum(own, 2.0), float(min_neighbors))
    return np.asarray(min_neighbors + flatness * (lowered - min_neighbors))


def _surface_count(counts: Counts, idx: NeighborIndex, flatness: Floats) -> Floats:
    """(n,) median count of the flat neighbours (flatness ≥ 0.5, column 0 skipped) of every
    point, NaN where none is flat (or no point is: the adaptive sphere is off)."""
    if not np.any(flatness >= 0.5):
        return np.full(len(counts), np.nan)
    values = counts.astype(np.float64)
    return np.asarray(masked_row_median(values, np.ascontiguousarray(idx), flatness >= 0.5))


def _move_share(misfit: Floats, noise: float) -> Floats:
    """(b,) share of its stage-1 move each point makes, in [0, 1]: 1 where its sphere's
    robust scale about its quadric (1.4826 · ``misfit``, the median |offset| from it,
    :func:`core.fuzzy.curvature_offset`; NaN without a fit) is at most ``_UNEXPLAINED[0]``
    · ``noise``, 0 from ``_UNEXPLAINED[1]`` · ``noise`` on, linear between (a ramp, so that
    rounding cannot flip a point)."""
    scale = _MAD_TO_SIGMA * np.nan_to_num(misfit, nan=0.0) / noise
    low, high = _UNEXPLAINED
    return np.asarray(np.clip((high - scale) / (high - low), 0.0, 1.0))


def _bend_weight(evidence: Floats, idx: NeighborIndex, inside: Mask) -> Floats:
    """(n,) share of its curvature correction that each point's move gets, in [0, 1].

    Parameters
    ----------
    evidence : (n,) float64 ndarray
        z² of every point's sphere (:func:`core.fuzzy.curvature_offset`; NaN for the points
        without a fit, deleted points included).
    idx : (n, k) int32 ndarray
        Neighbours of every point, itself first.
    inside : (n, k) bool ndarray
        Which of them lie in the point's sphere.

    Returns
    -------
    (n,) float64 ndarray
        Positive-part James–Stein on the median z̄² of the evidence of the sphere's members
        (the point itself left out): max(0, 1 − _BEND_EVIDENCE / z̄²); 0 where no member has a
        fit.

    Notes
    -----
    One sphere's z² is too noisy to decide alone (χ²₁ on a plane): with a per-sphere test
    (the quadric weighted as the FCM centre, corrected wherever its own z² passed 1) the
    cube at 1 % noise came out 2.9-3.5 % farther from its surface (``bench.quality``, mean
    distance) and the raw bunny scans 2.5-7.5 %. A thin pole's curvature is its whole
    neighbourhood's, and so is its evidence: the median over a sphere of its members' z² is
    17-70 (10th-90th percentile) on a 5 cm pole alone, sampled every 2.5 cm with 2 mm noise
    (48 mm spheres), and 0.8-1.0 (90th percentile) on the synthetic shapes of
    ``bench.quality`` measured (cube, sphere, torus and fandisk at 0.5-1 % noise, wall-g5),
    whose stage 1 the correction leaves as it was (but for 0.02 % of wall-g5's points).
    On three raw bunny scans the median exceeds 9 at 9-15 % of the points, and there the
    quadric follows the scan's own shape more than the reference mesh's: on ear_back the
    corrected points (7.4 %) came out of stage 1 at 77.7 µm from it on average, uncorrected
    68.2 µm.
    """
    # The members other than the row itself (masked_row_median skips column 0); slots outside
    # a row's sphere point at an extra entry (row n) that no row may use.
    values = np.append(evidence, np.nan)
    usable = ~np.isnan(values)  # inf counts: an exact fit is evidence
    pooled = np.empty(len(idx))
    for part in chunks(len(idx)):
        members = np.where(inside[part], idx[part], len(evidence)).astype(idx.dtype)
        pooled[part] = masked_row_median(values, members, usable)
    strong = pooled > _BEND_EVIDENCE  # (False where NaN)
    return np.where(strong, 1.0 - _BEND_EVIDENCE / np.where(strong, pooled, 1.0), 0.0)


def _flatness(points: Points, idx: NeighborIndex) -> tuple[Floats, Floats]:
    """Surface variation of every neighbourhood and the point's offset from its plane.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
    idx : (n, k) int32 ndarray
        Neighbourhoods, the point itself first.

    Returns
    -------
    curvature : (n,) float64 ndarray
        λ0 / (λ0 + λ1 + λ2) (Eq. 4); 0 where the neighbourhood is degenerate.
    offset : (n,) float64 ndarray
        Unsigned distance of the point from the plane through its neighbourhood's mean along
        the PCA normal (cloud units).
    """
    frames = local_frames(points, idx)
    offset = np.empty(len(points))
    for part in chunks(len(points)):
        mean = points[idx[part]].mean(axis=1)
        offset[part] = np.abs(np.einsum("nd,nd->n", points[part] - mean, frames.normals[part]))
    return frames.curvature, offset


def surface_support(kth_distance: Floats, curvature: Floats, radius: float) -> Mask:
    """Points that may define the surface of the residual test.

    Parameters
    ----------
    kth_distance : (m,) float64 ndarray
        Distance of every point to its k-th nearest neighbour after stage 1 (cloud units).
    curvature : (m,) float64 ndarray
        Surface variation λ0 / (λ0 + λ1 + λ2) of the same neighbourhoods (Eq. 4).
    radius : float
        ``small_scale.support_radius`` (cloud units).

    Returns
    -------
    (m,) bool ndarray
        Within ``radius`` (about as dense as the cloud) or flat (a piece of surface however
        sparse: the sparse parts of a real scan, whose density varies several-fold).

    Notes
    -----
    On ``bench.quality``'s four shapes at 2 % noise with 30 % outliers this alone (at
    ``k_max`` 64) raised the recall of far outliers from 0.12-0.68 to 0.77-0.91 and cut the
    mean distance to the surface by 32-49 %; on the twelve raw bunny cases the surface
    deleted changed by at most 0.003 percentage points. A cloud-wide density test instead
    (no flatness clause) deleted 3.3-5.7 % of those scans, whose density varies several-fold.
    """
    return np.asarray((kth_distance <= radius) | (curvature < _FLAT_SUPPORT))


def surface_outliers(
    original: Points,
    surface: Points,
    idx: NeighborIndex,
    threshold: float,
    usable: Mask | None = None,
    min_noise: float = 0.0,
    normals: Normals | None = None,
    normal_tolerance: float = 0.25,
    progress: Callable[[float], None] | None = None,
    support: Mask | None = None,
    sparseness: Floats | None = None,
) -> tuple[Mask, Floats, float]:
    """Points that lie too far off the denoised surface (the residual test).

    Parameters
    ----------
    original : (m, 3) float64 ndarray
        Input positions of the points being judged.
    surface : (m, 3) float64 ndarray
        Their denoised positions (same rows).
    idx : (m, k) int32 ndarray
        Neighbours of every row among the rows (itself first; column 0 is skipped).
    threshold : float
        Multiple of the local σ̂ beyond which a point is an outlier: σ̂ around a point is
        1.4826 · the median residual of its neighbours, clipped to [1, 4] times the
        cloud-wide value; the later rounds may lower it to the median of the surface-like
        neighbours' own estimates (√(π/2) · the mean residual of their surface-like
        neighbours, :func:`_surface_noise`), clipped to [1, 4] times a cloud-wide value that
        the second round measures again away from stray points (:func:`_stray_free_noise`).
    usable : (m,) bool ndarray, optional
        Rows that may serve as neighbours (default: all).
    min_noise : float
        Floor of σ̂ (cloud units), so a noise-free cloud does not delete every point that is
        off its plane by a rounding error.
    normals : (m, 3) float64 ndarray, optional
        Stage 2's filtered normals. Next to a crease the neighbours lie on two faces: the
        point is judged against the plane of the neighbours whose normal is within
        ``normal_tolerance`` (δ units) of its own and against the plane of the others, the
        better fit counts, so a point on either face passes. A face's PCA plane that leans
        more than 25° from its members' normals is replaced by a plane along them through the
        median of their ``surface`` offsets: the stray points stage 2 left where they were
        (a sixth of a neighbourhood, 3-4 σ off a curved surface) tilt a PCA plane until it
        stands across the surface and the stray point under test lies in it (2 % noise, 30 %
        outliers, far-outlier recall with PCA planes alone → with the check: cube 0.858 →
        0.913, fandisk 0.967 → 0.982, torus 0.940 → 0.951). The residual is the larger of
        that plane's offset and the median offset from the tangent planes (denoised position,
        normal) of the face's ``_TANGENT`` nearest members: inside a tube whose radius is a
        few σ (torus, 2 % noise) the plane of a whole neighbourhood runs near the axis, and a
        stray point 3.35 σ off the wall was 2.57 σ off that plane at the median.
    normal_tolerance : float
        See ``normals``. The pipeline keeps the default, 0.25 (half the default
        ``small_scale.normal_bandwidth``): a crease's faces are the surface's, whatever
        bandwidth the mean shift is given. Tied to the bandwidth, a bandwidth of 0.1 made
        the test delete 7.9 % of a torus's 3,000 surface points (5 % outliers), and 0.01
        36 % of them; now 1.2 % and 0.9 % (0.4 % at 0.5).
    progress : callable(fraction), optional
        Called with 0.5 after the first of the three rounds, 0.75 after the second and 1.0
        at the end.
    support : (m,) bool ndarray, optional
        Rows that may define the planes (:func:`surface_support`; default: every usable
        row). A row with fewer than three supporting neighbours (see ``normals``) gets no
        residual in the first round and ``inf`` in the second: no surface is near it. The
        noise level σ̂ is measured on every usable row with a residual: supporting rows sit
        nearer the middle of the noise band than the others.
    sparseness : (m,) float64 ndarray, optional
        How many times more sparsely each row's neighbourhood is sampled than the cloud
        (:func:`sampling_sparseness`; default 1). Where it is q, the local σ̂ may reach 4 q²
        times the cloud-wide one: a plane through a curved surface's neighbourhood is off it
        by the square of the neighbourhood's radius, so a part sampled q times more sparsely
        than the rest looks q² times as noisy. With the cap at 4 everywhere, a 300-point
        sphere 100 units from a 3,000-point one lost 52-68 % of its points to this test
        (alone, none).

    Returns
    -------
    outlier : (m,) bool ndarray
    residual : (m,) float64 ndarray
        Unsigned offset of ``original[i]`` from the plane fitted to its surface-like
        neighbours' denoised positions in the last round (cloud units); inf where too few are
        surface-like (three, or a quarter of the neighbourhood per face when ``normals`` are
        given).
    noise : float
        Cloud-wide σ̂ = 1.4826 · median residual (cloud units): of the first round, or
        lower, of the second round's rows away from stray points.
    """
    ok = np.ones(len(original), dtype=bool) if usable is None else usable
    idx = np.ascontiguousarray(idx)  # once, for every kernel below
    planes = ok if support is None else ok & support
    # A sparser part's neighbours reach farther round a curved surface, and their normals turn
    # by as much more (the angle grows with the distance): its faces take that much more.
    tolerance = normal_tolerance * (np.ones(len(original)) if sparseness is None else sparseness)
    face = (normals, tolerance) if normals is not None else None
    # Without support every usable row defines planes, and a lonely row (fewer than three
    # usable neighbours) counts as on the surface (residual 0), as it always has; with it,
    # a row without supporting neighbours has no residual and does not count towards σ̂.
    lonely = 0.0 if support is None else np.nan
    residual = _residuals(original, surface, idx, planes, face, lonely, np.inf)
    noise = _noise(residual, ok, min_noise)
    residual = np.where(np.isnan(residual), 0.0, residual)
    cap = _LOCAL_NOISE * (1.0 if sparseness is None else sparseness**2)
    # The noise level where each point is: real scans are noisier in some parts than in others
    # (a stereo scan's depth noise grows with the square of the distance), so the cloud-wide
    # σ̂ is only a floor; the local one is the robust spread of the neighbours' residuals.
    local = _MAD_TO_SIGMA * row_median(residual, idx, 1, idx.shape[1])
    limit = threshold * np.clip(local, noise, cap * noise)
    if progress is not None:
        progress(0.5)
    # Later rounds: only surface-like neighbours (residual within the limit) define the
    # surface, so a clump of stray points cannot vouch for itself; a point left with fewer
    # than three such neighbours has no surface near it. Each round's stricter limit drops
    # more stray points from the planes, and a point fails if it fails any of these rounds
    # (a plane through fewer neighbours may pass a point the round before caught; the first
    # round, whose planes stray points still define, only sets the limits).
    outlier = np.zeros(len(original), dtype=bool)
    for done in range(1, _ROUNDS):
        surface_like = planes & (residual <= limit)
        residual = _residuals(original, surface, idx, surface_like, face, np.inf, _BEND * noise)
        if done == 1:  # the floor again, away from the stray points in the noise band
            noise = min(noise, _stray_free_noise(residual, idx, surface_like, min_noise))
        # The local noise level again, from the surface-like neighbours alone: among many
        # stray points the first round's spread counts them too and lets stray points 3-4 σ
        # off the surface through (cube, 0.5 % noise, 30 % outliers: limit 3.6 σ̂ at the
        # median).
        local = _surface_noise(residual, idx, surface_like)
        limit = np.minimum(limit, threshold * np.clip(local, noise, cap * noise))
        outlier |= residual > limit
        if progress is not None:
            progress(0.5 + 0.5 * done / (_ROUNDS - 1))
    return outlier, residual, noise


def sampling_sparseness(kth_distance: Floats, idx: NeighborIndex, typical: float) -> Floats:
    """(m,) how many times more sparsely each row's neighbourhood is sampled than the cloud,
    at least 1 (see :func:`surface_outliers`).

    Parameters
    ----------
    kth_distance : (m,) float64 ndarray
        Distance of every row to its last neighbour in ``idx`` (cloud units).
    idx : (m, k) int32 ndarray
        Neighbours of every row, itself first.
    typical : float
        The cloud's typical ``kth_distance`` (cloud units; a tiled run passes the whole
        cloud's, so every tile measures against the same value).

    Notes
    -----
    The median over the row and its neighbours, not the row's own distance: a stray point
    off the surface has a long k-th distance of its own, while its neighbours are the
    surface's.
    """
    if typical <= 0.0:
        return np.ones(len(kth_distance))
    median = row_median(kth_distance, np.ascontiguousarray(idx), 0, idx.shape[1])
    return np.asarray(np.maximum(1.0, median / typical))


def _surface_noise(residual: Floats, idx: NeighborIndex, surface_like: Mask) -> Floats:
    """The residual test's local σ̂ of every row (cloud units; 0 where none is known).

    The median of the row's surface-like neighbours' own estimates (:func:`_local_noise`),
    or the row's own where none has one. The row's own estimate is not used where its
    neighbours have theirs: a stray point's neighbourhood is centred off the surface, so its
    surface-like neighbours are the side of the noise band nearest to it and their residuals
    overstate σ (sphere, 2 % noise, 30 % outliers: 1.58 σ at the median for the stray points
    3-8 σ off that passed, against 0.78 σ for the surface), while their own estimates are
    centred on the surface. The median of ~k estimates of overlapping neighbourhoods also
    varies less from row to row than one estimate does, and every row whose estimate chance
    put high was a gap for stray points.

    A row used to keep its own estimate where its neighbours were all surface-like, whose
    overstatement far into the noise band keeps more of fandisk's surface near creases. With
    the median everywhere, the tangent planes and the second round's floor together,
    ``bench.quality`` deletes 0.79 % of fandisk's surface at 2 % noise without outliers
    (0.59 % before) and raises far-outlier recall at 2 % noise with 10 % / 30 % outliers to
    0.998 / 0.993 on fandisk (0.986 / 0.982 before) and to 0.986-0.996 on the sphere and the
    torus (0.951-0.969 before).
    """
    own = _local_noise(residual, idx, surface_like)
    centred = masked_row_median(own, idx, surface_like & (own > 0))
    return np.asarray(np.where(np.isnan(centred), own, centred))


def _stray_free_noise(
    residual: Floats, idx: NeighborIndex, surface_like: Mask, min_noise: float
) -> float:
    """Cloud-wide σ̂ from the rows whose neighbourhoods hold (almost) no stray points; inf if
    fewer than ``_STRAY_FREE_ROWS`` rows qualify.

    The first round's σ̂ counts every row, and the stray points within the noise band are
    rows too: at 30 % outliers they raised σ̂ by 9-13 % on bench.quality's 2 % noise cases
    (sphere 1.078 σ against 0.990 σ for its surface rows alone), which raised every limit
    by as much. Rows that are surface-like and whose neighbours are too (all but
    ``_STRAY_FREE`` of them) are the surface away from stray points: 79-88 % of the rows
    in those cases, 97 % of a raw bunny scan's.
    """
    stray = 1.0 - np.mean(surface_like[idx[:, 1:]], axis=1)
    rows = surface_like & (stray <= _STRAY_FREE) & np.isfinite(residual)
    if np.count_nonzero(rows) < _STRAY_FREE_ROWS:
        return np.inf
    return _noise(residual, rows, min_noise)


def _local_noise(residual: Floats, idx: NeighborIndex, usable: Mask) -> Floats:
    """σ̂ from each row's usable neighbours (column 0 skipped): √(π/2) · their mean residual
    (the mean of |N(0, σ²)| is σ·√(2/π)); 0 where none is usable (the caller's floor applies).

    The mean, not the median: only surface-like neighbours are usable, whose residuals are
    bounded by the first round's limit, so the mean's lack of robustness costs little, while
    from ~k = 24 residuals its relative spread is about 16 % against the median's 24 %. With
    the median, stray points 4.4-5 σ off a sphere passed where chance had put the estimate at
    1.5 times the true noise (2 % of them on one draw); a spatially smoothed median also caught
    them but, blurring the higher noise level near creases, deleted 1.8 % of fandisk's surface
    at 2 % noise instead of 0.7 %.
    """
    mean, _ = masked_row_mean(residual, idx, usable)
    return np.asarray(_MEAN_TO_SIGMA * mean)


def _noise(residual: Floats, rows: Mask, min_noise: float) -> float:
    """Cloud-wide σ̂ = 1.4826 · the median finite residual of ``rows``, floored at
    ``min_noise``."""
    finite = residual[rows & np.isfinite(residual)]
    noise = _MAD_TO_SIGMA * float(np.median(finite)) if len(finite) else 0.0
    return max(noise, min_noise)


def _residuals(
    original: Points,
    surface: Points,
    idx: NeighborIndex,
    usable: Mask,
    face: tuple[Normals, Floats] | None,
    lonely: float,
    bend: float,
) -> Floats:
    """Offsets from the usable neighbours' plane (see :func:`surface_outliers`); a row with
    fewer than three usable neighbours gets ``lonely``. A face whose members lie farther
    than ``bend`` from their plane (rms, cloud units) and curve beyond their scatter is also
    judged by its quadric, where that puts the row nearer (:func:`core._kernels.face_residuals`)."""
    if face is None:
        normals, tolerance, least = np.zeros((0, 3)), np.zeros(0), 3
    else:
        # A face needs a quarter of the neighbourhood: a plane through a handful of points
        # can pass through anything.
        (normals, tolerance), least = face, max(3, (idx.shape[1] - 1) // 4)
    residual: Floats = face_residuals(
        np.ascontiguousarray(original),
        np.ascontiguousarray(surface),
        np.ascontiguousarray(idx),
        np.ascontiguousarray(usable),
        np.ascontiguousarray(normals),
        np.ascontiguousarray(tolerance, dtype=np.float64),
        int(least),
        float(lonely),
        _TANGENT if idx.shape[1] >= _TANGENT_GRAPH else 0,
        float(bend),
    )
    return residual
