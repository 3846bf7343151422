"""The ``scanclean`` command line: ``denoise``, ``info``, ``submit`` and ``serve``.

Commands
--------
``scanclean denoise IN.ply -o OUT.ply [--params P.json] [flags] [--json]``
    Read, denoise, write. Parameters come from, in increasing priority: the defaults (or the
    paper's literal settings with ``--paper``), the JSON file, then the flags. Everything is
    validated by :class:`core.params.DenoiseParams`, so errors name the field. ``-`` reads
    standard input / writes standard output. The output format: ``--format``, else
    ``output.format``, else OUT's extension (one naming no format is a usage error), else the
    input's format. Progress goes to stderr (a one-line bar with an
    ETA on a terminal, plain lines otherwise, nothing with ``--quiet``); the summary (a screen
    of text, or one JSON document with ``--json``) goes to stdout, or to stderr when the cloud
    itself goes to stdout.
``scanclean denoise --example -o OUT.ply``
    The same on the bundled example scan (:func:`core.example_path`).
``scanclean info IN.ply [--json]`` (or ``--example``, or ``-``)
    Header facts, finite / non-finite counts, median spacing and noise estimate.
``scanclean submit SCAN.ply... --server URL [-o OUT] [--labels L.npy] [--params P.json]``
    Send scans to a ``scanclean serve`` and fetch the results (:mod:`scanclean._submit`).
``scanclean serve ...``
    The HTTP service (``service.cli.serve_main``, imported only when asked for). With
    ``--example`` it also cleans the bundled example through its own API once it answers and
    prints the console's address and a ``curl`` to try (:mod:`scanclean._showcase`).

Outputs (:mod:`scanclean._files`): a regular file is replaced atomically with the umask's
permissions, a symlink is written through, a FIFO or a device is written directly.

Exit status: 0 success; 1 the data or the file system failed (malformed PLY, degenerate cloud,
unreadable input, unwritable output); 2 the command line or the parameters are wrong; 3 for
``denoise``: every point was removed, nothing written; 3 to 6 for ``submit`` (see
:mod:`scanclean._submit`); 130 interrupted; 141, quietly, when the reader
of stdout went away (``scanclean info … | head``). Every error is one line
``scanclean: error: ...`` on stderr, never a traceback (set ``SCANCLEAN_DEBUG=1`` to get one for
an unexpected error).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import os
import stat
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, TextIO, cast, get_args

import numpy as np
from pydantic import ValidationError

from scanclean import core
from scanclean._files import check_writable, is_stdio, read_input, write_output
from scanclean._progress import PROG, ProgressDisplay
from scanclean.core._types import Points
from scanclean.core.errors import (
    DegenerateInputError,
    ParameterError,
    PlyFormatError,
    ScancleanError,
)
from scanclean.core.formats import (
    EXTENSIONS,
    WRITABLE,
    CloudFormatError,
    MissingExtraError,
    OutputFormatError,
    format_conflict,
    format_of_path,
    is_pts_path,
    kept_rows_conflict,
    output_format,
    read_cloud,
    source_format,
    write_cloud,
)
from scanclean.core.formats.las import HIGH_NOISE, LOW_NOISE
from scanclean.core.params import DenoiseParams, OutputParams

if TYPE_CHECKING:
    from scanclean.core.pipeline import Result
    from scanclean.core.plyio import PlyCloud

__all__ = [
    "EXIT_DATA",
    "EXIT_EMPTY",
    "EXIT_OK",
    "EXIT_USAGE",
    "CliError",
    "ProgressDisplay",
    "main",
]

#: Exit statuses (see the module docstring).
EXIT_OK, EXIT_DATA, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
#: ``denoise`` removed every point: nothing worth writing (the output file is not written).
EXIT_EMPTY = 3
#: stdout's reader went away: 128 + SIGPIPE, what a shell reports for a tool the pipe killed.
EXIT_BROKEN_PIPE = 141
ENCODINGS: tuple[str, ...] = get_args(OutputParams.model_fields["encoding"].annotation)


@dataclass(frozen=True)
class ParamFlag:
    """A command-line flag that sets one :class:`DenoiseParams` field (overrides ``--params``).

    Attributes
    ----------
    flag : str
        The spelling, e.g. ``--k``.
    path : str
        Dotted field path, e.g. ``small_scale.k``.
    help : str
    type : callable, optional
        Converts the argument (flags with a value).
    const : object, optional
        The field value a switch (a flag without a value) sets.
    choices : tuple of str, optional
    """

    flag: str
    path: str
    help: str
    type: Callable[[str], Any] | None = None
    const: Any = None
    choices: tuple[str, ...] | None = None

    @property
    def dest(self) -> str:
        """The argparse destination."""
        return self.flag.lstrip("-").replace("-", "_")

    def add_to(self, parser: argparse.ArgumentParser) -> None:
        """Declare the flag on ``parser``."""
        if self.type is None:
            parser.add_argument(
                self.flag, dest=self.dest, action="store_const", const=self.const, help=self.help
            )
        else:
            parser.add_argument(
                self.flag, dest=self.dest, type=self.type, choices=self.choices, help=self.help
            )


#: The parameter flags of ``denoise`` and ``submit``; a new one is one more entry here.
PARAM_FLAGS: tuple[ParamFlag, ...] = (
    ParamFlag("--radius", "large_scale.radius", "stage-1 sphere radius (absolute)", float),
    ParamFlag("--min-neighbors", "large_scale.min_neighbors", "stage-1 count threshold "
              "(paper: size)", int),
    ParamFlag("--k", "small_scale.k", "stage-2 neighbours (paper: 12)", int),
    ParamFlag("--passes", "small_scale.passes", "stage-2 repetitions (1-5)", int),
    ParamFlag("--no-large-scale", "large_scale.enabled", "skip stage 1", const=False),
    ParamFlag("--no-small-scale", "small_scale.enabled", "skip stage 2", const=False),
    ParamFlag("--keep-removed", "output.removed", "write removed points too", const="keep"),
    ParamFlag("--encoding", "output.encoding", "output encoding (default: same)", str,
              choices=ENCODINGS),
)  # fmt: skip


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
        Exit status (see the module docstring).
    """
    args_list = list(sys.argv[1:] if argv is None else argv)
    try:
        if args_list[:1] == ["serve"]:
            try:
                return _serve(args_list[1:])
            except SystemExit as exc:  # its own --help, a usage error, uvicorn's exit
                return exc.code if isinstance(exc.code, int) else EXIT_OK
        try:
            args = build_parser().parse_args(args_list)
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
    except BrokenPipeError:
        # The reader of stdout went away (`scanclean info … | head`): stop quietly, as Unix
        # tools do, instead of "error: Broken pipe". Python would report the pipe again when
        # it flushes stdout at exit, so stdout goes to /dev/null first.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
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


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command but ``serve`` (which the service parses itself)."""
    parser = _Parser(
        prog=PROG,
        description="Denoise 3D point clouds (Ni, Gu & Wang 2014): outlier removal with fuzzy "
        "c-means, then feature-preserving smoothing with mean shift and a trilateral filter.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", required=True)

    den = sub.add_parser(
        "denoise", help="denoise a scan (PLY, LAS/LAZ, E57, PCD, XYZ)", description=_DENOISE_HELP
    )
    den.set_defaults(command=_cmd_denoise)
    den.add_argument(
        "input", nargs="?", metavar="IN", help="input scan: PLY, LAS/LAZ, E57, PCD or XYZ, "
        "detected by content ('-': stdin)"
    )  # fmt: skip
    den.add_argument(
        "-o", "--output", required=True, metavar="OUT",
        help="output file ('-': stdout); its extension picks the format unless --format "
        "(one naming no format is an error)",
    )  # fmt: skip
    den.add_argument(
        "--format", choices=WRITABLE, help="output format (default: OUT's extension, else "
        "the input's format; E57 input gives PLY)"
    )  # fmt: skip
    den.add_argument(
        "--noise-class", type=int, metavar="N",
        help=f"LAS/LAZ output: ASPRS class of removed points kept with --keep-removed "
        f"(default output.las_noise_class, {LOW_NOISE} low noise; {HIGH_NOISE} high noise)",
    )  # fmt: skip
    den.add_argument("--example", action="store_true", help="use the bundled example scan")
    add_params_arguments(den)
    den.add_argument("--json", action="store_true", help="the summary as one JSON document")
    den.add_argument("-q", "--quiet", action="store_true", help="no progress, no summary")
    # Big scans (core.tiling; README "Big scans").
    den.add_argument(
        "--tile-points", type=_tile_points, metavar="N", help="process in tiles of ≤ N points"
    )
    den.add_argument(
        "--memory-budget",
        type=_size,
        metavar="SIZE",
        help="tile when the estimated peak exceeds SIZE (bytes, or 512M, 3G; 0: no limit, as "
        "the service's SCANCLEAN_WORKER_MEMORY_BYTES=0)",
    )
    den.add_argument("--dask", metavar="ADDR", help="run the tiles on a Dask scheduler (tcp://…)")

    info = sub.add_parser("info", help="describe a scan", description=_INFO_HELP)
    info.set_defaults(command=_cmd_info)
    info.add_argument("input", nargs="?", metavar="IN", help="input scan ('-': stdin)")
    info.add_argument("--example", action="store_true", help="describe the bundled example")
    info.add_argument("--json", action="store_true", help="the report as one JSON document")

    from scanclean import _submit  # the station client; httpx is imported only when it runs

    _submit.add_parser(sub)
    sub.add_parser("serve", help="run the HTTP service (see 'scanclean serve --help')")
    return parser


def add_params_arguments(parser: argparse.ArgumentParser) -> None:
    """``--params``, ``--paper`` and :data:`PARAM_FLAGS` (read back by :func:`build_params`)."""
    parser.add_argument("--params", type=Path, metavar="P.json", help="parameters (JSON object)")
    parser.add_argument("--paper", action="store_true", help="start from the paper's settings")
    for flag in PARAM_FLAGS:
        flag.add_to(parser)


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
    serve_main = cast(Callable[..., int | None], module.serve_main)
    if "--example" in argv:
        from scanclean._showcase import serve_with_example

        return serve_with_example([a for a in argv if a != "--example"], serve_main)
    return serve_main(argv) or EXIT_OK


# ---------------------------------------------------------------------------------- denoise


def _cmd_denoise(args: argparse.Namespace) -> int:
    source = _source(args)
    params = build_params(args)
    target = str(args.output)
    # The flags win over the parameters (output.format, output.las_noise_class), as everywhere.
    asked = args.format or (None if params.output.format == "same" else params.output.format)
    if asked is None:
        check_extension(target)
    try:  # fail before the work, not after it, when OUT.ply cannot be written
        check_writable(target)
    except OSError as exc:
        raise CliError(f"cannot write {target}: {exc.strerror}", EXIT_DATA) from exc
    # With the cloud on stdout, everything else goes to stderr.
    report: TextIO = sys.stderr if is_stdio(target) else sys.stdout
    display = ProgressDisplay(sys.stderr, enabled=not args.quiet)

    # 1. Read.
    clock = time.perf_counter()
    cloud, _ = _read(source)
    read_ms = _ms(clock)

    noise_class = params.output.las_noise_class if args.noise_class is None else args.noise_class
    try:
        fmt = output_format(cloud, asked, path=None if is_stdio(target) else target)
    except ValueError as exc:
        raise CliError(str(exc), EXIT_USAGE) from exc
    # Written into a buffer first, so the path's .pts must be passed on. PTS writes only its
    # own columns: a list property is left out, as the pipeline's columns are.
    pts = not is_stdio(target) and is_pts_path(target)
    conflict = kept_rows_conflict(cloud, fmt, params.output.removed)
    conflict = conflict or (None if pts else format_conflict(cloud, fmt))
    if conflict is not None:  # before the work, not when writing its result
        raise CliError(f"{source}: {conflict}", EXIT_USAGE)

    # 2. Denoise (``out`` carries the output encoding asked for).
    from scanclean.core.pipeline import EverythingRemovedWarning

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", EverythingRemovedWarning)  # said below, once
            out, result = _denoise_big(cloud, params, args, display)
    except DegenerateInputError as exc:
        raise CliError(f"{source}: {exc}", EXIT_DATA) from exc
    finally:
        display.close()
    if result.counts["kept"] == 0 and params.output.removed == "drop":
        c = result.counts
        raise CliError(
            f"{source}: every point was removed ({c.get('count_test', 0)} by the count test, "
            f"{c.get('residual_test', 0)} by the residual test, {c['invalid']} invalid); "
            f"{target} was not written",
            EXIT_EMPTY,
        )

    # 3. Write (atomically for a regular file: a failed run never leaves half a file).
    clock = time.perf_counter()
    try:
        buffer = io.BytesIO()
        write_cloud(buffer, out, format=fmt, noise_class=noise_class, pts=pts)
        write_output(target, buffer.getvalue())
    except OutputFormatError as exc:  # the output asked for, not the data, is at fault
        raise CliError(f"cannot write {target}: {exc}", EXIT_USAGE) from exc
    except (CloudFormatError, MissingExtraError) as exc:
        raise CliError(f"cannot write {target}: {exc}", EXIT_DATA) from exc
    except OSError as exc:
        raise CliError(f"cannot write {target}: {exc.strerror or exc}", EXIT_DATA) from exc
    write_ms = _ms(clock)

    run = DenoiseRun(source, target, out, result, read_ms, write_ms)
    if args.json:
        print(json.dumps(denoise_document(run), indent=2), file=report)
    elif not args.quiet:
        print(denoise_summary(run), file=report)
    return EXIT_OK


def check_extension(target: str, choose: str = "--format") -> None:
    """Refuse an output whose extension names no format (no format asked for otherwise);
    ``choose`` says how the command asks for one instead.

    ``output_format`` falls back to the input's format for such a path, as a service writing
    to a fixed file name needs; on the command line ``-o scan.obj`` would silently get PLY.
    Without an extension (``-``, ``/dev/stdout``, ``out``) the input's format is still right,
    and so it is for a FIFO or a device, whose name says nothing about a format.
    """
    suffix = Path(target).suffix
    if is_stdio(target) or not suffix or format_of_path(target) is not None:
        return
    try:
        if not stat.S_ISREG(os.stat(target).st_mode):
            return
    except OSError:  # a new file (or one check_writable will explain)
        pass
    known = " ".join(ext for ext, fmt in EXTENSIONS.items() if fmt in WRITABLE)
    raise CliError(
        f"{target}: no format has the extension {suffix!r}; known: {known} (or choose one "
        f"with {choose})",
        EXIT_USAGE,
    )


def _denoise_big(
    cloud: PlyCloud, params: DenoiseParams, args: argparse.Namespace, display: ProgressDisplay
) -> tuple[PlyCloud, Result]:
    """``denoise_cloud``, or in tiles when ``--tile-points`` is given, the estimated peak
    exceeds ``--memory-budget``, or ``--dask`` is given (then at least one tile per Dask worker
    thread), the tiles run here one after the other or on the cluster."""
    from scanclean.core.pipeline import cloud_output, with_scan_viewpoint
    from scanclean.core.tiling import (
        CLOUD_BYTES,
        DRIVER_BYTES,
        TileMap,
        denoise_tiled,
        tile_points_for_budget,
    )

    n = cloud.vertex_count
    tile: int | None = args.tile_points
    if tile is None and args.memory_budget:  # 0: no limit
        try:
            # This process also holds the cloud as read and the cloud to write.
            driver = DRIVER_BYTES + CLOUD_BYTES
            tile = tile_points_for_budget(n, args.memory_budget, params, driver_bytes=driver)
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
        params = with_scan_viewpoint(cloud, params)  # as denoise_cloud does
        result = denoise_tiled(
            cloud.points(), params, tile_points=tile, map_tiles=map_tiles, progress=display
        )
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
    """``--memory-budget``: bytes, or a number with K, M, G or T (binary multiples); 0 for no
    limit."""
    units = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
    scale = units.get(text[-1:].upper(), 1)
    try:
        size = int(float(text[:-1] if scale > 1 else text) * scale)
    except (ValueError, OverflowError):  # OverflowError: 'inf'
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (e.g. 3G)") from None
    if size < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {text!r}")
    return size


def build_params(args: argparse.Namespace) -> DenoiseParams:
    """Merge defaults (or ``--paper``), the ``--params`` JSON file and the flags; validate.

    Raises
    ------
    CliError
        The JSON file cannot be read or is not a JSON object (exit status 2).
    pydantic.ValidationError
        A value is out of bounds or a field is unknown; the message names the field.
    """
    return DenoiseParams.model_validate(params_tree(args))


def params_tree(args: argparse.Namespace) -> dict[str, Any]:
    """The parameters asked for on the command line, as a JSON object (not yet validated)."""
    tree: dict[str, Any] = (
        DenoiseParams.paper().model_dump(exclude_unset=True) if args.paper else {}
    )
    if args.params is not None:
        _merge(tree, _load_json(args.params))
    flags: dict[str, Any] = {}
    for flag in PARAM_FLAGS:
        value = getattr(args, flag.dest)
        if value is not None:
            section, name = flag.path.split(".")
            flags.setdefault(section, {})[name] = value
    _merge(tree, flags)
    return tree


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
    by_path = {flag.path: flag.flag for flag in PARAM_FLAGS}
    parts = []
    for err in exc.errors(include_url=False):
        path = ".".join(str(p) for p in err["loc"]) or "(root)"
        flag = f" [{by_path[path]}]" if path in by_path else ""
        got = f" (got {err['input']!r})" if err["type"] != "missing" else ""
        parts.append(f"{path}{flag}: {err['msg']}{got}")
    return "; ".join(parts)


@dataclass(frozen=True)
class DenoiseRun:
    """One ``scanclean denoise``: what was read and written, the result and the I/O times."""

    source: str
    target: str
    out: PlyCloud
    result: Result
    read_ms: float
    write_ms: float

    def timings_ms(self) -> dict[str, float]:
        """Read, each stage, the whole denoise, write (ms)."""
        t = self.result.timings_ms
        stages = {name: round(t.get(name, 0.0), 3) for name in _STAGES}
        total = round(t.get("total", 0.0), 3)
        return {"read": round(self.read_ms, 3), **stages, "denoise": total,
                "write": round(self.write_ms, 3)}  # fmt: skip


def denoise_summary(run: DenoiseRun) -> str:
    """The one-screen report printed after ``scanclean denoise``."""
    source, target, out = run.source, run.target, run.out
    c, p = run.result.counts, run.result.params
    ls, ss = p.large_scale, p.small_scale
    n = max(c["input"], 1)
    lines = [
        f"{PROG} denoise: {source} -> {target}",
        f"points    {c['input']:,} input   {c['kept']:,} kept ({100 * c['kept'] / n:.1f} %)   "
        f"{c['outlier']:,} outlier   {c['invalid']:,} invalid"
        + (f"   {c['duplicates']:,} repeats" if c.get("duplicates") else ""),
        f"segments  {c['segments']:,}",
        f"scale     spacing {p.scale.spacing:.4g}   noise {p.scale.noise:.4g}"
        + (
            f"   {c['noise_regimes']} parts of unlike noise (the largest part's parameters)"
            if c.get("noise_regimes", 1) > 1
            else ""
        ),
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
    timings = "   ".join(f"{name} {ms:.0f}" for name, ms in run.timings_ms().items())
    lines.append(f"time ms   {timings}")
    lines.append(
        f"output    {out.vertex_count:,} vertices, {out.encoding}, "
        f"properties {' '.join(out.vertex_property_names)}"
    )
    return "\n".join(lines)


def denoise_document(run: DenoiseRun) -> dict[str, Any]:
    """What ``scanclean denoise --json`` prints: the summary as one JSON object."""
    result, out = run.result, run.out
    return {
        "input": run.source,
        "output": run.target,
        "counts": {k: int(v) for k, v in result.counts.items()},
        "scale": {"spacing": result.params.scale.spacing, "noise": result.params.scale.noise},
        "params": result.params.model_dump(mode="json"),
        "timings_ms": run.timings_ms(),
        "written": {
            "vertices": out.vertex_count,
            "encoding": out.encoding,
            "properties": list(out.vertex_property_names),
        },
    }


_STAGES = ("scale", "large_scale", "small_scale")


def _g(value: float | None) -> str:
    return "auto" if value is None else f"{value:.4g}"


# ------------------------------------------------------------------------------------- info


def _cmd_info(args: argparse.Namespace) -> int:
    source = _source(args)
    cloud, size = _read(source)
    doc = info_document(source, size, cloud)
    print(json.dumps(doc, indent=2) if args.json else info_text(doc))
    return EXIT_OK


def info_document(source: str, size: int, cloud: PlyCloud) -> dict[str, Any]:
    """What ``scanclean info`` reports: header facts, counts, spacing and noise."""
    from scanclean.core.plyio import ListProperty

    elements = [
        {
            "name": element.name,
            "count": element.count,
            "properties": [
                {"name": p.name, "type": f"list {p.count_type_name} {p.type_name}"}
                if isinstance(p, ListProperty)
                else {"name": p.name, "type": p.type_name}
                for p in element.properties
            ],
        }
        for element in cloud.elements
    ]
    points = cloud.points()
    finite = np.isfinite(points).all(axis=1)
    n_finite = int(finite.sum())
    fmt = source_format(cloud)
    return {
        "file": source,
        "bytes": size,
        # A PLY's encoding; any other format's name (the cloud read from a LAS carries the
        # encoding of a PLY it could be written as, which info printed as the file's).
        "format": cloud.encoding if fmt == "ply" else fmt,
        "elements": elements,
        "comments": list(cloud.comments),
        "obj_info": list(cloud.obj_info),
        "points": {"finite": n_finite, "non_finite": len(points) - n_finite},
        "scale": _scale(points[finite]),
    }


def info_text(doc: dict[str, Any]) -> str:
    """The text form of :func:`info_document`."""
    version = (
        " 1.0" if doc["format"] in ("ascii", "binary_little_endian", "binary_big_endian") else ""
    )
    lines = [
        f"file      {doc['file']} ({doc['bytes']:,} bytes)",
        f"format    {doc['format']}{version}",
    ]
    for element in doc["elements"]:
        props = ", ".join(f"{p['type']} {p['name']}" for p in element["properties"])
        lines.append(
            f"element   {element['name']} {element['count']:,}: {props or '(no properties)'}"
        )
    lines += [f"comment   {text}" for text in doc["comments"]]
    lines += [f"obj_info  {text}" for text in doc["obj_info"]]
    pts, scale = doc["points"], doc["scale"]
    lines.append(f"points    {pts['finite']:,} finite   {pts['non_finite']:,} NaN/Inf")
    if "spacing" in scale:
        lines.append(
            f"spacing   median nearest-neighbour distance {scale['spacing']:.6g}   "
            f"noise estimate {scale['noise']:.4g}"
        )
    else:
        lines.append(f"spacing   n/a ({scale['unavailable']})")
    return "\n".join(lines)


def _scale(points: Points) -> dict[str, Any]:
    from scanclean.core.pipeline import MIN_POINTS, measure

    if len(points) < MIN_POINTS:
        return {"unavailable": f"fewer than {MIN_POINTS} finite points"}
    try:
        scale = measure(points)  # as `denoise` measures it, so the two print the same
    except ScancleanError as exc:
        return {"unavailable": str(exc)}
    return {"spacing": scale.spacing, "noise": scale.noise}


# ---------------------------------------------------------------------------------- helpers


def _source(args: argparse.Namespace) -> str:
    if args.example and args.input is not None:
        raise CliError("give either IN.ply or --example, not both", EXIT_USAGE)
    if args.example:
        return str(core.example_path())
    if args.input is None:
        raise CliError("missing IN.ply (or --example)", EXIT_USAGE)
    return str(args.input)


def _read(source: str) -> tuple[PlyCloud, int]:
    """The cloud in ``source`` (``-``: stdin; any format :func:`read_cloud` detects) and its
    size in bytes."""
    if Path(source).is_dir():
        raise CliError(f"{source}: is a directory, not a scan file", EXIT_DATA)
    try:
        if is_stdio(source):
            data = read_input(source)
            return read_cloud(data), len(data)
        return read_cloud(source), Path(source).stat().st_size
    except (PlyFormatError, CloudFormatError, MissingExtraError) as exc:
        name = "standard input" if is_stdio(source) else source
        raise CliError(f"{name}: {exc}", EXIT_DATA) from exc


def _os_text(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        return f"{where}: {exc.strerror}" if where else exc.strerror
    return str(exc)


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1000.0
