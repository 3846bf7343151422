"""core.formats: detection by content, PCD (the PCL scene), E57, XYZ text, missing extras."""

from __future__ import annotations

import io
import struct
import sys
from pathlib import Path

import numpy as np
import pye57
import pytest

from scanclean.core.formats import (
    HEAD_BYTES,
    CloudFormatError,
    MissingExtraError,
    UnknownFormatError,
    declared_points,
    detect_format,
    format_of_media_type,
    output_format,
    read_cloud,
    source_format,
    write_cloud,
)
from scanclean.core.formats._common import get_record
from scanclean.core.plyio import PlyCloud, ply_bytes, read_ply

SCENES = Path(__file__).parents[2] / ".." / "shared" / "data" / "scans" / "pcl_scenes"
SCENE_PCD = SCENES / "table_scene_mug_stereo_textured.pcd"
SCENE_PLY = SCENES / "table_scene_mug_stereo_textured.ply"

ASCII_PCD = b"""# .PCD v0.7 - Point Cloud Data file format
# captured by rig 4
VERSION 0.7
FIELDS x y z intensity _ label h
SIZE 8 8 8 4 1 2 4
TYPE F F F F U U I
COUNT 1 1 1 1 1 1 2
WIDTH 3
HEIGHT 1
VIEWPOINT 1 2 3 1 0 0 0
POINTS 3
DATA ascii
0.1 0.2 0.30000000000000004 7.5 0 65535 -1 2
1e300 -2 3 nan 0 0 3 4
4 5 6 0.25 0 12 5 -6
"""


def _assert_same_properties(a: PlyCloud, b: PlyCloud) -> None:
    assert a.vertex_property_names == b.vertex_property_names
    for name in a.vertex_property_names:
        va, vb = a.vertex_property(name), b.vertex_property(name)
        assert va.dtype == vb.dtype, name
        np.testing.assert_array_equal(va, vb, err_msg=name)  # NaN == NaN here


# ------------------------------------------------------------------------------- detection


def _e57_bytes(tmp_path: Path) -> bytes:
    path = tmp_path / "tiny.e57"
    _write_e57(path, np.random.default_rng(0), scans=1)
    return path.read_bytes()


@pytest.mark.parametrize(
    ("head", "expected"),
    [
        (b"ply\nformat ascii 1.0\n", "ply"),
        (b"ply\r\nformat binary_little_endian 1.0\r\n", "ply"),
        (b"LASF" + bytes(100) + b"\x03", "las"),
        (b"LASF" + bytes(100) + b"\x83", "laz"),
        (b"ASTM-E57\x00\x00\x01\x00", "e57"),
        (ASCII_PCD[:80], "pcd"),
        (b"VERSION .7\nFIELDS x y z\n", "pcd"),
        (b"1.0 2.0 3.0\n4 5 6\n", "xyz"),
        (b"X,Y,Z,R,G,B\n1.5,2,3,255,0,0\n", "xyz"),
        (b"//X Y Z\n1 2 3 0.5\n", "xyz"),
    ],
)
def test_detection_reads_the_content(head: bytes, expected: str) -> None:
    assert detect_format(head) == expected


def test_content_wins_over_the_extension(tmp_path: Path) -> None:
    path = tmp_path / "really_a_ply.las"
    cloud = PlyCloud.from_points(np.eye(3), encoding="ascii")
    path.write_bytes(ply_bytes(cloud))
    np.testing.assert_array_equal(read_cloud(path).points(), np.eye(3))


@pytest.mark.parametrize(
    ("data", "seen"),
    [
        (b"\x89PNG\r\n\x1a\n\x00\x00", r"b'\\x89PNG"),
        (b"hello world\nthis is prose\n", "b'hello world"),
        (b"", "an empty file"),
    ],
)
def test_an_unknown_format_names_what_was_seen(tmp_path: Path, data: bytes, seen: str) -> None:
    path = tmp_path / "scan.bin"
    path.write_bytes(data)
    with pytest.raises(UnknownFormatError, match=rf"'{path}': it starts with {seen}.*PLY"):
        read_cloud(path)


# --------------------------------------------------------------------------------------- PCD


