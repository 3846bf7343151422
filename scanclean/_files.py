"""Reading inputs and writing outputs the way command-line tools are expected to.

``-`` is standard input or output. An output that is a regular file (or does not exist yet) is
written to a temporary file beside it and renamed into place, so a failed run never leaves a
half-written file; the new file gets the permissions a plain ``open()`` would give it (0666
less the umask), a replaced file keeps its own. A symlink is written through (its target is
replaced, the link stays). Anything else that exists — a FIFO, a character device such as
``/dev/null`` or ``/dev/stdout``, a socket — is opened and written directly: renaming over it
would replace the device node or the pipe with a plain file.

:func:`write_output` writes bytes held in memory; :func:`output_file` gives a file to write a
big output into piece by piece (a download), with the same outcome.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

#: The name meaning standard input (for a reader) or standard output (for a writer).
STDIO = "-"


def is_stdio(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is the conventional ``-``."""
    return os.fspath(path) == STDIO


def read_input(path: str | os.PathLike[str]) -> bytes:
    """The bytes of ``path``, or of standard input for ``-``."""
    if is_stdio(path):
        return sys.stdin.buffer.read()
    return Path(path).read_bytes()


def check_writable(path: str | os.PathLike[str]) -> None:
    """Raise :class:`OSError` now (before any work) if ``path`` can certainly not be written.

    Raises
    ------
    IsADirectoryError
        ``path`` is a folder.
    FileNotFoundError
        The folder that would hold ``path`` does not exist.
    """
    if is_stdio(path):
        return
    target = Path(os.path.realpath(path))
    if target.is_dir():
        raise IsADirectoryError(0, "is a directory", os.fspath(path))
    if not target.parent.is_dir():
        raise FileNotFoundError(0, "its folder does not exist", os.fspath(path))


def write_output(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` (``-``: standard output); see the module docstring.

    Raises
    ------
    OSError
        The file cannot be written; nothing is left behind for a regular file.
    """
    if is_stdio(path):
        _write_stdout(io.BytesIO(data))
        return
    target, mode = _target(path)
    if mode is not None and not stat.S_ISREG(mode):
        with target.open("wb") as stream:  # FIFO, device, socket: write into it
            stream.write(data)
        return
    with _replacing(target, mode) as stream:
        stream.write(data)


@contextlib.contextmanager
def output_file(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """A file (binary, seekable) whose content becomes ``path``'s when the block ends without
    an error (``-``: standard output); see the module docstring. Until then ``path`` is left
    as it was.

    A regular file is written beside ``path`` and renamed into place. Standard output, a
    FIFO or a device get the content from an anonymous temporary file once the block is over:
    a writer that must start over (a download whose server ignores ranges) can rewind it.

    Raises
    ------
    OSError
        The file cannot be written; nothing is left behind for a regular file.
    """
    if is_stdio(path):
        with tempfile.TemporaryFile() as spool:
            yield spool
            spool.seek(0)
            _write_stdout(spool)
        return
    target, mode = _target(path)
    if mode is not None and not stat.S_ISREG(mode):
        with tempfile.TemporaryFile() as spool:
            yield spool
            spool.seek(0)
            with target.open("wb") as stream:  # FIFO, device, socket: write into it
                shutil.copyfileobj(spool, stream)
        return
    with _replacing(target, mode) as stream:
        yield stream


def _target(path: str | os.PathLike[str]) -> tuple[Path, int | None]:
    """The file ``path`` names, through symlinks (chains of them included), and its
    ``st_mode`` (``None``: it does not exist yet)."""
    target = Path(os.path.realpath(path))
    try:
        return target, target.stat().st_mode
    except FileNotFoundError:
        return target, None


def _write_stdout(source: BinaryIO) -> None:
    sys.stdout.flush()
    shutil.copyfileobj(source, sys.stdout.buffer)
    sys.stdout.buffer.flush()


@contextlib.contextmanager
def _replacing(target: Path, mode: int | None) -> Iterator[BinaryIO]:
    """A temporary file beside ``target`` that replaces it when the block ends without an
    error, with ``target``'s permissions (``mode``, ``None`` for a new file); removed
    otherwise."""
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as stream:
            yield stream
            # mkstemp creates 0600; give the file what open() would have given it.
            os.chmod(stream.fileno(), _new_file_mode() if mode is None else stat.S_IMODE(mode))
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _new_file_mode() -> int:
    """0666 less the process umask (read by setting it back at once: there is no getter)."""
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask
