"""``scanclean submit``: send scans to a ``scanclean serve`` and fetch the results.

``scanclean submit SCAN.ply --server URL [--api-key K] [-o CLEAN.ply] [--labels L.npy]``
    One scan: upload, wait (progress on stderr), write the cleaned scan (default
    ``SCAN.clean.<ext>`` beside the scan, in the scan's format; E57 gives PLY) and, with
    ``--labels``, one label per input point as ``.npy``.
``scanclean submit A.ply B.ply 'scans/*.ply' folder/ --server URL [-o DIR] [--labels DIR]``
    Many scans (files, quoted globs, folders of ``*.ply``), at most ``--jobs`` in flight;
    ``-o`` and ``--labels`` then name folders. A path that ends with ``/`` names a folder
    whatever the number of scans, and is created (parents too) if missing. A scan that is
    the output of another one in the same run (``s1.clean.ply`` beside ``s1.ply``, left by an
    earlier run) is skipped, with a line on stderr.

One line per finished scan on stdout; progress on stderr.

Parameters: ``--params P.json``, ``--paper`` and the same flags as ``denoise``. The key can also
come from ``SCANCLEAN_API_KEY``. Retries, back-off and idempotency: :mod:`scanclean.client`.

Exit status: 0 every scan done; 1 a scan or a local file is bad (``malformed-ply``,
``malformed-scan``, ``unsupported-format``, ``format-not-installed``, ``degenerate-input``,
``everything-removed``, ``too-many-points``, ``upload-too-large``, unreadable input, unwritable
output); 2 usage or parameters (``invalid-params``); 3 the API key was refused
(``unauthorized``); 4 the service stayed unavailable (overloaded, draining, its data disk full,
unreachable, its Dask cluster lost) past ``--max-wait``, or lost its cluster while the job ran;
5 the job failed on the service (worker crash, timeout, internal error). With several scans
the status is the largest of theirs, and every scan is attempted.
"""

from __future__ import annotations

import argparse
import asyncio
import glob
import io
import json
import math
import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scanclean._files import check_writable, is_stdio, write_output
from scanclean._progress import PROG, ProgressDisplay

if TYPE_CHECKING:
    from scanclean.client import AsyncClient, JobDocument, Outcome, RemoteError

EXIT_DATA, EXIT_USAGE, EXIT_AUTH, EXIT_UNAVAILABLE, EXIT_JOB_FAILED = 1, 2, 3, 4, 5
#: Problem types -> exit status (anything else: EXIT_JOB_FAILED).
_STATUS_OF_KIND = {
    "malformed-ply": EXIT_DATA,
    "degenerate-input": EXIT_DATA,
    "too-many-points": EXIT_DATA,
    "upload-too-large": EXIT_DATA,
    "unsupported-media-type": EXIT_DATA,
    "unsupported-format": EXIT_DATA,
    "format-not-installed": EXIT_DATA,
    "malformed-scan": EXIT_DATA,
    "everything-removed": EXIT_DATA,
    "invalid-params": EXIT_USAGE,
    "invalid-request": EXIT_USAGE,
    "idempotency-key-reused": EXIT_USAGE,
    "unauthorized": EXIT_AUTH,
    "unavailable": EXIT_UNAVAILABLE,
    "overloaded": EXIT_UNAVAILABLE,
    "draining": EXIT_UNAVAILABLE,
    "storage-unavailable": EXIT_UNAVAILABLE,
    "cluster-unavailable": EXIT_UNAVAILABLE,
}


def exit_status(problem: RemoteError) -> int:
    """The exit status of ``scanclean submit`` for a problem (see the module docstring)."""
    return _STATUS_OF_KIND.get(problem.kind, EXIT_JOB_FAILED)


_HELP = (
    "Upload scans to a scanclean service, wait for their jobs (honouring 503 Retry-After, "
    "riding out restarts) and write the cleaned PLYs and, with --labels, the labels (.npy). "
    "Several scans: -o and --labels name folders, --jobs bound the scans in flight."
)


def add_parser(sub: Any) -> None:
    """Declare ``submit`` on the ``scanclean`` sub-command parsers ``sub``."""
    from scanclean.cli import add_params_arguments

    p = sub.add_parser("submit", help="denoise scans on a scanclean service", description=_HELP)
    p.set_defaults(command=run)
    p.add_argument("scans", nargs="+", metavar="SCAN", help="PLY files, globs or folders")
    p.add_argument(
        "--server", required=True, type=_server_url, metavar="URL", help="e.g. http://host:8000"
    )
    p.add_argument("--api-key", metavar="KEY", help="bearer key (default: $SCANCLEAN_API_KEY)")
    p.add_argument(
        "-o", "--output", metavar="OUT",
        help="cleaned scan, or a folder (for many scans; ending with '/': created if missing)",
    )  # fmt: skip
    p.add_argument(
        "--labels", metavar="L.npy",
        help="labels as .npy, or a folder (for many scans; ending with '/': created if missing)",
    )  # fmt: skip
    add_params_arguments(p)
    p.add_argument("--jobs", type=int, default=4, metavar="N", help="scans in flight (4)")
    p.add_argument(
        "--max-wait",
        type=_max_wait,
        default=300.0,
        metavar="S",
        help="seconds to keep retrying an unavailable service, per request (300)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress")


def _server_url(text: str) -> str:
    """``--server``: a service URL (:func:`scanclean.client.service_url`)."""
    from scanclean.client import service_url

    try:
        return service_url(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _max_wait(text: str) -> float:
    """``--max-wait``: seconds, finite and not negative.

    NaN would never compare greater than the time waited (retrying for ever), a negative
    limit would mean nothing.
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds >= 0, got {text}")
    return value


@dataclass(frozen=True)
class _Task:
    scan: Path
    output: Path
    labels: Path | None

    def writes(self) -> list[Path]:
        """The files this task writes (``-`` for stdout is none)."""
        return [p for p in (self.output, self.labels) if p is not None and not is_stdio(p)]


def run(args: argparse.Namespace) -> int:
    """Run ``scanclean submit`` (parsed ``args``); the exit status."""
    from scanclean.cli import EXIT_OK, CliError, build_params, check_extension

    chosen = build_params(args)
    params = chosen.model_dump_json(exclude_unset=True)
    if args.jobs < 1:
        raise CliError("--jobs must be at least 1", EXIT_USAGE)
    tasks = _skip_outputs(_tasks(expand_scans(args.scans), args.output, args.labels))
    if chosen.output.format == "same":  # else the result is in that format (_asking_for)
        for task in tasks:
            check_extension(str(task.output), "output.format in --params")
    for task in tasks:
        for path in (task.output, task.labels):
            if path is not None:
                try:
                    check_writable(path)
                except OSError as exc:
                    raise CliError(f"cannot write {path}: {exc.strerror}", EXIT_DATA) from exc
    api_key = args.api_key or os.environ.get("SCANCLEAN_API_KEY") or None
    in_flight: dict[Path, str] = {}  # scan → its job, until its result is written
    try:
        statuses = asyncio.run(_submit_all(tasks, args, api_key, params, in_flight))
    except KeyboardInterrupt:
        # Ctrl-C stops the waiting, not the jobs: say where each one's result will be.
        base = args.server.rstrip("/")
        for scan, job_id in in_flight.items():
            print(
                f"{PROG}: {scan}: job {job_id} goes on at {base}; its result: "
                f"{base}/v1/jobs/{job_id}/result",
                file=sys.stderr,
            )
        raise
    return max(statuses, default=EXIT_OK)


def expand_scans(patterns: Iterable[str]) -> list[Path]:
    """Files named, matched by a glob, or ``*.ply`` in a folder, in order, each once."""
    from scanclean.cli import CliError

    found: dict[Path, None] = {}
    for pattern in patterns:
        path = Path(pattern)
        if path.is_dir():
            matches = sorted(path.glob("*.ply"))
        elif glob.has_magic(pattern):
            matches = sorted(Path(m) for m in glob.glob(pattern, recursive=True))
        else:
            matches = [path]
        if not matches:
            raise CliError(f"{pattern}: no PLY file there", EXIT_DATA)
        found.update(dict.fromkeys(matches))
    return list(found)


def _clean_name(scan: Path) -> str:
    """``<stem>.clean.<ext>``: the service answers in the scan's own format (E57 in PLY)."""
    from scanclean.core.formats import format_of_path

    fmt = format_of_path(scan)
    suffix = scan.suffix.lower() if fmt is not None and fmt != "e57" else ".ply"
    return f"{scan.stem}.clean{suffix}"


def _tasks(scans: list[Path], output: str | None, labels: str | None) -> list[_Task]:
    """Where each scan's result and labels go; the folders ``-o`` and ``--labels`` name are
    created (see :func:`_folder`) once the command line is known to be right."""
    from scanclean.cli import CliError

    many = len(scans) > 1
    out_dir, labels_dir = _folder("-o", output, many), _folder("--labels", labels, many)
    tasks = []
    for scan in scans:
        if out_dir is not None:
            out = out_dir / _clean_name(scan)
        else:
            out = Path(output) if output else scan.with_name(_clean_name(scan))
        if labels_dir is not None:
            label: Path | None = labels_dir / f"{scan.stem}.labels.npy"
        else:
            label = Path(labels) if labels else None
        tasks.append(_Task(scan, out, label))
    # The paths written, not the scans' names: a/s.ply and b/s.ply beside themselves do not
    # clash, s.ply and s.las into one --labels folder do.
    writer: dict[Path, Path] = {}
    for task in tasks:
        for path in task.writes():
            other = writer.setdefault(path.resolve(), task.scan)
            if other != task.scan:
                raise CliError(f"{other} and {task.scan} would both write {path}", EXIT_USAGE)
    for folder, given in ((out_dir, output), (labels_dir, labels)):
        if folder is not None:
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise CliError(f"cannot create folder {given}: {exc.strerror}", EXIT_DATA) from exc
    return tasks


def _folder(name: str, path: str | None, many: bool) -> Path | None:
    """The folder that ``-o`` or ``--labels`` (``name``) names, or None when it names a file.

    ``path`` names a folder when it is one or ends with a separator (``cleaned/``: created
    with its parents if missing); with several scans it must. The separator, not the number
    of scans, asks for a new folder: a glob that matches one file more than meant must not
    turn ``-o clean.ply`` into a folder.

    Raises
    ------
    CliError
        Several scans and ``path`` names no folder (exit status 2).
    """
    from scanclean.cli import CliError

    if path is None:
        return None
    if Path(path).is_dir() or path.endswith(("/", os.sep)):
        return Path(path)
    if many:
        raise CliError(
            f"with several scans {name} must be a folder: an existing one, or one to create "
            f"ending with '/' (got {path})",
            EXIT_USAGE,
        )
    return None


def _skip_outputs(tasks: list[_Task]) -> list[_Task]:
    """``tasks`` but those whose scan another task writes, each skipped with a line on stderr.

    ``'scans/*.ply'`` run again matches the last run's ``s1.clean.ply`` beside ``s1.ply``:
    submitted, it would come back as ``s1.clean.clean.ply``, and be read while the job of
    ``s1.ply`` replaces it. Paths are compared resolved (``./a.ply`` is ``a.ply``).
    """
    writers: dict[Path, _Task] = {}
    for task in tasks:
        for path in task.writes():
            writers.setdefault(path.resolve(), task)
    kept = []
    for task in tasks:
        writer = writers.get(task.scan.resolve(), task)
        if writer is task:
            kept.append(task)
        else:
            print(
                f"{PROG}: {task.scan}: skipped, it is an output of {writer.scan} in this run",
                file=sys.stderr,
            )
    return kept


def _asking_for(params: str, output: Path) -> str:
    """``params`` (JSON) asking for the format ``output``'s extension names, when they leave
    the format to the scan (``output.format`` "same"): the service answers in the scan's own
    format, so ``-o x.ply`` for a LAS scan was LAS bytes under a PLY name. An output with no
    writable format's extension, and ``-o -``, leave ``params`` as they are."""
    from scanclean.core.formats import WRITABLE, format_of_path

    fmt = None if is_stdio(output) else format_of_path(output)
    doc = json.loads(params or "{}")
    asked = doc.setdefault("output", {})
    if fmt not in WRITABLE or asked.get("format", "same") != "same":
        return params
    asked["format"] = fmt
    return json.dumps(doc)


async def _submit_all(
    tasks: list[_Task],
    args: argparse.Namespace,
    api_key: str | None,
    params: str,
    in_flight: dict[Path, str],
) -> list[int]:
    from scanclean.client import AsyncClient, RetryPolicy

    policy = RetryPolicy(max_wait_s=args.max_wait)
    gate = asyncio.Semaphore(args.jobs)
    async with AsyncClient(args.server, api_key, policy=policy, max_connections=args.jobs) as c:
        many = len(tasks) > 1

        async def one(task: _Task) -> int:
            async with gate:
                return await _submit_one(c, task, params, args.quiet, many, in_flight)

        return list(await asyncio.gather(*(one(task) for task in tasks)))


async def _submit_one(
    client: AsyncClient,
    task: _Task,
    params: str,
    quiet: bool,
    many: bool,
    in_flight: dict[Path, str],
) -> int:
    from scanclean.client import RemoteError

    # Several scans at once share stderr: plain lines, each naming its scan.
    display = ProgressDisplay(
        sys.stderr, enabled=not quiet, label=task.scan.name if many else "", redraw=not many
    )

    def on_job(job: JobDocument) -> None:
        in_flight[task.scan] = job["id"]
        progress = job.get("progress") or {}
        display(str(progress.get("stage", job["status"])), float(progress.get("fraction", 0)))

    try:
        # Opened to be refused now if it cannot be read; the upload reads it as it is sent
        # (never whole in memory: it was held three times, 320 MB for a 112 MB scan).
        await asyncio.to_thread(_check_readable, task.scan)
    except OSError as exc:
        display.close()
        return _report(task, f"cannot read {task.scan}: {exc.strerror or exc}", EXIT_DATA)
    try:
        try:
            # The result streams to a file beside task.output, renamed to it once whole: not
            # held in memory (a 2M-point ASCII result: 169 MB), and no half file if cut short.
            outcome: Outcome = await client.denoise(
                task.scan, filename=task.scan.name, params=_asking_for(params, task.output),
                labels=task.labels is not None, on_job=on_job, output=task.output,
            )  # fmt: skip
        finally:
            display.close()
        if task.labels is not None and outcome.labels is not None:
            buffer = io.BytesIO()
            np.save(buffer, outcome.labels)
            write_output(task.labels, buffer.getvalue())
    except RemoteError as exc:  # the job ended (failed) or never was
        in_flight.pop(task.scan, None)
        return _report(task, str(exc), exit_status(exc))
    except OSError as exc:
        in_flight.pop(task.scan, None)
        if exc.filename is not None and os.fspath(exc.filename) == os.fspath(task.scan):
            # the scan changed, or could no longer be read, while it was being sent
            return _report(task, f"cannot read {task.scan}: {exc.strerror or exc}", EXIT_DATA)
        return _report(task, f"cannot write: {exc.strerror or exc}", EXIT_DATA)
    # (Left in in_flight when cancelled: Ctrl-C names the job that goes on.)
    in_flight.pop(task.scan, None)
    counts = (outcome.job.get("stats") or {}).get("counts", {})
    print(
        f"{task.scan} -> {task.output}: {counts.get('kept', 0):,} of {counts.get('input', 0):,} "
        f"points kept (job {outcome.job['id']})",
        file=sys.stderr if is_stdio(task.output) else sys.stdout,  # '-o -': the cloud is there
        flush=True,
    )
    return 0


def _check_readable(path: Path) -> None:
    """Raise the :class:`OSError` of opening ``path`` to read it, if any."""
    with path.open("rb"):
        pass


def _report(task: _Task, message: str, status: int) -> int:
    print(f"{PROG}: error: {task.scan}: {' '.join(message.split())}", file=sys.stderr)
    return status