def test_the_pcl_scene_reads_as_its_ply_conversion() -> None:
    pcd = read_cloud(SCENE_PCD)  # binary_compressed (LZF), packed float rgb, NaN pixels
    _assert_same_properties(read_ply(SCENE_PLY), pcd)
    record = get_record(pcd, "pcd")
    assert record is not None
    assert (record["width"], record["height"], record["data"]) == (640, 480, "binary_compressed")
    assert int(np.isnan(pcd.points()[:, 0]).sum()) == 97_920  # the organized scan's holes


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trips_bit_for_bit(data: str) -> None:
    scene = read_cloud(SCENE_PCD)
    cloud = scene.take_vertices(np.arange(0, scene.vertex_count, 37))  # NaNs included
    buffer = io.BytesIO()
    write_cloud(buffer, cloud, format="pcd", pcd_data=data)
    text = buffer.getvalue()
    assert b"FIELDS x y z rgb\n" in text
    assert f"WIDTH {cloud.vertex_count}\nHEIGHT 1\n".encode() in text  # no longer organized
    back = read_cloud(text)
    _assert_same_properties(cloud, back)
    assert get_record(back, "pcd")["data"] == data  # type: ignore[index]


def test_an_ascii_pcd_keeps_types_counts_viewpoint_and_comments() -> None:
    cloud = read_cloud(ASCII_PCD)
    assert cloud.vertex_property_names == ("x", "y", "z", "intensity", "label", "h_0", "h_1")
    assert cloud.vertex_property("label").dtype == np.uint16
    np.testing.assert_array_equal(cloud.vertex_property("h_1"), np.array([2, 4, -6], np.int32))
    np.testing.assert_array_equal(cloud.points()[:, 0], [0.1, 1e300, 4.0])  # doubles exact
    assert cloud.comments == ("captured by rig 4",)
    record = get_record(cloud, "pcd")
    assert record is not None
    assert record["viewpoint"] == [1, 2, 3, 1, 0, 0, 0]
    buffer = io.BytesIO()
    write_cloud(buffer, cloud, format="pcd")  # ascii again: the source's data encoding
    text = buffer.getvalue()
    assert b"\n# captured by rig 4\n" in text
    assert b"\nDATA ascii\n" in text
    assert b"\nVIEWPOINT 1.0 2.0 3.0 1.0 0.0 0.0 0.0\n" in text
    assert b"\nFIELDS x y z intensity label h\n" in text  # h_0 h_1: one field of COUNT 2 again
    assert b"\nCOUNT 1 1 1 1 1 2\n" in text
    _assert_same_properties(cloud, read_cloud(text))
    for data in ("binary", "binary_compressed"):
        write_cloud(buffer := io.BytesIO(), cloud, format="pcd", pcd_data=data)
        assert b"\nCOUNT 1 1 1 1 1 2\n" in buffer.getvalue()
        _assert_same_properties(cloud, read_cloud(buffer.getvalue()))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ((b"DATA ascii", b"DATA zip"), r"DATA must be one of ascii, binary, binary_compressed"),
        ((b"COUNT 1 1 1 1 1 1 2", b"COUNT 1 1"), r"must name the same number of fields"),
        ((b"TYPE F F F F U U I", b"TYPE F F F F U U Q"), r"field 'h': unsupported TYPE Q"),
        ((b"POINTS 3", b"POINTS 4"), r"ascii data has 24 values; 4 points × 8 need 32"),
        ((b"-1 2\n", b"-1 two\n"), r"ascii data: could not convert"),
        ((b"WIDTH 3", b"WIDE 3"), r"line 8: unknown header keyword 'WIDE'"),
    ],
)
def test_a_malformed_pcd_is_a_clear_error(change: tuple[bytes, bytes], message: str) -> None:
    with pytest.raises(CloudFormatError, match=message):
        read_cloud(ASCII_PCD.replace(*change))


def test_a_pcd_with_a_long_comment_block_is_a_pcd() -> None:
    """The first line that is no comment decides (only 12 lines were looked at: a longer
    comment block was "no known format", 415 on the service)."""
    comments = b"".join(b"# note %d\n" % i for i in range(40))
    cloud = read_cloud(comments + ASCII_PCD)
    assert cloud.vertex_count == read_cloud(ASCII_PCD).vertex_count


def test_a_truncated_binary_pcd_is_a_clear_error() -> None:
    buffer = io.BytesIO()
    write_cloud(buffer, read_cloud(ASCII_PCD), format="pcd", pcd_data="binary")
    with pytest.raises(CloudFormatError, match=r"binary data is truncated"):
        read_cloud(buffer.getvalue()[:-5])
    # a POINTS smaller than the body: refused (20,900 of 21,000 points were dropped in silence)
    text = buffer.getvalue()
    n = read_cloud(ASCII_PCD).vertex_count
    fewer = text.replace(f"POINTS {n}\n".encode(), f"POINTS {n - 2}\n".encode())
    fewer = fewer.replace(f"WIDTH {n}\n".encode(), f"WIDTH {n - 2}\n".encode())
    with pytest.raises(CloudFormatError, match=rf"binary data holds {n} points .*POINTS says"):
        read_cloud(fewer)
    write_cloud(
        buffer := io.BytesIO(), read_cloud(ASCII_PCD), format="pcd", pcd_data="binary_compressed"
    )
    with pytest.raises(CloudFormatError, match=r"binary_compressed"):
        read_cloud(buffer.getvalue()[:-5])


# --------------------------------------------------------------------------------------- E57


def _write_e57(path: Path, rng: np.random.Generator, *, scans: int) -> list[dict[str, np.ndarray]]:
    e57 = pye57.E57(str(path), mode="w")
    written = []
    for s in range(scans):
        n = 50 + s
        data = {
            "cartesianX": rng.normal(size=n) + 100,
            "cartesianY": rng.normal(size=n),
            "cartesianZ": rng.normal(size=n),
            "intensity": rng.uniform(0, 1, n).astype(np.float32),
            "colorRed": rng.integers(0, 256, n).astype(np.uint8),
            "colorGreen": rng.integers(0, 256, n).astype(np.uint8),
            "colorBlue": rng.integers(0, 256, n).astype(np.uint8),
            "rowIndex": np.arange(n, dtype=np.uint16),
            "columnIndex": np.full(n, s, np.uint16),
            "cartesianInvalidState": (np.arange(n) == 3).astype(np.int8) * 2,
        }
        # Scan 0 turned 90° about z and moved; the others at the origin.
        rotation = np.array([np.sqrt(0.5), 0, 0, np.sqrt(0.5)]) if s == 0 else None
        translation = np.array([10.0, 20.0, 30.0]) if s == 0 else None
        e57.write_scan_raw(data, name=f"station {s}", rotation=rotation, translation=translation)
        written.append(data)
    e57.close()
    return written


def test_e57_scans_come_out_in_the_world_frame_with_every_field(
    rng: np.random.Generator, tmp_path: Path
) -> None:
    path = tmp_path / "site.e57"
    written = _write_e57(path, rng, scans=2)
    cloud = read_cloud(path)
    n0 = len(written[0]["cartesianX"])
    assert cloud.vertex_count == n0 + len(written[1]["cartesianX"])
    # Compare with pye57's own pose-applied reading (which drops the invalid points).
    reference = pye57.E57(str(path)).read_scan(0, transform=True, ignore_missing_fields=True)
    world = np.stack([reference[f"cartesian{a}"] for a in "XYZ"], axis=1)
    valid = written[0]["cartesianInvalidState"] == 0
    np.testing.assert_allclose(cloud.points()[:n0][valid], world, rtol=0, atol=1e-9)
    # The 90° turn about z maps local (x, y) to (-y, x), then the translation.
    local = cloud.vertex_property("cartesianX")[:n0], cloud.vertex_property("cartesianY")[:n0]
    np.testing.assert_allclose(cloud.points()[:n0, 0][valid], (10 - local[1])[valid], atol=1e-9)
    assert np.isnan(cloud.points()[3]).all()
    assert np.isnan(cloud.points()[n0 + 3]).all()
    np.testing.assert_array_equal(cloud.vertex_property("red")[:n0], written[0]["colorRed"])
    np.testing.assert_array_equal(cloud.vertex_property("intensity")[n0:], written[1]["intensity"])
    np.testing.assert_array_equal(cloud.vertex_property("columnIndex")[n0:], 1)
    np.testing.assert_array_equal(np.unique(cloud.vertex_property("scan_index")), [0, 1])
    record = get_record(cloud, "e57")
    assert record is not None
    assert [s["name"] for s in record["scans"]] == ["station 0", "station 1"]
    assert record["scans"][0]["translation"] == [10.0, 20.0, 30.0]
    # An E57 is read only: written back as PLY by default, every property kept.
    buffer = io.BytesIO()
    assert write_cloud(buffer, cloud) == "ply"
    _assert_same_properties(cloud, read_ply(buffer.getvalue()))


