"""Reading inputs and writing outputs the way command-line tools are expected to.

``-`` is standard input or output. An output that is a regular file (or does not exist yet) is
written to a temporary file beside it and renamed into place, so a failed run never leaves a
half-written file; the new file gets the permissions a plain ``open()`` would give it (0666
less the umask), a replaced file keeps its own. A symlink is written through (its target is
replaced, the link stays). Anything else that exists — a FIFO, a character device such as
``/dev/null`` or ``/dev/stdout``, a socket — is opened and written directly: renaming over it
would replace the device node or the pipe with a plain file.
"""

from __future__ import annotations

import os
import stat
import sys
import tempfile
from pathlib import Path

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
        sys.stdout.flush()
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
        return
    target = Path(os.path.realpath(path))  # through symlinks, chains of them included
    try:
        mode = target.stat().st_mode
    except FileNotFoundError:
        mode = None
    if mode is not None and not stat.S_ISREG(mode):
        with target.open("wb") as stream:  # FIFO, device, socket: write into it
            stream.write(data)
        return
    _replace_atomically(target, data, None if mode is None else stat.S_IMODE(mode))


def _replace_atomically(target: Path, data: bytes, keep_mode: int | None) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as stream:
            stream.write(data)
            # mkstemp creates 0600; give the file what open() would have given it.
            os.chmod(stream.fileno(), _new_file_mode() if keep_mode is None else keep_mode)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _new_file_mode() -> int:
    """0666 less the process umask (read by setting it back at once: there is no getter)."""
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask
