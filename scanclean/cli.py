"""The ``scanclean`` command line: ``denoise``, ``info`` and ``serve``.

Commands
--------
``scanclean denoise IN.ply -o OUT.ply [--params P.json] [flags]``
    Read, denoise, write. Parameters come from, in increasing priority: the defaults (or the
    paper's literal settings with ``--paper``), the JSON file, then the flags. Everything is
    validated by :class:`core.params.DenoiseParams`, so errors name the field. Progress goes
    to stderr (a one-line bar on a terminal, plain lines otherwise, nothing with ``--quiet``);
    a one-screen summary goes to stdout.
``scanclean denoise --example -o OUT.ply``
    The same on the bundled example scan (:func:`core.example_path`).
``scanclean info IN.ply`` (or ``--example``)
    Header facts, finite / non-finite counts, median spacing and noise estimate.
``scanclean serve ...``
    The HTTP service (``service.cli.serve_main``, imported only when asked for).

Exit status: 0 success; 1 the data or the file system failed (malformed PLY, degenerate cloud,
unreadable input, unwritable output); 2 the command line or the parameters are wrong; 130
interrupted. Every error is one line ``scanclean: error: ...`` on stderr, never a traceback
(set ``SCANCLEAN_DEBUG=1`` to get one for an unexpected error).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, NoReturn, TextIO, cast, get_args

import numpy as np
from pydantic import ValidationError

from scanclean import core
from scanclean.core._types import Points
from scanclean.core.errors import (
    DegenerateInputError,
    ParameterError,
    PlyFormatError,
    ScancleanError,
)
from scanclean.core.params import DenoiseParams, OutputParams

if TYPE_CHECKING:
    from scanclean.core.pipeline import Result
    from scanclean.core.plyio import PlyCloud

PROG = "scanclean"
#: Exit statuses (see the module docstring).
EXIT_OK, EXIT_DATA, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
ENCODINGS: tuple[str, ...] = get_args(OutputParams.model_fields["encoding"].annotation)

#: Flag destination -> (dotted parameter path, flag spelling); flags override the JSON file.
_FLAG_FIELDS: dict[str, tuple[str, str]] = {
    "radius": ("large_scale.radius", "--radius"),
    "min_neighbors": ("large_scale.min_neighbors", "--min-neighbors"),
    "k": ("small_scale.k", "--k"),
    "passes": ("small_scale.passes", "--passes"),
    "no_large_scale": ("large_scale.enabled", "--no-large-scale"),
    "no_small_scale": ("small_scale.enabled", "--no-small-scale"),
    "keep_removed": ("output.removed", "--keep-removed"),
    "encoding": ("output.encoding", "--encoding"),
}


class CliError(Exception):
    """An error to report as one line, with the exit status to return."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error raises instead of printing the usage and exiting."""

    def error(self, message: str) -> NoReturn:
        raise CliError(f"{message} (see '{self.prog} --help')", EXIT_USAGE)


# ------------------------------------------------------------------------------- entry point


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``scanclean`` command line.

    Parameters
    ----------
    argv : list of str, optional
        Arguments without the program name; ``sys.argv[1:]`` by default.

    Returns
    -------
    int
        Exit status: 0 ok, 1 data or I/O error, 2 usage or parameter error, 130 interrupted.
    """
    args_list = list(sys.argv[1:] if argv is None else argv)
    try:
        if args_list[:1] == ["serve"]:
            return _serve(args_list[1:])
        try:
            args = _build_parser().parse_args(args_list)
        except SystemExit as exc:  # --help / --version printed and asked to exit
            return exc.code if isinstance(exc.code, int) else EXIT_OK
        command = cast(Callable[[argparse.Namespace], int], args.command)
        return command(args)
    except CliError as exc:
        return _fail(str(exc), exc.status)
    except ValidationError as exc:
        return _fail(f"invalid parameters: {_validation_text(exc)}", EXIT_USAGE)
    except ParameterError as exc:
        return _fail(f"invalid parameters: {exc}", EXIT_USAGE)
    except ScancleanError as exc:
        return _fail(str(exc), EXIT_DATA)
    except OSError as exc:
        return _fail(_os_text(exc), EXIT_DATA)
    except KeyboardInterrupt:
        return _fail("interrupted", EXIT_INTERRUPTED)
    except Exception as exc:
        if os.environ.get("SCANCLEAN_DEBUG"):
            raise
        return _fail(f"internal error: {type(exc).__name__}: {exc}", EXIT_DATA)


def _fail(message: str, status: int) -> int:
    print(f"{PROG}: error: {' '.join(message.split())}", file=sys.stderr)
    return status


def _build_parser() -> _Parser:
    parser = _Parser(
        prog=PROG,
        description="Denoise 3D point clouds (Ni, Gu & Wang 2014): outlier removal with fuzzy "
        "c-means, then feature-preserving smoothing with mean shift and a trilateral filter.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", required=True)

    den = sub.add_parser("denoise", help="denoise a PLY file", description=_DENOISE_HELP)
    den.set_defaults(command=_cmd_denoise)
    den.add_argument("input", nargs="?", type=Path, metavar="IN.ply", help="input PLY file")
    den.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.ply")
    den.add_argument("--example", action="store_true", help="use the bundled example scan")
    den.add_argument("--params", type=Path, metavar="P.json", help="parameters (JSON object)")
    den.add_argument("--paper", action="store_true", help="start from the paper's settings")
    den.add_argument("--radius", type=float, help="stage-1 sphere radius (absolute)")
    den.add_argument("--min-neighbors", type=int, help="stage-1 count threshold (paper: size)")
    den.add_argument("--k", type=int, help="stage-2 neighbours (paper: 12)")
    den.add_argument("--passes", type=int, help="stage-2 repetitions (1-5)")
    den.add_argument("--no-large-scale", action="store_true", help="skip stage 1")
    den.add_argument("--no-small-scale", action="store_true", help="skip stage 2")
    den.add_argument("--keep-removed", action="store_true", help="write removed points too")
    den.add_argument("--encoding", choices=ENCODINGS, help="output encoding (default: same)")
    den.add_argument("-q", "--quiet", action="store_true", help="no progress, no summary")
    # Big scans (core.tiling; README "Big scans").
    den.add_argument(
        "--tile-points", type=_tile_points, metavar="N", help="process in tiles of ≤ N points"
    )
    den.add_argument(
        "--memory-budget",
        type=_size,
        metavar="SIZE",
        help="tile when the estimated peak exceeds SIZE (bytes, or 512M, 3G)",
    )
    den.add_argument("--dask", metavar="ADDR", help="run the tiles on a Dask scheduler (tcp://…)")

    info = sub.add_parser("info", help="describe a PLY file", description=_INFO_HELP)
    info.set_defaults(command=_cmd_info)
    info.add_argument("input", nargs="?", type=Path, metavar="IN.ply", help="input PLY file")
    info.add_argument("--example", action="store_true", help="describe the bundled example")

    sub.add_parser("serve", help="run the HTTP service (see 'scanclean serve --help')")
    return parser


_DENOISE_HELP = (
    "Read IN.ply, denoise it and write OUT.ply with every input property and element kept, "
    "plus label, source_index, segment and nx ny nz. Parameters: defaults (or --paper), then "
    "--params P.json, then the flags, validated as one DenoiseParams."
)
_INFO_HELP = "Print the header, the finite / non-finite counts and the median point spacing."


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("scanclean")
    except Exception:  # not installed (running from a checkout)
        return "unknown"


def _serve(argv: list[str]) -> int:
    """Hand the remaining arguments to ``service.cli.serve_main`` (imported only now)."""
    try:
        module = importlib.import_module("scanclean.service.cli")
    except ImportError as exc:
        raise CliError(f"the HTTP service is not available: {exc}", EXIT_DATA) from exc
    serve_main = cast(Callable[[list[str]], int | None], module.serve_main)
    return serve_main(argv) or EXIT_OK


# ---------------------------------------------------------------------------------- denoise


def _cmd_denoise(args: argparse.Namespace) -> int:
    source = _source(args)
    params = build_params(args)
    target: Path = args.output
    # Fail before the work, not after it, when OUT.ply cannot be written.
    if target.is_dir() or not target.parent.is_dir():
        problem = "is a directory" if target.is_dir() else "its folder does not exist"
        raise CliError(f"cannot write {target}: {problem}", EXIT_DATA)
    display = ProgressDisplay(sys.stderr, enabled=not args.quiet)

    # 1. Read.
    clock = time.perf_counter()
    cloud = _read(source)
    read_ms = _ms(clock)

    # 2. Denoise (``out`` carries the output encoding asked for).
    try:
        out, result = _denoise_big(cloud, params, args, display)
    except DegenerateInputError as exc:
        raise CliError(f"{source}: {exc}", EXIT_DATA) from exc
    finally:
        display.close()

    # 3. Write, atomically: a failed run never leaves a half-written OUT.ply.
    clock = time.perf_counter()
    _write_atomic(target, core.ply_bytes(out))
    write_ms = _ms(clock)

    if not args.quiet:
        print(denoise_summary(source, target, out, result, read_ms, write_ms))
    return EXIT_OK


def _denoise_big(
    cloud: PlyCloud, params: DenoiseParams, args: argparse.Namespace, display: ProgressDisplay
) -> tuple[PlyCloud, Result]:
    """``denoise_cloud``, or in tiles when ``--tile-points`` is given, the estimated peak
    exceeds ``--memory-budget``, or ``--dask`` is given (then at least one tile per Dask worker
    thread), the tiles run here one after the other or on the cluster."""
    from scanclean.core.pipeline import cloud_output
    from scanclean.core.tiling import TileMap, denoise_tiled, tile_points_for_budget

    n = cloud.vertex_count
    tile: int | None = args.tile_points
    if tile is None and args.memory_budget is not None:
        try:
            tile = tile_points_for_budget(n, args.memory_budget, params)
        except ValueError as exc:  # a budget below what holding the cloud takes
            raise CliError(str(exc), EXIT_USAGE) from exc
    if args.dask is None and tile is None:
        return core.denoise_cloud(cloud, params, progress=display)
    with contextlib.ExitStack() as stack:
        map_tiles: TileMap = map
        if args.dask is not None:
            try:
                import distributed  # noqa: F401  (the optional extra)

                from scanclean.service.executors.dask import connect, dask_tile_map
            except ImportError as exc:
                raise CliError("--dask needs: pip install 'scanclean[dask]'", EXIT_USAGE) from exc
            try:
                client = stack.enter_context(connect(args.dask))
            except OSError as exc:
                raise CliError(str(exc), EXIT_USAGE) from exc
            tile = tile or max(-(-n // max(sum(client.nthreads().values()), 1)), 1000)
            map_tiles = dask_tile_map(client)
        assert tile is not None
        result = denoise_tiled(cloud.points(), params, tile_points=tile, map_tiles=map_tiles)
    return cloud_output(cloud, result, params.output), result


def _tile_points(text: str) -> int:
    """``--tile-points``: an integer of at least 1000."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1000:
        raise argparse.ArgumentTypeError(f"must be at least 1000, got {value}")
    return value