def test_e57_from_bytes_and_a_corrupt_one(tmp_path: Path) -> None:
    data = _e57_bytes(tmp_path)
    assert read_cloud(data).vertex_count == 50
    with pytest.raises(CloudFormatError, match=r"^E57: cannot read the file") as info:
        read_cloud(data[:2000])
    # libE57's first line only: its debug dump named the file's path on the server
    assert "\n" not in str(info.value)
    assert "fileName" not in str(info.value)


# --------------------------------------------------------------------------------------- XYZ


@pytest.mark.parametrize("bom", [b"", b"\xef\xbb\xbf"])  # a spreadsheet's export has one
def test_csv_with_a_header_names_its_columns(bom: bytes) -> None:
    text = bom + b"X,Y,Z,R,G,B,Intensity\n1.5,2,3,255,0,7,0.25\n-1,0.1,1e-3,0,128,255,1\n"
    cloud = read_cloud(text)
    assert cloud.vertex_property_names == ("x", "y", "z", "red", "green", "blue", "intensity")
    assert cloud.vertex_property("red").dtype == np.uint8
    np.testing.assert_array_equal(cloud.points(), [[1.5, 2, 3], [-1, 0.1, 1e-3]])
    written = io.BytesIO()
    write_cloud(written, cloud.with_vertex_properties({"label": np.zeros(2, np.uint8)}))
    assert written.getvalue().startswith(b"# X,Y,Z,R,G,B,Intensity,label\n")  # as it came
    again = read_cloud(written.getvalue())
    assert again.vertex_property_names == (*cloud.vertex_property_names, "label")


@pytest.mark.parametrize(
    ("row", "names"),
    [
        (b"1 2 3", ("x", "y", "z")),
        (b"1 2 3 0.5", ("x", "y", "z", "intensity")),
        (b"1 2 3 10 20 30", ("x", "y", "z", "red", "green", "blue")),
        (b"1 2 3 0.1 0.2 0.9", ("x", "y", "z", "field_3", "field_4", "field_5")),
    ],
)
def test_xyz_without_a_header_guesses_only_the_common_layouts(
    row: bytes, names: tuple[str, ...]
) -> None:
    assert read_cloud(b"# exported\n" + row + b"\n" + row + b"\n").vertex_property_names == names


def test_a_cloudcompare_comment_header_names_the_columns() -> None:
    cloud = read_cloud(b"//X Y Z Nx Ny Nz\n1 2 3 0 0 1\n")
    assert cloud.vertex_property_names == ("x", "y", "z", "nx", "ny", "nz")


def test_xyz_round_trips_values_exactly(rng: np.random.Generator) -> None:
    points = rng.normal(size=(40, 3)) * 1e5
    cloud = PlyCloud.from_points(points).with_vertex_properties(
        {"intensity": rng.uniform(size=40).astype(np.float32), "label": np.arange(40) % 3 == 0}
    )
    buffer = io.BytesIO()
    write_cloud(buffer, cloud, format="xyz")
    back = read_cloud(buffer.getvalue())
    assert back.vertex_property_names == cloud.vertex_property_names
    np.testing.assert_array_equal(back.points(), points)
    # Text columns read as double; each float32 was written in its shortest exact form.
    intensity = back.vertex_property("intensity")
    np.testing.assert_array_equal(intensity.astype(np.float32), cloud.vertex_property("intensity"))
    np.testing.assert_array_equal(back.vertex_property("label"), cloud.vertex_property("label"))


