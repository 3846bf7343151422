"""Tests of core.plyio's bounded-memory paths: chunked decoding, mapped files, the streaming
writer, absurd counts, short error quotes and trailing bytes (memory itself: bench/io.py)."""

from __future__ import annotations

import io
import os
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scanclean.core import _plyascii, _plybinary
from scanclean.core._plyparse import parse_header, read_header
from scanclean.core.errors import PlyFormatError
from scanclean.core.plyio import (
    Encoding,
    ListProperty,
    PlyCloud,
    PlyElement,
    PlyWriter,
    ply_bytes,
    read_ply,
    write_ply,
)
from tests.core.test_plyio import (
    DATA,
    ENCODINGS,
    GOLDEN,
    MALFORMED,
    assert_same_cloud,
    clouds,
)

XYZ = "property float x\nproperty float y\nproperty float z\n"


def _ascii(header: str, body: str = "") -> bytes:
    return f"ply\nformat ascii 1.0\n{header}end_header\n{body}".encode()


def _bin(header: str, body: bytes, fmt: str = "binary_little_endian") -> bytes:
    return f"ply\nformat {fmt} 1.0\n{header}end_header\n".encode() + body


@pytest.fixture
def tiny_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunks of a few bytes, so every boundary case of the chunked decoders is hit."""
    monkeypatch.setattr(_plyascii, "CHUNK_BYTES", 7)
    monkeypatch.setattr(_plybinary, "CHUNK_BYTES", 5)


# ------------------------------------------------------------------------- chunked decoding


@pytest.mark.usefixtures("tiny_chunks")
@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("name", GOLDEN)
def test_tiny_chunks_decode_the_same(name: str, encoding: Encoding, tmp_path: Path) -> None:
    cloud = read_ply(DATA / name)
    data = ply_bytes(cloud, encoding=encoding)
    path = tmp_path / "c.ply"
    path.write_bytes(data)
    assert_same_cloud(read_ply(data), cloud)
    assert_same_cloud(read_ply(path), cloud)  # through the mapping


@pytest.mark.usefixtures("tiny_chunks")
@settings(derandomize=True, max_examples=40, deadline=None)
@given(cloud=clouds(), encoding=st.sampled_from(ENCODINGS))
def test_random_clouds_round_trip_in_tiny_chunks(cloud: PlyCloud, encoding: Encoding) -> None:
    assert_same_cloud(read_ply(ply_bytes(cloud, encoding=encoding)), cloud)


@pytest.mark.usefixtures("tiny_chunks")
def test_errors_name_the_same_place_across_chunks() -> None:
    body = "0 0 0\n1 1 1\n2 2 2\n3 abc 3\n"
    with pytest.raises(PlyFormatError, match="non-numeric value 'abc'") as info:
        read_ply(_ascii("element vertex 4\n" + XYZ, body))
    assert (info.value.line, info.value.element, info.value.row) == (11, "vertex", 3)
    with pytest.raises(PlyFormatError, match="too few values") as info:
        read_ply(_ascii("element vertex 4\n" + XYZ, "0 0 0\n1 1 1\n2 2 2\n3 3\n"))
    assert (info.value.line, info.value.row, info.value.prop) == (11, 3, "z")


def test_a_line_longer_than_a_chunk(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(_plyascii, "CHUNK_BYTES", 4)
    data = _ascii("element vertex 2\n" + XYZ, "0.000000001 0.5 1\n1 1 1.25")  # no final newline
    np.testing.assert_array_equal(
        read_ply(data).points(), np.array([[1e-9, 0.5, 1], [1, 1, 1.25]], np.float32)
    )


@settings(derandomize=True, max_examples=200, deadline=None)
@given(tokens=st.lists(st.text("0123456789+-.eEnaifNIty_x", min_size=1, max_size=8), max_size=6))
def test_fast_number_parser_agrees_with_python_float(tokens: list[str]) -> None:
    """The C fast path either gives Python's value for every token or names the first bad one."""
    chunk = (" ".join(tokens) + "\n").encode()
    values, bad = _plyascii._numbers(chunk, len(tokens))

    def number(token: str) -> float | None:
        try:
            return None if "_" in token else float(token)
        except ValueError:
            return None

    expected = [number(t) for t in tokens]
    first_bad = next((i for i, v in enumerate(expected) if v is None), -1)
    assert bad == first_bad
    if bad < 0:
        np.testing.assert_array_equal(values, np.array(expected, np.float64))


