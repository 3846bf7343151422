"""core.features: PCA normals and surface variation (Eq. 2-4), degenerate neighbourhoods."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from scanclean.core.features import (
    crease_normals,
    local_frames,
    neighborhood_pca,
    own_side,
    sign_free_distance,
)
from scanclean.core.neighbors import build_tree, knn
from scanclean.core.synthetic import make_wall


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _plane(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n points on a randomly placed, randomly oriented plane, and its unit normal."""
    rot = _rotation(rng)
    flat = np.column_stack([rng.uniform(-1, 1, size=(n, 2)), np.zeros(n)])
    return flat @ rot.T + rng.normal(size=3), rot[:, 2]


def _cap_curvature(alpha: float) -> float:
    """Surface variation of an area-uniform spherical cap of angular radius alpha.

    With t = cos(theta) uniform on [c, 1] (Archimedes), var(z) = R²(1-c)²/12 and
    E[x²] = E[y²] = R²(1-c)(2+c)/6, so κ = λ0/(λ0+λ1+λ2) = (1-c)/(9+3c) (≈ α²/24).
    """
    c = np.cos(alpha)
    return float((1 - c) / (9 + 3 * c))


def test_plane_normals_match_the_truth_up_to_sign(rng: np.random.Generator) -> None:
    points, normal = _plane(rng, 2000)
    _, idx = knn(build_tree(points), points, 12)
    frames = local_frames(points, idx)
    np.testing.assert_allclose(np.abs(frames.normals @ normal), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(frames.normals, axis=1), 1.0, atol=1e-12)
    # The first principal axis lies in the plane.
    np.testing.assert_allclose(frames.axes @ normal, 0.0, atol=1e-9)
    assert frames.valid.all()


def test_plane_curvature_is_zero(rng: np.random.Generator) -> None:
    points, _ = _plane(rng, 1000)
    _, idx = knn(build_tree(points), points, 16)
    frames = local_frames(points, idx)
    assert np.max(frames.curvature) < 1e-12
    assert np.all(frames.eigenvalues[:, 0] <= frames.eigenvalues[:, 1])
    assert np.all(frames.eigenvalues[:, 1] <= frames.eigenvalues[:, 2])


@pytest.mark.parametrize("alpha", [0.1, 0.3, 0.6])
def test_sphere_cap_curvature_matches_the_closed_form(
    rng: np.random.Generator, alpha: float
) -> None:
    # Three caps in one batch, each a neighbourhood of 4000 area-uniform samples.
    m, n_caps = 4000, 3
    t = rng.uniform(np.cos(alpha), 1.0, size=(n_caps, m))
    phi = rng.uniform(0, 2 * np.pi, size=(n_caps, m))
    s = np.sqrt(1 - t**2)
    caps = np.stack([s * np.cos(phi), s * np.sin(phi), t], axis=-1)  # (n_caps, m, 3)
    rot = _rotation(rng)
    points = (caps.reshape(-1, 3) @ rot.T) * 3.0  # radius 3: κ is scale-free
    idx = np.arange(n_caps * m, dtype=np.int32).reshape(n_caps, m)
    frames = local_frames(points, idx)
    np.testing.assert_allclose(frames.curvature, _cap_curvature(alpha), rtol=0.05)
    # The normal of each cap is its axis (the rotated z axis).
    np.testing.assert_allclose(np.abs(frames.normals @ rot[:, 2]), 1.0, atol=1e-2)


def test_sphere_knn_curvature_is_near_the_cap_value(rng: np.random.Generator) -> None:
    g = rng.normal(size=(20_000, 3))
    points = g / np.linalg.norm(g, axis=1, keepdims=True)
    dist, idx = knn(build_tree(points), points, 24)
    frames = local_frames(points, idx)
    # A k-neighbourhood is roughly a cap reaching the k-th neighbour.
    expected = _cap_curvature(float(np.median(dist[:, -1])))
    assert float(np.median(frames.curvature)) == pytest.approx(expected, rel=0.25)
    # Normals are radial.
    np.testing.assert_allclose(
        np.abs(np.einsum("nd,nd->n", frames.normals, points)), 1.0, atol=5e-3
    )