def _size(text: str) -> int:
    """``--memory-budget``: bytes, or a number with K, M, G or T (binary multiples)."""
    units = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
    scale = units.get(text[-1:].upper(), 1)
    try:
        return int(float(text[:-1] if scale > 1 else text) * scale)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (e.g. 3G)") from None


def build_params(args: argparse.Namespace) -> DenoiseParams:
    """Merge defaults (or ``--paper``), the ``--params`` JSON file and the flags; validate.

    Raises
    ------
    CliError
        The JSON file cannot be read or is not a JSON object (exit status 2).
    pydantic.ValidationError
        A value is out of bounds or a field is unknown; the message names the field.
    """
    tree: dict[str, Any] = (
        DenoiseParams.paper().model_dump(exclude_unset=True) if args.paper else {}
    )
    if args.params is not None:
        _merge(tree, _load_json(args.params))
    flags: dict[str, Any] = {}
    values = {
        "radius": args.radius,
        "min_neighbors": args.min_neighbors,
        "k": args.k,
        "passes": args.passes,
        "no_large_scale": False if args.no_large_scale else None,
        "no_small_scale": False if args.no_small_scale else None,
        "keep_removed": "keep" if args.keep_removed else None,
        "encoding": args.encoding,
    }
    for dest, value in values.items():
        if value is not None:
            section, name = _FLAG_FIELDS[dest][0].split(".")
            flags.setdefault(section, {})[name] = value
    _merge(tree, flags)
    return DenoiseParams.model_validate(tree)


