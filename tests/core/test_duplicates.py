"""Exact repeats of a position (core.duplicates)."""

from __future__ import annotations

import numpy as np
import pytest

from scanclean.core.duplicates import canonical_order, distinct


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


def test_the_order_does_not_depend_on_the_unit_or_the_origin(rng: np.random.Generator) -> None:
    points = rng.normal(size=(5000, 3))
    order = canonical_order(points)
    np.testing.assert_array_equal(canonical_order(points * 1000.0), order)
    np.testing.assert_array_equal(canonical_order(points * 0.001 + [12.5, -300.0, 7.0]), order)


def test_repeats_on_an_integer_grid_are_found_whatever_the_order(
    rng: np.random.Generator,
) -> None:
    """Grid points share many coordinates; equal projections are sorted by x, y, z."""
    cloud = rng.integers(0, 12, size=(4000, 3)).astype(np.float64)
    rows = distinct(cloud)
    assert len(rows.points) == len(np.unique(cloud, axis=0))
    np.testing.assert_array_equal(rows.points[rows.of_row], cloud)
    shuffled = distinct(cloud[rng.permutation(len(cloud))])
    np.testing.assert_array_equal(shuffled.points, rows.points)


def test_a_cloud_of_another_shape_is_refused() -> None:
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        distinct(np.zeros((4, 2)))
