"""scanclean.cli: ``scanclean denoise / info / serve`` run in-process on temporary files (and in
a real process where stdin and stdout matter)."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import stat
import subprocess
import sys
import threading
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import scanclean.core as core
from scanclean.cli import ProgressDisplay, main
from scanclean.core.plyio import PlyCloud, read_ply, write_ply
from scanclean.core.synthetic import make_scan

REPO = Path(__file__).resolve().parents[1]


def _cloud(rng: np.random.Generator, n: int = 3000, *, nan_rows: int = 0) -> PlyCloud:
    scan = make_scan("sphere", n, noise=0.004, outliers=0.05, rng=rng)
    points = scan.points.copy()
    points[:nan_rows] = np.nan
    cloud = PlyCloud.from_points(points, encoding="binary_little_endian", comments=["test scan"])
    cloud = cloud.with_vertex_properties({"intensity": np.arange(len(points), dtype=np.float32)})
    return dataclasses.replace(cloud, obj_info=("scanner unit-test",))


@pytest.fixture
def scan_file(tmp_path: Path, rng: np.random.Generator) -> Path:
    path = tmp_path / "in.ply"
    write_ply(path, _cloud(rng))
    return path


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _one_error_line(err: str) -> str:
    """The single error line of ``err``: the last line; anything before is progress."""
    lines = err.strip().splitlines()
    assert lines, "nothing on stderr"
    assert "Traceback" not in err
    errors = [line for line in lines if line.startswith("scanclean: error: ")]
    assert errors == lines[-1:], err
    assert all(re.fullmatch(r"scanclean: \w+ \d+% \(.*\)", line) for line in lines[:-1]), err
    return lines[-1]


# -------------------------------------------------------------------------------- denoise


def test_denoise_writes_the_cleaned_file_and_a_summary(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "out.ply"
    code, out, err = _run(capsys, "denoise", str(scan_file), "-o", str(target))
    assert code == 0, err
    cloud = read_ply(target)
    labels_in = read_ply(scan_file).vertex_count
    # Every input property survives; the added ones follow.
    assert cloud.vertex_property_names[:4] == ("x", "y", "z", "intensity")
    assert {"scalar_label", "scalar_source_index", "scalar_segment", "nx", "ny", "nz"} <= set(
        cloud.vertex_property_names
    )
    assert cloud.encoding == "binary_little_endian"
    assert cloud.comments == ("test scan",)
    assert cloud.obj_info == ("scanner unit-test",)
    assert np.all(cloud.vertex_property("scalar_label") == 0)
    assert np.all(np.isfinite(cloud.points()))
    # The summary: counts per label, segments, scale, per-stage and I/O times.
    kept = cloud.vertex_count
    assert f"{labels_in:,} input" in out
    assert f"{kept:,} kept" in out
    assert f"{labels_in - kept:,} outlier" in out
    assert "0 invalid" in out
    for word in ("segments", "spacing", "noise", "radius", "min_neighbors", "k ", "passes"):
        assert word in out
    for stage in ("read", "scale", "large_scale", "small_scale", "denoise", "write"):
        assert f"{stage} " in out
    assert len(out.splitlines()) <= 24  # one screen
    # Progress went to stderr (plain lines: the capture is not a terminal), every stage.
    for stage in ("scale", "large_scale", "small_scale", "residual"):
        assert f"scanclean: {stage} 100%" in err


def test_quiet_prints_nothing(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _run(capsys, "denoise", str(scan_file), "-o", str(tmp_path / "o.ply"), "-q")
    assert (code, out, err) == (0, "", "")
    assert (tmp_path / "o.ply").is_file()


def test_flags_override_the_params_file(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    params = tmp_path / "p.json"
    params.write_text(
        json.dumps({"small_scale": {"k": 20, "passes": 2}, "large_scale": {"mapping": "hard"}})
    )
    code, out, err = _run(
        capsys, "denoise", str(scan_file), "-o", str(tmp_path / "o.ply"),
        "--params", str(params), "--k", "16",
    )  # fmt: skip
    assert code == 0, err
    assert "k 16 " in out  # the flag won
    assert "passes 2" in out  # the file's other values stay
    assert "mapping hard" in out


def test_paper_settings(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _run(
        capsys, "denoise", str(scan_file), "-o", str(tmp_path / "o.ply"), "--paper"
    )
    assert code == 0, err
    assert "min_neighbors 6 " in out
    assert "mapping hard" in out
    assert "k 12 " in out
    assert "residual off" in out


def test_stage_switches_leave_the_points_unchanged(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "in.ply"
    cloud = _cloud(rng, nan_rows=5)
    write_ply(source, cloud)
    target = tmp_path / "o.ply"
    code, out, err = _run(
        capsys, "denoise", str(source), "-o", str(target), "--no-large-scale", "--no-small-scale"
    )
    assert code == 0, err
    result = read_ply(target)
    np.testing.assert_array_equal(result.points(), cloud.points()[5:])
    assert "5 invalid" in out
    assert "stage 1   off" in out
    assert "stage 2   off" in out


def test_keep_removed_and_encoding(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "o.ply"
    code, _, err = _run(
        capsys,
        "denoise",
        str(scan_file),
        "-o",
        str(target),
        "--keep-removed",
        "--encoding",
        "ascii",
    )
    assert code == 0, err
    assert target.read_bytes().startswith(b"ply\nformat ascii 1.0\n")
    cloud = read_ply(target)
    assert cloud.vertex_count == read_ply(scan_file).vertex_count
    labels = cloud.vertex_property("scalar_label")
    assert set(np.unique(labels).tolist()) == {0, 1}
    np.testing.assert_array_equal(
        cloud.vertex_property("scalar_source_index"), np.arange(cloud.vertex_count)
    )


def test_radius_min_neighbors_and_passes_flags_reach_the_parameters(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _run(
        capsys,
        "denoise",
        str(scan_file),
        "-o",
        str(tmp_path / "o.ply"),
        "--radius",
        "0.125",
        "--min-neighbors",
        "7",
        "--passes",
        "2",
    )
    assert code == 0, err
    assert "radius 0.125 " in out
    assert "min_neighbors 7 " in out
    assert "passes 2" in out


def test_example(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "example_clean.ply"
    code, out, err = _run(capsys, "denoise", "--example", "-o", str(target))
    assert code == 0, err
    assert "21,000 input" in out
    cloud = read_ply(target)
    assert 19_000 <= cloud.vertex_count < 21_000  # most of the 1,000 outliers went
    assert any("synthetic" in c for c in cloud.comments)


# ----------------------------------------------------------------------------------- info


def test_info_prints_the_header_counts_and_spacing(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "in.ply"
    write_ply(source, _cloud(rng, 2000, nan_rows=7), encoding="ascii")
    code, out, err = _run(capsys, "info", str(source))
    assert code == 0, err
    assert "format    ascii 1.0" in out
    assert "element   vertex 2,100: double x, double y, double z, float intensity" in out
    assert "comment   test scan" in out
    assert "obj_info  scanner unit-test" in out
    assert "2,093 finite   7 NaN/Inf" in out
    spacing = float(out.split("median nearest-neighbour distance ")[1].split()[0])
    assert 0.01 < spacing < 0.1  # ~ sqrt(4π / 2000) / 2 on the unit sphere
    assert err == ""


def test_info_lists_other_elements(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "tri.ply"
    source.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    )
    code, out, _ = _run(capsys, "info", str(source))
    assert code == 0
    assert "element   face 1: list uchar int vertex_indices" in out
    assert "n/a" in out  # 3 points: no spacing


def test_info_example(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "info", "--example")
    assert code == 0
    assert "binary_little_endian" in out
    assert "element   vertex 21,000" in out


def test_info_measures_the_scale_as_denoise_does(capsys: pytest.CaptureFixture[str]) -> None:
    """The same spacing and noise as the run reports (info measured in input order, denoise
    in its kd-tree order, and the sampled noise estimate differed: 0.03451 against 0.03447)."""
    code, out, _ = _run(capsys, "info", "--example", "--json")
    assert code == 0
    run = core.denoise(read_ply(core.example_path()).points()).params.scale
    assert json.loads(out)["scale"] == {"spacing": run.spacing, "noise": run.noise}


# --------------------------------------------------------------------------------- errors


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("make_args", "status", "needle"),
    [
        (lambda d, s: ["denoise", str(d / "missing.ply"), "-o", str(d / "o.ply")], 1,
         "No such file"),
        (lambda d, s: ["denoise", str(_write(d / "bad.ply", "hello\n")), "-o", str(d / "o.ply")],
         1, "bad.ply"),
        (lambda d, s: ["denoise", str(s), "-o", str(d / "nodir" / "o.ply")], 1,
         "folder does not exist"),
        (lambda d, s: ["denoise", str(s), "-o", str(d)], 1, "is a directory"),
        (lambda d, s: ["denoise", str(s), "-o", str(d / "o.ply"), "--params",
                       str(_write(d / "p.json", "{oops"))], 2, "not valid JSON"),
        (lambda d, s: ["denoise", str(s), "-o", str(d / "o.ply"), "--params",
                       str(_write(d / "p.json", "[1, 2]"))], 2, "must be a JSON object"),
        (lambda d, s: ["denoise", str(s), "-o", str(d / "o.ply"), "--params",
                       str(_write(d / "p.json", '{"small_scale": {"kk": 3}}'))], 2,
         "small_scale.kk: Extra inputs are not permitted"),
        (lambda d, s: ["denoise", str(s), "-o", str(d / "o.ply"), "--params",
                       str(d / "none.json")], 2, "none.json"),
        (lambda d, s: ["denoise", str(s), "-o", str(d / "o.ply"), "--k", "3"], 2,
         "small_scale.k [--k]: Input should be greater than or equal to 4"),
        (lambda d, s: ["denoise", str(s), "-o", str(d / "o.ply"), "--passes", "9"], 2,
         "small_scale.passes"),
        (lambda d, s: ["denoise", str(s), "-o", str(d / "o.ply"), "--k", "abc"], 2,
         "invalid int value"),
        (lambda d, s: ["denoise", str(s)], 2, "-o/--output"),
        (lambda d, s: ["denoise", str(s), "--example", "-o", str(d / "o.ply")], 2, "not both"),
        (lambda d, s: ["denoise", "-o", str(d / "o.ply")], 2, "missing IN.ply"),
        (lambda d, s: ["denoise", str(s), "-o", str(d / "o.ply"), "--encoding", "utf8"], 2,
         "invalid choice"),
        (lambda d, s: ["frobnicate"], 2, "invalid choice"),
        (lambda d, s: [], 2, "required"),
        (lambda d, s: ["info", str(d)], 1, "directory"),
    ],
)  # fmt: skip
def test_errors_are_one_line_with_the_right_status(
    make_args: Callable[[Path, Path], list[str]],
    status: int,
    needle: str,
    scan_file: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = make_args(tmp_path, scan_file)
    code, out, err = _run(capsys, *argv)
    assert code == status
    assert needle in _one_error_line(err)
    assert out == ""
    assert not (tmp_path / "o.ply").exists()


@pytest.mark.parametrize(
    ("option", "value", "needle"),
    [
        ("--server", "127.0.0.1:18518", "'127.0.0.1:18518' is not a service URL: it needs "
         "http:// or https:// and a host, e.g. http://host:8000; did you mean "
         "http://127.0.0.1:18518?"),
        ("--server", "not-a-url", "'not-a-url' is not a service URL: it needs http://"),
        ("--server", "ftp://x", "'ftp://x' is not a service URL: it needs http://"),
        ("--server", "http://", "'http://' is not a service URL"),
        ("--server", "http://host:port", "'http://host:port' is not a service URL"),
        ("--max-wait", "-1", "argument --max-wait: must be a finite number of seconds >= 0, "
         "got -1"),
        ("--max-wait", "nan", "must be a finite number of seconds >= 0, got nan"),
        ("--max-wait", "soon", "argument --max-wait: not a number: 'soon'"),
    ],
)  # fmt: skip
def test_submit_refuses_a_bad_server_or_max_wait_before_any_request(
    option: str,
    value: str,
    needle: str,
    scan_file: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """httpx reports a URL it cannot send to as a transport error, which submit retried as if
    the service were down (for --max-wait seconds; a NaN limit for ever): usage errors now."""

    def no_client(*args: object, **kwargs: object) -> None:
        raise AssertionError("submit made a client")

    monkeypatch.setattr("scanclean.client.AsyncClient", no_client)
    options = {"--server": "http://127.0.0.1:1", "--max-wait": "0", option: value}
    code, out, err = _run(
        capsys, "submit", str(scan_file), *(a for pair in options.items() for a in pair), "-q"
    )
    assert code == 2
    assert needle in _one_error_line(err)
    assert out == ""


def test_submit_of_several_scans_to_a_missing_folder_needs_the_slash(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Only a trailing '/' asks for a new folder: with a glob that matched one scan more than
    meant, `-o clean.ply` must not become a folder."""
    second = tmp_path / "second.ply"
    second.write_bytes(scan_file.read_bytes())
    target = tmp_path / "clean.ply"
    code, out, err = _run(
        capsys, "submit", str(scan_file), str(second), "--server", "http://127.0.0.1:1",
        "-o", str(target), "-q",
    )  # fmt: skip
    assert code == 2
    assert _one_error_line(err) == (
        "scanclean: error: with several scans -o must be a folder: an existing one, or one to "
        f"create ending with '/' (got {target})"
    )
    assert out == ""
    assert not target.exists()


