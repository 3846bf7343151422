"""Proactive content negotiation: the ``Accept`` header (RFC 9110 §12.5.1) with its q-values.

A short parser rather than a dependency: the service offers two representations at one
route, and needs only which of them the client prefers.
"""

from __future__ import annotations

from collections.abc import Sequence


def _ranges(accept: str) -> list[tuple[str, str, float]]:
    """The media ranges of ``accept`` as ``(type, subtype, q)``, lower-cased.

    A range that is not ``type/subtype`` or whose q is not a number from 0 to 1 is left out:
    a malformed part must not make the whole header mean something it does not say.
    """
    out = []
    for part in accept.split(","):
        media, *params = (p.strip() for p in part.split(";"))
        kind, slash, sub = media.lower().partition("/")
        if not slash or not kind or not sub:
            continue
        q = 1.0
        for param in params:
            name, _, value = param.partition("=")
            if name.strip().lower() == "q":
                try:
                    q = float(value.strip())
                except ValueError:
                    q = -1.0
        if 0.0 <= q <= 1.0:
            out.append((kind, sub, q))
    return out


def _quality(offer: str, ranges: Sequence[tuple[str, str, float]]) -> tuple[float, int]:
    """The q ``ranges`` give ``offer`` and how specific the range that gave it is (2 exact,
    1 ``type/*``, 0 ``*/*``); ``(0, -1)`` when no range matches."""
    kind, _, sub = offer.lower().partition("/")
    best = (0.0, -1)
    for r_kind, r_sub, q in ranges:
        if (r_kind, r_sub) == (kind, sub):
            specificity = 2
        elif (r_kind, r_sub) == (kind, "*"):
            specificity = 1
        elif (r_kind, r_sub) == ("*", "*"):
            specificity = 0
        else:
            continue
        # The most specific range decides (``application/json;q=0, */*`` refuses JSON).
        if specificity > best[1]:
            best = (q, specificity)
    return best


def preferred(accept: str | None, offers: Sequence[str]) -> str | None:
    """The offer the ``Accept`` header ``accept`` prefers, or ``None`` if it accepts none.

    The highest q wins; on a tie, the offer matched by the more specific range
    (``application/x-npy, */*`` prefers npy), then the earlier offer (the default comes
    first). No header, or one naming no valid range, accepts anything: the first offer.

    Parameters
    ----------
    accept : str or None
        The header's value.
    offers : sequence of str
        Media types that can be produced, the default first.
    """
    if not offers:
        return None
    ranges = _ranges(accept or "")
    if not ranges:
        return offers[0]
    scored = [(_quality(offer, ranges), -i, offer) for i, offer in enumerate(offers)]
    (q, _), _, offer = max(scored)
    return offer if q > 0 else None
