"""The learning-rate schedule of every training loop here: linear warm-up, then a cosine to 0."""

from __future__ import annotations

import math

__all__ = ["cosine_with_warmup"]


def cosine_with_warmup(
    step: int, *, warmup: int, total: int, progress: float | None = None
) -> float:
    """Multiplier of the base learning rate at ``step``.

    Args:
        step: the optimiser step, from 0.
        warmup: steps of linear warm-up, ``(step + 1) / warmup``.
        total: steps of the whole run; the cosine runs over ``total - warmup``.
        progress: the cosine's progress in [0, 1] when a budget other than steps binds (a
            time-budgeted loop passes ``max(step / total, elapsed / seconds)``); ``None``
            derives it from the steps.
    """
    if step < warmup:
        return (step + 1) / max(1, warmup)
    if progress is None:
        progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, max(0.0, progress))))
