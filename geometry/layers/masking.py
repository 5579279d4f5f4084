"""Masks, one rule for all: True = valid, and an invalid entry is *replaced* by zero.

``torch.where`` replaces; multiplying by a 0/1 mask does not (``0 * nan = nan``). Every layer that
takes a mask zeroes the masked entries with :func:`zero_masked` before any arithmetic, so a NaN
or inf under a mask reaches neither the output nor the gradient; a query with no valid key gets
zeros (:func:`zero_rows_without_keys`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["concat_masks", "zero_masked", "zero_rows_without_keys"]


def zero_masked(x: Tensor, mask: Tensor | None) -> Tensor:
    """``x`` with the entries where ``mask`` is False replaced by 0.

    Args:
        x: ``[*S, *T]`` values.
        mask: ``[*S]`` bool (True = valid), a prefix of ``x``'s shape; ``None`` keeps ``x``.
    """
    if mask is None:
        return x
    if tuple(x.shape[: mask.ndim]) != tuple(mask.shape):
        raise ValueError(
            f"mask must match the leading dims of x; got mask {tuple(mask.shape)} "
            f"for x {tuple(x.shape)}"
        )
    mask = mask.reshape(*mask.shape, *(1,) * (x.ndim - mask.ndim))
    return torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))


def zero_rows_without_keys(out: Tensor, key_mask: Tensor | None) -> Tensor:
    """Zero the samples of ``out [B, ...]`` whose ``key_mask [B, m]`` has no valid key."""
    if key_mask is None:
        return out
    return zero_masked(out, key_mask.any(dim=-1))


def concat_masks(
    masks: Sequence[Tensor | None],
    sizes: Sequence[int],
    *,
    batch: int,
    device: torch.device | str | None = None,
) -> Tensor | None:
    """The mask ``[B, n_1 + ... + n_k]`` of a concatenation of token sequences along tokens.

    Args:
        masks: each ``[B, n_i]`` bool, or None for a sequence whose tokens are all valid.
        sizes: ``n_i`` of each sequence (read for the None masks).
        batch: ``B``.
        device: where the all-valid parts are made.

    Returns:
        None when every mask is None (no masking), else the joined mask.
    """
    if len(masks) != len(sizes):
        raise ValueError(f"concat_masks needs one size per mask; got {len(masks)} and {len(sizes)}")
    if all(m is None for m in masks):
        return None
    parts = [
        torch.ones(batch, n, dtype=torch.bool, device=device) if m is None else m
        for m, n in zip(masks, sizes, strict=True)
    ]
    return torch.cat(parts, dim=1)
