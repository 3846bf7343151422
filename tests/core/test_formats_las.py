"""LAS/LAZ: real files generated with laspy, read and written back through core.formats."""

from __future__ import annotations

import io
from pathlib import Path

import laspy
import numpy as np
import pytest

from scanclean.core.formats import CloudFormatError, read_cloud, write_cloud
from scanclean.core.formats._common import get_record
from scanclean.core.plyio import PlyCloud, read_ply, write_ply

N = 200


def _las(rng: np.random.Generator, *, point_format: int = 3, version: str = "1.2") -> laspy.LasData:
    """A LAS file as a survey would write it: UTM-sized coordinates, mm scale, extra bytes."""
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array([0.001, 0.001, 0.0001])
    header.offsets = np.array([500_000.0, 4_000_000.0, 100.0])
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(name="range m", type=np.float32, description="range"),
            laspy.ExtraBytesParams(name="normal", type="3f8"),
            laspy.ExtraBytesParams(
                name="temp", type=np.int16, scales=np.array([0.1]), offsets=np.array([20.0])
            ),
        ]
    )
    header.vlrs.append(laspy.VLR("surveyor", 7, "a custom record", b"\x00\x01binary\xff"))
    las = laspy.LasData(header, points=laspy.ScaleAwarePointRecord.zeros(N, header=header))
    las.x = 500_000 + rng.uniform(0, 100, N)
    las.y = 4_000_000 + rng.uniform(0, 100, N)
    las.z = 100 + rng.uniform(0, 5, N)
    las.intensity = rng.integers(0, 65536, N)
    las.return_number = rng.integers(1, 5, N)
    las.number_of_returns = np.full(N, 5)
    las.classification = rng.integers(0, 10, N)
    las.point_source_id = rng.integers(0, 100, N)
    las.gps_time = rng.uniform(0, 1e6, N)
    if "red" in las.point_format.dimension_names:
        las.red, las.green, las.blue = rng.integers(0, 65536, (3, N))
    las["range m"] = rng.uniform(1, 50, N).astype(np.float32)
    las["normal"] = rng.normal(size=(N, 3))
    las["temp"] = np.round(rng.uniform(0, 40, N), 1)
    return las


def _bytes(las: laspy.LasData, *, compress: bool = False) -> bytes:
    buffer = io.BytesIO()
    las.write(buffer, do_compress=compress)
    return buffer.getvalue()


def _assert_same_points(a: laspy.LasData, b: laspy.LasData) -> None:
    assert list(a.point_format.dimension_names) == list(b.point_format.dimension_names)
    for name in a.point_format.dimension_names:  # raw X Y Z integers too: exact
        np.testing.assert_array_equal(np.asarray(a[name]), np.asarray(b[name]), err_msg=name)


def test_every_dimension_and_the_header_survive_a_round_trip(
    rng: np.random.Generator, tmp_path: Path
) -> None:
    original = _las(rng)
    path = tmp_path / "survey.las"
    path.write_bytes(_bytes(original))
    cloud = read_cloud(path)
    # x y z are doubles: the stored integers times the scale plus the offset.
    np.testing.assert_array_equal(cloud.vertex_property("x"), np.asarray(original.x))
    assert cloud.vertex_property("x").dtype == np.float64
    assert cloud.vertex_property("intensity").dtype == np.uint16
    np.testing.assert_array_equal(cloud.vertex_property("normal_2"), original["normal"][:, 2])
    assert "range_m" in cloud.vertex_property_names
    out = tmp_path / "back.las"
    assert write_cloud(out, cloud) == "las"
    back = laspy.read(out)
    _assert_same_points(original, back)
    assert back.header.version == original.header.version
    assert back.header.point_format.id == 3
    np.testing.assert_array_equal(back.header.scales, original.header.scales)
    np.testing.assert_array_equal(back.header.offsets, original.header.offsets)
    custom = [v for v in back.header.vlrs if v.user_id == "surveyor"]
    assert [bytes(v.record_data_bytes()) for v in custom] == [b"\x00\x01binary\xff"]
    extra = {d.name: d for d in back.point_format.extra_dimensions}
    assert extra["range m"].description == "range"
    np.testing.assert_array_equal(extra["temp"].scales, [0.1])


def test_laz_is_detected_and_round_trips(rng: np.random.Generator, tmp_path: Path) -> None:
    original = _las(rng, point_format=7, version="1.4")
    data = _bytes(original, compress=True)
    cloud = read_cloud(data)  # bytes, no name: detected by content
    assert get_record(cloud, "las")["compressed"] is True  # type: ignore[index]
    buffer = io.BytesIO()
    assert write_cloud(buffer, cloud) == "laz"  # the source's format by default
    back = laspy.read(io.BytesIO(buffer.getvalue()))
    assert back.header.are_points_compressed
    _assert_same_points(original, back)


def test_a_truncated_laz_is_a_format_error(rng: np.random.Generator) -> None:
    """lazrs's own error (it was an internal error: 500 on the service, a "crashed" worker on
    Dask)."""
    data = _bytes(_las(rng, point_format=7, version="1.4"), compress=True)
    with pytest.raises(CloudFormatError, match=r"^LAS: cannot read the file: "):
        read_cloud(data[: len(data) // 2])


def test_a_las_cloud_goes_through_ply_and_back_losslessly(
    rng: np.random.Generator, tmp_path: Path
) -> None:
    original = _las(rng, point_format=6, version="1.4")
    write_ply(tmp_path / "mid.ply", read_cloud(_bytes(original)))
    write_cloud(tmp_path / "back.las", read_ply(tmp_path / "mid.ply"))
    _assert_same_points(original, laspy.read(tmp_path / "back.las"))


def _labelled(rng: np.random.Generator, point_format: int, version: str) -> PlyCloud:
    cloud = read_cloud(_bytes(_las(rng, point_format=point_format, version=version)))
    labels = np.zeros(N, np.uint8)
    labels[::10] = 1  # outlier
    labels[5] = 2  # invalid
    return cloud.with_vertex_properties({"scalar_label": labels, "scalar_reason": labels})


@pytest.mark.parametrize(("noise_class", "point_format"), [(7, 3), (18, 6)])
def test_removed_points_get_the_noise_class_and_kept_ones_keep_theirs(
    rng: np.random.Generator, noise_class: int, point_format: int
) -> None:
    cloud = _labelled(rng, point_format, "1.4")
    buffer = io.BytesIO()
    write_cloud(buffer, cloud, format="las", noise_class=noise_class)
    back = laspy.read(io.BytesIO(buffer.getvalue()))
    removed = cloud.vertex_property("scalar_label") != 0
    classification = np.asarray(back.classification)
    assert np.all(classification[removed] == noise_class)
    np.testing.assert_array_equal(
        classification[~removed], cloud.vertex_property("classification")[~removed]
    )
    np.testing.assert_array_equal(
        np.asarray(back["scalar_label"]), cloud.vertex_property("scalar_label")
    )


def test_a_noise_class_beyond_the_point_format_is_refused(rng: np.random.Generator) -> None:
    cloud = _labelled(rng, 3, "1.2")
    with pytest.raises(CloudFormatError, match=r"noise class 40 does not fit LAS point format 3"):
        write_cloud(io.BytesIO(), cloud, format="las", noise_class=40)


def test_a_ply_cloud_becomes_las_14_with_colour_and_extra_bytes(
    rng: np.random.Generator,
) -> None:
    points = rng.uniform(-1, 1, (N, 3)) * 1000 + 12_345.678
    cloud = PlyCloud.from_points(points, comments=("scanner: demo",)).with_vertex_properties(
        {
            "red": rng.integers(0, 256, N).astype(np.uint8),
            "green": rng.integers(0, 256, N).astype(np.uint8),
            "blue": np.full(N, 255, np.uint8),
            "confidence": rng.uniform(0, 1, N).astype(np.float32),
        }
    )
    buffer = io.BytesIO()
    write_cloud(buffer, cloud, format="las")
    back = laspy.read(io.BytesIO(buffer.getvalue()))
    assert (back.header.version, back.header.point_format.id) == ("1.4", 7)
    # The scale holds the extent in 32 bits: the positions are within half a step.
    step = back.header.scales
    assert np.all(np.abs(np.stack([back.x, back.y, back.z], axis=1) - points) <= step / 2 + 1e-12)
    assert np.all(step <= 1e-6)
    assert np.all(np.asarray(back.blue) == 65535)  # 8-bit colours to the 16-bit range
    np.testing.assert_array_equal(
        np.asarray(back["confidence"]), cloud.vertex_property("confidence")
    )
    again = read_cloud(buffer.getvalue())
    assert again.comments == ("scanner: demo",)  # carried in the scanclean VLR


def test_nan_coordinates_cannot_be_written_as_las() -> None:
    points = np.array([[0.0, 0, 0], [1, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(CloudFormatError, match=r"1 points have NaN/Inf coordinates"):
        write_cloud(io.BytesIO(), PlyCloud.from_points(points), format="las")


def test_a_corrupt_las_file_is_a_clear_error(rng: np.random.Generator) -> None:
    data = _bytes(_las(rng))
    with pytest.raises(CloudFormatError, match=r"^LAS: cannot read the file"):
        read_cloud(data[:100])
    cut = len(data) - 3 * 64  # whole records missing: laspy alone would not notice
    with pytest.raises(CloudFormatError, match=rf"declares {N} points, the file holds {N - 3}"):
        read_cloud(data[:cut])


def test_a_denoised_las_keeps_its_header_and_marks_the_removed_points(
    rng: np.random.Generator,
) -> None:
    """LAS in, the pipeline with ``output.removed=keep``, LAS out: the whole station path."""
    from scanclean.core.params import DenoiseParams
    from scanclean.core.pipeline import Reason, denoise_cloud
    from scanclean.core.synthetic import make_scan

    scan = make_scan("sphere", 800, noise=0.01, outliers=0.05, rng=rng).points * 10
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = np.full(3, 1e-4), np.array([1000.0, 2000.0, 0.0])
    las = laspy.LasData(header, points=laspy.ScaleAwarePointRecord.zeros(len(scan), header=header))
    las.x, las.y, las.z = scan[:, 0] + 1000, scan[:, 1] + 2000, scan[:, 2]
    las.classification = np.full(len(scan), 2)  # ground
    las.gps_time = np.arange(len(scan), dtype=np.float64)
    params = DenoiseParams.model_validate({"output": {"removed": "keep"}})
    out, result = denoise_cloud(read_cloud(_bytes(las)), params)
    buffer = io.BytesIO()
    write_cloud(buffer, out)
    back = laspy.read(io.BytesIO(buffer.getvalue()))
    removed = result.labels != 0
    assert removed.any()
    assert (back.header.point_format.id, back.header.version) == (1, "1.2")
    np.testing.assert_array_equal(back.header.offsets, header.offsets)
    np.testing.assert_array_equal(np.asarray(back.classification)[removed], 7)
    np.testing.assert_array_equal(np.asarray(back.classification)[~removed], 2)
    np.testing.assert_array_equal(np.asarray(back.gps_time), np.asarray(las.gps_time))
    np.testing.assert_array_equal(np.asarray(back["scalar_reason"]), result.reasons)
    assert set(np.unique(np.asarray(back["scalar_reason"])[removed])) <= {
        Reason.COUNT_TEST,
        Reason.RESIDUAL_TEST,
    }
    # Removed points are kept unmoved: their integers are the input's.
    np.testing.assert_array_equal(np.asarray(back.X)[removed], np.asarray(las.X)[removed])


def test_evlrs_of_las_14_survive(rng: np.random.Generator) -> None:
    from laspy.vlrs.vlrlist import VLRList

    las = _las(rng, point_format=6, version="1.4")
    las.evlrs = VLRList([laspy.VLR("big", 9, "an extended record", b"w" * 70_000)])
    buffer = io.BytesIO()
    write_cloud(buffer, read_cloud(_bytes(las)), format="las")
    back = laspy.read(io.BytesIO(buffer.getvalue()))
    assert [(v.user_id, len(v.record_data_bytes())) for v in back.evlrs] == [("big", 70_000)]


def test_a_lone_label_of_another_tool_leaves_the_classification_alone(
    rng: np.random.Generator,
) -> None:
    cloud = _labelled(rng, 6, "1.4")
    foreign = read_cloud(_bytes(_las(rng, point_format=6, version="1.4")))
    labels = cloud.vertex_property("scalar_label")
    foreign = foreign.with_vertex_properties({"scalar_label": labels})
    buffer = io.BytesIO()
    write_cloud(buffer, foreign, format="las")
    back = laspy.read(io.BytesIO(buffer.getvalue()))
    np.testing.assert_array_equal(back.classification, foreign.vertex_property("classification"))