def test_ascii_doubles_are_correctly_rounded(rng: np.random.Generator) -> None:
    values = rng.normal(size=3000) * 10.0 ** rng.integers(-300, 300, 3000)
    text = "\n".join(f"{v!r} {v:.17g} {v:.6e}" for v in values.tolist())
    header = "element vertex 3000\nproperty double x\nproperty double y\nproperty double z\n"
    points = read_ply(_ascii(header, text)).points()
    np.testing.assert_array_equal(points[:, 0], values)
    np.testing.assert_array_equal(points[:, 1], values)
    np.testing.assert_array_equal(points[:, 2], [float(f"{v:.6e}") for v in values.tolist()])


@pytest.mark.parametrize("token", ["0x10", "1e5x", "1_0", "nan(1)", "--1", "1e"])
def test_ascii_refuses_what_python_float_refuses(token: str) -> None:
    with pytest.raises(PlyFormatError, match="non-numeric value") as info:
        read_ply(_ascii("element vertex 1\n" + XYZ, f"0 {token} 0\n"))
    assert (info.value.line, info.value.row) == (8, 0)


@pytest.mark.parametrize(("data", "match", "fields"), MALFORMED)
def test_malformed_files_read_from_a_path_raise_the_same_error(
    data: bytes, match: str, fields: dict[str, object], tmp_path: Path
) -> None:
    """The mapping is closed (or left to the traceback) without masking the format error."""
    path = tmp_path / "bad.ply"
    path.write_bytes(data)
    with pytest.raises(PlyFormatError, match=match) as info:
        read_ply(path)
    for name, value in fields.items():
        assert getattr(info.value, name) == value


def test_a_pipe_is_read_whole(tmp_path: Path) -> None:
    fifo = tmp_path / "scan.fifo"
    os.mkfifo(fifo)
    data = ply_bytes(read_ply(DATA / "double_le.ply"))
    writer = threading.Thread(target=fifo.write_bytes, args=(data,))
    writer.start()
    try:
        cloud = read_ply(fifo)
    finally:
        writer.join(timeout=10)
    assert_same_cloud(cloud, read_ply(data))


# ------------------------------------------------------------------------------- the header


def test_long_header_is_found_past_the_first_prefix(tmp_path: Path) -> None:
    comments = "".join(f"comment {'c' * 1000} end_header {i}\n" for i in range(300))
    data = _ascii(comments + "element vertex 1\n" + XYZ, "1 2 3\n")
    path = tmp_path / "long.ply"
    path.write_bytes(data)
    cloud = read_ply(path)
    assert len(cloud.comments) == 300
    assert cloud.points().tolist() == [[1, 2, 3]]
    assert read_header(data) == parse_header(data)


