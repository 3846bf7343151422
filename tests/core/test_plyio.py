"""Tests of core.plyio: golden files, round trips, re-indexing, malformed input, real scans."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path
from typing import Any

import hypothesis.extra.numpy as hnp
import numpy as np
import numpy.typing as npt
import plyfile
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scanclean.core import _plybinary, _plyparse
from scanclean.core.errors import PlyFormatError
from scanclean.core.plyio import (
    Encoding,
    ListProperty,
    PlyCloud,
    PlyElement,
    ScalarProperty,
    ply_bytes,
    read_ply,
    write_ply,
)

DATA = Path(__file__).resolve().parents[1] / "data"
SHARED = Path(__file__).resolve().parents[2].parent / "shared"
SCANS = SHARED / "data" / "scans"
RAW = SCANS / "stanford_bunny" / "raw"
ENCODINGS: tuple[Encoding, ...] = ("ascii", "binary_little_endian", "binary_big_endian")
GOLDEN = ("golden_ascii.ply", "aliases_ascii.ply", "double_le.ply", "range_grid_be.ply")


def assert_same_cloud(a: PlyCloud, b: PlyCloud) -> None:
    """Every element, property name, type spelling, dtype and value equal (NaN == NaN)."""
    assert (a.comments, a.obj_info) == (b.comments, b.obj_info)
    assert [(e.name, e.count) for e in a.elements] == [(e.name, e.count) for e in b.elements]
    for ea, eb in zip(a.elements, b.elements, strict=True):
        assert len(ea.properties) == len(eb.properties)
        for pa, pb in zip(ea.properties, eb.properties, strict=True):
            assert type(pa) is type(pb)
            assert (pa.name, pa.type_name) == (pb.name, pb.type_name)
            assert pa.values.dtype == pb.values.dtype
            np.testing.assert_array_equal(pa.values, pb.values)
            if pa.values.dtype.kind == "f":  # -0.0 keeps its sign (a NaN's sign is not kept)
                number = ~np.isnan(pa.values)
                np.testing.assert_array_equal(
                    np.signbit(pa.values[number]), np.signbit(pb.values[number])
                )
            if isinstance(pa, ListProperty) and isinstance(pb, ListProperty):
                assert pa.count_type_name == pb.count_type_name
                np.testing.assert_array_equal(pa.counts, pb.counts)


def lists(cloud: PlyCloud, element: str, prop: str = "vertex_indices") -> list[list[int]]:
    p = cloud.element(element).property(prop)
    assert isinstance(p, ListProperty)
    return [p.values[a:b].tolist() for a, b in zip(p.offsets[:-1], p.offsets[1:], strict=True)]


# ------------------------------------------------------------------------------ golden files


def test_golden_ascii_values() -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    assert cloud.encoding == "ascii"
    assert cloud.comments == (
        "scanclean golden file: colours, intensity, a double property, faces",
        "second comment",
    )
    assert cloud.obj_info == ("num_cols 2", "num_rows 3")
    assert cloud.vertex_count == 5
    assert cloud.vertex_property_names == (
        "x", "y", "z", "red", "green", "blue", "intensity", "quality",
    )  # fmt: skip
    pts = cloud.points()
    assert pts.dtype == np.float64
    assert pts.shape == (5, 3)
    np.testing.assert_array_equal(pts[3], np.array([0.1, 1.0, 0.0], np.float32).astype(np.float64))
    red = cloud.vertex_property("red")
    assert red.dtype == np.uint8
    assert red.tolist() == [255, 0, 0, 10, 128]
    intensity = cloud.vertex_property("intensity")
    assert intensity.dtype == np.float32
    assert np.isnan(intensity[4])
    quality = cloud.vertex_property("quality")
    assert quality.dtype == np.float64
    assert quality.tolist() == [0.1, 1e-05, -2.5, 3.141592653589793, 1e100]
    assert lists(cloud, "face") == [[0, 1, 2], [0, 1, 2, 3], [2, 3, 4]]


def test_golden_ascii_written_byte_for_byte() -> None:
    """A cloud built from arrays is written exactly as the golden file."""
    golden = (DATA / "golden_ascii.ply").read_bytes()
    xyz = np.array([[0, 0, 0], [1, 0, 0], [1, 1, -1.5], [0.1, 1, 0], [0.5, 0.5, 1]], np.float32)
    vertex = PlyElement(
        "vertex",
        5,
        (
            *(ScalarProperty(a, "float", xyz[:, j].copy()) for j, a in enumerate("xyz")),
            ScalarProperty("red", "uchar", np.array([255, 0, 0, 10, 128], np.uint8)),
            ScalarProperty("green", "uchar", np.array([0, 255, 0, 20, 128], np.uint8)),
            ScalarProperty("blue", "uchar", np.array([0, 0, 255, 30, 128], np.uint8)),
            ScalarProperty(
                "intensity", "float", np.array([0.5, 0.25, 1, 0.125, np.nan], np.float32)
            ),
            ScalarProperty("quality", "double", np.array([0.1, 1e-5, -2.5, np.pi, 1e100])),
        ),
    )
    face = PlyElement(
        "face",
        3,
        (
            ListProperty(
                "vertex_indices", "uchar", "int", np.array([3, 4, 3]),
                np.array([0, 1, 2, 0, 1, 2, 3, 2, 3, 4], np.int32),
            ),
        ),
    )  # fmt: skip
    comments = read_ply(golden).comments
    built = PlyCloud("ascii", comments, ("num_cols 2", "num_rows 3"), (vertex, face))
    assert ply_bytes(built) == golden
    assert ply_bytes(read_ply(golden)) == golden


@pytest.mark.parametrize("name", ["golden_ascii.ply", "aliases_ascii.ply"])
def test_ascii_goldens_are_in_writer_form(name: str) -> None:
    data = (DATA / name).read_bytes()
    assert ply_bytes(read_ply(data)) == data


def test_type_aliases_keep_their_spelling_and_range() -> None:
    cloud = read_ply(DATA / "aliases_ascii.ply")
    vertex = cloud.element("vertex")
    got = {p.name: (p.type_name, p.values.dtype.str[1:]) for p in vertex.properties}
    assert got == {
        "x": ("float32", "f4"), "y": ("float32", "f4"), "z": ("float32", "f4"),
        "a": ("int8", "i1"), "b": ("uint8", "u1"), "c": ("int16", "i2"), "d": ("uint16", "u2"),
        "e": ("int32", "i4"), "f": ("uint32", "u4"), "g": ("float64", "f8"),
    }  # fmt: skip
    assert cloud.vertex_property("e").tolist() == [-(2**31), 2**31 - 1, 4]
    assert cloud.vertex_property("f").tolist() == [2**32 - 1, 0, 5]
    assert lists(cloud, "face", "vertex_index") == [[2, 1, 0]]


def test_binary_goldens_agree_with_plyfile() -> None:
    """Files written by plyfile read the same through both readers."""
    for name in ("double_le.ply", "range_grid_be.ply"):
        ours = read_ply(DATA / name)
        theirs = plyfile.PlyData.read(str(DATA / name))
        assert ours.comments == tuple(theirs.comments)
        assert ours.obj_info == tuple(theirs.obj_info)
        for e, t in zip(ours.elements, theirs.elements, strict=True):
            assert (e.name, e.count) == (t.name, t.count)
            for p in e.properties:
                column = t.data[p.name]
                if isinstance(p, ListProperty):
                    np.testing.assert_array_equal(p.counts, [len(r) for r in column])
                    flat = np.concatenate([np.asarray(r) for r in column])
                    np.testing.assert_array_equal(p.values, flat.astype(p.values.dtype))
                else:
                    assert p.values.dtype == column.dtype.newbyteorder("=")
                    np.testing.assert_array_equal(p.values, column)
    cloud = read_ply(DATA / "double_le.ply")
    assert cloud.points().dtype == np.float64
    np.testing.assert_array_equal(cloud.vertex_property("x")[:3], [0.1, 1 / 3, np.pi])
    assert np.signbit(cloud.vertex_property("z")[1])


# -------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_plyfile_reads_what_we_write(encoding: Encoding) -> None:
    """An independent reader sees the same values in our output."""
    cloud = read_ply(DATA / "golden_ascii.ply")
    theirs = plyfile.PlyData.read(io.BytesIO(ply_bytes(cloud, encoding=encoding)))
    assert list(theirs.comments) == list(cloud.comments)
    for name in cloud.vertex_property_names:
        column = theirs["vertex"][name]
        assert column.dtype.newbyteorder("=") == cloud.vertex_property(name).dtype
        np.testing.assert_array_equal(column, cloud.vertex_property(name))
    faces = [np.asarray(r).tolist() for r in theirs["face"]["vertex_indices"]]
    assert faces == lists(cloud, "face")


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("name", GOLDEN)
def test_round_trip_every_encoding(name: str, encoding: Encoding) -> None:
    cloud = read_ply(DATA / name)
    data = ply_bytes(cloud, encoding=encoding)
    again = read_ply(data)
    assert again.encoding == encoding
    assert_same_cloud(cloud, again)
    assert ply_bytes(again) == data  # writing is deterministic


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_write_to_path_and_stream(tmp_path: Path, encoding: Encoding) -> None:
    cloud = read_ply(DATA / "golden_ascii.ply").with_encoding(encoding)
    path = tmp_path / "out.ply"
    write_ply(path, cloud)
    stream = io.BytesIO()
    write_ply(stream, cloud)
    assert path.read_bytes() == stream.getvalue() == ply_bytes(cloud)
    assert_same_cloud(read_ply(str(path)), cloud)
    assert_same_cloud(read_ply(io.BytesIO(stream.getvalue())), cloud)


def test_binary_lists_walked_in_small_windows(monkeypatch: pytest.MonkeyPatch) -> None:
    """Variable-length binary lists decode the same however the walk is windowed."""
    cloud = read_ply(DATA / "golden_ascii.ply")
    data = ply_bytes(cloud, encoding="binary_big_endian")
    for window in (1, 7, 16):
        monkeypatch.setattr(_plybinary, "_WINDOW", window)
        assert_same_cloud(read_ply(data), cloud)


def test_crlf_and_blank_lines_are_accepted() -> None:
    text = (DATA / "golden_ascii.ply").read_bytes().replace(b"\n", b"\r\n")
    text = text.replace(b"end_header\r\n", b"end_header\r\n\r\n")
    assert_same_cloud(read_ply(text), read_ply(DATA / "golden_ascii.ply"))


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_zero_vertices_is_an_empty_cloud(encoding: Encoding) -> None:
    empty = PlyCloud.from_points(np.zeros((0, 3)), encoding=encoding, comments=("nothing",))
    cloud = read_ply(ply_bytes(empty))
    assert cloud.vertex_count == 0
    assert cloud.points().shape == (0, 3)
    assert cloud.comments == ("nothing",)


def test_from_points_is_double_binary_little_endian(rng: np.random.Generator) -> None:
    pts = rng.normal(size=(10, 3))
    cloud = PlyCloud.from_points(pts)
    data = ply_bytes(cloud)
    assert data.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert b"property double x\n" in data
    np.testing.assert_array_equal(read_ply(data).points(), pts)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        PlyCloud.from_points(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="unknown PLY encoding"):
        ply_bytes(cloud, encoding="binary")  # type: ignore[arg-type]


# ---------------------------------------------------------------- derived clouds (immutable)


def test_take_vertices_reindexes_and_drops_faces() -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    kept = cloud.take_vertices(np.array([4, 2, 3, 0]))
    assert kept.vertex_count == 4
    assert kept.vertex_property("red").tolist() == [128, 0, 10, 255]
    np.testing.assert_array_equal(kept.points(), cloud.points()[[4, 2, 3, 0]])
    # [0 1 2] loses vertex 1 -> 2 left -> dropped; the quad keeps 3 corners; [2 3 4] stays.
    assert lists(kept, "face") == [[3, 1, 2], [1, 2, 0]]
    assert kept.element("face").property("vertex_indices").values.dtype == np.int32  # type: ignore[union-attr]
    assert lists(cloud, "face") == [[0, 1, 2], [0, 1, 2, 3], [2, 3, 4]]  # original unchanged


def test_take_vertices_keeps_the_range_grid_raster() -> None:
    cloud = read_ply(DATA / "range_grid_be.ply")
    kept = cloud.take_vertices(np.array([2, 0]))
    grid = kept.element("range_grid")
    assert grid.count == 6  # rows are the raster: never dropped
    assert lists(kept, "range_grid") == [[1], [], [], [], [], [0]]
    assert kept.vertex_property("intensity").tolist() == [1.0, 0.5]
    assert kept.take_vertices(np.array([], np.int64)).element("range_grid").count == 6


def test_take_vertices_drops_other_elements_rows_with_their_properties() -> None:
    cloud = read_ply(DATA / "double_le.ply")  # faces [0 1 2], [0 1 2 3], [1 3] + material
    kept = cloud.take_vertices(np.array([0, 1, 3]))
    # [0 1 2] -> [0 1] dropped; the quad -> [0 1 2]; [1 3] lost nothing: kept as [1 2].
    assert lists(kept, "face") == [[0, 1, 2], [1, 2]]
    assert kept.element("face").property("material").values.tolist() == [2, 3]  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("indices", "error", "match"),
    [
        (np.array([0, 5]), IndexError, r"must lie in \[0, 5\)"),
        (np.array([-1]), IndexError, "must lie in"),
        (np.array([1, 1]), ValueError, "must not repeat"),
        (np.array([[0, 1]]), ValueError, "1-D integer array"),
        (np.array([0.0, 1.0]), ValueError, "1-D integer array"),
    ],
)
def test_take_vertices_rejects_bad_indices(
    indices: npt.NDArray[Any], error: type[Exception], match: str
) -> None:
    with pytest.raises(error, match=match):
        read_ply(DATA / "golden_ascii.ply").take_vertices(indices)


def test_with_points_keeps_coordinate_dtypes() -> None:
    single = read_ply(DATA / "golden_ascii.ply")
    new = single.points() + 1.0 / 3.0
    moved = single.with_points(new)
    assert moved.vertex_property("x").dtype == np.float32
    np.testing.assert_array_equal(moved.vertex_property("x"), new[:, 0].astype(np.float32))
    assert moved.vertex_property_names == single.vertex_property_names
    assert b"property float x\n" in ply_bytes(moved)
    np.testing.assert_array_equal(moved.vertex_property("red"), single.vertex_property("red"))
    assert single.points()[0, 0] == 0.0  # the original is unchanged
    double = read_ply(DATA / "double_le.ply")
    exact = double.points() * np.pi
    assert double.with_points(exact).vertex_property("y").dtype == np.float64
    np.testing.assert_array_equal(double.with_points(exact).points(), exact)
    with pytest.raises(ValueError, match=r"shape \(5, 3\)"):
        single.with_points(np.zeros((4, 3)))


def test_with_vertex_properties_maps_dtypes_and_keeps_order() -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    n = cloud.vertex_count
    out = cloud.with_vertex_properties(
        {
            "label": np.ones(n, np.uint8),
            "source_index": np.arange(n, dtype=np.int64),
            "segment": np.arange(n, dtype=np.int32),
            "nx": np.zeros(n, np.float32),
            "removed": np.zeros(n, np.bool_),
            "red": np.full(n, 7, np.uint8),  # replaced in place
            "quality": np.zeros(n, np.float32),  # replaced, new type
        }
    )
    names = (*cloud.vertex_property_names, "label", "source_index", "segment", "nx", "removed")
    assert out.vertex_property_names == names
    data = ply_bytes(out).decode("ascii")
    for line in (
        "property uchar label", "property int source_index", "property int segment",
        "property float nx", "property uchar removed", "property uchar red",
        "property float quality",
    ):  # fmt: skip
        assert line + "\n" in data
    again = read_ply(ply_bytes(out, encoding="binary_big_endian"))
    assert again.vertex_property("source_index").tolist() == list(range(n))
    assert again.vertex_property("red").tolist() == [7] * n
    assert again.vertex_property("removed").dtype == np.uint8


@pytest.mark.parametrize(
    ("props", "error", "match"),
    [
        ({"a": np.zeros(4)}, ValueError, r"shape \(5,\)"),
        ({"a b": np.zeros(5)}, ValueError, "one printable token"),
        ({"a": np.zeros(5, np.complex128)}, TypeError, "has no PLY type"),
        ({"a": np.full(5, 2**40)}, ValueError, "do not fit"),
    ],
)
def test_with_vertex_properties_rejects(
    props: dict[str, npt.NDArray[Any]], error: type[Exception], match: str
) -> None:
    with pytest.raises(error, match=match):
        read_ply(DATA / "golden_ascii.ply").with_vertex_properties(props)


def test_clouds_are_immutable() -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    red = cloud.vertex_property("red")
    red[:] = 0  # a copy
    assert cloud.vertex_property("red")[0] == 255
    prop = cloud.element("vertex").property("red")
    assert prop is not None
    with pytest.raises(ValueError, match="read-only"):
        prop.values[0] = 1


def test_property_lookup_errors() -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    with pytest.raises(KeyError, match="no vertex property 'nope'"):
        cloud.vertex_property("nope")
    with pytest.raises(KeyError, match="no element 'edge'"):
        cloud.element("edge")


def test_write_rejects_a_list_longer_than_its_count_type() -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    long = ListProperty("vertex_indices", "uchar", "int", np.array([300]), np.zeros(300, np.int32))
    bad = PlyCloud("ascii", (), (), (cloud.element("vertex"), PlyElement("face", 1, (long,))))
    with pytest.raises(PlyFormatError, match="a list of 300 entries does not fit") as info:
        ply_bytes(bad, encoding="binary_little_endian")
    assert (info.value.element, info.value.row, info.value.prop) == ("face", 0, "vertex_indices")


# ---------------------------------------------------------------------------- malformed input

XYZ = "property float x\nproperty float y\nproperty float z\n"
V2 = "element vertex 2\n" + XYZ
FACE = "element face 1\nproperty list uchar int vertex_indices\n"
FACE2 = "element face 2\nproperty list {} int vertex_indices\n"
BODY = "0 0 0\n1 1 1\n"
LE_VERTS = np.arange(6, dtype="<f4").tobytes()  # two rows of float x y z


def _ascii(header: str, body: str = "") -> bytes:
    return f"ply\nformat ascii 1.0\n{header}end_header\n{body}".encode()


def _bin(fmt: str, header: str, body: bytes) -> bytes:
    return f"ply\nformat {fmt} 1.0\n{header}end_header\n".encode() + body


def _case(name: str, data: bytes, match: str, **fields: object) -> Any:
    return pytest.param(data, match, fields, id=name)


MALFORMED = [
    _case("bad magic", b"PLY\nformat ascii 1.0\n", "not a PLY file", line=1),
    _case("empty", b"", "not a PLY file", line=1),
    _case("magic only", b"ply", "no 'end_header' line"),
    _case("stray CR", b"ply\nformat ascii 1.0\ncomment a\rb\n", "stray carriage return", line=3),
    _case("not text", b"ply\nformat ascii 1.0\ncomment \xff\n", "not UTF-8 text", line=3),
    _case("format fields", b"ply\nformat ascii\nend_header\n", "malformed 'format' line", line=2),
    _case("format name", b"ply\nformat binary 1.0\n", "unknown format 'binary'", line=2),
    _case("version", b"ply\nformat ascii 2.0\n", r"unsupported PLY version '2.0'", line=2),
    _case("two formats", _ascii(V2 + "format ascii 1.0\n"), "duplicate 'format'", line=7),
    _case("no format", b"ply\n" + V2.encode() + b"end_header\n", "no 'format' line", line=6),
    _case(
        "unknown type", _ascii("element vertex 1\nproperty flot x\n"),
        "unknown property type 'flot'", line=4, element="vertex", prop="x",
    ),
    _case(
        "float count", _ascii(V2 + FACE.replace("uchar", "float")),
        "count type must be an integer type, got 'float'", line=8, prop="vertex_indices",
    ),
    _case("element fields", _ascii("element vertex\n"), "malformed 'element' line", line=3),
    _case(
        "element count", _ascii("element vertex -3\n"),
        "must be a non-negative integer, got '-3'", line=3, element="vertex",
    ),
    _case(
        "property fields", _ascii(V2 + "property float\n"),
        "malformed 'property' line", line=7, element="vertex",
    ),
    _case("list fields", _ascii(V2 + "property list uchar int\n"), "malformed 'property'", line=7),
    _case("orphan property", _ascii(XYZ), "'property' line before any 'element'", line=3),
    _case("dup property", _ascii(V2 + XYZ), "duplicate property 'x'", line=7, prop="x"),
    _case("dup element", _ascii(V2 + V2), "duplicate element 'vertex'", line=7),
    _case("keyword", _ascii(V2 + "elephant 2\n"), "unknown header keyword 'elephant'", line=7),
    _case("no end_header", b"ply\nformat ascii 1.0\n" + V2.encode(), "no 'end_header' line"),
    _case("no end_header, body", (f"ply\nformat ascii 1.0\n{V2}{BODY}").encode(), "no 'end_he"),
    _case("no vertex", _ascii("element point 0\n" + XYZ), "declares no 'vertex' element"),
    _case(
        "no z", _ascii("element vertex 1\nproperty float x\nproperty float y\n", "0 0\n"),
        "the vertex element has no 'z' property", element="vertex", prop="z", line=3,
    ),
    _case(
        "list x", _ascii("element vertex 1\nproperty list uchar float x\n" + XYZ[17:]),
        "vertex property 'x' is a list", element="vertex", prop="x", line=4,
    ),
    _case(
        "truncated", _ascii(V2, "0 0 0\n"),
        "truncated body: element 'vertex' declares 2 rows, the file has 1",
        element="vertex", row=1, line=9,
    ),
    _case(
        "truncated face", _ascii(V2 + FACE, BODY), "element 'face' declares 1 rows, the file has 0",
        element="face", row=0, line=12,
    ),
    _case(
        "short line", _ascii(V2, "0 0 0\n1 1\n"), r"too few values on the line \(2\): no 'z'",
        element="vertex", row=1, line=9, prop="z",
    ),
    _case(
        "long line", _ascii(V2, "0 0 0 0\n1 1 1\n"),
        r"too many values on the line \(4; the row has 3\)", element="vertex", row=0, line=8,
    ),
    _case("extra rows", _ascii(V2, BODY + "\n2 2 2\n"), "extra data after the last el", line=11),
    _case(
        "non-numeric", _ascii(V2, "0 0 0\n1 abc 1\n"), "non-numeric value 'abc'",
        line=9, element="vertex", row=1,
    ),
    _case("underscore", _ascii(V2, "0 0 0\n1 1_0 1\n"), "non-numeric value '1_0'", line=9),
    _case(  # cut off inside a number: said as a truncation (was "non-numeric value '-'")
        "cut in a value", _ascii(V2, "0 0 0\n1 1 -"),
        "truncated body: the file ends inside a value '-'", line=9, element="vertex", row=1,
    ),
    _case(
        "count past line", _ascii(V2 + FACE, BODY + "4 0 1 0\n"),
        r"list count 4 runs past the end of the line \(4 values\)",
        element="face", row=0, line=12, prop="vertex_indices",
    ),
    _case(
        "negative count", _ascii(V2 + FACE, BODY + "-1\n"), "negative list count -1",
        element="face", row=0, prop="vertex_indices",
    ),
    _case(
        "fractional count", _ascii(V2 + FACE, BODY + "2.5 0 1\n"),
        r"bad list count: value 2.5 is not an integer \(uchar\)", line=12,
    ),
    _case(
        "count range", _ascii(V2 + FACE, BODY + "256 0\n"),
        r"value 256 out of range for uchar \[0, 255\]", line=12,
    ),
    _case(
        "index range", _ascii(V2 + FACE, BODY + "3 0 1 3000000000\n"),
        "value 3000000000 out of range for int", line=12, row=0, prop="vertex_indices",
    ),
    _case(
        "uchar range", _ascii(V2 + "property uchar red\n", "0 0 0 255\n1 1 1 256\n"),
        "value 256 out of range for uchar", line=10, row=1, prop="red",
    ),
    _case(
        "int fraction", _ascii(V2 + "property int s\n", "0 0 0 1.5\n1 1 1 1\n"),
        r"value 1.5 is not an integer \(int\)", line=9, row=0, prop="s",
    ),
    _case(
        "int nan", _ascii(V2 + "property int s\n", "0 0 0 nan\n1 1 1 1\n"),
        "value nan is not an integer", line=9,
    ),
    _case(
        "float overflow", _ascii(V2, "0 0 1e39\n1 1 1\n"),
        r"value 1e\+39 out of range for float", line=8, prop="z",
    ),
    _case(
        "bin truncated", _bin("binary_little_endian", V2, LE_VERTS[:20]),
        "truncated body: element 'vertex' is incomplete",
        element="vertex", row=1, prop="z", offset=127,
    ),
    _case(
        "bin empty body", _bin("binary_big_endian", V2, b""), "element 'vertex' is incomplete",
        row=0, prop="x", offset=112,
    ),
    _case(
        "bin trailing", _bin("binary_little_endian", V2, LE_VERTS + b"\n\0\0"),
        "3 bytes of extra data after the last element", offset=139,
    ),
    _case(
        "bin count past", _bin("binary_little_endian", V2 + FACE, LE_VERTS + b"\xc8" + bytes(12)),
        "list count 200 runs past the end of the data",
        element="face", row=0, prop="vertex_indices", offset=193,
    ),
    _case(
        "bin negative",
        _bin("binary_big_endian", V2 + FACE2.format("char"), LE_VERTS + b"\1\0\0\0\0\xfe"),
        "negative list count -2", element="face", row=1, offset=194,
    ),
    _case(
        "bin face short",
        _bin("binary_little_endian", V2 + FACE2.format("uchar"), LE_VERTS + b"\1\0\0\0\0"),
        "element 'face' is incomplete", element="face", row=1, prop="vertex_indices", offset=198,
    ),
]  # fmt: skip


@pytest.mark.parametrize(("data", "match", "fields"), MALFORMED)
def test_malformed_input_raises_ply_format_error(
    data: bytes, match: str, fields: dict[str, object]
) -> None:
    with pytest.raises(PlyFormatError, match=match) as info:
        read_ply(data)
    for name, value in fields.items():
        assert getattr(info.value, name) == value, (name, str(info.value))


def test_error_message_names_the_place() -> None:
    with pytest.raises(PlyFormatError) as info:
        read_ply(_ascii(V2, "0 0 0\n1 abc 1\n"))
    assert str(info.value) == "non-numeric value 'abc' (line 9, element 'vertex', row 1)"


@settings(derandomize=True, max_examples=50, deadline=None)
@given(
    name=st.sampled_from(GOLDEN),
    encoding=st.sampled_from(ENCODINGS),
    cut=st.floats(0.0, 1.0),
    flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=3),
)
def test_damaged_files_raise_only_ply_format_error(
    name: str, encoding: Encoding, cut: float, flips: list[tuple[float, int]]
) -> None:
    """Truncated or corrupted files either read or raise PlyFormatError, never anything else."""
    data = bytearray(ply_bytes(read_ply(DATA / name), encoding=encoding))
    for where, byte in flips:
        data[int(where * (len(data) - 1))] = byte
    damaged = bytes(data[: max(1, int(cut * len(data)))]) if cut < 1.0 else bytes(data)
    with contextlib.suppress(PlyFormatError):
        read_ply(damaged)


# ------------------------------------------------------------------- property: random clouds

_TYPES = ("char", "uchar", "short", "ushort", "int", "uint", "float", "double")


@st.composite
def _values(draw: st.DrawFn, type_name: str, size: int) -> npt.NDArray[Any]:
    return draw(hnp.arrays(_plyparse.dtype_of(type_name), size))


@st.composite
def _lists(draw: st.DrawFn, name: str, rows: int, n_vertices: int) -> ListProperty:
    count_type = draw(st.sampled_from(("uchar", "char", "ushort", "int", "uint32")))
    counts = np.array(draw(st.lists(st.integers(0, 5), min_size=rows, max_size=rows)), np.int64)
    if name in INDEX_NAMES:
        # mostly valid vertex indices, some pointing at no vertex (-1, n, n + 1)
        within = st.integers(-1, n_vertices + 1)
        flat = draw(hnp.arrays(np.int32, int(counts.sum()), elements=within))
        return ListProperty(name, count_type, "int", counts, flat)
    type_name = draw(st.sampled_from(_TYPES))
    return ListProperty(
        name, count_type, type_name, counts, draw(_values(type_name, int(counts.sum())))
    )


INDEX_NAMES = ("vertex_indices", "vertex_index")


@st.composite
def clouds(draw: st.DrawFn) -> PlyCloud:
    """Random small clouds: random scalar vertex properties, maybe another element (before or
    after the vertices) mixing scalar and list columns of every type."""
    n = draw(st.integers(0, 12))
    xyz_type = draw(st.sampled_from(("float", "double")))
    props: list[ScalarProperty] = []
    names = ["x", "y", "z", *draw(st.lists(st.sampled_from("abcdefg"), unique=True, max_size=3))]
    for name in names:
        type_name = xyz_type if name in "xyz" else draw(st.sampled_from(_TYPES))
        props.append(ScalarProperty(name, type_name, draw(_values(type_name, n))))
    elements = [PlyElement("vertex", n, tuple(props))]
    if draw(st.booleans()):
        rows = draw(st.integers(0, 6))
        columns: list[ScalarProperty | ListProperty] = []
        kinds = ["vertex_indices", "texcoord", "tag", "uv"]
        for name in draw(st.lists(st.sampled_from(kinds), unique=True, min_size=1, max_size=3)):
            if name in ("tag", "uv"):
                type_name = draw(st.sampled_from(_TYPES))
                columns.append(ScalarProperty(name, type_name, draw(_values(type_name, rows))))
            else:
                columns.append(draw(_lists(name, rows, n)))
        other = PlyElement(draw(st.sampled_from(("face", "range_grid"))), rows, tuple(columns))
        elements.insert(draw(st.integers(0, 1)), other)
    comments = tuple(
        draw(st.lists(st.sampled_from(["", "a comment", "ünïcode  text "]), max_size=2))
    )
    return PlyCloud(draw(st.sampled_from(ENCODINGS)), comments, ("k v",), tuple(elements))


@settings(derandomize=True, max_examples=50, deadline=None)
@given(cloud=clouds(), encoding=st.sampled_from(ENCODINGS))
def test_random_clouds_round_trip(cloud: PlyCloud, encoding: Encoding) -> None:
    again = read_ply(ply_bytes(cloud, encoding=encoding))
    assert again.encoding == encoding
    assert_same_cloud(cloud, again)


@settings(derandomize=True, max_examples=50, deadline=None)
@given(cloud=clouds(), data=st.data())
def test_take_vertices_matches_a_row_by_row_rule(cloud: PlyCloud, data: st.DataObject) -> None:
    """Re-indexing equals the documented rule applied row by row in plain Python."""
    n = cloud.vertex_count
    keep = data.draw(st.permutations(range(n)).flatmap(lambda p: st.just(p[: len(p) // 2])))
    kept = cloud.take_vertices(np.array(keep, dtype=np.int64))
    new_of_old = {old: new for new, old in enumerate(keep)}
    for before in cloud.elements:
        if before.name == "vertex":
            continue
        after = kept.element(before.name)
        index_props = [p for p in before.properties if p.name in INDEX_NAMES]
        expected_rows: list[list[list[int]]] = []
        for row in range(before.count):
            cells = [lists(cloud, before.name, p.name)[row] for p in index_props]
            new = [[new_of_old[v] for v in c if v in new_of_old] for c in cells]
            lost = any(len(a) < len(b) and len(a) < 3 for a, b in zip(new, cells, strict=True))
            if before.name == "range_grid" or not lost:
                expected_rows.append(new)
        assert after.count == len(expected_rows)
        for j, p in enumerate(index_props):
            assert lists(kept, after.name, p.name) == [r[j] for r in expected_rows]


# -------------------------------------------------------------------------------- real scans


def _scan(path: Path) -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared scan data not found at {SHARED}")
    return path


def _header_count(path: Path, element: str) -> int:
    head = path.read_bytes()[:4096].split(b"end_header")[0].decode()
    return int(
        next(ln.split()[2] for ln in head.splitlines() if ln.startswith(f"element {element} "))
    )


@pytest.mark.parametrize("name", ["bun000", "bun045", "bun090", "chin", "ear_back", "top2"])
def test_raw_bunny_scans(name: str) -> None:
    path = _scan(RAW / f"{name}.ply")
    cloud = read_ply(path)
    assert cloud.vertex_count == _header_count(path, "vertex")
    if name == "bun000":
        assert cloud.vertex_count == 40_256
    assert cloud.obj_info[:2] == ("is_cyberware_data 1", "is_mesh 0")
    grid = cloud.element("range_grid").property("vertex_indices")
    assert isinstance(grid, ListProperty)
    assert cloud.element("range_grid").count == 512 * 400
    assert set(np.unique(grid.counts).tolist()) <= {0, 1}
    assert np.count_nonzero(grid.counts) == cloud.vertex_count
    assert grid.values.min() >= 0
    assert grid.values.max() < cloud.vertex_count


def test_raw_scan_survives_binary_and_take_vertices() -> None:
    cloud = read_ply(_scan(RAW / "bun000.ply"))
    again = read_ply(ply_bytes(cloud, encoding="binary_big_endian"))
    assert_same_cloud(cloud, again)
    keep = np.flatnonzero(cloud.points()[:, 2] > np.median(cloud.points()[:, 2]))[::-1].copy()
    kept = cloud.take_vertices(keep)
    grid = kept.element("range_grid").property("vertex_indices")
    assert isinstance(grid, ListProperty)
    assert grid.counts.size == 512 * 400
    assert np.count_nonzero(grid.counts) == keep.size
    np.testing.assert_array_equal(np.sort(grid.values), np.arange(keep.size))
    # the cell of new vertex i is the cell that held old vertex keep[i]
    old = cloud.element("range_grid").property("vertex_indices")
    assert isinstance(old, ListProperty)
    old_cell = np.repeat(np.arange(old.counts.size), old.counts)[np.argsort(old.values)]
    new_cell = np.repeat(np.arange(grid.counts.size), grid.counts)[np.argsort(grid.values)]
    np.testing.assert_array_equal(new_cell, old_cell[keep])


def test_bunny_reconstruction_faces() -> None:
    cloud = read_ply(_scan(SCANS / "stanford_bunny" / "reconstruction" / "bun_zipper.ply"))
    assert cloud.vertex_count == 35_947
    assert cloud.vertex_property_names == ("x", "y", "z", "confidence", "intensity")
    faces = cloud.element("face").property("vertex_indices")
    assert isinstance(faces, ListProperty)
    assert faces.counts.size == 69_451
    assert np.all(faces.counts == 3)
    assert faces.values.max() < cloud.vertex_count
    assert_same_cloud(read_ply(ply_bytes(cloud, encoding="binary_little_endian")), cloud)


def test_mug_scene_binary_with_nan() -> None:
    cloud = read_ply(_scan(SCANS / "pcl_scenes" / "table_scene_mug_stereo_textured.ply"))
    assert cloud.encoding == "binary_little_endian"
    assert cloud.vertex_count == 307_200
    assert cloud.vertex_property_names == ("x", "y", "z", "red", "green", "blue")
    assert cloud.vertex_property("x").dtype == np.float32
    assert cloud.vertex_property("red").dtype == np.uint8
    assert np.count_nonzero(np.isnan(cloud.vertex_property("x"))) == 97_920
