"""Noise regimes: parts of a scan whose noise level differs severalfold from the rest.

Every default of the denoiser follows the cloud's one noise level σ̂ (:mod:`core.defaults`):
the stage-1 radius, stage 2's neighbourhood size and passes, the residual test's floor. A
scan whose noise varies severalfold across it (a stereo or time-of-flight scan, whose depth
noise grows with the square of the distance) gets the parameters of its quiet majority, and
its noisy part is neither smoothed nor kept: a 40,000-point plane (spacing 0.01) with σ =
0.001 on its left half and 0.02 on its right lost 19.5 % of its right half (count test 2,225
points, residual test 1,648) and kept an RMS height there of 0.0143 against the input's
0.0200. Denoised on its own, the same right half lost 0.43 % and came out at 0.0029.

:func:`noise_regimes` measures the noise level around a sample of the points at the scale
where a noise band is flat, and groups the points into regimes of like noise, at least fivefold
apart; :func:`core.pipeline.denoise` then denoises each regime as a cloud of its own.

Measuring the noise locally has four pitfalls, and the measurement guards against each
(:func:`_sample_levels`):

- A volumetric scatter of stray points is "noisy" by any plane fit. Only neighbourhoods that
  are flat at their scale (surface variation below ``_FLAT``; a scatter has about 1/3) and
  whose offsets have no heavy tails measure a level, and a sample needs ``_COMPANY`` of its
  nearest samples to have one too (chance makes a few random sets of stray points flat).
- Over a wide neighbourhood, curvature and creases look like noise. Each sample measures at
  the smallest neighbourhood in ``_KS`` that is at least ``_THIN`` noise widths wide (as
  :func:`core.defaults.measure_scale` does for the whole cloud), so a quiet curved surface
  measures over a small one, and the level is smoothed over the nearest samples (their
  median), so a crease's few samples do not make a regime.
- The two sheets of a thin wall spread a plane fit as a noise band would; but their offsets
  are bimodal, with few near the middle (``_CENTRAL``).
- So does a thin pole, whose neighbourhoods wrap round it at every size: a 5 cm pole with
  2 mm noise measured 16 mm at the median, and with 911 ground points round its foot it was a
  regime of its own. But its offsets, or their magnitudes, follow a quadric over the plane,
  which noise does not (``_CURVED``).

None of ``bench.quality``'s 51 cases (shapes with up to 30 % stray points, thin walls, raw
scans) and none of ``bench.sampled``'s 72 is split; the two-noise plane above is, and in two
regimes its right half lost 1.71 % and came out at 0.0031.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial import cKDTree

from scanclean.core._types import Floats, Indices, Points
from scanclean.core.features import neighborhood_pca
from scanclean.core.neighbors import build_tree, chunks, knn

#: Neighbourhood sizes the noise level is measured over (the point included: one more).
_KS = (32, 64, 128, 256)
#: A neighbourhood measures the noise when its radius is at least this many noise widths
#: (core.defaults.measure_scale's rule, at four widths rather than its five, so that 256
#: neighbours measure a band up to about two spacings thick).
_THIN = 4.0
#: Largest surface variation of a neighbourhood that measures a noise level: a noise band of
#: σ = 2 spacings has 0.078 over 256 neighbours at the median (0.090 at the 90th percentile),
#: a volumetric scatter about 1/3.
_FLAT = 0.1
#: Largest ratio of a plane fit's spread √λ0 to the robust spread of its offsets in a noise
#: band (a Gaussian band: about 1), and the farthest a sampled point may lie off its plane, in
#: robust spreads (see _sample_levels).
_CONSISTENT = 1.5
_OWN = 3.0
#: Fewest of a band's offsets within half a robust spread of its middle: 38 % for a Gaussian
#: band, none for the two sheets of a thin wall, whose spread across both is no noise.
_CENTRAL = 0.25
#: Least share of a band's offset scatter that a quadric must leave unexplained
#: (:func:`_unexplained_by_a_quadric`): noise leaves about (c − 6) / (c − 3) of it over c
#: points (the ground of make_pole's scene, 2 mm noise: 0.72 / 0.82 at the 10th percentile /
#: median over 33 points, 0.96 / 0.98 over 257); a 5 cm pole sampled every 2.5 cm leaves
#: 0.10, 0.48, 0.16 and 0.11 at the median over 33, 65, 129 and 257 points.
_CURVED = 0.5
#: MAD → σ for a Gaussian (here of offsets from a plane through the band's middle).
_MAD_TO_SIGMA = 1.4826
#: Level, in 32-neighbour radii, below which a surface counts as noise-free.
_NOISE_FREE = 0.01
#: Points sampled for the measurement: _SAMPLE, or every _SAMPLE_STRIDE-th point of a smaller
#: cloud. 20,000 found the same regimes on the two-noise plane and the stereo scene (within
#: 0.8 % of the noisy points) at four times the cost; 2,500 did too, but on bench.quality's
#: twonoise-r20 deleted 1.22 % of the surface instead of 0.96 % (a coarser border).
_SAMPLE = 5_000
_SAMPLE_STRIDE = 4
#: Sampled neighbours whose median level is a sample's, and the least share of them that
#: must have measured one.
_SMOOTH = 16
_COMPANY = 0.25
#: Least ratio of the median noise levels of two regimes.
_CONTRAST = 5.0
#: Most regimes.
_MOST = 4
#: Fewest points of a regime: a share of the samples, and a count.
_MIN_SHARE = 0.02
_MIN_POINTS = 2_000
#: Sample rows per chunk of the measurement: bounds the (rows, 257, 3) gathers to 25 MB.
_CHUNK = 4096


def noise_regimes(points: Points, tree: cKDTree | None = None) -> Indices | None:
    """Group the points into regimes of like noise level, or None if the cloud has one.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Finite, distinct points.
    tree : cKDTree, optional
        Over ``points`` (built when omitted).

    Returns
    -------
    (n,) int64 ndarray or None
        Regime of every point, 0 the quietest; None when every point is in one regime (the
        common case).

    Notes
    -----
    The sampled levels (:func:`_sample_levels`, smoothed over the ``_SMOOTH`` nearest
    samples) are split in two at the cut of their logarithms that best separates them
    (Otsu's rule: the largest between-class variance), and each part again, while the
    medians of the two sides of a cut differ ``_CONTRAST``-fold and each side holds
    ``_MIN_SHARE`` of the samples and ``_MIN_POINTS`` points: a cloud whose noise varies
    continuously (a stereo scan) is cut where it varies most, and a cloud of one noise level
    is not cut at all.
    """
    n = len(points)
    if n < 2 * _MIN_POINTS:
        return None
    tree = tree if tree is not None else build_tree(points)
    stride = -(-n // min(_SAMPLE, n // _SAMPLE_STRIDE))
    sample = np.arange(0, n, stride)
    level = _sample_levels(points, tree, sample)
    # Smooth over the nearest samples; a sample that measured nothing takes theirs.
    near = cKDTree(points[sample])
    _, idx = near.query(points[sample], k=min(_SMOOTH, len(sample)))
    around = level[np.reshape(idx, (len(sample), -1))]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: no level
        smooth = np.nanmedian(around, axis=1)
    # Chance makes a few random sets of stray points look flat: a level needs company.
    smooth[np.isfinite(around).sum(axis=1) < _COMPANY * around.shape[1]] = np.nan
    measured = np.flatnonzero(np.isfinite(smooth))
    least = max(int(_MIN_SHARE * len(sample)), -(-_MIN_POINTS // stride))
    parts = _split(np.log(smooth[measured]), least)
    if len(parts) == 1:
        return None
    regime_of_measured = np.zeros(len(measured), dtype=np.int64)
    for g, members in enumerate(parts):
        regime_of_measured[members] = g
    # Every point takes the regime of the nearest sample that measured a level: a stray
    # point that of the surface nearest to it, a point of a band too noisy to measure
    # everywhere that of the band.
    _, owner = cKDTree(points[sample[measured]]).query(points, k=1)
    return np.asarray(regime_of_measured[owner], dtype=np.int64)


def _split(log_level: Floats, least: int) -> list[Indices]:
    """Rows of ``log_level`` in regimes, quietest first (see :func:`noise_regimes`)."""
    parts = [np.arange(len(log_level))]
    while len(parts) < _MOST:
        for i, members in enumerate(parts):
            cut = _otsu(log_level[members], least)
            if cut is not None:
                low, high = members[log_level[members] <= cut], members[log_level[members] > cut]
                parts[i : i + 1] = [low, high]
                break
        else:
            break
    return parts


def _otsu(values: Floats, least: int) -> float | None:
    """The cut of ``values`` with the largest between-class variance, if both sides hold
    ``least`` values and their medians are ``_CONTRAST``-fold apart (in logarithms)."""
    if len(values) < 2 * least:
        return None
    ordered = np.sort(values)
    position = np.arange(least, len(ordered) - least + 1)  # the low side's size
    prefix = np.concatenate([[0.0], np.cumsum(ordered)])
    mean_low = prefix[position] / position
    mean_high = (prefix[-1] - prefix[position]) / (len(ordered) - position)
    between = position * (len(ordered) - position) * (mean_high - mean_low) ** 2
    best = int(position[np.argmax(between)])
    low, high = ordered[:best], ordered[best:]
    if float(np.median(high) - np.median(low)) < np.log(_CONTRAST):
        return None
    return float(ordered[best - 1])


def _sample_levels(points: Points, tree: cKDTree, sample: Indices) -> Floats:
    """(s,) noise level around each sampled point (cloud units; NaN where it measures none).

    The level is the robust spread of the neighbours' offsets from their PCA plane, 1.4826 ·
    their median absolute offset, over the smallest neighbourhood of ``_KS`` at least
    ``_THIN`` such spreads wide (or the widest). It counts only where it describes a noise
    band: flat (surface variation below ``_FLAT``), the plane fit's own spread √λ0 at most
    ``_CONSISTENT`` times the robust one (a surface among stray points has heavy tails: the
    stray points raise √λ0, not the median), at least ``_CENTRAL`` of the offsets within
    half a spread of the middle (not the two sheets of a thin wall), at least ``_CURVED``
    of their scatter left by a quadric (not a surface curved well beyond its noise,
    :func:`_unexplained_by_a_quadric`), and the sampled point itself within ``_OWN`` spreads
    of the plane (a stray point near a surface measures the surface).
    """
    level = np.full(len(sample), np.nan)
    k = min(_KS[-1] + 1, len(points))
    sizes = [size for size in _KS if size + 1 <= k]
    for part in chunks(len(sample), _CHUNK):
        query = points[sample[part]]
        dist, idx = knn(tree, query, k)
        chosen = np.full(len(dist), np.nan)
        for size in sizes:
            # Only the rows no smaller neighbourhood has decided.
            rows = np.flatnonzero(np.isnan(chosen))
            if not len(rows):
                break
            nb = np.ascontiguousarray(idx[rows, : size + 1])
            mean, evals, evecs = neighborhood_pca(points, nb)
            normal = evecs[:, :, 0]
            evals = np.maximum(evals, 0.0)
            offsets = np.abs(np.einsum("bkd,bd->bk", points[nb] - mean[:, None], normal))
            robust = _MAD_TO_SIGMA * np.median(offsets, axis=1)
            # E[λ0] of a c-point plane fit is about σ²·(c−3)/c: undo that shrinkage.
            spread = np.sqrt(evals[:, 0] * (size + 1) / (size - 2))
            own = np.abs(np.einsum("bd,bd->b", query[rows] - mean, normal))
            central = np.mean(offsets <= 0.5 * robust[:, None], axis=1)
            band = (
                (evals[:, 0] < _FLAT * np.maximum(evals.sum(axis=1), 1e-300))
                & (central >= _CENTRAL)
                & (spread <= _CONSISTENT * robust)
                & (own <= _OWN * robust)
            )
            # The smallest thin neighbourhood decides; where none is, the widest, whose level
            # is then a lower bound.
            take = (dist[rows, size] >= _THIN * robust) | (size == sizes[-1])
            fit = np.flatnonzero(take & band)  # the quadric only where it may still decide
            centred = points[nb[fit]] - mean[fit, None]
            band[fit] = _unexplained_by_a_quadric(centred, evecs[fit]) >= _CURVED
            chosen[rows[take]] = np.where(band[take], robust[take], -1.0)
        # A level under a hundredth of the 32-neighbour radius is no noise (a noise-free
        # surface's rounding), and all such are alike.
        floor = _NOISE_FREE * dist[:, min(_KS[0], k - 1)]
        level[part] = np.where(chosen >= 0, np.maximum(chosen, floor), np.nan)
    return level


def _unexplained_by_a_quadric(centred: Points, evecs: Floats) -> Floats:
    """(b,) share of each neighbourhood's offset scatter that a quadric over the plane leaves.

    Parameters
    ----------
    centred : (b, c, 3) float64 ndarray
        Each neighbourhood's points less their mean.
    evecs : (b, 3, 3) float64 ndarray
        Their PCA axes as columns, ascending (the normal first).

    Returns
    -------
    (b,) float64 ndarray
        In [0, 1], the smaller of two shares: of the squared offsets h from the PCA plane
        that the least-squares quadric h ≈ c₀ + c₁u + c₂v + c₃u² + c₄uv + c₅v² (u, v along
        the plane) leaves, and of the scatter of |h| about its mean that a quadric in |h|
        leaves. Noise leaves about (c − 6) / (c − 3) of either. A surface curved well beyond
        its noise leaves little of h (one side of a pole sampled every 2.5 cm within its 33
        nearest neighbours), and a neighbourhood round a whole thin pole, two-valued over the
        plane through its axis, little of |h| (|h| = √(R² − u²)). 1 where the offsets
        do not scatter at all (a noise-free plane).
    """
    local = centred @ evecs  # (h, u, v) per point
    h, u, v = local[:, :, 0], local[:, :, 1], local[:, :, 2]
    scale = np.maximum(np.sqrt(np.mean(u * u + v * v, axis=1, keepdims=True)), 1e-300)
    u, v = u / scale, v / scale
    design = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=2)
    transposed = design.transpose(0, 2, 1)
    # A ridge of 1e-9 of the mean pivot: collinear points (a line along a pole) fit the
    # quadric along their line, instead of a singular system.
    gram = transposed @ design
    gram += 1e-9 * np.trace(gram, axis1=1, axis2=2)[:, None, None] / 6 * np.eye(6)
    magnitude = np.abs(h)
    targets = np.stack([h, magnitude], axis=2)  # (b, c, 2)
    coef = np.linalg.solve(gram, transposed @ targets)  # (b, 6, 2)
    rest = np.sum((targets - design @ coef) ** 2, axis=1)  # (b, 2)
    spread = magnitude - magnitude.mean(axis=1, keepdims=True)
    scatter = np.stack([np.sum(h * h, axis=1), np.sum(spread * spread, axis=1)], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.min(np.where(scatter > 0, rest / scatter, 1.0), axis=1)
    return np.asarray(np.minimum(share, 1.0))
