"""``scanclean denoise`` on other formats: detection by content, output by extension or
``--format`` (an unknown extension is refused), the LAS noise class, unknown content, and
"everything removed" (exit 3)."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest

from scanclean.cli import EXIT_DATA, EXIT_EMPTY, EXIT_OK, EXIT_USAGE, main
from scanclean.core.formats import read_cloud
from scanclean.core.plyio import PlyCloud, write_ply
from scanclean.core.synthetic import make_scan


def _las(path: Path, rng: np.random.Generator) -> np.ndarray:
    points = make_scan("sphere", 3000, noise=0.01, outliers=0.05, rng=rng).points * 10
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = np.full(3, 1e-4), np.array([500.0, 0.0, 0.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0] + 500, points[:, 1], points[:, 2]
    las.classification = np.full(len(points), 2, dtype=np.uint8)
    las.write(str(path))
    return points


def test_las_in_laz_out_marks_the_removed_points_with_the_noise_class(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    # a LAS file named .dat: the content decides, not the extension
    _las(source := tmp_path / "scan.dat", rng)
    target = tmp_path / "clean.laz"
    code = main(["denoise", str(source), "-o", str(target), "--keep-removed", "-q",
                 "--noise-class", "18", "--json"])  # fmt: skip
    assert code == EXIT_OK, capsys.readouterr().err
    back = laspy.read(str(target))
    assert back.header.are_points_compressed
    classes = np.asarray(back.classification)
    assert set(np.unique(classes)) == {2, 18}
    assert back.header.point_format.id == 1  # the input's point format is kept
    np.testing.assert_allclose(back.header.offsets, [500.0, 0.0, 0.0])


def test_format_flag_overrides_the_extension(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    _las(source := tmp_path / "scan.las", rng)
    target = tmp_path / "clean.out"
    assert main(["denoise", str(source), "-o", str(target), "--format", "pcd", "-q"]) == EXIT_OK
    assert target.read_bytes().startswith(b"# .PCD")
    assert read_cloud(target).vertex_count > 2500


def test_an_extension_naming_no_format_is_a_usage_error(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    """`-o clean.obj` silently got the input's format, though the help says the extension
    picks it; without an extension the input's format is still what the user expects."""
    _las(source := tmp_path / "scan.las", rng)
    target = tmp_path / "clean.obj"
    assert main(["denoise", str(source), "-o", str(target), "-q"]) == EXIT_USAGE
    assert capsys.readouterr().err == (
        f"scanclean: error: {target}: no format has the extension '.obj'; known: .ply .las "
        ".laz .pcd .xyz .txt .csv .pts .asc (or choose one with --format)\n"
    )
    assert not target.exists()
    bare = tmp_path / "clean"
    assert main(["denoise", str(source), "-o", str(bare), "-q"]) == EXIT_OK
    assert bare.read_bytes().startswith(b"LASF")


