"""Helpers shared by the tiling modules."""

from __future__ import annotations

import time


def _ms(start: float) -> float:
    return round((time.perf_counter() - start) * 1000.0, 3)