def test_collinear_coincident_and_tiny_neighbourhoods_are_invalid(
    rng: np.random.Generator,
) -> None:
    line = np.outer(np.linspace(0, 1, 8), [1.0, 2.0, -0.5]) + 0.3
    same = np.tile([[0.2, -0.4, 1.0]], (8, 1))
    plane, _ = _plane(rng, 8)
    points = np.vstack([line, same, plane])
    idx = np.arange(24, dtype=np.int32).reshape(3, 8)
    frames = local_frames(points, idx)
    np.testing.assert_array_equal(frames.valid, [False, False, True])
    np.testing.assert_array_equal(frames.curvature[:2], 0.0)
    # Only two real neighbours (mask) -> invalid, even on a plane.
    mask = np.zeros((1, 8), dtype=bool)
    mask[0, :2] = True
    assert not local_frames(points, idx[2:], mask).valid[0]


def test_masked_slots_do_not_change_the_frame(rng: np.random.Generator) -> None:
    points = rng.normal(size=(40, 3))
    n = len(points)
    real = np.arange(10, dtype=np.int32)[None, :]
    padded = np.concatenate([real, np.full((1, 6), n, dtype=np.int32)], axis=1)
    mask = padded < n
    a = local_frames(points, real)
    b = local_frames(points, padded, mask)
    np.testing.assert_allclose(b.eigenvalues, a.eigenvalues, atol=1e-14)
    np.testing.assert_allclose(np.abs(np.sum(a.normals * b.normals)), 1.0, atol=1e-12)


def test_neighborhood_pca_matches_numpy(rng: np.random.Generator) -> None:
    points = rng.normal(size=(40, 3)) * np.array([1.0, 0.3, 0.01])
    idx = rng.integers(0, 40, size=(50, 9)).astype(np.int32)
    w = rng.uniform(0.1, 2.0, size=(50, 9))
    w[:, -1] = 0.0  # a zero-weight slot may hold any index, even one past the end
    idx[:, -1] = 40
    mean, evals, evecs = neighborhood_pca(points, idx, w)
    nb = points[np.minimum(idx, 39)]
    for b in range(50):
        cov = np.cov(nb[b].T, aweights=w[b], bias=True)
        ref_vals, ref_vecs = np.linalg.eigh(cov)
        np.testing.assert_allclose(mean[b], np.average(nb[b], axis=0, weights=w[b]))
        np.testing.assert_allclose(evals[b], ref_vals, atol=1e-14)
        # Same eigenvectors up to sign, and they rebuild the covariance.
        np.testing.assert_allclose(np.abs(np.sum(evecs[b] * ref_vecs, axis=0)), 1.0, atol=1e-9)
        np.testing.assert_allclose(evecs[b] @ np.diag(evals[b]) @ evecs[b].T, cov, atol=1e-14)


def test_neighborhood_pca_of_an_empty_or_single_point_row() -> None:
    points = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    idx = np.array([[0, 1], [1, 1]], dtype=np.int32)
    w = np.array([[0.0, 0.0], [1.0, 1.0]])
    mean, evals, evecs = neighborhood_pca(points, idx, w)
    np.testing.assert_array_equal(mean[0], 0.0)
    np.testing.assert_array_equal(evecs[0], np.eye(3))
    np.testing.assert_allclose(mean[1], points[1])
    np.testing.assert_allclose(evals[1], 0.0, atol=1e-300)


_unit = (
    arrays(np.float64, 3, elements=st.floats(-1, 1))
    .filter(lambda v: np.linalg.norm(v) > 1e-3)
    .map(lambda v: v / np.linalg.norm(v))
)


