"""Consistent orientation of normals (core.orientation)."""

from __future__ import annotations

import numpy as np

from scanclean.core.orientation import orient_consistently
from scanclean.core.pipeline import denoise
from scanclean.core.synthetic import TORUS_MAJOR, make_scan


def _torus_outward(points: np.ndarray) -> np.ndarray:
    ring = points.copy()
    ring[:, 2] = 0
    ring *= TORUS_MAJOR / np.linalg.norm(ring, axis=1, keepdims=True)
    out = points - ring
    return np.asarray(out / np.linalg.norm(out, axis=1, keepdims=True))


def test_a_torus_points_out_of_its_solid_inner_rim_included(rng: np.random.Generator) -> None:
    """Away from the centroid, the inner rim's normals pointed into the solid."""
    points = make_scan("torus", 5000, noise=0.0, rng=rng).points
    truth = _torus_outward(points)
    signs = rng.choice([-1.0, 1.0], size=(len(points), 1))
    oriented = orient_consistently(points, truth * signs)
    np.testing.assert_allclose(oriented, truth)


def test_a_single_view_patch_faces_the_side_it_bulges_towards(rng: np.random.Generator) -> None:
    """A scan sees one side of a surface; here a wavy cap that bulges towards +z."""
    xy = rng.uniform(-1, 1, size=(4000, 2))
    z = 0.5 * np.cos(1.2 * np.linalg.norm(xy, axis=1)) + 0.1 * np.sin(4 * xy[:, 0])
    points = np.column_stack([xy, z])
    dz = np.column_stack(
        [
            -0.6 * np.sin(1.2 * np.linalg.norm(xy, axis=1)) * xy[:, 0] / np.linalg.norm(xy, axis=1)
            + 0.4 * np.cos(4 * xy[:, 0]),
            -0.6 * np.sin(1.2 * np.linalg.norm(xy, axis=1)) * xy[:, 1] / np.linalg.norm(xy, axis=1),
        ]
    )
    up = np.column_stack([-dz, np.ones(len(xy))])
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    signs = rng.choice([-1.0, 1.0], size=(len(points), 1))
    np.testing.assert_allclose(orient_consistently(points, up * signs), up)


def test_each_separate_part_is_oriented_on_its_own(rng: np.random.Generator) -> None:
    g = rng.normal(size=(2000, 3))
    sphere = g / np.linalg.norm(g, axis=1, keepdims=True)
    points = np.vstack([sphere[:1000], sphere[1000:] * 0.5 + [10.0, 0, 0]])
    truth = np.vstack([sphere[:1000], sphere[1000:]])
    signs = rng.choice([-1.0, 1.0], size=(len(points), 1))
    np.testing.assert_allclose(orient_consistently(points, truth * signs), truth)


def test_the_denoisers_output_normals_point_out_of_a_torus(rng: np.random.Generator) -> None:
    """28.5 % of the bundled torus's output normals pointed into the solid (centroid rule)."""
    scan = make_scan("torus", 8000, noise=0.005, outliers=0.02, rng=rng)
    r = denoise(scan.points)
    agree = np.einsum("nd,nd->n", r.normals, _torus_outward(r.points))
    assert np.mean(agree > 0) >= 0.999