def test_submit_refuses_scans_that_would_write_the_same_file(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The check is on the paths written: s.ply and s.las into one --labels folder clash (they
    passed: the stems' check saw different names); a/s.ply and b/s.ply, each written beside
    itself, do not (they were refused as "the same name")."""
    ply, las = tmp_path / "scan.ply", tmp_path / "scan.las"
    ply.write_bytes(scan_file.read_bytes())
    las.write_bytes(b"LASF")  # never read: the clash is found first
    labels = tmp_path / "labels"
    code, _, err = _run(
        capsys, "submit", str(ply), str(las), "--server", "http://127.0.0.1:1",
        "-o", f"{tmp_path}/out/", "--labels", f"{labels}/", "-q", "--max-wait", "0",
    )  # fmt: skip
    assert code == 2
    assert _one_error_line(err) == (
        f"scanclean: error: {ply} and {las} would both write {labels}/scan.labels.npy"
    )
    assert not labels.exists()  # nothing created
    assert not (tmp_path / "out").exists()
    twins = []
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        twins.append(tmp_path / folder / "scan.ply")
        twins[-1].write_bytes(scan_file.read_bytes())
    code, _, err = _run(
        capsys, "submit", *map(str, twins), "--server", "http://127.0.0.1:1", "--max-wait", "0"
    )
    assert "would both write" not in err
    assert "same name" not in err
    assert code == 4  # they went as far as the (absent) service


@pytest.mark.parametrize(
    ("rows", "needle"),
    [
        (0, "no points"),
        (3, "at least"),
    ],
)
def test_degenerate_clouds_are_data_errors(
    rows: int, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "tiny.ply"
    write_ply(source, PlyCloud.from_points(np.arange(rows * 3, dtype=float).reshape(rows, 3)))
    code, _, err = _run(capsys, "denoise", str(source), "-o", str(tmp_path / "o.ply"))
    assert code == 1
    line = _one_error_line(err)
    assert needle in line
    assert str(source) in line
    assert not (tmp_path / "o.ply").exists()


def test_all_nan_cloud_is_a_data_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "nan.ply"
    write_ply(source, PlyCloud.from_points(np.full((10, 3), np.nan)))
    code, _, err = _run(capsys, "denoise", str(source), "-o", str(tmp_path / "o.ply"))
    assert code == 1
    assert "finite" in _one_error_line(err)


def test_unexpected_errors_are_one_line_too(
    scan_file: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from scanclean import core

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("kaput")

    monkeypatch.setattr(core, "denoise_cloud", boom)
    monkeypatch.delenv("SCANCLEAN_DEBUG", raising=False)
    code, _, err = _run(capsys, "denoise", str(scan_file), "-o", str(tmp_path / "o.ply"))
    assert code == 1
    assert "internal error: RuntimeError: kaput" in _one_error_line(err)


def test_help_exits_zero(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "--help")
    assert code == 0
    assert "denoise" in out
    assert "info" in out
    assert "serve" in out
    code, out, _ = _run(capsys, "denoise", "--help")
    assert code == 0
    assert "--no-large-scale" in out


# ---------------------------------------------------------------------------------- serve


def test_serve_hands_the_rest_of_argv_to_the_service(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[list[str]] = []
    fake = types.ModuleType("scanclean.service.cli")

    def serve_main(argv: list[str]) -> int:
        seen.append(argv)
        return 3

    fake.serve_main = serve_main  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "scanclean.service.cli", fake)
    assert main(["serve", "--port", "8123", "--help"]) == 3
    assert seen == [["--port", "8123", "--help"]]


def test_serve_help_lists_the_example(capsys: pytest.CaptureFixture[str]) -> None:
    """`scanclean serve --help` names --example, the README's first command."""
    code, out, _ = _run(capsys, "serve", "--help")
    assert code == 0
    assert "--example" in out
    assert "--port" in out


def test_serve_without_the_service_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "scanclean.service.cli", None)  # import raises ImportError
    code, _, err = _run(capsys, "serve")
    assert code == 1
    assert "service is not available" in _one_error_line(err)


# ------------------------------------------------------------------------------- progress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_redraws_one_line_on_a_terminal() -> None:
    stream = _Tty()
    show = ProgressDisplay(stream)
    show("large_scale", 0.0)
    show("large_scale", 0.5)
    show("large_scale", 0.5)  # unchanged: not redrawn
    show("small_scale", 1.0)
    show.close()
    text = stream.getvalue()
    assert "\n" not in text
    assert text.count("\r") == 4  # three draws and the final clear
    assert "[############------------]  50% large_scale" in text
    assert text.endswith("\r\x1b[K")


def test_progress_writes_plain_lines_elsewhere_and_nothing_when_disabled() -> None:
    stream = io.StringIO()
    show = ProgressDisplay(stream)
    for stage, fraction in [
        ("large_scale", 0.0),
        ("large_scale", 1.0),
        ("small_scale", 0.2),
        ("small_scale", 0.6),
        ("small_scale", 1.0),
    ]:
        show(stage, fraction)
    show.close()
    lines = stream.getvalue().splitlines()
    assert [line.split(" (")[0] for line in lines] == [
        "scanclean: large_scale 0%", "scanclean: large_scale 100%",
        "scanclean: small_scale 20%", "scanclean: small_scale 100%",
    ]  # fmt: skip
    quiet = io.StringIO()
    off = ProgressDisplay(quiet, enabled=False)
    off("large_scale", 0.5)
    off.close()
    assert quiet.getvalue() == ""


# ------------------------------------------------------------------------- output files


def test_a_new_output_honours_the_umask(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    old = os.umask(0o027)
    try:
        code, _, err = _run(capsys, "denoise", str(scan_file), "-o", str(tmp_path / "o.ply"), "-q")
    finally:
        os.umask(old)
    assert code == 0, err
    assert stat.S_IMODE((tmp_path / "o.ply").stat().st_mode) == 0o640  # 0666 & ~0027
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp left


def test_a_replaced_output_keeps_its_mode(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "o.ply"
    target.write_bytes(b"old")
    target.chmod(0o604)
    code, _, err = _run(capsys, "denoise", str(scan_file), "-o", str(target), "-q")
    assert code == 0, err
    assert stat.S_IMODE(target.stat().st_mode) == 0o604
    assert read_ply(target).vertex_count > 0


def test_an_output_symlink_is_written_through(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "real").mkdir()
    real = tmp_path / "real" / "clean.ply"
    real.write_bytes(b"old")
    link = tmp_path / "link.ply"
    link.symlink_to(real)
    dangling = tmp_path / "dangling.ply"
    dangling.symlink_to(tmp_path / "real" / "new.ply")
    for target in (link, dangling):
        code, _, err = _run(capsys, "denoise", str(scan_file), "-o", str(target), "-q")
        assert code == 0, err
        assert target.is_symlink()  # the link stays a link ...
    assert read_ply(real).vertex_count > 0  # ... and its target got the cloud
    assert read_ply(tmp_path / "real" / "new.ply").vertex_count > 0


def test_a_fifo_output_is_written_into_not_replaced(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    received: list[bytes] = []
    reader = threading.Thread(target=lambda: received.append(fifo.read_bytes()), daemon=True)
    reader.start()
    code, _, err = _run(capsys, "denoise", str(scan_file), "-o", str(fifo), "-q")
    reader.join(30)
    assert code == 0, err
    assert stat.S_ISFIFO(fifo.stat().st_mode)  # still a FIFO, not a regular file
    assert read_ply(received[0]).vertex_count > 0


def test_an_output_file_becomes_the_output_only_when_whole(
    tmp_path: Path, capfdbinary: pytest.CaptureFixture[bytes]
) -> None:
    """output_file (a download written piece by piece, scanclean submit): the output keeps
    its old content and mode until the block ends, and keeps them when the block fails; a
    FIFO and standard output get the content once, at the end, after a rewind."""
    from scanclean._files import output_file

    target = tmp_path / "o.ply"
    target.write_bytes(b"old")
    target.chmod(0o604)

    def cut_off() -> None:
        with output_file(target) as f:
            f.write(b"half a download")
            assert target.read_bytes() == b"old"
            raise RuntimeError("cut off")

    with pytest.raises(RuntimeError, match="cut off"):
        cut_off()
    assert target.read_bytes() == b"old"
    with output_file(target) as f:
        f.write(b"first try")
        f.seek(0)
        f.truncate()  # started over
        f.write(b"new")
    assert (target.read_bytes(), stat.S_IMODE(target.stat().st_mode)) == (b"new", 0o604)
    assert [p.name for p in tmp_path.iterdir()] == ["o.ply"]  # no temporary left
    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    received: list[bytes] = []
    reader = threading.Thread(target=lambda: received.append(fifo.read_bytes()), daemon=True)
    reader.start()
    for path in (fifo, "-"):
        with output_file(path) as f:
            f.write(b"a first try")
            f.seek(0)
            f.truncate()  # started over: what went before never reaches the reader
            f.write(b"whole")
    reader.join(30)
    assert received == [b"whole"]
    assert stat.S_ISFIFO(fifo.stat().st_mode)
    assert capfdbinary.readouterr().out == b"whole"


def test_dev_null_stays_a_device(scan_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = os.stat("/dev/null")
    code, _, err = _run(capsys, "denoise", str(scan_file), "-o", "/dev/null", "-q")
    assert code == 0, err
    after = os.stat("/dev/null")
    assert stat.S_ISCHR(after.st_mode)
    assert (after.st_ino, after.st_rdev) == (before.st_ino, before.st_rdev)


def test_an_unwritable_folder_is_one_line_and_leaves_nothing(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if os.geteuid() == 0:
        pytest.skip("root may write anywhere")
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        code, _, err = _run(capsys, "denoise", str(scan_file), "-o", str(folder / "o.ply"))
    finally:
        folder.chmod(0o700)
    assert code == 1
    assert "cannot write" in _one_error_line(err)
    assert list(folder.iterdir()) == []


# ---------------------------------------------------------------------- stdin and stdout


def _run_process(*argv: str, stdin: bytes = b"") -> subprocess.CompletedProcess[bytes]:
    """``python -m scanclean ...`` in a real process, with real stdin/stdout pipes."""
    env = os.environ | {
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    }
    return subprocess.run(
        [sys.executable, "-m", "scanclean", *argv], input=stdin, capture_output=True, env=env,
        timeout=300, check=False,
    )  # fmt: skip


def test_denoise_reads_stdin_and_writes_stdout(scan_file: Path) -> None:
    run = _run_process("denoise", "-", "-o", "-", stdin=scan_file.read_bytes())
    assert run.returncode == 0, run.stderr.decode()
    cloud = read_ply(run.stdout)  # stdout is exactly the cloud ...
    assert cloud.vertex_count > 0
    assert cloud.vertex_property_names[:4] == ("x", "y", "z", "intensity")
    err = run.stderr.decode()
    assert "scanclean denoise: - -> -" in err  # ... the summary went to stderr
    assert "large_scale 100%" in err


def test_denoise_json_to_stderr_when_the_cloud_is_on_stdout(scan_file: Path) -> None:
    run = _run_process("denoise", str(scan_file), "-o", "-", "--json", "-q")
    assert run.returncode == 0, run.stderr.decode()
    assert read_ply(run.stdout).vertex_count == json.loads(run.stderr)["counts"]["kept"]


def test_info_reads_stdin(scan_file: Path) -> None:
    run = _run_process("info", "-", "--json", stdin=scan_file.read_bytes())
    assert run.returncode == 0, run.stderr.decode()
    doc = json.loads(run.stdout)
    assert doc["file"] == "-"
    assert doc["bytes"] == scan_file.stat().st_size
    assert doc["elements"][0]["count"] == read_ply(scan_file).vertex_count


def test_malformed_stdin_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    run = _run_process("info", "-", stdin=b"hello\n")
    assert run.returncode == 1
    lines = run.stderr.decode().strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("scanclean: error: standard input: ")


# ----------------------------------------------------------------------------------- json


def test_denoise_json_is_one_document_with_counts_params_timings_and_scale(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "o.ply"
    code, out, err = _run(
        capsys, "denoise", str(scan_file), "-o", str(target), "--json", "--k", "20"
    )
    assert code == 0, err
    doc = json.loads(out)  # the whole of stdout is one JSON document
    assert doc["input"] == str(scan_file)
    assert doc["output"] == str(target)
    counts = doc["counts"]
    assert counts["input"] == read_ply(scan_file).vertex_count
    assert counts["kept"] == read_ply(target).vertex_count == doc["written"]["vertices"]
    assert counts["kept"] + counts["outlier"] + counts["invalid"] == counts["input"]
    assert doc["params"]["small_scale"]["k"] == 20
    assert doc["params"]["large_scale"]["radius"] > 0  # resolved: absolute lengths
    assert doc["scale"]["spacing"] == doc["params"]["scale"]["spacing"] > 0
    assert set(doc["timings_ms"]) == {
        "read",
        "scale",
        "large_scale",
        "small_scale",
        "denoise",
        "write",
    }
    assert all(v >= 0 for v in doc["timings_ms"].values())
    assert "scalar_label" in doc["written"]["properties"]


def test_info_json(
    tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "in.ply"
    write_ply(source, _cloud(rng, 2000, nan_rows=7), encoding="ascii")
    code, out, err = _run(capsys, "info", str(source), "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["format"] == "ascii"
    assert doc["bytes"] == source.stat().st_size
    assert doc["points"] == {"finite": 2093, "non_finite": 7}
    assert doc["elements"][0]["properties"][3] == {"name": "intensity", "type": "float"}
    assert doc["comments"] == ["test scan"]
    assert 0.01 < doc["scale"]["spacing"] < 0.1
    tiny = tmp_path / "tiny.ply"
    write_ply(tiny, PlyCloud.from_points(np.zeros((2, 3))))
    code, out, _ = _run(capsys, "info", str(tiny), "--json")
    assert "fewer than" in json.loads(out)["scale"]["unavailable"]


def test_progress_shows_an_eta_within_a_stage(monkeypatch: pytest.MonkeyPatch) -> None:
    from scanclean import _progress

    clock = iter([0.0, 0.0, 10.0, 20.0, 25.0])
    monkeypatch.setattr(_progress.time, "perf_counter", lambda: next(clock))
    stream = _Tty()
    show = ProgressDisplay(stream)  # started at t = 0
    show("large_scale", 0.0)  # t = 0: nothing to extrapolate from
    show("large_scale", 0.25)  # t = 10: a quarter in 10 s, 30 s to go
    show("small_scale", 0.5)  # t = 20: a new stage restarts the estimate
    show("small_scale", 0.75)  # t = 25: 5 s into the stage at 75 %: 1.7 s to go
    draws = stream.getvalue().split("\r")[1:]
    assert "eta" not in draws[0]
    assert "eta    30 s" in draws[1]
    assert "eta" not in draws[2]
    assert "eta     2 s" in draws[3]


# --------------------------------------------------------------------------------- README


def readme_blocks(section: str, language: str = "python") -> list[str]:
    """The ``language`` code blocks of the README section whose heading is ``section``."""
    text = (REPO / "README.md").read_text()
    start = text.index(f"\n{section}\n")
    end = text.find("\n## ", start + len(section) + 2)
    body = text[start : end if end > 0 else len(text)]
    return re.findall(rf"```{language}\n(.*?)```", body, flags=re.S)


def test_the_readme_library_example_runs_as_written(tmp_path: Path) -> None:
    (block,) = readme_blocks("## Library")
    env = os.environ | {"PYTHONPATH": str(REPO)}
    run = subprocess.run(
        [sys.executable, "-c", block], cwd=tmp_path, env=env, capture_output=True, text=True,
        timeout=300, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert "'input': 21000" in run.stdout


def test_a_closed_stdout_ends_quietly_with_status_141() -> None:
    """`scanclean info … | head -1`: the reader leaves, the command stops as Unix tools do
    (it said "scanclean: error: Broken pipe" and exited 1, on some runs)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "scanclean", "info", "--example"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None
    proc.stdout.close()  # before it writes: its first write meets a pipe without a reader
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141, err
    assert err == b""
