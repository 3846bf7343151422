"""Tests of what PLY properties mean to scanclean: vertex references of other elements
(faces, edges), property-name synonyms, and the properties denoise_cloud adds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from scanclean.core.errors import ParameterError, PlyFormatError
from scanclean.core.params import DenoiseParams
from scanclean.core.pipeline import Label, denoise_cloud
from scanclean.core.plyio import (
    ListProperty,
    PlyCloud,
    PlyElement,
    ScalarProperty,
    ply_bytes,
    read_ply,
)
from scanclean.core.synthetic import make_scan

EDGES = b"""ply
format ascii 1.0
element vertex 5
property float x
property float y
property float z
element edge 6
property int vertex1
property int vertex2
property uchar red
element face 1
property list uchar int vertex_indices
end_header
0 0 0
1 0 0
1 1 0
0 1 0
0 0 1
0 1 10
1 2 11
2 3 12
3 0 13
0 4 14
4 7 15
3 0 1 2
"""


def _edges(cloud: PlyCloud) -> list[tuple[int, int, int]]:
    e = cloud.element("edge")
    columns = [p.values.tolist() for p in e.properties]
    return list(zip(*columns, strict=True))


# ------------------------------------------------------------------------- vertex references


def test_edges_are_renumbered_and_lose_rows_whose_vertex_is_gone() -> None:
    cloud = read_ply(EDGES)
    kept = cloud.take_vertices(np.array([4, 2, 3, 0]))  # vertex 1 deleted
    # (0 1) and (1 2) lose vertex 1; (4 7) never had a vertex 7; the rest are renumbered.
    assert _edges(kept) == [(1, 2, 12), (2, 3, 13), (3, 0, 14)]
    for encoding in ("ascii", "binary_little_endian", "binary_big_endian"):
        again = read_ply(ply_bytes(kept, encoding=encoding))  # type: ignore[arg-type]
        assert _edges(again) == _edges(kept)
        assert again.element("edge").property("vertex1").type_name == "int"  # type: ignore[union-attr]


@settings(derandomize=True, max_examples=60, deadline=None)
@given(
    n=st.integers(1, 8),
    ends=st.lists(st.tuples(st.integers(-1, 9), st.integers(-1, 9)), max_size=10),
    data=st.data(),
)
def test_scalar_vertex_references_follow_the_row_rule(
    n: int, ends: list[tuple[int, int]], data: st.DataObject
) -> None:
    """An edge survives iff both its vertices are kept; then it names their new indices."""
    xyz = tuple(ScalarProperty(a, "float", np.zeros(n, np.float32)) for a in "xyz")
    pairs = np.array(ends, np.int32).reshape(-1, 2)
    edge = PlyElement(
        "edge",
        len(pairs),
        (ScalarProperty("vertex1", "int", pairs[:, 0].copy()),
         ScalarProperty("vertex2", "int", pairs[:, 1].copy())),
    )  # fmt: skip
    cloud = PlyCloud("ascii", (), (), (PlyElement("vertex", n, xyz), edge))
    keep = data.draw(st.permutations(range(n)).flatmap(lambda p: st.just(p[: len(p) // 2 + 1])))
    new = {old: i for i, old in enumerate(keep)}
    expected = [(new[a], new[b]) for a, b in ends if a in new and b in new]
    assert [e[:2] for e in _edges(cloud.take_vertices(np.array(keep)))] == expected


def test_faces_and_edges_in_one_file() -> None:
    kept = read_ply(EDGES).take_vertices(np.array([0, 2, 1]))  # vertices 3, 4 deleted
    assert _edges(kept) == [(0, 2, 10), (2, 1, 11)]
    faces = kept.element("face").property("vertex_indices")
    assert faces is not None
    assert faces.values.tolist() == [0, 2, 1]


@pytest.mark.parametrize("removed", ["drop", "keep"])
def test_a_face_past_the_last_vertex_is_not_written(scan: np.ndarray, removed: str) -> None:
    # Dropped with the removed points, it was written as read when they were kept: an
    # invalid file (a face naming vertex 10,000 of 1,575).
    n = len(scan)
    xyz = tuple(ScalarProperty(a, "float", scan[:, i].astype(np.float32)) for i, a in
                enumerate("xyz"))  # fmt: skip
    corners = np.array([0, 1, 2, 0, 1, 10_000], np.int32)
    faces = ListProperty("vertex_indices", "uchar", "int", np.array([3, 3]), corners)
    cloud = PlyCloud("ascii", (), (), (PlyElement("vertex", n, xyz),
                                       PlyElement("face", 2, (faces,))))  # fmt: skip
    params = DenoiseParams.model_validate({"output": {"removed": removed}})
    out, _ = denoise_cloud(cloud, params)
    written = out.element("face").property("vertex_indices")
    assert written is not None
    assert written.values.max(initial=-1) < out.vertex_count
    assert len(written.counts) <= 1


# ------------------------------------------------------------------------------- synonyms


def _renamed(data: bytes, old: bytes, new: bytes) -> bytes:
    head, body = data.split(b"end_header\n")
    return head.replace(old, new) + b"end_header\n" + body


def test_upper_case_coordinates_are_read() -> None:
    data = _renamed(
        EDGES,
        b"float x\nproperty float y\nproperty float z",
        b"float X\nproperty float Y\nproperty float Z",
    )
    cloud = read_ply(data)
    assert cloud.position_names == ("X", "Y", "Z")
    np.testing.assert_array_equal(cloud.points(), read_ply(EDGES).points())
    moved = cloud.with_points(cloud.points() + 1)
    assert moved.vertex_property_names == ("X", "Y", "Z")
    np.testing.assert_array_equal(moved.vertex_property("Z"), [1, 1, 1, 1, 2])


def test_a_cloud_without_coordinates_is_still_refused() -> None:
    with pytest.raises(PlyFormatError, match="no 'z' property"):
        read_ply(_renamed(EDGES, b"float z", b"float Z"))  # x y Z mixes two spellings


@pytest.mark.parametrize(
    ("spelling", "role"),
    [
        (("nx", "ny", "nz"), "normal"),
        (("normal_x", "normal_y", "normal_z"), "normal"),
        (("NX", "NY", "NZ"), "normal"),
        (("red", "green", "blue"), "color"),
        (("diffuse_red", "diffuse_green", "diffuse_blue"), "color"),
    ],
)
def test_normal_and_colour_synonyms(spelling: tuple[str, str, str], role: str) -> None:
    base = PlyCloud.from_points(np.eye(3))
    values = {name: np.arange(3, dtype=np.uint8) + j for j, name in enumerate(spelling)}
    cloud = base.with_vertex_properties(values)
    if role == "normal":
        assert cloud.normal_names == spelling
        assert cloud.color_names is None
        got = cloud.normals()
    else:
        assert cloud.color_names == spelling
        assert cloud.normal_names is None
        got = cloud.colors()
    assert got is not None
    np.testing.assert_array_equal(got, np.stack(list(values.values()), axis=1))
    assert base.normals() is None


# --------------------------------------------------------------------- added properties


@pytest.fixture(scope="module")
def scan() -> np.ndarray:
    rng = np.random.default_rng(7)
    return make_scan("sphere", 1500, noise=0.005, outliers=0.05, rng=rng).points


def _input(points: np.ndarray, **props: np.ndarray) -> PlyCloud:
    return PlyCloud.from_points(points).with_vertex_properties(props)


def test_added_properties_default_to_cloudcompare_scalar_fields(scan: np.ndarray) -> None:
    out, r = denoise_cloud(_input(scan))
    assert out.vertex_property_names == (
        "x", "y", "z", "scalar_label", "scalar_reason", "scalar_source_index", "scalar_segment",
        "nx", "ny", "nz",
    )  # fmt: skip
    assert r.output_names == {
        "label": ("scalar_label",), "reason": ("scalar_reason",),
        "source_index": ("scalar_source_index",),
        "segment": ("scalar_segment",), "normals": ("nx", "ny", "nz"),
    }  # fmt: skip
    np.testing.assert_array_equal(out.vertex_property("scalar_source_index"), r.source_index)


def test_input_properties_of_the_same_name_are_kept_and_ours_renamed(scan: np.ndarray) -> None:
    n = len(scan)
    mine = {
        "scalar_label": np.full(n, 9, np.uint8),
        "scalar_label_1": np.full(n, 8, np.uint8),
        "scalar_segment": np.arange(n, dtype=np.int32),
        "nx": np.full(n, 0.5, np.float32),  # nx alone is not a normal triple
    }
    out, r = denoise_cloud(_input(scan, **mine))
    assert r.output_names["label"] == ("scalar_label_2",)
    assert r.output_names["segment"] == ("scalar_segment_1",)
    assert r.output_names["normals"] == ("nx_1", "ny_1", "nz_1")
    kept = r.source_index
    for name, values in mine.items():  # the input's own values, untouched
        np.testing.assert_array_equal(out.vertex_property(name), values[kept])
    np.testing.assert_array_equal(out.vertex_property("scalar_label_2"), r.labels[kept])


def test_a_clash_can_be_an_error(scan: np.ndarray) -> None:
    params = DenoiseParams.model_validate({"output": {"label_name": "label", "on_clash": "error"}})
    cloud = _input(scan, label=np.zeros(len(scan), np.uint8))
    with pytest.raises(ParameterError, match="already has a vertex property 'label'") as info:
        denoise_cloud(cloud, params)
    assert info.value.field == "output.label_name"
    # Two added properties named alike are refused with the parameters (a job, when it is
    # submitted); the default normal names meet another only on a scan without normals.
    with pytest.raises(ValidationError, match="distinct names; \\['scalar_label'\\] named twice"):
        DenoiseParams.model_validate({"output": {"segment_name": "scalar_label"}})
    with pytest.raises(ValidationError, match="distinct names"):
        DenoiseParams.model_validate({"output": {"normal_names": ["a", "b", "a"]}})
    meets_normals = DenoiseParams.model_validate({"output": {"label_name": "nx"}})
    with pytest.raises(ParameterError, match="distinct names"):
        denoise_cloud(_input(scan), meets_normals)


def test_normals_go_into_the_inputs_own_normal_properties(scan: np.ndarray) -> None:
    n = len(scan)
    own = {f"normal_{a}": np.zeros(n) for a in "xyz"}  # double, named normal_x ...
    params = DenoiseParams.model_validate({"output": {"removed": "keep"}})
    out, r = denoise_cloud(_input(scan, **own), params)
    names = out.vertex_property_names
    assert "nx" not in names
    assert r.output_names["normals"] == ("normal_x", "normal_y", "normal_z")
    normals = out.normals()
    assert normals is not None
    assert out.vertex_property("normal_x").dtype == np.float64
    kept = r.labels == Label.KEPT
    np.testing.assert_allclose(np.linalg.norm(normals[kept], axis=1), 1.0, rtol=1e-6)
    np.testing.assert_array_equal(normals[~kept], 0.0)


def test_custom_names(scan: np.ndarray) -> None:
    params = DenoiseParams.model_validate(
        {"output": {"label_name": "cls", "normal_names": ["n0", "n1", "n2"], "segments": False}}
    )
    out, r = denoise_cloud(_input(scan), params)
    assert out.vertex_property_names[3:] == (
        "cls", "scalar_reason", "scalar_source_index", "n0", "n1", "n2",
    )  # fmt: skip
    assert "segment" not in r.output_names


# ------------------------------------------------------------------------- triangle strips


def _strip_triangles(rows: list[list[int]]) -> set[tuple[int, int, int]]:
    """Every non-degenerate triangle of the strips, in its winding (rotated to start low)."""
    out = set()
    for row in rows:
        strip: list[int] = []
        for v in [*row, -1]:
            if v >= 0:
                strip.append(v)
                continue
            for t in range(len(strip) - 2):
                a, b, c = strip[t : t + 3]
                if len({a, b, c}) == 3:
                    tri = (a, b, c) if t % 2 == 0 else (b, a, c)
                    k = tri.index(min(tri))
                    out.add(tri[k:] + tri[:k])  # type: ignore[arg-type]
            strip = []
    return out


def _strips_cloud(n: int, rows: list[list[int]]) -> PlyCloud:
    xyz = tuple(ScalarProperty(a, "float", np.zeros(n, np.float32)) for a in "xyz")
    flat = np.array([v for r in rows for v in r], np.int32)
    strips = ListProperty("vertex_indices", "int", "int", np.array([len(r) for r in rows]), flat)
    return PlyCloud("ascii", (), (), (PlyElement("vertex", n, xyz),
                                      PlyElement("tristrips", len(rows), (strips,))))  # fmt: skip


@settings(derandomize=True, max_examples=80, deadline=None)
@given(
    n=st.integers(3, 9),
    rows=st.lists(st.lists(st.integers(-1, 8), max_size=14), min_size=1, max_size=3),
    data=st.data(),
)
def test_strips_keep_exactly_the_surviving_triangles_with_their_winding(
    n: int, rows: list[list[int]], data: st.DataObject
) -> None:
    rows = [[v if v < n else -1 for v in r] for r in rows]
    cloud = _strips_cloud(n, rows)
    keep = data.draw(st.permutations(range(n)).flatmap(lambda p: st.just(p[: len(p) // 2 + 2])))
    kept = cloud.take_vertices(np.array(keep))
    new = {old: i for i, old in enumerate(keep)}
    expected = {
        tuple(new[v] for v in tri) for tri in _strip_triangles(rows) if all(v in new for v in tri)
    }
    expected = {t[t.index(min(t)) :] + t[: t.index(min(t))] for t in expected}  # type: ignore[misc]
    after = lists_of(kept, "tristrips")
    assert _strip_triangles(after) == expected
    # a row left without a strip is dropped; rows that were empty stay
    assert sum(1 for r in after if not r) == sum(1 for r in rows if not r)


def lists_of(cloud: PlyCloud, element: str) -> list[list[int]]:
    p = cloud.element(element).property("vertex_indices")
    assert isinstance(p, ListProperty)
    return [p.values[a:b].tolist() for a, b in zip(p.offsets[:-1], p.offsets[1:], strict=True)]


def test_a_strip_resumes_after_a_deleted_vertex_with_its_winding() -> None:
    cloud = _strips_cloud(7, [[0, 1, 2, 3, 4, 5, 6]])
    kept = cloud.take_vertices(np.array([0, 1, 3, 4, 5, 6]))  # vertex 2 deleted
    # 0 1 alone hold no triangle; 3 4 5 6 resumes at odd position 3: its first vertex repeats
    assert lists_of(kept, "tristrips") == [[2, 2, 3, 4, 5]]
    two = cloud.take_vertices(np.array([0, 1, 2, 3, 5, 6, 4]))  # none deleted: unchanged order
    assert _strip_triangles(lists_of(two, "tristrips")) == {
        tuple(int(v) for v in t) for t in _strip_triangles([[0, 1, 2, 3, 6, 4, 5]])
    }
