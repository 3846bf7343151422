"""core.large_scale at the limits of float64: a point whose distances overflow."""

from __future__ import annotations

import numpy as np

from scanclean.core.pipeline import denoise, denoise_cloud
from scanclean.core.plyio import read_ply
from scanclean.core.synthetic import make_scan


def test_a_point_at_the_float64_limit_is_invalid(rng: np.random.Generator) -> None:
    # Every distance to (1e308, -1e308, 1e308) overflows to inf, so the kd-tree reports
    # that point's neighbours as missing; it must come out labelled, not as an IndexError.
    # It was labelled an outlier, with numpy's overflow warnings on the way, and beside a
    # cloud large enough for the noise regimes (2,000 points) it raised an IndexError; beyond
    # ±1e150 a point is now invalid, as a NaN one is, and set aside before anything.
    scan = make_scan("sphere", 1500, noise=0.005, rng=rng)
    points = np.vstack([scan.points, [[1e308, -1e308, 1e308]]])
    result = denoise(points)
    assert result.labels[-1] == 2  # invalid
    assert int((result.labels[:-1] == 0).sum()) > 1400


def test_a_point_at_the_float64_limit_does_not_spoil_the_noise_level() -> None:
    # float64 unit sphere read back from a PLY: the far point's PCA is NaN here (not inf),
    # and a NaN in the median made the measured noise level NaN.
    rng = np.random.default_rng(0)
    v = rng.normal(size=(2000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v += rng.normal(scale=0.005, size=v.shape)
    rows = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in [*v.tolist(), [1e308, -1e308, 1e308]])
    header = "ply\nformat ascii 1.0\nelement vertex 2001\n"
    header += "property double x\nproperty double y\nproperty double z\nend_header\n"
    out, result = denoise_cloud(read_ply((header + rows).encode()))
    assert result.labels[-1] == 2
    assert np.isfinite(result.params.scale.noise)
    assert out.vertex_count == int((result.labels == 0).sum())
