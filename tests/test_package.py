"""The installed distribution: one import name, ``scanclean``, that no other folder shadows."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest


def test_scanclean_imports_beside_a_project_with_its_own_core_and_service(tmp_path: Path) -> None:
    for name in ("core", "service"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text("raise ImportError('the wrong package')\n")
    code = (
        "import scanclean, core; "
        "from scanclean import DenoiseParams, denoise; "
        "from scanclean.core import read_ply; "
        "print(scanclean.DenoiseParams is DenoiseParams, scanclean.core.__name__)"
    )
    # -c puts the working directory first on sys.path, like a user's project would
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert "the wrong package" in out.stderr  # their core is theirs ...
    out = subprocess.run(
        [sys.executable, "-c", code.replace("import scanclean, core; ", "import scanclean; ")],
        cwd=tmp_path, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert out.stdout.split() == ["True", "scanclean.core"]  # ... and ours is ours


def test_the_package_re_exports_exactly_the_core_api() -> None:
    import scanclean
    from scanclean import core

    assert scanclean.__all__ == core.__all__
    assert scanclean.denoise is core.denoise
    with pytest.raises(AttributeError, match="no attribute 'frobnicate'"):
        _ = scanclean.frobnicate


def test_the_wheel_installs_only_scanclean(tmp_path: Path) -> None:
    # a copy, so the in-tree build leaves no build/ folder in the checkout
    repo = tmp_path / "src"
    shutil.copytree(
        Path(__file__).resolve().parents[1], repo, symlinks=True,
        ignore=shutil.ignore_patterns(".*", "build", "*.egg-info", "__pycache__", "tests", "bench"),
    )  # fmt: skip
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
         "-w", str(tmp_path / "dist"), str(repo)],
        check=True, capture_output=True,
    )  # fmt: skip
    (wheel,) = (tmp_path / "dist").glob("scanclean-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
    tops = {n.split("/")[0] for n in names if ".dist-info/" not in n}
    assert tops == {"scanclean"}
    # the symlinked folders arrive as real files
    assert "scanclean/core/pipeline.py" in names
    assert "scanclean/service/app.py" in names
    assert "scanclean/core/data/example.ply" in names