def test_info_names_a_las_files_format(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    """Not the PLY encoding its cloud would be written in ("binary_little_endian 1.0")."""
    _las(tmp_path / "site.las", rng)
    assert main(["info", str(tmp_path / "site.las")]) == EXIT_OK
    assert capsys.readouterr().out.splitlines()[1] == "format    las"


def test_unknown_content_is_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (source := tmp_path / "scan.ply").write_bytes(b"\x00\x01\x02 not a scan")
    assert main(["denoise", str(source), "-o", str(tmp_path / "o.ply")]) == EXIT_DATA
    err = capsys.readouterr().err.strip()
    assert err.startswith("scanclean: error: ")
    assert "unrecognised point-cloud file" in err
    assert "expected PLY" in err
    assert not (tmp_path / "o.ply").exists()


def test_everything_removed_exits_3_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a sparse cloud whose every point is alone inside its sphere
    source = tmp_path / "sparse.ply"
    write_ply(source, PlyCloud.from_points(np.random.default_rng(0).uniform(size=(40, 3))))
    code = main(["denoise", str(source), "-o", str(tmp_path / "o.ply"), "-q",
                 "--min-neighbors", "200"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == EXIT_EMPTY, err
    assert "every point was removed" in err
    assert not (tmp_path / "o.ply").exists()


def test_the_output_parameters_choose_format_and_noise_class_too(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    _las(source := tmp_path / "scan.las", rng)
    (params := tmp_path / "p.json").write_text(
        '{"output": {"format": "laz", "las_noise_class": 18, "removed": "keep"}}'
    )
    target = tmp_path / "clean.out"  # no extension: the parameters decide
    assert main(["denoise", str(source), "-o", str(target), "--params", str(params), "-q"]) == 0
    back = laspy.read(str(target))
    assert back.header.are_points_compressed
    assert set(np.unique(np.asarray(back.classification))) == {2, 18}


def test_las_output_of_kept_nan_points_is_refused_before_the_work(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    points = make_scan("sphere", 2000, noise=0.01, outliers=0.0, rng=rng).points
    points[::100] = np.nan
    source = tmp_path / "holes.ply"
    write_ply(source, PlyCloud.from_points(points))
    out = tmp_path / "holes.las"
    code = main(["denoise", str(source), "-o", str(out), "--keep-removed", "-q"])
    err = capsys.readouterr().err
    assert code == EXIT_USAGE
    assert "20 points have NaN/Inf coordinates" in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert main(["denoise", str(source), "-o", str(out), "-q"]) == EXIT_OK  # dropped: fine


def test_a_pts_scan_denoised_keeps_its_column_names(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    """``denoise in.pts -o out.pts`` wrote every added column after the count line, and the
    result read back as ``field_3 …``: a ``.pts`` output is PTS's own columns, any other text
    output names every column, and denoising either again finds its colours and normals."""
    points = make_scan("sphere", 2000, noise=0.01, outliers=0.02, rng=rng).points
    rows = [f"{x:.6f} {y:.6f} {z:.6f} {i % 2000 - 1000} {i % 256} 7 {255 - i % 256}"
            for i, (x, y, z) in enumerate(points)]  # fmt: skip
    source = tmp_path / "scan.pts"
    source.write_text(f"{len(rows)}\n" + "\n".join(rows) + "\n")
    own = ("x", "y", "z", "intensity", "red", "green", "blue")
    pts, xyz = tmp_path / "clean.pts", tmp_path / "clean.xyz"
    assert main(["denoise", str(source), "-o", str(pts), "-q"]) == EXIT_OK, capsys.readouterr()
    assert read_cloud(pts).vertex_property_names == own
    assert main(["denoise", str(source), "-o", str(xyz), "-q"]) == EXIT_OK, capsys.readouterr()
    names = read_cloud(xyz).vertex_property_names
    assert names[:7] == own
    assert {"nx", "ny", "nz"} <= set(names)
    again = tmp_path / "again.xyz"
    assert main(["denoise", str(xyz), "-o", str(again), "-q"]) == EXIT_OK, capsys.readouterr()
    assert "nx_1" not in read_cloud(again).vertex_property_names  # its normals were found


def test_a_header_only_xyz_file_is_an_empty_scan(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A header and no row said "unrecognised point-cloud file": it is a scan of no points."""
    source = tmp_path / "empty.csv"
    source.write_bytes(b"x,y,z\n")
    assert main(["denoise", str(source), "-o", str(tmp_path / "out.ply"), "-q"]) == EXIT_DATA
    err = capsys.readouterr().err
    assert err == f"scanclean: error: {source}: the cloud has no points\n"


@pytest.mark.parametrize("suffix", [".las", ".pcd", ".xyz"])
def test_an_output_format_that_cannot_hold_the_scan_is_a_usage_error(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str], suffix: str
) -> None:
    """A vertex list property cannot go to LAS, PCD or XYZ: that was "cannot write" after the
    whole run, exit 1 as for bad data; it is the output asked for, refused before the work
    (exit 2, one line), as LAS output of kept NaN points is. PTS keeps only its columns."""
    points = make_scan("sphere", 2000, noise=0.01, outliers=0.0, rng=rng).points
    rows = "".join(f"{x:.6f} {y:.6f} {z:.6f} 1 {i}\n" for i, (x, y, z) in enumerate(points))
    source = tmp_path / "lists.ply"
    source.write_text(
        f"ply\nformat ascii 1.0\nelement vertex {len(points)}\nproperty float x\n"
        "property float y\nproperty float z\nproperty list uchar int idx\nend_header\n" + rows
    )
    out = tmp_path / f"clean{suffix}"
    code = main(["denoise", str(source), "-o", str(out), "-q"])
    err = capsys.readouterr().err
    assert code == EXIT_USAGE
    assert f"{source}: vertex list properties ['idx'] cannot be written" in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()
    pts = tmp_path / "clean.pts"
    assert main(["denoise", str(source), "-o", str(pts), "-q"]) == EXIT_OK
    assert read_cloud(pts).vertex_property_names == ("x", "y", "z")


def test_a_noise_class_the_las_output_cannot_hold_is_a_usage_error(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    """The writer's own refusal (classification 40 in point format 1's 5 bits) is the output's
    parameters at fault too: exit 2, not 1."""
    _las(source := tmp_path / "scan.las", rng)
    out = tmp_path / "clean.las"
    code = main(["denoise", str(source), "-o", str(out), "-q", "--keep-removed",
                 "--noise-class", "40"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == EXIT_USAGE, err
    assert "noise class 40 does not fit LAS point format 1" in err
    assert not out.exists()
