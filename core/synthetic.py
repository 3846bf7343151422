"""Synthetic scans with analytic truth, for tests, benchmarks and the bundled example.

:func:`make_scan` samples one of four analytic surfaces uniformly by area, adds Gaussian noise
(a fraction of the bounding-box diagonal) and optionally uniform outliers, and returns the
noisy cloud together with everything needed to score a denoiser against it: the noise-free
sample behind each point, the true normal there, which points are outliers, and
:meth:`SyntheticScan.distance`, the exact unsigned distance of any point to the true surface.

The surfaces (all centred on the origin, unit-sized):

============  ===================================================================
``plane``     the square patch ``z = 0``, ``-1 ≤ x, y ≤ 1`` (distance is to the finite square)
``sphere``    the unit sphere
``torus``     tube radius ``r = 0.35`` around the unit circle in the ``xy`` plane (``R = 1``)
``cube``      the surface of the cube ``[-1, 1]³`` (all six faces)
============  ===================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from scanclean.core._types import Floats, Mask, Normals, Points

SurfaceName = Literal["plane", "sphere", "torus", "cube"]
NoiseDirection = Literal["normal", "isotropic"]

#: Major radius ``R`` and tube radius ``r`` of the ``torus``.
TORUS_MAJOR = 1.0
TORUS_MINOR = 0.35

#: Outlier box margin per side, as a fraction of the clean bounding box's extent.
_OUTLIER_MARGIN = 0.10


@dataclass(frozen=True)
class SyntheticScan:
    """A noisy sample of an analytic surface, with its ground truth.

    Surface samples and outliers are shuffled together (deterministically, from the ``rng``
    given to :func:`make_scan`), so a method cannot tell them apart by position in the array.

    Attributes
    ----------
    points : (n, 3) float64 ndarray
        The scan: noisy surface samples and outliers.
    clean : (n, 3) float64 ndarray
        The noise-free surface sample behind each point; NaN rows for outliers.
    normals : (n, 3) float64 ndarray
        Unit outward normal of the true surface at ``clean``; NaN rows for outliers.
    is_outlier : (n,) bool ndarray
        True where the point is an injected outlier.
    noise_sigma : float
        Absolute standard deviation σ of the Gaussian noise (per axis for isotropic noise,
        along the normal for normal noise), in the scan's units.
    diagonal : float
        Diagonal of the bounding box of the clean surface.
    surface : {'plane', 'sphere', 'torus', 'cube'}
        Which surface was sampled.
    """

    points: Points
    clean: Points
    normals: Normals
    is_outlier: Mask
    noise_sigma: float
    diagonal: float
    surface: SurfaceName

    def distance(self, query: Points) -> Floats:
        """Unsigned distance of each query point to the true surface.

        Parameters
        ----------
        query : (q, 3) float64 ndarray
            Points to measure.

        Returns
        -------
        (q,) float64 ndarray
            Exact Euclidean distance to the surface (see :func:`surface_distance`).
        """
        return surface_distance(self.surface, query)


# --- analytic distances ------------------------------------------------------------------------


def _plane_distance(q: Points) -> Floats:
    # Distance to the square [-1, 1]² × {0}: clamp x, y to the square, keep z.
    dx = np.maximum(np.abs(q[:, 0]) - 1.0, 0.0)
    dy = np.maximum(np.abs(q[:, 1]) - 1.0, 0.0)
    d: Floats = np.sqrt(dx * dx + dy * dy + q[:, 2] * q[:, 2])
    return d


def _sphere_distance(q: Points) -> Floats:
    d: Floats = np.abs(np.linalg.norm(q, axis=1) - 1.0)
    return d


def _torus_distance(q: Points) -> Floats:
    # Distance to the core circle, minus the tube radius.
    radial = np.hypot(q[:, 0], q[:, 1]) - TORUS_MAJOR
    return np.abs(np.hypot(radial, q[:, 2]) - TORUS_MINOR)


def _cube_distance(q: Points) -> Floats:
    a = np.abs(q)
    inside = a.max(axis=1) <= 1.0
    # Inside: distance to the nearest face. Outside: distance to the box (faces, edges, corners).
    d_in = 1.0 - a.max(axis=1)
    d_out = np.linalg.norm(np.maximum(a - 1.0, 0.0), axis=1)
    d: Floats = np.where(inside, d_in, d_out)
    return d


_DISTANCES: dict[str, Callable[[Points], Floats]] = {
    "plane": _plane_distance,
    "sphere": _sphere_distance,
    "torus": _torus_distance,
    "cube": _cube_distance,
}

#: Axis-aligned bounding box (low, high) of each clean surface.
_BBOX: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "plane": ((-1.0, -1.0, 0.0), (1.0, 1.0, 0.0)),
    "sphere": ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
    "torus": (
        (-(TORUS_MAJOR + TORUS_MINOR), -(TORUS_MAJOR + TORUS_MINOR), -TORUS_MINOR),
        (TORUS_MAJOR + TORUS_MINOR, TORUS_MAJOR + TORUS_MINOR, TORUS_MINOR),
    ),
    "cube": ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
}


def _check_surface(surface: str) -> None:
    if surface not in _DISTANCES:
        raise ValueError(
            f"unknown surface {surface!r}; expected one of {', '.join(get_args(SurfaceName))}"
        )


def surface_distance(surface: SurfaceName, query: Points) -> Floats:
    """Exact unsigned distance of points to one of the analytic surfaces.

    Parameters
    ----------
    surface : {'plane', 'sphere', 'torus', 'cube'}
        ``plane``: the finite square ``z = 0``, ``|x|, |y| ≤ 1``; ``sphere``: unit sphere;
        ``torus``: ``R = 1``, ``r = 0.35``, axis ``z``; ``cube``: surface of ``[-1, 1]³``.
    query : (q, 3) float64 ndarray
        Points to measure.

    Returns
    -------
    (q,) float64 ndarray
        Euclidean distance from each query point to the nearest point of the surface.

    Raises
    ------
    ValueError
        If ``surface`` is unknown or ``query`` is not of shape ``(q, 3)``.
    """
    # Convert, validate.
    _check_surface(surface)
    q = np.asarray(query, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"query must have shape (q, 3), got {q.shape}")
    # Compute.
    return _DISTANCES[surface](q)


# --- area-uniform sampling ---------------------------------------------------------------------


def _sample_plane(n: int, rng: np.random.Generator) -> tuple[Points, Normals]:
    xy = rng.uniform(-1.0, 1.0, size=(n, 2))
    points = np.column_stack([xy, np.zeros(n)])
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    return points, normals


def _sample_sphere(n: int, rng: np.random.Generator) -> tuple[Points, Normals]:
    # Normalised Gaussian vectors are uniform on the sphere.
    g = rng.standard_normal((n, 3))
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    # A zero vector has probability 0; guard anyway with a fixed direction.
    g = np.where(norm > 0, g, [0.0, 0.0, 1.0])
    unit = g / np.linalg.norm(g, axis=1, keepdims=True)
    return unit.copy(), unit


def _sample_torus(n: int, rng: np.random.Generator) -> tuple[Points, Normals]:
    R, r = TORUS_MAJOR, TORUS_MINOR
    # The area element is r (R + r cos v) du dv: u is uniform, v has density ∝ R + r cos v.
    # Invert its CDF F(v) = (R v + r sin v) / (2πR) exactly with Newton's method (F' > 0).
    u = rng.uniform(0.0, 2.0 * np.pi, size=n)
    target = rng.uniform(0.0, 2.0 * np.pi * R, size=n)
    v = target / R
    for _ in range(50):
        step = (R * v + r * np.sin(v) - target) / (R + r * np.cos(v))
        v -= step
        if np.max(np.abs(step), initial=0.0) < 1e-13:
            break
    normals = np.column_stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)])
    ring = np.column_stack([R * np.cos(u), R * np.sin(u), np.zeros(n)])
    return ring + r * normals, normals


def _sample_cube(n: int, rng: np.random.Generator) -> tuple[Points, Normals]:
    # Six faces of equal area: pick a face, then a uniform point on it.
    face = rng.integers(0, 6, size=n)
    axis = face // 2
    sign = np.where(face % 2 == 0, -1.0, 1.0)
    points = rng.uniform(-1.0, 1.0, size=(n, 3))
    rows = np.arange(n)
    points[rows, axis] = sign
    normals = np.zeros((n, 3))
    normals[rows, axis] = sign
    return points, normals


_SAMPLERS: dict[str, Callable[[int, np.random.Generator], tuple[Points, Normals]]] = {
    "plane": _sample_plane,
    "sphere": _sample_sphere,
    "torus": _sample_torus,
    "cube": _sample_cube,
}


def make_scan(
    surface: SurfaceName,
    n_points: int,
    *,
    noise: float = 0.01,
    outliers: float = 0.0,
    noise_direction: NoiseDirection = "isotropic",
    rng: np.random.Generator,
) -> SyntheticScan:
    """Sample an analytic surface, add Gaussian noise and uniform outliers.

    Parameters
    ----------
    surface : {'plane', 'sphere', 'torus', 'cube'}
        The surface to sample (see :func:`surface_distance`).
    n_points : int
        Number of surface samples (≥ 1), drawn uniformly by area.
    noise : float, optional
        Standard deviation σ of the Gaussian noise as a fraction of the bounding-box diagonal
        of the clean surface (≥ 0). Default 0.01 (1 %).
    outliers : float, optional
        Number of outliers as a fraction of ``n_points`` (≥ 0): ``round(outliers · n_points)``
        points uniform in the clean bounding box enlarged on each side by 10 % of its extent
        along that axis (at least 10 % of its largest extent, so the flat ``plane`` still
        gets a slab). Default 0.
    noise_direction : {'isotropic', 'normal'}, optional
        ``'isotropic'``: independent N(0, σ²) on each axis; ``'normal'``: N(0, σ²) along the
        true normal only.
    rng : numpy.random.Generator
        Source of all randomness; the same seed gives identical scans.

    Returns
    -------
    SyntheticScan
        ``n_points + round(outliers · n_points)`` points, shuffled.

    Raises
    ------
    ValueError
        If ``surface`` or ``noise_direction`` is unknown, ``n_points < 1``, or ``noise`` or
        ``outliers`` is negative or not finite.
    """
    # Validate.
    _check_surface(surface)
    if noise_direction not in get_args(NoiseDirection):
        raise ValueError(
            f"unknown noise_direction {noise_direction!r}; expected 'isotropic' or 'normal'"
        )
    if int(n_points) != n_points or n_points < 1:
        raise ValueError(f"n_points must be a positive integer, got {n_points!r}")
    if not (np.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite fraction ≥ 0, got {noise!r}")
    if not (np.isfinite(outliers) and outliers >= 0):
        raise ValueError(f"outliers must be a finite fraction ≥ 0, got {outliers!r}")
    n_points = int(n_points)

    # Clean sample and its normals; scale of the surface.
    clean, normals = _SAMPLERS[surface](n_points, rng)
    low, high = (np.asarray(b, dtype=np.float64) for b in _BBOX[surface])
    extent = high - low
    diagonal = float(np.linalg.norm(extent))
    sigma = float(noise) * diagonal

    # Noise.
    if noise_direction == "isotropic":
        noisy = clean + sigma * rng.standard_normal((n_points, 3))
    else:
        noisy = clean + sigma * rng.standard_normal((n_points, 1)) * normals

    # Outliers, uniform in the enlarged box.
    n_out = round(float(outliers) * n_points)
    margin = _OUTLIER_MARGIN * np.maximum(extent, extent.max())
    stray = rng.uniform(low - margin, high + margin, size=(n_out, 3))

    # Shuffle surface samples and outliers together.
    nan_rows = np.full((n_out, 3), np.nan)
    order = rng.permutation(n_points + n_out)
    return SyntheticScan(
        points=np.concatenate([noisy, stray])[order],
        clean=np.concatenate([clean, nan_rows])[order],
        normals=np.concatenate([normals, nan_rows])[order],
        is_outlier=np.concatenate([np.zeros(n_points, bool), np.ones(n_out, bool)])[order],
        noise_sigma=sigma,
        diagonal=diagonal,
        surface=surface,
    )


def example_scan(rng_seed: int = 0) -> SyntheticScan:
    """The bundled example: a noisy torus with 5 % outliers.

    Parameters
    ----------
    rng_seed : int, optional
        Seed of the generator; the default gives the documented example.

    Returns
    -------
    SyntheticScan
        ``make_scan('torus', 20_000, noise=0.01, outliers=0.05)``: 20,000 surface samples
        plus 1,000 outliers (21,000 points), isotropic noise σ = 1 % of the diagonal.
    """
    return make_scan(
        "torus", 20_000, noise=0.01, outliers=0.05, rng=np.random.default_rng(rng_seed)
    )


def make_wall(
    n_points: int, *, gap: float, noise: float, rng: np.random.Generator
) -> tuple[Points, Points, Floats]:
    """A thin wall: two parallel unit squares ``gap`` apart, each with half of the points.

    The squares are ``[-1, 1]² × {0}`` and ``[-1, 1]² × {gap}``, sampled uniformly (area
    ``4`` each, so the grid spacing is ``s = sqrt(8 / n_points)``), with isotropic Gaussian
    noise of absolute standard deviation ``noise``.

    Parameters
    ----------
    n_points : int
        Points in all (even).
    gap : float
        Distance between the two sheets (absolute; e.g. ``3 * sqrt(8 / n_points)`` for a wall
        three spacings thick).
    noise : float
        Absolute σ per axis.
    rng : numpy.random.Generator

    Returns
    -------
    points : (n, 3) float64 ndarray
        Noisy points; the first half on the sheet ``z = 0``.
    clean : (n, 3) float64 ndarray
        The noise-free sample behind each point.
    sheet_z : (n,) float64 ndarray
        Height of each point's own sheet (0 or ``gap``).
    """
    half = n_points // 2
    sheet_z = np.repeat([0.0, float(gap)], [half, n_points - half])
    clean = np.column_stack([rng.uniform(-1.0, 1.0, size=(n_points, 2)), sheet_z])
    return clean + noise * rng.standard_normal(clean.shape), clean, sheet_z


#: make_pole's poles: radius, height and sampling (m).
POLE_RADIUS, POLE_HEIGHT, POLE_SPACING = 0.05, 2.0, 0.025


def pole_grid(ground_spacing: float) -> tuple[tuple[float, float], ...]:
    """Axes (x, y) of nine poles on a 3 × 3 grid a quarter of :func:`make_pole`'s ground
    apart (m): ``bench.quality``'s ``poles-g<cm>`` scene."""
    step = 120 * ground_spacing / 4
    return tuple((float(i * step), float(j * step)) for i in (-1, 0, 1) for j in (-1, 0, 1))


