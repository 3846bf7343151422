"""Tests of core.synthetic: analytic truth, sampling, noise, outliers, determinism."""

from __future__ import annotations

from typing import get_args

import numpy as np
import pytest

from scanclean.core.synthetic import (
    TORUS_MAJOR,
    TORUS_MINOR,
    SurfaceName,
    example_scan,
    make_scan,
    surface_distance,
)

SURFACES: tuple[SurfaceName, ...] = get_args(SurfaceName)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20140101)


@pytest.mark.parametrize("surface", SURFACES)
def test_clean_samples_lie_on_the_surface(surface: SurfaceName, rng: np.random.Generator) -> None:
    scan = make_scan(surface, 5000, noise=0.01, outliers=0.1, rng=rng)
    on = ~scan.is_outlier
    assert np.max(scan.distance(scan.clean[on])) < 1e-12


@pytest.mark.parametrize("surface", SURFACES)
def test_normals_are_unit_and_along_the_distance_gradient(
    surface: SurfaceName, rng: np.random.Generator
) -> None:
    scan = make_scan(surface, 500, noise=0.0, rng=rng)
    n = scan.normals
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    # Stepping eps along the normal moves exactly eps away from the surface ...
    eps = 1e-3
    off = scan.clean + eps * n
    np.testing.assert_allclose(scan.distance(off), eps, rtol=1e-6)
    # ... and there the gradient of the distance (central differences) is the normal.
    h = 1e-7
    grad = np.stack(
        [(scan.distance(off + h * e) - scan.distance(off - h * e)) / (2 * h) for e in np.eye(3)],
        axis=1,
    )
    np.testing.assert_allclose(grad, n, atol=1e-5)


@pytest.mark.parametrize(("n_points", "fraction"), [(1000, 0.0), (1000, 0.1), (777, 0.3)])
def test_outlier_count_and_nan_truth(
    n_points: int, fraction: float, rng: np.random.Generator
) -> None:
    scan = make_scan("sphere", n_points, outliers=fraction, rng=rng)
    n_out = round(fraction * n_points)
    assert scan.points.shape == (n_points + n_out, 3)
    assert scan.points.dtype == np.float64
    assert int(scan.is_outlier.sum()) == n_out
    np.testing.assert_array_equal(np.isnan(scan.clean).all(axis=1), scan.is_outlier)
    np.testing.assert_array_equal(np.isnan(scan.normals).all(axis=1), scan.is_outlier)
    assert np.isfinite(scan.points).all()


def test_outliers_fill_the_enlarged_box(rng: np.random.Generator) -> None:
    scan = make_scan("torus", 2000, outliers=1.0, rng=rng)
    stray = scan.points[scan.is_outlier]
    half = TORUS_MAJOR + TORUS_MINOR
    # xy: 10 % of the 2.7 extent per side; z: floored at 10 % of the largest extent.
    bound = np.array([half + 0.27, half + 0.27, TORUS_MINOR + 0.27])
    assert (np.abs(stray) <= bound).all()
    assert (np.abs(stray).max(axis=0) > 0.95 * bound).all()
    # Outliers are mixed in, not appended.
    assert 0 < np.flatnonzero(scan.is_outlier).mean() < len(scan.points)
    assert not scan.is_outlier[-len(stray) :].all()


def test_plane_outliers_leave_the_plane(rng: np.random.Generator) -> None:
    scan = make_scan("plane", 2000, outliers=0.5, rng=rng)
    assert np.median(scan.distance(scan.points[scan.is_outlier])) > 0.05


@pytest.mark.parametrize("surface", SURFACES)
def test_same_seed_same_scan(surface: SurfaceName) -> None:
    a = make_scan(surface, 1000, outliers=0.2, rng=np.random.default_rng(7))
    b = make_scan(surface, 1000, outliers=0.2, rng=np.random.default_rng(7))
    c = make_scan(surface, 1000, outliers=0.2, rng=np.random.default_rng(8))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.clean, b.clean)
    np.testing.assert_array_equal(a.is_outlier, b.is_outlier)
    assert not np.array_equal(a.points, c.points)


@pytest.mark.parametrize("surface", SURFACES)
def test_isotropic_noise_has_the_stated_sigma(
    surface: SurfaceName, rng: np.random.Generator
) -> None:
    scan = make_scan(surface, 20_000, noise=0.02, rng=rng)
    assert scan.noise_sigma == pytest.approx(0.02 * scan.diagonal)
    residual = scan.points - scan.clean
    np.testing.assert_allclose(residual.std(axis=0), scan.noise_sigma, rtol=0.03)


