"""core.large_scale at the limits of float64: a point whose distances overflow."""

from __future__ import annotations

import numpy as np
import pytest

from scanclean.core.pipeline import denoise
from scanclean.core.synthetic import make_scan


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_a_point_at_the_float64_limit_is_an_outlier(rng: np.random.Generator) -> None:
    # Every distance to (1e308, -1e308, 1e308) overflows to inf, so the kd-tree reports
    # that point's neighbours as missing; it must come out labelled, not as an IndexError.
    scan = make_scan("sphere", 1500, noise=0.005, rng=rng)
    points = np.vstack([scan.points, [[1e308, -1e308, 1e308]]])
    result = denoise(points)
    assert result.labels[-1] == 1  # outlier
    assert int((result.labels[:-1] == 0).sum()) > 1400
