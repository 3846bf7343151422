"""The library's exceptions.

One small hierarchy, so callers (the CLI, the HTTP service) map whole families at once:

* :class:`ScancleanError` — base of everything raised on purpose.
* :class:`PlyFormatError` — the input is not a PLY file we can read; carries the element, the
  line (ASCII or header) or byte offset (binary) and the property where known.
* :class:`InvalidPointsError` — an array given to :func:`core.pipeline.denoise` is not
  ``(n, 3)`` real numbers (another shape, ragged rows, strings, complex values).
* :class:`DegenerateInputError` — the file is fine but the cloud cannot be denoised as asked
  (no finite point, fewer points than a stage needs).
* :class:`ParameterError` — parameters that are valid one by one but not together, or that the
  cloud cannot support (e.g. a zero point spacing with no absolute length given).
"""

from __future__ import annotations

#: Longest excerpt of user input (a token, a name) quoted in an error message.
QUOTE_LIMIT = 40


def shorten(text: str, limit: int = QUOTE_LIMIT) -> str:
    """``text``, or its first ``limit`` characters and ``…`` when longer.

    Error messages quote the offending input so a user can find it, but a quote must never
    grow with the input: one 20 MB junk token must not make a 20 MB message (it ends up in job
    state files and HTTP answers).
    """
    return text if len(text) <= limit else text[:limit] + "…"


class ScancleanError(Exception):
    """Base class of every error the library raises on purpose."""


class PlyFormatError(ScancleanError, ValueError):
    """Malformed or unsupported PLY input.

    Parameters
    ----------
    message : str
        What is wrong, in words a user can act on.
    element : str, optional
        Name of the PLY element being read (``"vertex"``, ``"face"`` ...).
    line : int, optional
        1-based line number in the file (header, or ASCII body).
    row : int, optional
        0-based row of ``element`` being read.
    prop : str, optional
        Name of the property being read.
    offset : int, optional
        Byte offset in the file (binary bodies).
    """

    def __init__(
        self,
        message: str,
        *,
        element: str | None = None,
        line: int | None = None,
        row: int | None = None,
        prop: str | None = None,
        offset: int | None = None,
    ) -> None:
        self.message = message
        self.element = element
        self.line = line
        self.row = row
        self.prop = prop
        self.offset = offset
        super().__init__(str(self))

    def __str__(self) -> str:
        where = [
            f"{name} {value}" if name != "element" else f"element '{value}'"
            for name, value in (
                ("line", self.line),
                ("element", None if self.element is None else shorten(self.element)),
                ("row", self.row),
                ("property", None if self.prop is None else shorten(self.prop)),
                ("byte offset", self.offset),
            )
            if value is not None
        ]
        return f"{self.message} ({', '.join(where)})" if where else self.message


class InvalidPointsError(ScancleanError, ValueError):
    """Points that are not an ``(n, 3)`` array of real numbers.

    A ``ValueError`` too, as :func:`core.pipeline.denoise` has always documented.

    Parameters
    ----------
    message : str
        What was given and what is needed.
    shape : tuple of int, optional
        The shape given, where there is one (a ragged sequence has none).
    dtype : str, optional
        The dtype given, where there is one.
    """

    def __init__(
        self, message: str, *, shape: tuple[int, ...] | None = None, dtype: str | None = None
    ) -> None:
        self.message = message
        self.shape = shape
        self.dtype = dtype
        super().__init__(message)


class DegenerateInputError(ScancleanError, ValueError):
    """The cloud cannot be processed as asked.

    Parameters
    ----------
    message : str
        What is wrong.
    n_points : int
        Number of usable (finite) points the stage saw.
    required : int, optional
        Number of points the stage needs.
    """

    def __init__(self, message: str, *, n_points: int, required: int | None = None) -> None:
        self.message = message
        self.n_points = n_points
        self.required = required
        super().__init__(message)


class ParameterError(ScancleanError, ValueError):
    """Parameters that cannot be used together or with this cloud.

    Parameters
    ----------
    message : str
        What is wrong.
    field : str
        Dotted path of the offending field (``"small_scale.k"``).
    """

    def __init__(self, message: str, *, field: str) -> None:
        self.message = message
        self.field = field
        super().__init__(f"{field}: {message}")
