"""core (the package): the public API, lazy imports, the bundled example, ``python -m core``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scanclean import core

REPO = Path(__file__).resolve().parents[2]


def test_every_public_name_resolves_to_its_defining_module() -> None:
    from scanclean.core import errors, params, pipeline, plyio

    homes = {"errors": errors, "params": params, "pipeline": pipeline, "plyio": plyio}
    for name in core.__all__:
        value = getattr(core, name)
        assert value is not None
        module = core._LAZY.get(name)
        if module is not None:
            assert value is getattr(homes[module.rsplit(".", 1)[1]], name)
    assert core.denoise is pipeline.denoise
    assert core.read_ply is plyio.read_ply
    assert issubclass(core.PlyFormatError, core.ScancleanError)
    assert issubclass(core.DegenerateInputError, core.ScancleanError)
    assert issubclass(core.ResolvedParams, core.DenoiseParams)
    assert set(core.__all__) <= set(dir(core))


def test_unknown_attributes_raise_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'frobnicate'"):
        _ = core.frobnicate


def test_every_public_submodule_is_an_attribute_on_first_use() -> None:
    """``from scanclean import core; core.synthetic`` was an AttributeError in a fresh
    process unless something had imported ``core.synthetic`` before."""
    package = Path(core.__file__).parent
    public = {
        p.stem if p.is_file() else p.name
        for p in package.iterdir()
        if not p.name.startswith("_") and (p.suffix == ".py" or (p / "__init__.py").is_file())
    }
    assert public == core._SUBMODULES
    code = (
        "from scanclean import core; "
        f"print(all(getattr(core, m).__name__ == 'scanclean.core.' + m for m in {sorted(public)}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "True"


def test_importing_core_is_light() -> None:
    code = (
        "import sys, scanclean, scanclean.core; "
        "heavy = [m for m in ('numba', 'scipy', 'pydantic', 'scanclean.service', 'fastapi') "
        "if m in sys.modules]; print(','.join(heavy))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == ""


def test_importing_the_cli_does_not_load_the_service() -> None:
    code = (
        "import sys, scanclean.cli; "
        "print('scanclean.service' in sys.modules, 'fastapi' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["False", "False"]


def test_the_example_is_a_small_synthetic_binary_scan() -> None:
    path = core.example_path()
    assert path.is_file()
    assert path.stat().st_size <= 600_000
    cloud = core.read_ply(path)
    assert cloud.encoding == "binary_little_endian"
    assert any("synthetic" in c for c in cloud.comments)
    from scanclean.core.synthetic import example_scan

    np.testing.assert_array_equal(cloud.points(), example_scan().points)


def test_the_example_is_up_to_date_with_its_script() -> None:
    out = subprocess.run(
        [sys.executable, "scripts/make_example.py", "--check"],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr


def test_python_dash_m_scanclean_runs_the_cli() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "scanclean", "--help"], cwd=REPO, capture_output=True, text=True
    )
    assert out.returncode == 0
    assert out.stdout.startswith("usage: scanclean")
    bad = subprocess.run(
        [sys.executable, "-m", "scanclean", "info", "/nonexistent.ply"],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    assert bad.returncode == 1
    assert bad.stderr.startswith("scanclean: error: ")
    assert len(bad.stderr.splitlines()) == 1
