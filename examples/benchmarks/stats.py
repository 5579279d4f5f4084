"""Intervals for success rates: Wilson's score interval and Newcombe's for a difference.

A success rate is ``k`` successes in ``n`` independent episodes. The studies report it with
the 95% Wilson score interval (good coverage at small ``n`` and near 0 or 1, unlike the normal
approximation), and compare two rates with Newcombe's hybrid score interval for the
difference (method 10 of Newcombe, 1998), built from the two Wilson intervals. A difference
is called *resolved* when that interval excludes 0.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = [
    "Z95",
    "difference_interval",
    "difference_record",
    "drop_difference_interval",
    "is_resolved",
    "wilson_interval",
]

Z95 = 1.959963984540054  # the standard normal's 97.5% quantile


def _check(k: int, n: int, name: str) -> None:
    if n < 1:
        raise ValueError(f"{name}: episodes n must be >= 1; got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"{name}: successes k must be in [0, n={n}]; got {k}")


def wilson_interval(k: int, n: int, *, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval ``(low, high)`` of the rate ``k / n``.

    Raises:
        ValueError: if ``n < 1`` or ``k`` is outside ``[0, n]``.
    """
    _check(k, n, "wilson_interval")
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if k == 0 else max(0.0, centre - half)  # exactly 0 and 1 at the ends
    high = 1.0 if k == n else min(1.0, centre + half)
    return low, high


def difference_interval(
    k1: int, n1: int, k2: int, n2: int, *, z: float = Z95
) -> tuple[float, float, float]:
    """Newcombe's hybrid score interval of ``p1 - p2`` (``p1 = k1/n1``, ``p2 = k2/n2``).

    Returns:
        ``(difference, low, high)``.
    """
    _check(k1, n1, "difference_interval (first)")
    _check(k2, n2, "difference_interval (second)")
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z=z)
    l2, u2 = wilson_interval(k2, n2, z=z)
    d = p1 - p2
    low = d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)
    high = d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)
    return d, low, high


def drop_difference_interval(
    a: tuple[tuple[int, int], tuple[int, int]],
    b: tuple[tuple[int, int], tuple[int, int]],
    *,
    z: float = Z95,
) -> tuple[float, float, float]:
    """The interval of a difference of two drops, ``(pa1 - pa2) - (pb1 - pb2)``, from the
    Newcombe intervals of both drops combined by the MOVER rule (Zou & Donner, 2008): e.g.
    how much more a velocity head loses than AML as the chunk grows.

    Args:
        a, b: ``((k_short, n_short), (k_long, n_long))`` for each of the two rows.

    Returns:
        ``(difference, low, high)``.
    """
    (ka1, na1), (ka2, na2) = a
    (kb1, nb1), (kb2, nb2) = b
    da, la, ua = difference_interval(ka1, na1, ka2, na2, z=z)
    db, lb, ub = difference_interval(kb1, nb1, kb2, nb2, z=z)
    d = da - db
    low = d - math.sqrt((da - la) ** 2 + (ub - db) ** 2)
    high = d + math.sqrt((ua - da) ** 2 + (db - lb) ** 2)
    return d, low, high


def difference_record(difference: float, low: float, high: float) -> dict[str, Any]:
    """A difference and its 95% interval as the studies store it: ``difference``, ``ci95``
    and ``resolved`` (the interval excludes 0)."""
    return {"difference": difference, "ci95": [low, high], "resolved": low > 0 or high < 0}


def is_resolved(k1: int, n1: int, k2: int, n2: int) -> bool:
    """Whether the 95% interval of ``p1 - p2`` excludes 0."""
    return difference_record(*difference_interval(k1, n1, k2, n2))["resolved"]
