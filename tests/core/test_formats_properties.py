"""Round trips of random clouds through every writable format (Hypothesis, deterministic)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from scanclean.core.formats import read_cloud, write_cloud
from scanclean.core.plyio import PlyCloud

#: Every numeric type PLY (and so the in-memory cloud) can hold.
DTYPES = ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"]


@st.composite
def clouds(draw: st.DrawFn, *, min_points: int = 0, finite: bool = False) -> PlyCloud:
    """A cloud of 0–25 points: double or float x y z, 0–4 columns of random types (any bits,
    NaN and infinities included), perhaps ``red green blue``."""
    n = draw(st.integers(min_points, 25))
    coordinate = draw(st.sampled_from(["f4", "f8"]))
    # Finite: anything a georeferenced scan holds (|x| ≤ 1e9, down to subnormals); else any bits.
    elements = st.floats(-1e9, 1e9, width=32 if coordinate == "f4" else 64) if finite else None
    columns = {axis: draw(hnp.arrays(coordinate, n, elements=elements)) for axis in "xyz"}
    for j in range(draw(st.integers(0, 4))):
        columns[f"p{j}"] = draw(hnp.arrays(draw(st.sampled_from(DTYPES)), n))
    if draw(st.booleans()):  # colour: packed into PCD's rgb, widened to 16 bits in LAS
        for name in ("red", "green", "blue"):
            columns[name] = draw(hnp.arrays(np.uint8, n))
    return PlyCloud.from_points(np.zeros((n, 3))).with_vertex_properties(columns)


def _round_trip(cloud: PlyCloud, format: str, **options: str) -> PlyCloud:
    buffer = io.BytesIO()
    write_cloud(buffer, cloud, format=format, **options)  # type: ignore[arg-type]
    return read_cloud(buffer.getvalue())


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
@given(cloud=clouds())
def test_pcd_keeps_every_value_and_type(data: str, cloud: PlyCloud) -> None:
    back = _round_trip(cloud, "pcd", pcd_data=data)
    assert back.vertex_property_names == cloud.vertex_property_names
    for name in cloud.vertex_property_names:
        expected = cloud.vertex_property(name)
        assert back.vertex_property(name).dtype == expected.dtype
        np.testing.assert_array_equal(back.vertex_property(name), expected)


@given(cloud=clouds(min_points=1))
def test_xyz_keeps_every_value(cloud: PlyCloud) -> None:
    back = _round_trip(cloud, "xyz")
    assert back.vertex_property_names == cloud.vertex_property_names
    for name in cloud.vertex_property_names:
        expected = cloud.vertex_property(name)
        np.testing.assert_array_equal(back.vertex_property(name).astype(expected.dtype), expected)


@given(cloud=clouds(finite=True))
def test_las_keeps_positions_within_half_a_step_and_every_column(cloud: PlyCloud) -> None:
    import laspy

    buffer = io.BytesIO()
    write_cloud(buffer, cloud, format="las")
    scales = laspy.read(io.BytesIO(buffer.getvalue())).header.scales
    back = read_cloud(buffer.getvalue())
    error = np.abs(back.points() - cloud.points())
    # Half a step, plus the rounding of X · scale + offset in double (at the axis' magnitude).
    magnitude = np.abs(cloud.points()).max(axis=0, initial=0.0)
    assert np.all(error <= scales / 2 + 4 * np.spacing(magnitude))
    for name in cloud.vertex_property_names[3:]:
        expected = cloud.vertex_property(name)
        if name in ("red", "green", "blue"):
            expected = expected.astype(np.uint16) * 257
        np.testing.assert_array_equal(back.vertex_property(name), expected)