def test_a_leica_pts_file_skips_its_count_lines() -> None:
    """PTS: a count line before each scan's points, then ``x y z intensity r g b`` (was
    refused: the count line made the first row one column wide)."""
    scan = b"2\n1 2 3 -1200 10 20 30\n4 5 6 310 0 255 9\n1\n7 8 9 0 1 2 3\n"
    cloud = read_cloud(scan)
    assert cloud.vertex_property_names == ("x", "y", "z", "intensity", *("red", "green", "blue"))
    np.testing.assert_array_equal(cloud.points(), [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    np.testing.assert_array_equal(cloud.vertex_property("intensity"), [-1200, 310, 0])
    assert read_cloud(b"1\n1 2 3\n").vertex_count == 1
    written = io.BytesIO()
    write_cloud(written, cloud, format="xyz", pts=True)  # a count line, no header
    assert written.getvalue().splitlines()[:2] == [b"3", b"1.0 2.0 3.0 -1200.0 10 20 30"]
    assert read_cloud(written.getvalue()).vertex_property_names == cloud.vertex_property_names
    with pytest.raises(CloudFormatError, match="count lines declare 3 points, the file holds 2"):
        read_cloud(b"3\n1 2 3 0\n4 5 6 0\n")


#: A PTS scan as the pipeline leaves it: its own columns, then the added ones PTS cannot name.
_PTS = b"2\n1 2 3 -1200 10 20 30\n4 5 6 310 0 255 9\n"
_ADDED = {
    "label": np.array([0, 1], np.uint8),
    "reason": np.array([0, 2], np.uint8),
    "nx": np.array([0.0, 0.6]),
}


def test_a_pts_output_holds_only_the_columns_pts_names(tmp_path: Path) -> None:
    """A ``.pts`` output held every column after a count line (label, normals ...), and read
    back as ``field_3 ... field_k``: now only ``x y z intensity r g b``, which read back named."""
    cloud = read_cloud(_PTS).with_vertex_properties(_ADDED)
    assert write_cloud(tmp_path / "out.pts", cloud) == "xyz"
    assert (tmp_path / "out.pts").read_bytes().splitlines() == [
        b"2", b"1.0 2.0 3.0 -1200.0 10 20 30", b"4.0 5.0 6.0 310.0 0 255 9"
    ]  # fmt: skip
    _assert_same_properties(read_cloud(tmp_path / "out.pts"), read_cloud(_PTS))
    # Without intensity or colours: just x y z; LAS's 16-bit colours come back as bytes.
    plain = PlyCloud.from_points(np.eye(3))
    write_cloud(tmp_path / "plain.PTS", plain.with_vertex_properties({"nx": np.ones(3)}))
    assert read_cloud(tmp_path / "plain.PTS").vertex_property_names == ("x", "y", "z")
    wide = {c: np.array([0, 257 * 200, 65535], np.uint16) for c in ("red", "green", "blue")}
    write_cloud(tmp_path / "las.pts", plain.with_vertex_properties(wide))
    np.testing.assert_array_equal(read_cloud(tmp_path / "las.pts").vertex_property("red"),
                                  [0, 200, 255])  # fmt: skip


@pytest.mark.parametrize("suffix", [".xyz", ".csv", ".txt"])
def test_text_output_of_a_pts_source_names_every_column(tmp_path: Path, suffix: str) -> None:
    """An XYZ output of a PTS source was a PTS file (a count line, no names): now it has the
    ``# names`` header of any XYZ output, and reads back exactly, every name kept."""
    cloud = read_cloud(_PTS).with_vertex_properties(_ADDED)
    target = tmp_path / f"out{suffix}"
    write_cloud(target, cloud)
    assert target.read_bytes().startswith(b"# x y z intensity red green blue label reason nx\n")
    _assert_same_properties(read_cloud(target), _as_text_reads(cloud))
    buffer = io.BytesIO()  # a buffer, with no path to say .pts: the same
    write_cloud(buffer, cloud)
    assert buffer.getvalue() == target.read_bytes()


def _as_text_reads(cloud: PlyCloud) -> PlyCloud:
    """``cloud`` as XYZ text reads it: every column double, colours uchar."""
    return cloud.with_vertex_properties(
        {n: cloud.vertex_property(n).astype(np.float64) for n in ("label", "reason")}
    )


@pytest.mark.parametrize(
    ("text", "names"),
    [
        (b"x y z\n", ("x", "y", "z")),
        (b"X,Y,Z,Intensity\r\n\n", ("x", "y", "z", "intensity")),
        (b"# x y z\n", ("x", "y", "z")),  # what write_cloud makes of a cloud of no points
        (b"//X Y Z R G B\n", ("x", "y", "z", "red", "green", "blue")),
    ],
)
def test_a_header_only_xyz_file_is_a_cloud_of_no_points(
    text: bytes, names: tuple[str, ...]
) -> None:
    """A header and no row was an ``UnknownFormatError`` ("unrecognised point-cloud file"):
    now it reads as no points with the header's columns, as an empty PLY does, and denoising
    it is the ``DegenerateInputError`` of every empty scan."""
    from scanclean.core.errors import DegenerateInputError
    from scanclean.core.pipeline import denoise_cloud

    assert detect_format(text) == "xyz"
    cloud = read_cloud(text)
    assert (cloud.vertex_count, cloud.vertex_property_names) == (0, names)
    with pytest.raises(DegenerateInputError, match="the cloud has no points"):
        denoise_cloud(cloud)
    empty = io.BytesIO()
    write_cloud(empty, PlyCloud.from_points(np.zeros((0, 3))), format="xyz")
    assert read_cloud(empty.getvalue()).vertex_count == 0  # an empty output reads back


@pytest.mark.parametrize("text", [b"hello world foo\n", b"# exported\n", b"x y\n", b"x x z\n"])
def test_text_without_points_or_an_xyz_header_is_still_unknown(text: bytes) -> None:
    with pytest.raises(UnknownFormatError):
        read_cloud(text)


_ROWS = b"".join(b"%d 0.5 -1\n" % i for i in range(1499))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (b"x y z\n1 2 3\n4 5 6 7\n", "4 values where the rows before have 3 (line 3)"),
        # The audit's cases: the file line, not numpy's row "counting from line 1".
        (b"x y z\n" + _ROWS + b"1 2 3 4 5\n", "5 values where the rows before have 3 (line 1501)"),
        (b"x y z\n" + _ROWS + b"hello\n", "non-numeric value 'hello' (line 1501, column 1)"),
        # Comment lines, blank lines, an inline comment and PTS count lines are lines too.
        (b"# a\n\n//b\n1 2 3 # c\n4 5 six\n", "non-numeric value 'six' (line 5, column 3)"),
        (b"2\n1 2 3\n4 5 6\n1\n7 8\n", "2 values where the rows before have 3 (line 5)"),
        (b"x,y,z\n1,2,3\n4,,6\n", "empty value (line 3, column 2)"),
        (
            b"1,2,3\n4 5 6\n",
            "non-numeric value '4 5 6' (line 2, column 1; the values are separated by ',')",
        ),
        (b"1 2 3\n4 5 1_0\n", "non-numeric value '1_0' (line 2, column 3)"),
    ],
)
def test_an_unreadable_xyz_line_is_named_by_its_file_line(text: bytes, message: str) -> None:
    """numpy's own messages came through: its 0-based row from the body's start "counting
    from line N", its advice to use ``usecols``; now our message names the 1-based file line."""
    with pytest.raises(CloudFormatError) as info:
        read_cloud(text, format="xyz")
    assert str(info.value) == f"XYZ: {message}"


