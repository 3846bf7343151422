"""Progress on a text stream for the command line, fed by ``progress(stage, fraction)``.

The same callback that :func:`scanclean.core.denoise` calls in-process is what the service's
worker writes to a job's ``progress.json`` (and ``GET /v1/jobs/{id}`` returns), so
``scanclean denoise`` and ``scanclean submit`` show the same stages.
"""

from __future__ import annotations

import time
from typing import IO, TextIO

PROG = "scanclean"


def eta_seconds(fraction: float, elapsed: float) -> float | None:
    """Seconds left in a stage that is ``fraction`` done after ``elapsed`` seconds, by linear
    extrapolation; None until there is something to extrapolate from (2 % and 0.5 s)."""
    if fraction < 0.02 or elapsed < 0.5 or fraction >= 1.0:
        return None
    return elapsed * (1.0 - fraction) / fraction


class ProgressDisplay:
    """Progress of the stages of one run.

    On a terminal: one line redrawn with ``\\r`` (a bar, the stage, the elapsed time and an
    ETA for the stage) and cleared by :meth:`close`. Elsewhere (a log file, a pipe): one plain
    line per new stage and when a stage completes. Disabled: nothing at all.

    Parameters
    ----------
    stream : text stream
        Normally ``sys.stderr``.
    enabled : bool
        False prints nothing (``--quiet``).
    label : str
        Put before the stage (the file name when several run at once).
    redraw : bool
        Redraw one line on a terminal (False: plain lines even there).
    """

    WIDTH = 24

    def __init__(
        self,
        stream: TextIO | IO[str],
        *,
        enabled: bool = True,
        label: str = "",
        redraw: bool = True,
    ) -> None:
        self._stream = stream
        self._enabled = enabled
        self._label = f"{label}: " if label else ""
        isatty = getattr(stream, "isatty", None)
        self._tty = redraw and bool(isatty and isatty())
        self._start = self._stage_start = time.perf_counter()
        self._last: tuple[str, int] | None = None
        self._drawn = False

    def __call__(self, stage: str, fraction: float) -> None:
        if not self._enabled:
            return
        percent = int(100 * min(max(fraction, 0.0), 1.0))
        key = (stage, percent)
        if key == self._last:
            return
        now = time.perf_counter()
        if self._last is None or self._last[0] != stage:
            self._stage_start = now
        elapsed = now - self._start
        if self._tty:
            filled = self.WIDTH * percent // 100
            bar = "#" * filled + "-" * (self.WIDTH - filled)
            eta = eta_seconds(fraction, now - self._stage_start)
            eta_text = f"  eta {eta:5.0f} s" if eta is not None else ""
            self._stream.write(
                f"\r{PROG}: {self._label}[{bar}] {percent:3d}% {stage:<12} {elapsed:6.1f} s"
                f"{eta_text}\x1b[K"
            )
            self._drawn = True
        elif self._last is None or self._last[0] != stage or percent == 100:
            self._stream.write(f"{PROG}: {self._label}{stage} {percent}% ({elapsed:.1f} s)\n")
        self._stream.flush()
        self._last = key

    def close(self) -> None:
        """Clear the terminal line (so the summary starts clean)."""
        if self._enabled and self._tty and self._drawn:
            self._stream.write("\r\x1b[K")
            self._stream.flush()
            self._drawn = False
