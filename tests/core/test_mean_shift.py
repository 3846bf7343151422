"""core.mean_shift: joint-domain modes (Eq. 5-7) and mode clustering (Step 3)."""

from __future__ import annotations

from typing import TypedDict

import numpy as np
import pytest

from scanclean.core.features import local_frames
from scanclean.core.mean_shift import (
    Kernel,
    Modes,
    cluster_modes,
    mean_shift,
    range_distance2,
    range_kernel,
)
from scanclean.core.neighbors import build_tree, knn

K = 16


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


class Bandwidths(TypedDict):
    spatial_bandwidth: float
    normal_bandwidth: float
    curvature_bandwidth: float


def _bandwidths(dist: np.ndarray, curvature: np.ndarray) -> Bandwidths:
    """The pipeline's default reading of DESIGN §2."""
    return {
        "spatial_bandwidth": float(np.median(dist[:, -1])),
        "normal_bandwidth": 0.5,
        "curvature_bandwidth": max(2.0 * float(np.std(curvature)), 0.02),
    }


def _shift(points: np.ndarray, kernel: Kernel = "gaussian") -> tuple[Modes, np.ndarray, Bandwidths]:
    dist, idx = knn(build_tree(points), points, K)
    frames = local_frames(points, idx)
    bw = _bandwidths(dist, frames.curvature)
    modes = mean_shift(points, frames.normals, frames.curvature, idx, **bw, kernel=kernel)
    return modes, idx, bw


def _crease(rng: np.random.Generator, n: int, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An L-shaped profile: face A (z = 0, x in [-1, 0]) meets face B (x = 0, z in [0, 1])
    at a 90° crease along the y axis. Returns the points and which face each lies on."""
    on_b = rng.random(n) < 0.5
    u, y = rng.uniform(0, 1, n), rng.uniform(-1, 1, n)
    pts = np.where(
        on_b[:, None], np.column_stack([np.zeros(n), y, u]), np.column_stack([-u, y, np.zeros(n)])
    )
    return pts + noise * rng.normal(size=(n, 3)), on_b


@pytest.mark.parametrize("kernel", ["gaussian", "epanechnikov"])
def test_modes_of_a_plane_stay_on_the_plane(rng: np.random.Generator, kernel: Kernel) -> None:
    rot = _rotation(rng)
    flat = np.column_stack([rng.uniform(-1, 1, size=(3000, 2)), np.zeros(3000)])
    points = flat @ rot.T + [0.5, -2.0, 3.0]
    modes, _, bw = _shift(points, kernel=kernel)
    normal = rot[:, 2]
    offsets = (modes.positions - points) @ normal
    assert np.max(np.abs(offsets)) < 1e-9
    np.testing.assert_allclose(np.abs(modes.normals @ normal), 1.0, atol=1e-9)
    assert np.max(modes.curvature) < 1e-9
    # A mode is a weighted mean of the point's candidates: it stays in their reach.
    dist, _ = knn(build_tree(points), points, K)
    reach = np.linalg.norm(modes.positions - points, axis=1)
    assert np.all(reach <= dist[:, -1] + 1e-12)
    assert float(np.median(reach)) < 0.5 * bw["spatial_bandwidth"]


@pytest.mark.parametrize("draw", range(6))
def test_a_perfect_plane_is_one_segment(rng: np.random.Generator, draw: int) -> None:
    # Several draws per run: a plane used to fragment on about half of all seeds.
    flat = np.column_stack([rng.uniform(-1, 1, size=(3000, 2)), np.zeros(3000)])
    modes, idx, bw = _shift(flat)
    segments = cluster_modes(modes, idx, **bw)
    assert set(segments.tolist()) == {0}


def test_filtered_normals_follow_the_sign_of_the_input_normals(rng: np.random.Generator) -> None:
    points, _ = _crease(rng, 2000, noise=0.005)
    dist, idx = knn(build_tree(points), points, K)
    frames = local_frames(points, idx)
    bw = _bandwidths(dist, frames.curvature)
    flip = rng.random(len(points)) < 0.5
    flipped = np.where(flip[:, None], -frames.normals, frames.normals)
    a = mean_shift(points, frames.normals, frames.curvature, idx, **bw)
    b = mean_shift(points, flipped, frames.curvature, idx, **bw)
    # Sign-free: the same modes; each filtered normal on the side of its own input normal.
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-12)
    np.testing.assert_allclose(b.curvature, a.curvature, atol=1e-12)
    np.testing.assert_allclose(
        b.normals, np.where(flip[:, None], -a.normals, a.normals), atol=1e-12
    )
    assert np.all(np.einsum("nd,nd->n", b.normals, flipped) >= 0)


def test_two_planes_meeting_at_a_crease_split_at_the_crease(rng: np.random.Generator) -> None:
    points, on_b = _crease(rng, 4000, noise=0.002)
    modes, idx, bw = _shift(points)
    segments = cluster_modes(modes, idx, **bw)
    assert segments.max() + 1 >= 2
    # Away from the crease (farther than two windows), no segment holds points of both faces.
    margin = 2 * bw["spatial_bandwidth"]
    far_a = ~on_b & (points[:, 0] < -margin)
    far_b = on_b & (points[:, 2] > margin)
    shared = set(segments[far_a].tolist()) & set(segments[far_b].tolist())
    assert not shared, f"segments {sorted(shared)} span the crease"
    # And each face's interior is mostly one segment (the crease did not shatter it).
    for side in (far_a, far_b):
        assert np.bincount(segments[side]).max() >= 0.9 * side.sum()


def test_segment_ids_are_0_to_s_minus_1_in_order_of_first_point(
    rng: np.random.Generator,
) -> None:
    points, _ = _crease(rng, 3000, noise=0.01)
    modes, idx, bw = _shift(points)
    segments = cluster_modes(modes, idx, **bw, min_size=5)
    assert segments.dtype == np.int32
    assert segments.shape == (len(points),)
    s = int(segments.max()) + 1
    assert set(segments.tolist()) == set(range(s))
    _, first = np.unique(segments, return_index=True)
    assert np.all(np.diff(first) > 0)  # id i first appears before id i + 1
    # Small segments were merged away (each has a larger neighbour on a connected cloud).
    assert np.bincount(segments).min() >= 5


def test_range_kernels_and_distance() -> None:
    sq = np.array([0.0, 0.5, 1.0, 4.0])
    np.testing.assert_allclose(range_kernel(sq, "gaussian"), np.exp(-0.5 * sq))
    np.testing.assert_allclose(range_kernel(sq, "epanechnikov"), [1.0, 0.5, 0.0, 0.0])
    e = np.eye(3)
    d2 = range_distance2(e[0], np.array(0.1), -e[0], np.array(0.3), 0.5, 0.1)
    assert float(d2) == pytest.approx(4.0)  # opposite normals are equal; Δκ = 2 h_κ
    d2 = range_distance2(e[0], np.array(0.0), e[1], np.array(0.0), 0.5, 0.1)
    assert float(d2) == pytest.approx(2.0 / 0.25)
