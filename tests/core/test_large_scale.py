"""core.large_scale: the residual test's planes."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from scanclean.core._kernels import face_residuals
from scanclean.core.large_scale import surface_outliers
from scanclean.core.neighbors import build_tree, knn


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
    plain = face_residuals(points, points, idx, usable, np.zeros((0, 3)), np.zeros(0), 3, np.inf, 0)
    normals = np.full((n, 3), fill)
    residual = face_residuals(points, points, idx, usable, normals, np.full(n, 0.25), 5, np.inf, 0)
    np.testing.assert_allclose(residual, plain, rtol=1e-12, atol=0.0)


def test_a_point_inside_a_thin_tube_is_judged_by_the_wall_nearest_to_it(
    rng: np.random.Generator,
) -> None:
    # A sparse noise-free tube of radius 1 and points 0.6 inside its wall (as stray points
    # inside a torus whose tube radius is 4.5 σ): the 92 neighbours of such a point cover a
    # good part of the tube, whose PCA plane runs towards the axis and passes the point too
    # near (0.559 at the median here; on bench.quality's torus at 2 % noise, 2.57 σ for 3.35 σ).
    # The nearest neighbours' tangent planes put it where it is.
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
        out = face_residuals(points, points, idx, usable, normals, tolerance, 10, np.inf, nearest)
        return np.asarray(out[n:])

    assert np.median(residuals(0)) < 0.95 * depth  # the plane alone
    # The tangent planes of a concave wall lie a little beyond the point (by up to 4 % here).
    np.testing.assert_allclose(residuals(16), depth, rtol=0.05)