def test_normal_noise_is_along_the_normal(rng: np.random.Generator) -> None:
    scan = make_scan("torus", 5000, noise=0.01, noise_direction="normal", rng=rng)
    residual = scan.points - scan.clean
    along = np.einsum("ij,ij->i", residual, scan.normals)
    np.testing.assert_allclose(residual, along[:, None] * scan.normals, atol=1e-12)
    assert along.std() == pytest.approx(scan.noise_sigma, rel=0.05)


def test_diagonals() -> None:
    rng = np.random.default_rng(0)
    torus_extent = np.array([2.7, 2.7, 0.7])
    expected = {
        "plane": np.sqrt(8.0),
        "sphere": np.sqrt(12.0),
        "cube": np.sqrt(12.0),
        "torus": float(np.linalg.norm(torus_extent)),
    }
    for surface, diagonal in expected.items():
        scan = make_scan(surface, 20_000, noise=0.0, rng=rng)  # type: ignore[arg-type]
        assert scan.diagonal == pytest.approx(diagonal)
        sampled = np.linalg.norm(scan.clean.max(axis=0) - scan.clean.min(axis=0))
        assert sampled == pytest.approx(diagonal, rel=0.01)


def test_torus_sampling_is_uniform_by_area(rng: np.random.Generator) -> None:
    scan = make_scan("torus", 40_000, noise=0.0, rng=rng)
    # Outer half (cos v > 0) holds (πR + 2r) / (2πR) of the area.
    outer = np.hypot(scan.clean[:, 0], scan.clean[:, 1]) > TORUS_MAJOR
    expected = 0.5 + TORUS_MINOR / (np.pi * TORUS_MAJOR)
    assert outer.mean() == pytest.approx(expected, abs=0.01)


def test_cube_sampling_covers_all_faces_equally(rng: np.random.Generator) -> None:
    scan = make_scan("cube", 60_000, noise=0.0, rng=rng)
    face = np.argmax(np.abs(scan.normals), axis=1) * 2 + (scan.normals.sum(axis=1) > 0)
    counts = np.bincount(face, minlength=6)
    np.testing.assert_allclose(counts / counts.sum(), 1 / 6, atol=0.01)


@pytest.mark.parametrize("surface", SURFACES)
def test_distance_equals_brute_force_over_a_dense_sample(surface: SurfaceName) -> None:
    dense = make_scan(surface, 400_000, noise=0.0, rng=np.random.default_rng(1)).clean
    queries = np.array(
        [
            [0.0, 0.0, 0.0],
            [0.3, -0.2, 0.5],
            [1.5, 1.2, 0.4],
            [-2.0, 0.1, -0.3],
            [0.9, 0.9, 0.9],
            [1.0, 0.0, 0.2],
        ]
    )
    brute = np.array([np.linalg.norm(dense - q, axis=1).min() for q in queries])
    exact = surface_distance(surface, queries)
    # The analytic distance is a true minimum: never above any sample's distance ...
    assert (exact <= brute + 1e-12).all()
    # ... and the dense sample (spacing below 0.01) comes within a small margin of it.
    np.testing.assert_allclose(brute, exact, atol=0.01)


def test_example_scan() -> None:
    scan = example_scan()
    assert scan.surface == "torus"
    assert scan.points.shape == (21_000, 3)
    assert int(scan.is_outlier.sum()) == 1_000
    assert scan.noise_sigma == pytest.approx(0.01 * scan.diagonal)
    np.testing.assert_array_equal(scan.points, example_scan().points)
    assert not np.array_equal(scan.points, example_scan(1).points)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"surface": "cone"}, "unknown surface 'cone'"),
        ({"n_points": 0}, "n_points must be a positive integer"),
        ({"noise": -0.1}, "noise must be a finite fraction"),
        ({"noise": float("nan")}, "noise must be a finite fraction"),
        ({"outliers": -1.0}, "outliers must be a finite fraction"),
        ({"noise_direction": "radial"}, "unknown noise_direction 'radial'"),
    ],
)
def test_bad_arguments_raise(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"surface": "sphere", "n_points": 10} | kwargs
    with pytest.raises(ValueError, match=match):
        make_scan(rng=np.random.default_rng(0), **args)  # type: ignore[arg-type]


def test_surface_distance_checks_its_input() -> None:
    with pytest.raises(ValueError, match="unknown surface 'disc'"):
        surface_distance("disc", np.zeros((1, 3)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"shape \(q, 3\)"):
        surface_distance("sphere", np.zeros((4, 2)))
