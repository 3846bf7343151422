"""core.large_scale: stage 1's move on curved surfaces, and the residual test's planes."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

import scanclean.core.large_scale as large_scale
from scanclean.core._kernels import face_residuals
from scanclean.core._types import Mask, Normals, Points
from scanclean.core.fuzzy import SetQuadric
from scanclean.core.large_scale import LargeScaleResult, remove_large_scale_noise, surface_outliers
from scanclean.core.neighbors import build_tree, knn
from scanclean.core.synthetic import make_scan


def _stage_one(points: Points, radius: float) -> LargeScaleResult:
    """Stage 1 with the defaults' FCM settings and one sphere radius for every point."""
    return remove_large_scale_noise(
        points, None, radius=radius, min_neighbors=None, clusters=2, fuzziness=2.0, gamma=1.0,
        mapping="soft", max_iterations=30, tolerance=1e-3,
    )  # fmt: skip


def _pole(rng: np.random.Generator, noise: float) -> Points:
    """A pole of radius 1 along z, 20 long, sampled at random every 0.5 (12-13 points round
    it: a 5 cm pole sampled every 2.5 cm), with isotropic Gaussian noise."""
    n = round(2 * np.pi * 20 / 0.5**2)
    angle, z = rng.uniform(0.0, 2 * np.pi, n), rng.uniform(0.0, 20.0, n)
    clean = np.column_stack([np.cos(angle), np.sin(angle), z])
    return np.asarray(clean + noise * rng.standard_normal((n, 3)))


def test_the_count_threshold_is_lowered_only_on_flat_sparse_parts(
    rng: np.random.Generator,
) -> None:
    # Never above the cloud's threshold nor below 2; the cloud's where the neighbourhood is
    # not flat or no flat point is near; on a flat one the fraction of its surface's count.
    n = 1_000
    surface = rng.uniform(0.0, 60.0, n)
    surface[rng.random(n) < 0.2] = np.nan
    flatness = np.clip(rng.uniform(-0.5, 1.5, n), 0.0, 1.0)
    least = large_scale.count_threshold(5, 0.25, surface, flatness)
    assert np.all((least >= 2.0) & (least <= 5.0))
    assert np.all(least[(flatness == 0.0) | np.isnan(surface)] == 5.0)
    flat = (flatness == 1.0) & ~np.isnan(surface)
    expected = np.clip(np.floor(0.25 * surface[flat]), 2.0, 5.0)
    np.testing.assert_array_equal(least[flat], expected)


@pytest.mark.parametrize(("noise", "tolerance"), [(0.04, 0.02), (0.0, 0.05)])
def test_a_thin_pole_keeps_its_radius_through_stage_one(
    rng: np.random.Generator, noise: float, tolerance: float
) -> None:
    # Spheres twice as wide as the pole (a 5 cm pole in the 96 mm spheres of a ground sampled
    # every 5 cm; noise 2 mm): a sphere's FCM centre lies inside the pole, and moving each
    # point towards it along the normal sank the pole to 0.70-0.72 of its radius (suite seed
    # 0-4 and the default, noisy or not). With the quadric's correction: 0.992-1.014 (noisy)
    # and 1.022-1.035 (noise-free, where the evidence is complete and so is the correction,
    # of the sphere's mean rather than of the FCM centre's, by a quadric over ±2 radians of
    # a circle), over 30 draws. Away from the pole's ends, which are not a cylinder.
    points = _pole(rng, noise)
    r = _stage_one(points, 2.0)
    middle = (points[:, 2] > 2.0) & (points[:, 2] < 18.0) & ~r.outlier
    radius = float(np.mean(np.hypot(r.points[middle, 0], r.points[middle, 1])))
    assert abs(radius - 1.0) <= tolerance, f"mean radius {radius:.3f} after stage 1"