def test_header_of_many_elements() -> None:
    # Duplicate names are looked up in a set of the names so far: matching them against the
    # elements so far was quadratic (5 s for this header; bench/io.py --headers times it).
    n = 20_000
    others = "".join(f"element e{i} {i % 2}\nproperty uchar a\n" for i in range(n))
    data = _ascii("element vertex 1\n" + XYZ + others, "1 2 3\n" + "7\n" * (n // 2))
    header = parse_header(data)
    assert [e.name for e in header.elements] == ["vertex", *(f"e{i}" for i in range(n))]
    assert [e.count for e in header.elements[1:]] == [i % 2 for i in range(n)]
    assert {tuple(p.name for p in e.props) for e in header.elements[1:]} == {("a",)}
    assert header.elements[-1].line == 7 + 2 * (n - 1)  # after ply, format, vertex, x y z
    assert header.n_lines == 7 + 2 * n
    assert read_header(data) == header
    cloud = read_ply(data)
    assert cloud.points().tolist() == [[1, 2, 3]]
    assert [e.properties[0].values.tolist() for e in cloud.elements[-2:]] == [[], [7]]
    # A repeated name is still refused, however far from the first.
    with pytest.raises(PlyFormatError, match="duplicate element 'e0'") as info:
        parse_header(_ascii("element vertex 0\n" + XYZ + others + "element e0 0\n"))
    assert info.value.line == 7 + 2 * n


def test_header_of_many_properties() -> None:
    n = 20_000
    props = "".join(f"property uchar p{i}\n" for i in range(n))
    data = _ascii("element vertex 1\n" + XYZ + props, "1 2 3" + " 9" * n + "\n")
    header = parse_header(data)
    assert [p.name for p in header.elements[0].props] == ["x", "y", "z"] + [
        f"p{i}" for i in range(n)
    ]
    cloud = read_ply(data)
    assert cloud.vertex_property(f"p{n - 1}").tolist() == [9]
    with pytest.raises(PlyFormatError, match="duplicate property 'p0'") as info:
        parse_header(_ascii("element vertex 0\n" + XYZ + props + "property uchar p0\n"))
    assert (info.value.line, info.value.element, info.value.prop) == (7 + n, "vertex", "p0")


# --------------------------------------------------------------------------- absurd counts


@pytest.mark.parametrize(
    ("data", "match"),
    [
        pytest.param(
            _ascii("element vertex 1\n" + XYZ + "element nothing 1000000000000\n", "0 0 0\n"),
            "declares 1000000000000 rows of no properties",
            id="empty element, ascii",
        ),
        pytest.param(
            _bin("element vertex 1\n" + XYZ + "element nothing 1000000000000\n", bytes(12)),
            "declares 1000000000000 rows of no properties",
            id="empty element, binary",
        ),
        pytest.param(
            _ascii("element vertex 1000000000000\n" + XYZ, "0 0 0\n"),
            "body cannot hold them",
            id="vertex count, ascii",
        ),
        pytest.param(
            _bin("element vertex 1000000000000\n" + XYZ, bytes(12)),
            "truncated body: element 'vertex' is incomplete",
            id="vertex count, binary",
        ),
        pytest.param(
            _bin(
                "element vertex 1\n" + XYZ + "element face 100000000000\n"
                "property list uchar int vertex_indices\n",
                bytes(12) + b"\x03" + bytes(12),
            ),
            "element 'face' is incomplete",
            id="face count, binary",
        ),
    ],
)
def test_absurd_counts_are_format_errors(data: bytes, match: str) -> None:
    """Not a MemoryError: the count is checked against the file before allocating."""
    with pytest.raises(PlyFormatError, match=match):
        read_ply(data)


def test_the_count_bound_admits_the_tightest_ascii_body() -> None:
    """Rows of one character each, the last line without its newline: exactly at the bound."""
    header = "element vertex 0\n" + XYZ + "element tag 3\nproperty uchar t\n"
    cloud = read_ply(_ascii(header, "1\n2\n3"))
    assert cloud.element("tag").property("t").values.tolist() == [1, 2, 3]  # type: ignore[union-attr]
    with pytest.raises(PlyFormatError, match="body cannot hold them"):
        read_ply(_ascii(header.replace("tag 3", "tag 4"), "1\n2\n3"))


def test_a_large_empty_element_costs_nothing_to_reindex() -> None:
    data = _ascii("element vertex 2\n" + XYZ + "element nothing 30\n", "0 0 0\n1 1 1\n")
    kept = read_ply(data).take_vertices(np.array([1]))
    assert kept.element("nothing").count == 30
    assert read_ply(ply_bytes(kept)).element("nothing").count == 30


# ------------------------------------------------------------------------ short quotations


def test_error_messages_quote_a_short_prefix() -> None:
    junk = "j" * 100_000
    cases = [
        _ascii("element vertex 1\n" + XYZ, f"0 {junk} 0\n"),
        _ascii(f"{junk} 1\nelement vertex 1\n" + XYZ),
        _ascii(f"element vertex 1\nproperty {junk} x\n"),
        _ascii("element vertex 1\n" + XYZ + f"element {junk} 1\nproperty int a\n", "0 0 0\n"),
        _ascii("element vertex 1\n" + XYZ + f"property int {junk}\n", "0 0 0\n"),
        b"ply\nformat " + junk.encode() + b" 1.0\n",
    ]
    for data in cases:
        with pytest.raises(PlyFormatError) as info:
            read_ply(data)
        assert len(str(info.value)) < 200, str(info.value)[:300]
        assert "j" * 40 + "…" in str(info.value)


# --------------------------------------------------------------------- bytes after the body


@pytest.mark.parametrize("tail", [b"\n", b"\r\n", b" \t\n\n", b"\x0b\x0c"])
@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian"])
def test_trailing_whitespace_after_a_binary_body_is_accepted(tail: bytes, fmt: str) -> None:
    rows = np.arange(6, dtype=">f4" if "big" in fmt else "<f4").tobytes()
    cloud = read_ply(_bin("element vertex 2\n" + XYZ, rows + tail, fmt))
    assert cloud.points().tolist() == [[0, 1, 2], [3, 4, 5]]


@pytest.mark.parametrize("tail", [b"\n\0", b"x", b"\n\n1"])
def test_other_bytes_after_a_binary_body_are_refused(tail: bytes) -> None:
    rows = np.arange(6, dtype="<f4").tobytes()
    with pytest.raises(PlyFormatError, match=f"{len(tail)} bytes of extra data") as info:
        read_ply(_bin("element vertex 2\n" + XYZ, rows + tail))
    assert info.value.offset == len(_bin("element vertex 2\n" + XYZ, rows))


# ------------------------------------------------------------------------ streaming writer


def _layout(cloud: PlyCloud) -> PlyCloud:
    return cloud.take_vertices(np.zeros(0, np.int64))


def _vertex_rows(cloud: PlyCloud, rows: slice) -> PlyElement:
    return cloud.element("vertex").take(np.arange(cloud.vertex_count)[rows])


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_writer_tile_by_tile_equals_write_ply(encoding: Encoding, tmp_path: Path) -> None:
    cloud = read_ply(DATA / "range_grid_be.ply")  # vertices, then a range_grid raster
    n = cloud.vertex_count
    path = tmp_path / "tiles.ply"
    with PlyWriter(path, _layout(cloud), counts={"vertex": n}, encoding=encoding) as writer:
        for element in cloud.elements:
            if element.name == "vertex":
                for first in range(0, n, 2):
                    writer.write(_vertex_rows(cloud, slice(first, first + 2)))
            else:
                writer.write(element)
    assert path.read_bytes() == ply_bytes(cloud, encoding=encoding)


def test_writer_leaves_a_stream_open_and_checks_counts() -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    stream = io.BytesIO()
    writer = PlyWriter(stream, cloud)
    writer.write(_vertex_rows(cloud, slice(0, 5)))
    with pytest.raises(ValueError, match="rows of element 'vertex', expected 'face' next"):
        writer.write(_vertex_rows(cloud, slice(0, 1)))
    with pytest.raises(ValueError, match=r"incomplete PLY: element 'face' has 0 of 3 rows"):
        writer.close()
    assert not stream.closed


def test_writer_refuses_rows_that_do_not_fit_the_header() -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    writer = PlyWriter(io.BytesIO(), cloud, counts={"vertex": 2})
    with pytest.raises(ValueError, match="3 rows exceed the 2 still declared"):
        writer.write(_vertex_rows(cloud, slice(0, 3)))
    other = PlyCloud.from_points(np.zeros((2, 3))).element("vertex")
    with pytest.raises(ValueError, match="differ from the header's"):
        writer.write(other)
    with pytest.raises(ValueError, match="no element 'edge'"):
        PlyWriter(io.BytesIO(), cloud, counts={"edge": 1})
    with pytest.raises(ValueError, match="unknown PLY encoding"):
        PlyWriter(io.BytesIO(), cloud, encoding="binary")  # type: ignore[arg-type]


def test_writer_in_a_failing_with_block_only_closes(tmp_path: Path) -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    path = tmp_path / "partial.ply"
    stream = path.open("wb")

    def failing_run() -> None:
        with PlyWriter(stream, cloud) as writer:
            writer.write(_vertex_rows(cloud, slice(0, 2)))
            raise RuntimeError("tile failed")

    with pytest.raises(RuntimeError, match="tile failed"):  # not "incomplete PLY"
        failing_run()
    stream.close()
    assert path.read_bytes().startswith(b"ply\nformat ascii 1.0\n")


def test_write_ply_checks_list_counts_before_writing(tmp_path: Path) -> None:
    cloud = read_ply(DATA / "golden_ascii.ply")
    long = ListProperty("vertex_indices", "uchar", "int", np.array([300]), np.zeros(300, np.int32))
    bad = PlyCloud("ascii", (), (), (cloud.element("vertex"), PlyElement("face", 1, (long,))))
    path = tmp_path / "bad.ply"
    with pytest.raises(PlyFormatError, match="does not fit count type uchar"):
        write_ply(path, bad)
    assert not path.exists()


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_write_ply_in_chunks_is_the_same_file(
    encoding: Encoding, monkeypatch: pytest.MonkeyPatch
) -> None:
    from scanclean.core import _plywrite

    cloud = read_ply(DATA / "golden_ascii.ply")
    whole = ply_bytes(cloud, encoding=encoding)
    monkeypatch.setattr(_plywrite, "ROWS_PER_CHUNK", 2)
    assert ply_bytes(cloud, encoding=encoding) == whole