# ---------------------------------------------------------------------------- missing extras


@pytest.mark.parametrize(
    ("module", "extra", "make"),
    [
        ("laspy", "las", lambda p: b"LASF" + bytes(300)),
        ("lazrs", "las", lambda p: b"LASF" + bytes(100) + b"\x83" + bytes(300)),
        ("pye57", "e57", _e57_bytes),
        ("lzf", "pcd", lambda p: SCENE_PCD.read_bytes()),
    ],
)
def test_a_missing_extra_is_named(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, module: str, extra: str, make: object
) -> None:
    data = make(tmp_path)  # type: ignore[operator]
    monkeypatch.setitem(sys.modules, module, None)  # import now raises ImportError
    with pytest.raises(MissingExtraError, match=rf"pip install 'scanclean\[{extra}\]'"):
        read_cloud(data)


def test_writing_laz_without_lazrs_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "lazrs", None)
    with pytest.raises(MissingExtraError, match=r"module 'lazrs' is not installed"):
        write_cloud(io.BytesIO(), PlyCloud.from_points(np.eye(3)), format="laz")


# ------------------------------------------------------------------------ output format choice


def test_the_output_format_follows_the_extension_then_the_source(tmp_path: Path) -> None:
    cloud = read_cloud(ASCII_PCD)
    assert write_cloud(tmp_path / "a.xyz", cloud) == "xyz"
    assert write_cloud(tmp_path / "a.out", cloud) == "pcd"  # no known extension: the source's
    assert write_cloud(io.BytesIO(), PlyCloud.from_points(np.eye(3))) == "ply"
    with pytest.raises(ValueError, match=r"cannot write 'e57'"):
        write_cloud(io.BytesIO(), cloud, format="e57")
    # A service writing to a fixed file name asks output_format for the source's format.
    assert output_format(cloud, path="result.bin") == "pcd"
    assert output_format(cloud, "laz", path="result.ply") == "laz"


