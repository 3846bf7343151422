"""scanclean: two-stage point-cloud denoising (Ni, Gu & Wang 2014) as a library.

Stage 1 deletes large-scale noise (radius count + improved fuzzy c-means), stage 2 smooths
small-scale noise along the normal (joint mean shift + trilateral filter). Every default is
derived from the cloud's own point spacing, so the result does not depend on the unit.

Usage::

    from scanclean import core

    cloud = core.read_ply(core.example_path())           # any PLY: ascii or binary
    out, result = core.denoise_cloud(cloud)              # keeps every property and element
    core.write_ply("clean.ply", out)
    print(result.counts, result.timings_ms)              # kept / outlier / invalid, ms
    params = core.DenoiseParams.model_validate_json('{"small_scale": {"k": 24}}')
    result = core.denoise(cloud.points(), params)        # plain (n, 3) arrays work too
    kept = result.labels == core.Label.KEPT              # one label per input point
    print(result.params.large_scale.radius)              # resolved, absolute lengths

Names are imported on first use (PEP 562), so ``import core`` stays cheap: the numerical
modules (scipy, numba) load only when :func:`denoise` or the PLY functions are first touched.
"""

from __future__ import annotations

import importlib
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from scanclean.core.errors import (
        DegenerateInputError,
        ParameterError,
        PlyFormatError,
        ScancleanError,
    )
    from scanclean.core.params import (
        DenoiseParams,
        LargeScaleParams,
        OutputParams,
        ResolvedParams,
        Scale,
        SmallScaleParams,
    )
    from scanclean.core.pipeline import Label, Progress, Result, denoise, denoise_cloud
    from scanclean.core.plyio import PlyCloud, ply_bytes, read_ply, write_ply

__all__ = [
    "DegenerateInputError",
    "DenoiseParams",
    "Label",
    "LargeScaleParams",
    "OutputParams",
    "ParameterError",
    "PlyCloud",
    "PlyFormatError",
    "Progress",
    "ResolvedParams",
    "Result",
    "Scale",
    "ScancleanError",
    "SmallScaleParams",
    "denoise",
    "denoise_cloud",
    "example_path",
    "ply_bytes",
    "read_ply",
    "write_ply",
]

#: Public name -> the module that defines it (imported on first access).
_LAZY: dict[str, str] = {
    "DegenerateInputError": "scanclean.core.errors",
    "ParameterError": "scanclean.core.errors",
    "PlyFormatError": "scanclean.core.errors",
    "ScancleanError": "scanclean.core.errors",
    "DenoiseParams": "scanclean.core.params",
    "LargeScaleParams": "scanclean.core.params",
    "OutputParams": "scanclean.core.params",
    "ResolvedParams": "scanclean.core.params",
    "Scale": "scanclean.core.params",
    "SmallScaleParams": "scanclean.core.params",
    "Label": "scanclean.core.pipeline",
    "Progress": "scanclean.core.pipeline",
    "Result": "scanclean.core.pipeline",
    "denoise": "scanclean.core.pipeline",
    "denoise_cloud": "scanclean.core.pipeline",
    "PlyCloud": "scanclean.core.plyio",
    "ply_bytes": "scanclean.core.plyio",
    "read_ply": "scanclean.core.plyio",
    "write_ply": "scanclean.core.plyio",
}

#: Submodules that ``core.<name>`` imports on first access, as the names above are: the
#: docstrings refer to them so (``core.synthetic.make_scan``), and without this an attribute
#: access failed unless something had imported the module before.
_SUBMODULES = frozenset(
    {
        "defaults",
        "duplicates",
        "errors",
        "features",
        "formats",
        "fuzzy",
        "large_scale",
        "mean_shift",
        "neighbors",
        "orientation",
        "params",
        "pipeline",
        "plyio",
        "regimes",
        "synthetic",
        "tile_agreement",
        "tiling",
        "trilateral",
    }
)

#: File name of the bundled example scan inside ``core/data``.
EXAMPLE_FILE = "example.ply"


def example_path() -> Path:
    """Path of the bundled example scan (``core/data/example.ply``).

    A synthetic noisy torus with outliers (:func:`core.synthetic.example_scan`), written as
    binary little-endian PLY by ``scripts/make_example.py``.

    Returns
    -------
    pathlib.Path
        The file inside the installed package (packages are installed unzipped).

    Raises
    ------
    FileNotFoundError
        If the package was installed without its data files.
    """
    path = Path(str(resources.files("scanclean.core").joinpath("data", EXAMPLE_FILE)))
    if not path.is_file():
        raise FileNotFoundError(f"the bundled example is missing: {path}")
    return path


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"scanclean.core.{name}")  # sets the attribute itself
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'scanclean.core' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