def _load_json(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CliError(f"cannot read parameters {path}: {_os_text(exc)}", EXIT_USAGE) from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CliError(
            f"{path}: not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})",
            EXIT_USAGE,
        ) from exc
    if not isinstance(data, dict):
        raise CliError(f"{path}: parameters must be a JSON object, got {_kind(data)}", EXIT_USAGE)
    return data


def _merge(base: dict[str, Any], override: dict[str, Any]) -> None:
    """Deep-merge ``override`` into ``base`` (objects merge, anything else replaces)."""
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value


def _kind(value: object) -> str:
    return {list: "an array", str: "a string", bool: "a boolean"}.get(
        type(value), "a number" if isinstance(value, int | float) else "null"
    )


def _validation_text(exc: ValidationError) -> str:
    by_path = dict(_FLAG_FIELDS.values())
    parts = []
    for err in exc.errors(include_url=False):
        path = ".".join(str(p) for p in err["loc"]) or "(root)"
        flag = f" [{by_path[path]}]" if path in by_path else ""
        got = f" (got {err['input']!r})" if err["type"] != "missing" else ""
        parts.append(f"{path}{flag}: {err['msg']}{got}")
    return "; ".join(parts)


def _write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary file next to ``path``, then rename it into place."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise CliError(f"cannot write {path}: {exc.strerror or exc}", EXIT_DATA) from exc
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise CliError(f"cannot write {path}: {exc.strerror or exc}", EXIT_DATA) from exc
        raise


def denoise_summary(
    source: Path,
    target: Path,
    out: PlyCloud,
    result: Result,
    read_ms: float,
    write_ms: float,
) -> str:
    """The one-screen report printed after ``scanclean denoise``."""
    c, p = result.counts, result.params
    ls, ss, t = p.large_scale, p.small_scale, result.timings_ms
    n = max(c["input"], 1)
    lines = [
        f"{PROG} denoise: {source} -> {target}",
        f"points    {c['input']:,} input   {c['kept']:,} kept ({100 * c['kept'] / n:.1f} %)   "
        f"{c['outlier']:,} outlier   {c['invalid']:,} invalid",
        f"segments  {c['segments']:,}",
        f"scale     spacing {p.scale.spacing:.4g}   noise {p.scale.noise:.4g}",
    ]
    if ls.enabled:
        residual = "off" if ls.residual_threshold is None else f"{ls.residual_threshold:g} x noise"
        lines.append(
            f"stage 1   radius {ls.radius:.4g}   min_neighbors {ls.min_neighbors}   "
            f"clusters {ls.clusters}   mapping {ls.mapping}   residual {residual}"
        )
    else:
        lines.append("stage 1   off")
    if ss.enabled:
        lines.append(
            f"stage 2   k {ss.k}   h_s {_g(ss.spatial_bandwidth)}   h_n {ss.normal_bandwidth:g}"
            f"   h_k {_g(ss.curvature_bandwidth)}   sigma {_g(ss.sigma_spatial)} / "
            f"{_g(ss.sigma_offset)} / {_g(ss.sigma_curvature)}   passes {ss.passes}"
        )
    else:
        lines.append("stage 2   off")
    stages = "   ".join(f"{name} {t.get(name, 0.0):.0f}" for name in _STAGES)
    lines.append(
        f"time ms   read {read_ms:.0f}   {stages}   denoise {t.get('total', 0.0):.0f}   "
        f"write {write_ms:.0f}"
    )
    lines.append(
        f"output    {out.vertex_count:,} vertices, {out.encoding}, "
        f"properties {' '.join(out.vertex_property_names)}"
    )
    return "\n".join(lines)


_STAGES = ("scale", "large_scale", "small_scale")


def _g(value: float | None) -> str:
    return "auto" if value is None else f"{value:.4g}"


# ------------------------------------------------------------------------------------- info


def _cmd_info(args: argparse.Namespace) -> int:
    source = _source(args)
    cloud = _read(source)
    print(info_text(source, cloud))
    return EXIT_OK


def info_text(source: Path, cloud: PlyCloud) -> str:
    """The report of ``scanclean info``: header facts, counts, spacing and noise."""
    from scanclean.core.plyio import ListProperty

    size = source.stat().st_size if source.is_file() else 0
    lines = [f"file      {source} ({size:,} bytes)", f"format    {cloud.encoding} 1.0"]
    for element in cloud.elements:
        props = ", ".join(
            f"list {p.count_type_name} {p.type_name} {p.name}"
            if isinstance(p, ListProperty)
            else f"{p.type_name} {p.name}"
            for p in element.properties
        )
        lines.append(f"element   {element.name} {element.count:,}: {props or '(no properties)'}")
    lines += [f"comment   {text}" for text in cloud.comments]
    lines += [f"obj_info  {text}" for text in cloud.obj_info]
    points = cloud.points()
    finite = np.isfinite(points).all(axis=1)
    n_finite = int(finite.sum())
    lines.append(f"points    {n_finite:,} finite   {len(points) - n_finite:,} NaN/Inf")
    lines.append(f"spacing   {_spacing_text(points[finite])}")
    return "\n".join(lines)


def _spacing_text(points: Points) -> str:
    from scanclean.core.defaults import measure_scale
    from scanclean.core.neighbors import build_tree
    from scanclean.core.pipeline import MIN_POINTS

    if len(points) < MIN_POINTS:
        return f"n/a (fewer than {MIN_POINTS} finite points)"
    try:
        scale, _ = measure_scale(points, build_tree(points))
    except ScancleanError as exc:
        return f"n/a ({exc})"
    return (
        f"median nearest-neighbour distance {scale.spacing:.6g}   noise estimate {scale.noise:.4g}"
    )


# ---------------------------------------------------------------------------------- helpers


def _source(args: argparse.Namespace) -> Path:
    if args.example and args.input is not None:
        raise CliError("give either IN.ply or --example, not both", EXIT_USAGE)
    if args.example:
        return core.example_path()
    if args.input is None:
        raise CliError("missing IN.ply (or --example)", EXIT_USAGE)
    return cast(Path, args.input)


def _read(path: Path) -> PlyCloud:
    try:
        return core.read_ply(path)
    except PlyFormatError as exc:
        raise CliError(f"{path}: {exc}", EXIT_DATA) from exc
    except IsADirectoryError as exc:
        raise CliError(f"{path}: is a directory, not a PLY file", EXIT_DATA) from exc


def _os_text(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        return f"{where}: {exc.strerror}" if where else exc.strerror
    return str(exc)


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1000.0


class ProgressDisplay:
    """Progress on a text stream, fed by :func:`core.denoise`'s ``progress(stage, fraction)``.

    On a terminal: one line redrawn with ``\\r`` (a bar, the stage, the elapsed time) and
    cleared by :meth:`close`. Elsewhere (a log file, a pipe): one plain line per new stage and
    when a stage completes. Disabled: nothing at all.
    """

    WIDTH = 24

    def __init__(self, stream: TextIO | IO[str], *, enabled: bool = True) -> None:
        self._stream = stream
        self._enabled = enabled
        isatty = getattr(stream, "isatty", None)
        self._tty = bool(isatty and isatty())
        self._start = time.perf_counter()
        self._last: tuple[str, int] | None = None
        self._drawn = False

    def __call__(self, stage: str, fraction: float) -> None:
        if not self._enabled:
            return
        percent = round(100 * min(max(fraction, 0.0), 1.0))
        key = (stage, percent)
        if key == self._last:
            return
        elapsed = time.perf_counter() - self._start
        if self._tty:
            filled = self.WIDTH * percent // 100
            bar = "#" * filled + "-" * (self.WIDTH - filled)
            self._stream.write(
                f"\r{PROG}: [{bar}] {percent:3d}% {stage:<12} {elapsed:6.1f} s\x1b[K"
            )
            self._drawn = True
        elif self._last is None or self._last[0] != stage or percent == 100:
            self._stream.write(f"{PROG}: {stage} {percent}% ({elapsed:.1f} s)\n")
        self._stream.flush()
        self._last = key

    def close(self) -> None:
        """Clear the terminal line (so the summary starts clean)."""
        if self._enabled and self._tty and self._drawn:
            self._stream.write("\r\x1b[K")
            self._stream.flush()
            self._drawn = False