# ------------------------------------------------------------------- what a service needs first


def test_declared_points_reads_only_the_header(tmp_path: Path) -> None:
    import laspy

    for version, point_format in (("1.2", 3), ("1.4", 6)):
        header = laspy.LasHeader(point_format=point_format, version=version)
        las = laspy.LasData(header, points=laspy.ScaleAwarePointRecord.zeros(1234, header=header))
        buffer = io.BytesIO()
        las.write(buffer)
        assert declared_points(buffer.getvalue()[:HEAD_BYTES], "las") == 1234
    assert declared_points(SCENE_PCD.read_bytes()[:HEAD_BYTES], "pcd") == 307_200
    assert declared_points(SCENE_PLY.read_bytes()[:HEAD_BYTES], "ply") == 307_200
    assert declared_points(b"1 2 3\n", "xyz") is None


@pytest.mark.parametrize(
    ("media_type", "expected"),
    [
        ("application/vnd.las", "las"),
        ("application/vnd.laszip; charset=binary", "laz"),
        ("model/e57", "e57"),
        ("application/octet-stream", None),
        (None, None),
    ],
)
def test_a_media_type_names_a_format_or_leaves_it_to_detection(
    media_type: str | None, expected: str | None
) -> None:
    assert format_of_media_type(media_type) == expected


def test_an_implausible_compressed_size_is_refused_before_allocating() -> None:
    n = 10**6  # 39 MB claimed from 16 bytes
    header = ASCII_PCD.split(b"DATA")[0].replace(b"WIDTH 3", f"WIDTH {n}".encode())
    header = header.replace(b"POINTS 3", f"POINTS {n}".encode())
    size = n * (8 * 3 + 4 + 1 + 2 + 8)
    body = struct.pack("<II", 16, size) + bytes(16)
    with pytest.raises(CloudFormatError, match=r"binary_compressed sizes do not match"):
        read_cloud(header + b"DATA binary_compressed\n" + body)


@pytest.mark.parametrize("separator", [",", ";", " "])
def test_a_text_scan_is_written_back_as_it_came(separator: str) -> None:
    # A station's CSV cleaned without naming a format comes back as the same kind of text.
    text = separator.join(["x", "y", "z", "intensity"]) + "\n1.5{0}2{0}3{0}7\n4{0}5{0}6.25{0}8\n"
    cloud = read_cloud(text.format(separator).encode())
    assert source_format(cloud) == "xyz"
    assert output_format(cloud) == "xyz"
    buffer = io.BytesIO()
    assert write_cloud(buffer, cloud) == "xyz"
    lines = buffer.getvalue().decode().splitlines()
    assert lines[0] == "# " + separator.join(["x", "y", "z", "intensity"])
    assert lines[1:] == [
        separator.join(["1.5", "2.0", "3.0", "7.0"]),
        separator.join(["4.0", "5.0", "6.25", "8.0"]),
    ]
    np.testing.assert_array_equal(read_cloud(buffer.getvalue()).points(), cloud.points())
