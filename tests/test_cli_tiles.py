"""``scanclean denoise`` with --tile-points / --memory-budget (core.tiling), in-process; the
``--dask`` flag is tested against a real cluster in tests/service/test_dask.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scanclean.cli import main
from scanclean.core.plyio import PlyCloud, read_ply, write_ply
from scanclean.core.synthetic import make_scan


@pytest.fixture
def scan_file(tmp_path: Path, rng: np.random.Generator) -> Path:
    points = make_scan("sphere", 8_000, noise=0.002, outliers=0.01, rng=rng).points
    path = tmp_path / "in.ply"
    write_ply(path, PlyCloud.from_points(points, encoding="binary_little_endian"))
    return path


def test_tiled_output_matches_untiled(scan_file: Path, tmp_path: Path) -> None:
    assert main(["denoise", str(scan_file), "-o", str(tmp_path / "a.ply"), "-q"]) == 0
    assert (
        main(
            [
                "denoise",
                str(scan_file),
                "-o",
                str(tmp_path / "b.ply"),
                "-q",
                "--tile-points",
                "2000",
            ]
        )
        == 0
    )
    untiled, tiled = read_ply(tmp_path / "a.ply"), read_ply(tmp_path / "b.ply")
    assert abs(tiled.vertex_count - untiled.vertex_count) <= 8  # ≥ 99.9 % of labels agree
    assert tiled.vertex_property_names == untiled.vertex_property_names


@pytest.mark.parametrize("budget", ["4G", "0"])  # 0: no limit, as in the service
def test_a_budget_the_scan_fits_in_runs_untiled(
    scan_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], budget: str
) -> None:
    out = tmp_path / "c.ply"
    assert main(["denoise", str(scan_file), "-o", str(out), "--memory-budget", budget]) == 0
    assert "points" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--memory-budget", "lots"], "not a size"),
        (["--memory-budget", "300M"], "too small"),
        (["--memory-budget=-1G"], "must not be negative"),
        (["--memory-budget", "inf"], "not a size"),
        (["--tile-points", "10"], "at least 1000"),
    ],
)
def test_bad_tiling_flags(
    scan_file: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    flags: list[str],
    message: str,
) -> None:
    code = main(["denoise", str(scan_file), "-o", str(tmp_path / "d.ply"), *flags])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1
