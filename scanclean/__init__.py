"""scanclean: two-stage point-cloud denoising (Ni, Gu & Wang 2014) as a library, CLI and service.

The installed distribution has exactly one top-level import name, ``scanclean``:

``scanclean.core``
    The library (no web code): parameters, PLY I/O, the denoiser. Its public API is
    re-exported here, so ``from scanclean import denoise, read_ply`` works.
``scanclean.service``
    The HTTP service (FastAPI), loaded only by ``scanclean serve``.
``scanclean.cli``
    The command line above both (``scanclean ...`` or ``python -m scanclean ...``).

Usage::

    import scanclean

    cloud = scanclean.read_ply(scanclean.example_path())
    out, result = scanclean.denoise_cloud(cloud)
    scanclean.write_ply("clean.ply", out)

Names are resolved on first use (PEP 562), so ``import scanclean`` stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from scanclean import core

if TYPE_CHECKING:
    from scanclean.core import DegenerateInputError as DegenerateInputError
    from scanclean.core import DenoiseParams as DenoiseParams
    from scanclean.core import Label as Label
    from scanclean.core import LargeScaleParams as LargeScaleParams
    from scanclean.core import OutputParams as OutputParams
    from scanclean.core import ParameterError as ParameterError
    from scanclean.core import PlyCloud as PlyCloud
    from scanclean.core import PlyFormatError as PlyFormatError
    from scanclean.core import Progress as Progress
    from scanclean.core import ResolvedParams as ResolvedParams
    from scanclean.core import Result as Result
    from scanclean.core import Scale as Scale
    from scanclean.core import ScancleanError as ScancleanError
    from scanclean.core import SmallScaleParams as SmallScaleParams
    from scanclean.core import denoise as denoise
    from scanclean.core import denoise_cloud as denoise_cloud
    from scanclean.core import example_path as example_path
    from scanclean.core import ply_bytes as ply_bytes
    from scanclean.core import read_ply as read_ply
    from scanclean.core import write_ply as write_ply

__all__ = core.__all__


def __getattr__(name: str) -> Any:
    if name in core.__all__:
        return getattr(core, name)
    raise AttributeError(f"module 'scanclean' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
