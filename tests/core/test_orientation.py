"""Consistent orientation of normals (core.orientation)."""

from __future__ import annotations

import numpy as np
import pytest

from scanclean.core.formats import read_cloud
from scanclean.core.orientation import orient_consistently
from scanclean.core.params import DenoiseParams
from scanclean.core.pipeline import denoise, denoise_cloud
from scanclean.core.synthetic import TORUS_MAJOR, make_scan, make_wall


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


def test_the_two_sides_of_a_thin_wall_face_apart(rng: np.random.Generator) -> None:
    """Each flat side is a part of its own whose normals split evenly about its centroid:
    it faces away from the whole cloud's centroid (with its own, both sides faced one way)."""
    n = 20_000
    spacing = np.sqrt(8 / n)
    points, _, _ = make_wall(n, gap=5 * spacing, noise=0.1 * spacing, rng=rng)
    r = denoise(points)
    top = r.points[:, 2] > 2.5 * spacing
    assert np.mean(r.normals[top, 2] > 0) >= 0.99
    assert np.mean(r.normals[~top, 2] < 0) >= 0.99


def test_a_scan_faces_the_viewpoint_it_records(rng: np.random.Generator) -> None:
    """A single-view scene seen from the origin, whose parts the outward rule gets backwards
    (a table under an object): with output.viewpoint every normal faces the sensor.

    Only what the sensor sees: the half of the ball facing it, less the band by its rim whose
    surface turns away from the sensor (n · (sensor − p) < 0: 10 % of that half, which a
    single view does not record). With that band in, exact normals would face the sensor at
    97.8 % of the points. The test passed while the denoised rim was rounded (radius 0.2986,
    normals 2.9° off at the median by the rim): the band's normals faced the sensor by that
    error. With stage 1's curvature correction (0.3000, 2.0°) 1.1-1.2 % of all normals faced
    away on three suite seeds of ten."""
    xy = rng.uniform(-1, 1, size=(6000, 2))
    table = np.column_stack([xy, np.full(len(xy), 3.0)])  # the sensor at 0 looks along +z
    g = rng.normal(size=(3000, 3))
    outward = g / np.linalg.norm(g, axis=1, keepdims=True)
    cap = 0.3 * outward + [0.0, 0.0, 2.9]  # a ball in front of the table
    cap = cap[np.einsum("nd,nd->n", outward, -cap) > 0]  # its part facing the sensor
    points = np.vstack([table, cap])
    params = DenoiseParams.model_validate({"output": {"viewpoint": [0, 0, 0]}})
    r = denoise(points, params)
    facing = np.einsum("nd,nd->n", r.normals, -r.points) > 0
    assert facing.mean() >= 0.99, facing.mean()


def _pcd(points: np.ndarray, viewpoint: str, size: int = 4) -> bytes:
    """An ASCII PCD of ``points`` whose header records ``viewpoint`` (``tx ty tz qw qx qy qz``),
    its coordinates ``size``-byte floats."""
    header = (
        f"VERSION 0.7\nFIELDS x y z\nSIZE {size} {size} {size}\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT {viewpoint}\n"
        f"POINTS {len(points)}\nDATA ascii\n"
    )
    body = "\n".join(
        " ".join(f"{v:.6g}" if abs(v) > 1e6 else f"{v:.6f}" for v in row) for row in points
    )
    return (header + body + "\n").encode()


@pytest.mark.parametrize("sensor_z", [0.0, 10.0])
def test_a_pcd_scans_viewpoint_orients_its_normals(
    rng: np.random.Generator, sensor_z: float
) -> None:
    """The PCD header's VIEWPOINT is the sensor's position: the normals face it (one inside
    the cloud's box is a model's own origin, and is not used)."""
    xy = rng.uniform(-1, 1, size=(4000, 2))
    points = np.column_stack([xy, 3.0 + 0.3 * np.sin(2 * xy[:, 0])])
    _, result = denoise_cloud(read_cloud(_pcd(points, f"0 0 {sensor_z} 1 0 0 0")))
    assert result.params.output.viewpoint == (0.0, 0.0, sensor_z)
    facing = np.einsum("nd,nd->n", result.normals, [0.0, 0.0, sensor_z] - result.points) > 0
    assert facing.mean() >= 0.99, facing.mean()