@given(a=_unit, b=_unit, c=_unit)
def test_sign_free_distance_is_a_metric_on_unoriented_normals(
    a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> None:
    d_ab = float(sign_free_distance(a, b))
    assert 0.0 <= d_ab <= np.sqrt(2) + 1e-12
    assert d_ab == pytest.approx(float(sign_free_distance(b, a)), abs=1e-12)
    assert d_ab == pytest.approx(float(sign_free_distance(-a, b)), abs=1e-12)
    assert float(sign_free_distance(a, a)) < 1e-6
    assert float(sign_free_distance(a, -a)) < 1e-6
    tri = float(sign_free_distance(a, c))
    assert tri <= d_ab + float(sign_free_distance(b, c)) + 1e-6


def test_sign_free_distance_values_and_broadcasting() -> None:
    e = np.eye(3)
    np.testing.assert_allclose(sign_free_distance(e[0], e[1]), np.sqrt(2))
    tilt = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    np.testing.assert_allclose(sign_free_distance(e[0], tilt), 2 * np.sin(0.15))
    grid = sign_free_distance(e[:, None, :], e[None, :, :])
    assert grid.shape == (3, 3)
    np.testing.assert_allclose(grid, np.sqrt(2) * (1 - np.eye(3)), atol=1e-12)


def test_own_side_leaves_out_the_facing_sheet_and_only_it(rng: np.random.Generator) -> None:
    # A wall three grid spacings thick, σ = a quarter spacing; 64-neighbourhoods reach across.
    n = 8000
    spacing = np.sqrt(8.0 / n)
    points, _, sheet_z = make_wall(n, gap=3 * spacing, noise=0.25 * spacing, rng=rng)
    _, idx = knn(build_tree(points), points, 65)
    own = own_side(points, idx, local_frames(points, idx[:, :17]).normals)
    same = sheet_z[idx] == sheet_z[:, None]
    assert own[:, 0].all()
    # Nearly every neighbour on the other sheet is left out, few on the own one
    # (away from the rims, where a one-sided neighbourhood tilts the plane).
    inner = (np.abs(points[:, :2]) < 0.8).all(axis=1)
    assert own[inner][~same[inner]].mean() <= 0.01
    assert own[inner][same[inner]].mean() >= 0.95


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.clip(np.abs(np.einsum("nd,nd->n", a, b)), 0.0, 1.0)
    return np.asarray(np.degrees(np.arccos(cos)))


@pytest.mark.parametrize("noise", [0.0, 0.002])
def test_crease_normals_take_the_face_of_the_point_not_the_mean_of_both(
    rng: np.random.Generator, noise: float
) -> None:
    # An L-shaped profile (face A: z = 0, x < 0; face B: x = 0, z > 0), randomly rotated;
    # noise as light as on filtered points, which the function is for.
    n, k = 6000, 24
    on_b = rng.random(n) < 0.5
    u, y = rng.uniform(0, 1, n), rng.uniform(-1, 1, n)  # u: distance to the crease line
    flat = np.where(
        on_b[:, None], np.column_stack([np.zeros(n), y, u]), np.column_stack([-u, y, np.zeros(n)])
    )
    rot = _rotation(rng)
    points = (flat + noise * rng.normal(size=(n, 3))) @ rot.T
    truth = np.where(on_b[:, None], rot[:, 0], rot[:, 2])
    dist, cand = knn(build_tree(points), points, 2 * k)
    plain = local_frames(points, cand[:, :k]).normals
    floor = max(noise, 1e-3 * float(dist[:, 1].mean()))
    normals, valid = crease_normals(points, cand[:, :k], lambda rows: cand[rows], floor)
    assert valid.all()
    # Near the crease a plain fit averages both faces; the crease-aware one keeps its face.
    near = u < 0.5 * float(np.median(dist[:, k - 1]))
    err_plain, err_ours = _angle(plain, truth)[near], _angle(normals, truth)[near]
    assert err_ours.mean() <= 0.5 * err_plain.mean(), (err_ours.mean(), err_plain.mean())
    # Where a neighbourhood lies on one face, nothing changes.
    one_face = (on_b[cand[:, :k]] == on_b[:, None]).all(axis=1)
    np.testing.assert_array_equal(normals[one_face], plain[one_face])
