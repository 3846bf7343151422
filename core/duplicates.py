"""Exact duplicate points, collapsed before the denoiser and restored after it.

A scan merged from overlapping passes, or stored with integer coordinates (LAS), repeats
points exactly. Every neighbourhood statistic then counts a repeat as a neighbour at
distance 0: doubling a raw bunny scan lowered the noise estimate σ̂ by 32 % and changed 0.74 %
of its labels, and with every point of a sphere repeated eight times σ̂ was exactly 0 and the
neighbourhoods collapsed. So :func:`core.pipeline.denoise` runs on the distinct positions
only, and every repeat gets the label, position, normal and segment of the position it
repeats (its own other properties are kept as they are).

The distinct positions are also put in a canonical order, by a hash of their coordinates'
bits. The denoiser works in a kd-tree's order of its input, and a kd-tree built on the same
points listed in another order is another tree, which changed the sampled noise estimate:
on a 21,000-point scan whose rows were shuffled, σ̂ moved by 0.3-0.6 % and two labels
flipped. In the canonical order the result no longer depends on the order of the rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from scanclean.core._types import Indices, Points

#: Largest coordinate magnitude a point may have to be denoised. Beyond it the squared
#: distance between two points may overflow float64 (from about 1.3e154): a kd-tree then
#: reports the point's neighbours as missing, and it would have crashed the noise regimes'
#: sampling. Such a row is as unusable as a NaN one, and is labelled invalid.
MAX_COORDINATE = 1e150

#: Odd 64-bit multipliers of the row hash (golden ratio and two of xxHash's primes): each
#: coordinate's bits are spread over the whole word before the three are combined.
_MIX = tuple(np.uint64(c) for c in (0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9))


def usable_rows(points: Points) -> npt.NDArray[np.bool_]:
    """(n,) bool: rows whose coordinates are finite and within ±``MAX_COORDINATE`` (the
    others are the cloud's invalid points)."""
    with np.errstate(invalid="ignore"):
        return np.asarray((np.abs(points) <= MAX_COORDINATE).all(axis=1))


@dataclass(frozen=True)
class Distinct:
    """The distinct rows of a cloud, and where each input row went.

    Attributes
    ----------
    points : (u, 3) float64 ndarray
        The distinct usable positions (:func:`usable_rows`) in canonical order, then every
        other row as it is (in input order; each stays a row of its own).
    rows : (u,) int64 ndarray
        An input row holding each of ``points``.
    of_row : (n,) int64 ndarray
        The row of ``points`` that each input row maps to.
    n_finite : int
        How many of ``points`` are usable (they come first).
    """

    points: Points
    rows: Indices
    of_row: Indices
    n_finite: int

    @property
    def finite(self) -> npt.NDArray[np.bool_]:
        """(u,) bool: which of ``points`` are usable (finite, within ±``MAX_COORDINATE``)."""
        return np.arange(len(self.rows)) < self.n_finite

    @property
    def repeats(self) -> int:
        """Input rows that repeat another row's position."""
        return len(self.of_row) - len(self.rows)


def distinct(points: Points) -> Distinct:
    """Collapse exact repeats of a position (``0.0`` and ``-0.0`` count as one).

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Any coordinates; rows that are not usable (NaN/Inf, beyond ±``MAX_COORDINATE``) are
        never merged.

    Returns
    -------
    Distinct

    Raises
    ------
    ValueError
        ``points`` is not (n, 3).

    Notes
    -----
    One sort of a 64-bit hash per row (about 2 s for 10⁷ rows on one core), then an exact
    comparison of the rows whose hashes are equal. Two different positions whose hashes
    collide (chance about n² / 2⁶⁵) may stay in input order, or stay two rows where they
    repeat each other; neither changes a result beyond that order.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}")
    ok = usable_rows(points)
    finite, invalid = np.flatnonzero(ok), np.flatnonzero(~ok)
    bits, key = _row_hash(points[finite])
    order = np.argsort(key)
    sorted_key = key[order]
    first = np.ones(len(order), dtype=bool)
    # Equal rows have equal hashes: only rows whose hash equals the previous one's can
    # repeat it, and only those are compared in full.
    candidate = np.flatnonzero(sorted_key[1:] == sorted_key[:-1]) + 1
    same = (bits[order[candidate]] == bits[order[candidate - 1]]).all(axis=1)
    first[candidate[same]] = False
    group = np.cumsum(first) - 1
    rows = np.concatenate([finite[order[first]], invalid]).astype(np.int64)
    of_row = np.empty(len(points), dtype=np.int64)
    of_row[finite[order]] = group
    n_finite = int(np.count_nonzero(first))
    of_row[invalid] = n_finite + np.arange(len(invalid))
    return Distinct(points[rows], rows, of_row, n_finite)


def canonical_order(points: Points) -> Indices:
    """The order :func:`distinct` lists finite ``points`` in (rows of distinct positions
    keep it when no position repeats): by a hash of their coordinates, so it is the same
    whatever the order of the rows.

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Finite coordinates.

    Returns
    -------
    (n,) int64 ndarray
        A permutation of the rows.
    """
    return np.argsort(_row_hash(points)[1]).astype(np.int64)


def _row_hash(points: Points) -> tuple[npt.NDArray[np.uint64], npt.NDArray[np.uint64]]:
    """The (n, 3) bits of finite ``points`` and a 64-bit hash of each row (multiplications
    wrap around)."""
    # + 0.0 turns -0.0 into 0.0: the same position with other bits.
    bits = np.ascontiguousarray(points + 0.0).view(np.uint64)
    key = (bits[:, 0] * _MIX[0]) ^ (bits[:, 1] * _MIX[1]) ^ (bits[:, 2] * _MIX[2])
    return bits, key