def test_an_invalid_point_does_not_hide_a_pcd_scans_viewpoint(rng: np.random.Generator) -> None:
    """The cloud's box is that of its usable points: with a point at 1e200 (invalid, beyond
    ±1e150) in the box, every viewpoint lay inside it and was dropped."""
    xy = rng.uniform(-1, 1, size=(4000, 2))
    points = np.column_stack([xy, 3.0 + 0.3 * np.sin(2 * xy[:, 0])])
    points = np.vstack([points, [[1e200, 1e200, 1e200], [-1e200, -1e200, -1e200]]])
    _, result = denoise_cloud(read_cloud(_pcd(points, "0 0 10 1 0 0 0", size=8)))
    assert result.counts["invalid"] == 2
    assert result.params.output.viewpoint == (0.0, 0.0, 10.0)


def test_a_pcd_viewpoint_inside_the_cloud_is_not_a_sensor(rng: np.random.Generator) -> None:
    """A sphere saved as PCD in its own frame (VIEWPOINT at its centre, the format's default)
    keeps its normals outwards."""
    g = rng.normal(size=(4000, 3))
    points = g / np.linalg.norm(g, axis=1, keepdims=True)
    _, result = denoise_cloud(read_cloud(_pcd(points, "0 0 0 1 0 0 0")))
    assert result.params.output.viewpoint is None
    outward = np.einsum("nd,nd->n", result.normals, result.points) > 0
    assert outward.mean() >= 0.99, outward.mean()


def _scan_rings(rng: np.random.Generator, rings: int, per_ring: int) -> np.ndarray:
    """A spinning LiDAR 1.8 above flat ground (z = 0): ``rings`` cones of elevation -25° to
    -2°, ``per_ring`` beams each, 1 cm of range noise."""
    elevation = np.deg2rad(np.linspace(-25.0, -2.0, rings))[:, None]
    azimuth = np.linspace(0.0, 2 * np.pi, per_ring, endpoint=False)[None, :]
    beam = np.stack(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
         np.sin(elevation) * np.ones_like(azimuth)], axis=-1,
    ).reshape(-1, 3)  # fmt: skip
    reach = -1.8 / beam[:, 2] + rng.normal(0.0, 0.01, len(beam))
    return np.asarray([0.0, 0.0, 1.8] + reach[:, None] * beam)


def test_the_rings_of_a_lidar_scan_of_flat_ground_agree(rng: np.random.Generator) -> None:
    # Each ring is far denser along itself than across: the neighbour graph falls apart into
    # one part per ring, and each ring took its sign on its own (15.6 % of the ground faced
    # down, ring by ring). Joined as pieces of one surface, every ring faces the same way.
    points = _scan_rings(rng, 32, 1800)
    normals = denoise(points).normals
    up = np.mean(normals[:, 2] > 0)
    assert max(up, 1 - up) >= 0.999, f"{up:.1%} of the ground faces up"


def test_separate_parts_facing_each_other_are_not_joined(rng: np.random.Generator) -> None:
    # Two parallel sheets 20 spacings apart face each other across their normals, not along a
    # tangent plane: they stay two parts and face apart (core.orientation._join_parts).
    grid = rng.uniform(0.0, 1.0, (4000, 2))
    sheet = np.column_stack([grid, np.zeros(4000)])
    points = np.vstack([sheet[:2000], sheet[2000:] + np.array([0.0, 0.0, 0.4])])
    truth = np.vstack([np.tile([0.0, 0.0, -1.0], (2000, 1)), np.tile([0.0, 0.0, 1.0], (2000, 1))])
    signs = rng.choice([-1.0, 1.0], size=(len(points), 1))
    np.testing.assert_allclose(orient_consistently(points, truth * signs), truth)