def make_pole(
    *,
    ground_spacing: float,
    rng: np.random.Generator,
    noise: float = 0.002,
    axes: tuple[tuple[float, float], ...] = ((0.0, 0.0),),
) -> tuple[Points, Mask]:
    """Thin poles on the ground, in metres: radius 5 cm, 2 m tall, sampled every 2.5 cm
    (12-13 points round each), standing on a square of ground 120 ``ground_spacing`` wide.

    Both are sampled uniformly at random (120² ground points, less those inside a pole;
    each pole's area over (2.5 cm)²: 1,005 points), with isotropic Gaussian noise ``noise``
    (m). A pole is thin at the scale of the neighbourhoods a ground sampled every 2.5-5 cm
    gives: its k nearest wrap a third of the way round it.

    Parameters
    ----------
    ground_spacing : float
        Mean spacing of the ground's samples (m).
    rng : numpy.random.Generator
    noise : float
        Absolute σ per axis (m).
    axes : tuple of (x, y)
        Where the poles stand (m); one at the origin by default.

    Returns
    -------
    points : (n, 3) float64 ndarray
        Ground first, then each pole's points in the order of ``axes`` (vertical axes, z
        from 0 to 2).
    pole : (n,) bool ndarray
        Which points are the poles'.
    """
    side, n = 120 * ground_spacing, 120 * 120
    ground = np.column_stack([rng.uniform(-side / 2, side / 2, (n, 2)), np.zeros(n)])
    # A scanner cannot see the ground inside a pole (the draws stay those of the whole square,
    # so the rest of the scene does not depend on where the poles stand).
    inside = np.zeros(n, dtype=bool)
    for x, y in axes:
        inside |= np.hypot(ground[:, 0] - x, ground[:, 1] - y) < POLE_RADIUS
    per_pole = round(2 * np.pi * POLE_RADIUS * POLE_HEIGHT / POLE_SPACING**2)
    parts = [ground]
    for x, y in axes:
        angle = rng.uniform(0.0, 2 * np.pi, per_pole)
        height = rng.uniform(0.0, POLE_HEIGHT, per_pole)
        parts.append(
            np.column_stack(
                [x + POLE_RADIUS * np.cos(angle), y + POLE_RADIUS * np.sin(angle), height]
            )
        )
    points = np.vstack(parts)
    points = points + noise * rng.standard_normal(points.shape)
    keep = np.concatenate([~inside, np.ones(len(points) - n, dtype=bool)])
    return points[keep], np.arange(len(points))[keep] >= n