def test_the_curvature_correction_leaves_a_noisy_plane_as_it_was(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    # On a flat surface a sphere's quadric and mean differ by noise only (z² is χ²₁), and
    # the median over a sphere of its members' z² stays far below the line (9): stage 1 must
    # come out as without the correction, but for a point or two near the patch's rim, where
    # a sphere is one-sided (0-2 of 5,000 over seeds 0-9 and 0.5-2 % noise).
    points = make_scan("plane", 5000, noise=0.01, rng=rng).points
    corrected = _stage_one(points, 0.085)

    def no_fit(nb: Points, mask: Mask, normals: Normals, *, least: int) -> SetQuadric:
        return SetQuadric(*(np.full(len(nb), np.nan) for _ in range(3)))

    monkeypatch.setattr(large_scale, "curvature_offset", no_fit)
    plain = _stage_one(points, 0.085)
    moved = np.any(corrected.points != plain.points, axis=1)
    assert moved.sum() <= 5, f"{moved.sum()} points moved by the correction"


def test_stray_points_left_in_place_cannot_tilt_the_plane_they_are_judged_by(
    rng: np.random.Generator,
) -> None:
    # A noisy plane (σ three spacings, as at 2 % noise) that stage 2 has flattened, and stray
    # points 3-6 σ off it that it left where they were, with random normals (1 200 of 9 200
    # points). A PCA plane through the neighbours' denoised positions leans towards the other
    # stray points and the point under test comes to lie in it (recall 0.009-0.035 on seeds
    # 0-9 with PCA planes alone); a plane that leans from the neighbours' normals is replaced
    # by one along them through their median offset (0.81-0.90; 0.33-0.72 % of the plane
    # deleted either way).
    n = 8000
    sigma = 3.0 / np.sqrt(n)
    xy = rng.uniform(0.0, 1.0, size=(n, 2))
    noisy = np.column_stack([xy, rng.normal(0.0, sigma, n)])
    flattened = np.column_stack([xy, rng.normal(0.0, 0.1 * sigma, n)])
    offset = rng.uniform(3.0, 6.0, 1200) * rng.choice([-1.0, 1.0], 1200)
    stray = np.column_stack([rng.uniform(0.0, 1.0, size=(1200, 2)), sigma * offset])
    original, surface = np.vstack([noisy, stray]), np.vstack([flattened, stray])
    normals = np.zeros_like(original)
    normals[:n, 2] = 1.0
    normals[n:] = rng.normal(size=(len(stray), 3))
    normals[n:] /= np.linalg.norm(normals[n:], axis=1, keepdims=True)
    _, idx = knn(build_tree(surface), surface, 90)

    outlier, _, _ = surface_outliers(original, surface, idx, 3.0, normals=normals)

    inner = np.all((original[:, :2] > 0.1) & (original[:, :2] < 0.9), axis=1)  # off the rim
    recall = float(outlier[n:][inner[n:]].mean())
    lost = float(outlier[:n][inner[:n]].mean())
    assert recall >= 0.6, f"recall {recall:.3f}"
    assert lost <= 0.01, f"{lost:.2%} of the plane deleted"


@pytest.mark.parametrize("fill", [0.0, np.nan])
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_normals_without_a_direction_leave_the_pca_plane(
    rng: np.random.Generator, axis: int, fill: float
) -> None:
    # Zero (a degenerate frame's) or non-finite normals agree on no direction: they cannot
    # correct a plane, so every row gets its PCA plane's offset, as without normals (such a
    # row has no face of its own: all its neighbours form the other face).
    n = 3000
    points = rng.uniform(0.0, 1.0, size=(n, 3))
    points[:, axis] = rng.normal(0.0, 0.01, n)
    _, idx = knn(build_tree(points), points, 24)
    idx = np.ascontiguousarray(idx)
    usable = np.ones(n, dtype=bool)
    plain = face_residuals(
        points, points, idx, usable, np.zeros((0, 3)), np.zeros(0), 3, np.inf, 0, np.inf
    )
    normals = np.full((n, 3), fill)
    residual = face_residuals(
        points, points, idx, usable, normals, np.full(n, 0.25), 5, np.inf, 0, 0.0
    )
    np.testing.assert_allclose(residual, plain, rtol=1e-12, atol=0.0)


def test_a_point_inside_a_thin_tube_is_judged_by_the_wall_nearest_to_it(
    rng: np.random.Generator,
) -> None:
    # A sparse noise-free tube of radius 1 and points 0.6 inside its wall (as stray points
    # inside a torus whose tube radius is 4.5 σ): the 92 neighbours of such a point cover a
    # good part of the tube, whose PCA plane runs towards the axis and passes the point too
    # near (0.559 at the median here; on bench.quality's torus at 2 % noise, 2.57 σ for 3.35 σ).
    # The nearest neighbours' tangent planes put it where it is. (The quadric of a curved
    # face may only lower an offset: it cannot help here, nor does it hurt.)
    n, inside, depth = 2000, 200, 0.6
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    wall = np.column_stack([np.cos(phi), np.sin(phi), rng.uniform(-3.0, 3.0, n)])
    angle = rng.uniform(0.0, 2.0 * np.pi, inside)
    radial = np.column_stack([np.cos(angle), np.sin(angle), np.zeros(inside)])
    strays = (1.0 - depth) * radial + np.column_stack(
        [np.zeros((inside, 2)), rng.uniform(-1, 1, inside)]
    )
    points = np.vstack([wall, strays])
    normals = np.vstack([wall * [1.0, 1.0, 0.0], radial])
    _, idx = knn(build_tree(points), points, 93)
    idx = np.ascontiguousarray(idx)
    usable = np.arange(len(points)) < n  # only the wall defines the surface

    def residuals(nearest: int) -> npt.NDArray[np.float64]:
        tolerance = np.ones(len(points))
        out = face_residuals(
            points, points, idx, usable, normals, tolerance, 10, np.inf, nearest, 0.0
        )
        return np.asarray(out[n:])

    assert np.median(residuals(0)) < 0.95 * depth  # the plane alone
    # The tangent planes of a concave wall lie a little beyond the point (by up to 4 % here).
    np.testing.assert_allclose(residuals(16), depth, rtol=0.05)
