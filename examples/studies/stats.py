"""Intervals for success rates: Wilson's score interval and Newcombe's for a difference.

A success rate is ``k`` successes in ``n`` independent episodes. The studies report it with
the 95% Wilson score interval (good coverage at small ``n`` and near 0 or 1, unlike the normal
approximation), and compare two rates with Newcombe's hybrid score interval for the
difference (method 10 of Newcombe, 1998), built from the two Wilson intervals. A difference
is called *resolved* when that interval excludes 0.

Several training seeds evaluated on the same layouts are not independent episodes: the seed
is a cluster (one trained policy), and so is the layout (every seed meets it).
:func:`seed_layout_bootstrap` gives the interval that treats them so, a two-stage bootstrap
over seeds and, within each, over layouts, paired when it compares two rows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "Z95",
    "difference_interval",
    "difference_record",
    "drop_difference_interval",
    "holm",
    "is_resolved",
    "ratio_interval",
    "seed_layout_bootstrap",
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


def seed_layout_bootstrap(
    a: Sequence[Sequence[bool]],
    b: Sequence[Sequence[bool]] | None = None,
    *,
    reps: int = 10_000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """The mean success of ``a`` (or the difference ``a - b``) and its 95% percentile interval
    from a two-stage bootstrap: seeds drawn with replacement, then within each drawn seed its
    layouts drawn with replacement.

    Args:
        a: ``[S][L]`` outcomes: seed ``s``'s success on layout ``l`` (every seed on the same
            ``L`` layouts, in the same order: tasks x layouts flattened).
        b: another row on the same seeds and layouts (paired: each draw takes the same seeds
            and layouts for both); None for ``a``'s own interval.
        reps: bootstrap draws.
        seed: the draws' generator seed (the interval is a function of its inputs).

    Returns:
        ``(estimate, low, high)``.

    Raises:
        ValueError: ragged outcomes, or ``b`` of another shape.
    """
    try:
        x = np.asarray(a, dtype=np.float64)
    except ValueError:
        raise ValueError("a must be [seeds][layouts] outcomes, every seed on as many") from None
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"a must be [seeds][layouts] outcomes; got shape {x.shape}")
    if b is not None:
        try:
            y = np.asarray(b, dtype=np.float64)
        except ValueError:
            raise ValueError(f"b must have a's shape {x.shape} (paired); it is ragged") from None
        if y.shape != x.shape:
            raise ValueError(f"b must have a's shape {x.shape} (paired); got {y.shape}")
        x = x - y
    s, n = x.shape
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, s, size=(reps, s))
    layouts = rng.integers(0, n, size=(reps, s, n))
    draws = x[seeds[:, :, None], layouts].mean(axis=(1, 2))
    low, high = np.quantile(draws, [0.025, 0.975])
    return float(x.mean()), float(low), float(high)


def ratio_interval(k1: int, n1: int, k0: int, n0: int, *, z: float = Z95) -> tuple[float, float]:
    """Katz's log interval for the ratio ``(k1/n1) / (k0/n0)`` of two independent rates (how
    much of a clean success a perturbed one keeps); ``(0, inf)`` bounds where a count is 0.

    Raises:
        ValueError: counts outside ``0 <= k <= n``, ``n >= 1``.
    """
    _check(k1, n1, "ratio numerator")
    _check(k0, n0, "ratio denominator")
    if k0 == 0:
        return (0.0, math.inf)
    if k1 == 0:
        return (0.0, 0.0)
    ratio = (k1 / n1) / (k0 / n0)
    se = math.sqrt((1 - k1 / n1) / k1 + (1 - k0 / n0) / k0)
    return (ratio * math.exp(-z * se), ratio * math.exp(z * se))


def holm(differences: Sequence[dict[str, Any]], *, alpha: float = 0.05) -> list[bool]:
    """Holm's step-down rule over several stored differences
    (:func:`difference_record`): which stay resolved when all of them are read from one table.

    Each difference's two-sided p-value comes from the normal approximation its 95% interval
    implies (standard error: the interval's half-width / 1.96); sorted by p, the ``i``-th
    smallest (from 0) is resolved while every smaller one was and ``p <= alpha / (m - i)``.
    """
    pvalues = []
    for d in differences:
        low, high = d["ci95"]
        se = (high - low) / (2 * Z95)
        z = abs(d["difference"]) / se if se > 0 else math.inf
        pvalues.append(math.erfc(z / math.sqrt(2)))
    m = len(pvalues)
    resolved = [False] * m
    for rank, i in enumerate(sorted(range(m), key=lambda j: pvalues[j])):
        if pvalues[i] > alpha / (m - rank):
            break
        resolved[i] = True
    return resolved
