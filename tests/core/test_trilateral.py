"""core.trilateral: the normalised trilateral filter along the normal (Eq. 8, Step 4)."""

from __future__ import annotations

import numpy as np
import pytest

from scanclean.core._kernels import offset_std
from scanclean.core.features import local_frames
from scanclean.core.mean_shift import Modes, cluster_modes, mean_shift
from scanclean.core.neighbors import build_tree, knn
from scanclean.core.trilateral import (
    ORDER_TWO_EVIDENCE,
    TrilateralWidths,
    default_order,
    offset_spread,
    quadric_evidence,
    trilateral_filter,
)

K = 24


def _filter(
    points: np.ndarray, *, flip: np.ndarray | None = None, order: int = 1, k: int = K
) -> tuple[np.ndarray, np.ndarray, Modes]:
    """Stage 2 once, with the pipeline's default widths (DESIGN §2)."""
    dist, idx = knn(build_tree(points), points, k)
    frames = local_frames(points, idx)
    h_s = float(np.median(dist[:, -1]))
    h_k = max(2 * float(np.std(frames.curvature)), 0.02)
    bw = {"spatial_bandwidth": h_s, "normal_bandwidth": 0.5, "curvature_bandwidth": h_k}
    modes = mean_shift(points, frames.normals, frames.curvature, idx, **bw)  # type: ignore[arg-type]
    segments = cluster_modes(modes, idx, **bw)  # type: ignore[arg-type]
    if flip is not None:
        modes = Modes(
            modes.positions,
            np.where(flip[:, None], -modes.normals, modes.normals),
            modes.curvature,
        )
    widths = TrilateralWidths(
        spatial=h_s / 2,
        offset=max(2 * offset_spread(points, frames.normals, idx), 1e-9 * h_s),
        curvature=max(float(np.std(frames.curvature)), 0.01),
    )
    out, shift, _ = trilateral_filter(
        points, modes, segments, idx, widths, normal_bandwidth=0.5, curvature_bandwidth=h_k,
        order=order,
    )  # fmt: skip
    return out, shift, modes


