"""Exact duplicate points, collapsed before the denoiser and restored after it.

A scan merged from overlapping passes, or stored with integer coordinates (LAS), repeats
points exactly. Every neighbourhood statistic then counts a repeat as a neighbour at
distance 0: doubling a raw bunny scan lowered the noise estimate σ̂ by 32 % and changed 0.74 %
of its labels, and with every point of a sphere repeated eight times σ̂ was exactly 0 and the
neighbourhoods collapsed. So :func:`core.pipeline.denoise` runs on the distinct positions
only, and every repeat gets the label, position, normal and segment of the position it
repeats (its own other properties are kept as they are).

The distinct positions are also put in a canonical order. The denoiser works in a kd-tree's
order of its input, and a kd-tree built on the same points listed in another order is
another tree, which changed the sampled noise estimate: on a 21,000-point scan whose rows
were shuffled, σ̂ moved by 0.3-0.6 % and two labels flipped. In the canonical order the
result no longer depends on the order of the rows. The order is that of a fixed linear
projection of the positions (ties by x, y, z), which a change of unit or origin leaves as
it is: with an order by a hash of the coordinates' bits, the same 22,000-point sphere in
metres and in millimetres was sampled differently, its spacing came out 0.19 % apart and two
labels differed.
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

#: Weights of the projection that orders the rows (1, 1/φ, 1/φ²): irrational ratios, so that
#: points of an integer grid (LAS) rarely share a value, and far from the axes' own order,
#: which ties on every scan line of a grid.
_AXIS_WEIGHTS = (1.0, 0.6180339887498949, 0.3819660112501051)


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
    One sort of a projection of the rows (:func:`canonical_order`), then an exact comparison
    of the rows whose projections are equal: repeats are among them.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}")
    ok = usable_rows(points)
    finite, invalid = np.flatnonzero(ok), np.flatnonzero(~ok)
    usable = points[finite]
    order, tied = _sorted_projection(usable)
    first = np.ones(len(order), dtype=bool)
    # Equal rows project to equal values and the ties are sorted by x, y, z: only a row tied
    # with the one before it can repeat it, and only those are compared in full (-0.0 == 0.0).
    same = (usable[order[tied]] == usable[order[tied - 1]]).all(axis=1)
    first[tied[same]] = False
    group = np.cumsum(first) - 1
    rows = np.concatenate([finite[order[first]], invalid]).astype(np.int64)
    of_row = np.empty(len(points), dtype=np.int64)
    of_row[finite[order]] = group
    n_finite = int(np.count_nonzero(first))
    of_row[invalid] = n_finite + np.arange(len(invalid))
    return Distinct(points[rows], rows, of_row, n_finite)


def canonical_order(points: Points) -> Indices:
    """The order :func:`distinct` lists finite ``points`` in (rows of distinct positions
    keep it when no position repeats): the same whatever the order of the rows, and whatever
    the unit or origin of the coordinates (but for rounding).

    Parameters
    ----------
    points : (n, 3) float64 ndarray
        Finite coordinates.

    Returns
    -------
    (n,) int64 ndarray
        A permutation of the rows: by x + y/φ + z/φ², ties by x, then y, then z.

    Notes
    -----
    A projection's order survives a positive scale and a shift of the origin, and a sort of
    one float64 key costs about as much as the 64-bit hash of the coordinates' bits that it
    replaced (whose order every unit changed); ``np.lexsort`` of the three coordinates took
    2.5 times as long on 10⁷ rows.
    """
    return _sorted_projection(points)[0]


def _sorted_projection(points: Points) -> tuple[Indices, Indices]:
    """:func:`canonical_order`, and the positions in it of the rows whose projection equals
    that of the row before (sorted)."""
    a, b, c = _AXIS_WEIGHTS
    # + 0.0 turns -0.0 into 0.0 (the same position); elementwise, so no BLAS summation order.
    x, y, z = (points[:, i] + 0.0 for i in range(3))
    key = x * a + y * b + z * c
    order = np.argsort(key).astype(np.int64)
    sorted_key = key[order]
    tied = np.flatnonzero(sorted_key[1:] == sorted_key[:-1]) + 1
    if len(tied):
        # Each run of equal keys is contiguous: sorting its positions by (key, x, y, z) keeps
        # every run in place and puts its rows in an order of their own.
        runs = np.unique(np.concatenate([tied - 1, tied]))
        rows = order[runs]
        order[runs] = rows[np.lexsort((z[rows], y[rows], x[rows], sorted_key[runs]))]
    return order, tied
