"""Exact repeats of a position (core.duplicates)."""

from __future__ import annotations

import numpy as np
import pytest

from scanclean.core.duplicates import distinct


def test_repeats_map_to_one_row_and_every_row_maps_back(rng: np.random.Generator) -> None:
    points = rng.normal(size=(500, 3))
    cloud = np.vstack([points, points[:200], points[:50]])[rng.permutation(750)]
    rows = distinct(cloud)
    assert len(rows.points) == 500
    assert rows.repeats == 250
    np.testing.assert_array_equal(rows.points[rows.of_row], cloud)
    np.testing.assert_array_equal(cloud[rows.rows], rows.points)


def test_signed_zeros_are_one_position_and_non_finite_rows_stay_apart() -> None:
    cloud = np.array(
        [[0.0, 1.0, 2.0], [-0.0, 1.0, 2.0], [np.nan, 0.0, 0.0], [np.nan, 0.0, 0.0], [np.inf, 1, 1]]
    )
    rows = distinct(cloud)
    assert rows.of_row[0] == rows.of_row[1]
    assert len(set(rows.of_row[2:].tolist())) == 3
    assert rows.repeats == 1


def test_the_distinct_rows_do_not_depend_on_the_input_order(rng: np.random.Generator) -> None:
    points = rng.normal(size=(1000, 3))
    a = distinct(points)
    b = distinct(points[rng.permutation(1000)])
    np.testing.assert_array_equal(a.points, b.points)


def test_a_cloud_of_another_shape_is_refused() -> None:
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        distinct(np.zeros((4, 2)))