def _sphere(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """``n`` points on the unit sphere, moved radially by N(0, σ²)."""
    unit = rng.normal(size=(n, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    return unit * (1.0 + sigma * rng.normal(size=(n, 1)))


def _noisy_plane(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    xy = rng.uniform(-1, 1, size=(n, 2))
    return np.column_stack([xy, sigma * rng.normal(size=n)])


@pytest.mark.parametrize("order", [1, 2])
def test_perfect_plane_has_zero_displacement(rng: np.random.Generator, order: int) -> None:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    flat = np.column_stack([rng.uniform(-1, 1, size=(3000, 2)), np.zeros(3000)])
    points = flat @ q.T + [10.0, -3.0, 2.0]
    out, shift, _ = _filter(points, order=order)
    assert np.max(np.abs(shift)) < 1e-9
    np.testing.assert_allclose(out, points, atol=1e-9)


def test_offset_spread_is_zero_on_a_plane_and_the_noise_on_a_noisy_one(
    rng: np.random.Generator,
) -> None:
    flat = _noisy_plane(rng, 3000, 0.0)
    normals = np.tile([0.0, 0.0, 1.0], (3000, 1))
    _, idx = knn(build_tree(flat), flat, K)
    assert offset_spread(flat, normals, idx) == 0.0
    noisy = _noisy_plane(rng, 3000, 0.01)
    _, idx = knn(build_tree(noisy), noisy, K)
    # The std of q_j - v_i along z: sqrt(1 + 1/K)·σ·(K-1)/K-ish; between 0.8σ and 1.2σ.
    assert offset_spread(noisy, normals, idx) == pytest.approx(0.01, rel=0.2)


@pytest.mark.parametrize("sigma", [0.005, 0.01])
def test_noisy_plane_rms_offset_decreases(rng: np.random.Generator, sigma: float) -> None:
    points = _noisy_plane(rng, 5000, sigma)
    out, _, _ = _filter(points)
    interior = np.all(np.abs(points[:, :2]) < 0.9, axis=1)
    before = float(np.sqrt(np.mean(points[interior, 2] ** 2)))
    after = float(np.sqrt(np.mean(out[interior, 2] ** 2)))
    assert after < 0.7 * before, f"RMS {before:.4g} -> {after:.4g}"


@pytest.mark.parametrize("order", [1, 2])
def test_points_move_along_their_filtered_normals_only(
    rng: np.random.Generator, order: int
) -> None:
    points = _noisy_plane(rng, 3000, 0.01)
    out, shift, modes = _filter(points, order=order)
    np.testing.assert_allclose(out - points, shift[:, None] * modes.normals, atol=1e-15)


@pytest.mark.parametrize("order", [1, 2])
def test_filter_does_not_depend_on_the_sign_of_the_normals(
    rng: np.random.Generator, order: int
) -> None:
    points = _noisy_plane(rng, 3000, 0.01)
    flip = rng.random(3000) < 0.5
    a, shift_a, _ = _filter(points, order=order)
    b, shift_b, _ = _filter(points, flip=flip, order=order)
    np.testing.assert_allclose(b, a, atol=1e-12)
    np.testing.assert_allclose(shift_b, np.where(flip, -shift_a, shift_a), atol=1e-12)


def test_order_1_shrinks_a_clean_sphere_and_order_2_does_not(rng: np.random.Generator) -> None:
    # A weighted mean of offsets is a plane estimate: on a sphere every neighbour lies below
    # the tangent plane (by r²/2), so the first-order filter moves points inwards; the
    # quadric fit passes through the sphere and leaves them where they are.
    points = _sphere(rng, 4000, 0.0)
    plane, _, _ = _filter(points, order=1)
    quadric, _, _ = _filter(points, order=2)
    shrink = 1.0 - np.linalg.norm(plane, axis=1)
    assert np.median(shrink) > 1e-3  # about 0.3 % of the radius at this density
    assert np.max(np.abs(np.linalg.norm(quadric, axis=1) - 1.0)) < 0.02 * np.median(shrink)


def test_order_2_reduces_the_bias_on_a_noisy_sphere_and_keeps_a_plane_as_smooth(
    rng: np.random.Generator,
) -> None:
    # Where noise hides the curvature the move stays near the plane estimate (the shrinkage
    # towards it), so only part of the bias goes; on a plane nearly all of the correction is
    # shrunk away, so it smooths as well as order 1 (the unshrunk quadric: ~1.4x the RMS).
    sphere = _sphere(rng, 4000, 0.005)
    radius = {o: np.linalg.norm(_filter(sphere, order=o)[0], axis=1) for o in (1, 2)}
    assert float(np.mean(radius[1])) - 1.0 < -1e-3
    assert abs(float(np.mean(radius[2])) - 1.0) < 0.75 * abs(float(np.mean(radius[1])) - 1.0)
    assert float(np.std(radius[2])) < 0.7 * 0.005  # and it still smooths
    plane = _noisy_plane(rng, 5000, 0.01)
    interior = np.all(np.abs(plane[:, :2]) < 0.9, axis=1)
    rms = {o: float(np.sqrt(np.mean(_filter(plane, order=o)[0][interior, 2] ** 2))) for o in (1, 2)}
    assert rms[2] < 1.06 * rms[1]


def test_order_2_falls_back_to_the_mean_when_the_fit_is_underdetermined(
    rng: np.random.Generator,
) -> None:
    # 5 neighbours (the point itself included) cannot determine 6 coefficients.
    points = _sphere(rng, 2000, 0.005)
    _, shift_plane, _ = _filter(points, order=1, k=5)
    _, shift_quadric, _ = _filter(points, order=2, k=5)
    # equal to rounding: trilateral_shift sums in SIMD order with its own exp (core._kernels)
    np.testing.assert_allclose(shift_quadric, shift_plane, rtol=1e-12, atol=1e-15 * 0.005)


def test_an_unknown_order_is_refused(rng: np.random.Generator) -> None:
    with pytest.raises(ValueError, match="order must be 1 or 2"):
        _filter(_noisy_plane(rng, 200, 0.01), order=3)


def _evidence(points: np.ndarray, k: int = 32) -> np.ndarray:
    dist, idx = knn(build_tree(points), points, k)
    frames = local_frames(points, idx)
    spread = offset_std(points, frames.normals, idx)
    return quadric_evidence(points, frames.normals, idx, dist[:, -1], spread)


@pytest.mark.parametrize("sigma", [0.005, 0.01, 0.03])
def test_quadric_evidence_is_small_on_a_noisy_plane(rng: np.random.Generator, sigma: float) -> None:
    # Flat ground truth: d is noise, z² = d² / v of order 1 (χ²₁ has median 0.455; 0.47-0.57
    # measured through the pipeline, after stage 1; ~0.2 on the raw cloud), so the rule says 1.
    z2 = _evidence(_noisy_plane(rng, 6000, sigma))
    assert np.isfinite(z2).mean() > 0.99
    assert 0.05 < float(np.nanmedian(z2)) < 0.6 * ORDER_TWO_EVIDENCE
    assert default_order(z2) == 1


def test_quadric_evidence_is_large_on_a_sparse_sphere(rng: np.random.Generator) -> None:
    # 1,500 points on a unit sphere, noise 0.2 % of the radius: each neighbourhood bends by
    # far more than the noise (median z² ~ 90 through the pipeline).
    z2 = _evidence(_sphere(rng, 1500, 0.002))
    assert float(np.nanmedian(z2)) > 10 * ORDER_TWO_EVIDENCE
    assert default_order(z2) == 2


def test_quadric_evidence_is_undefined_without_spread_and_the_rule_ignores_it() -> None:
    flat = np.column_stack([np.mgrid[0:20, 0:20].reshape(2, -1).T / 20.0, np.zeros(400)])
    z2 = _evidence(flat)
    assert np.isnan(z2).all()  # a perfect plane: no noise to measure against
    assert default_order(z2) == 1
    assert default_order(np.array([np.nan, 2.0, 3.0])) == 2
