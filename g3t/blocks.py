"""Attention blocks of the G3T stages and the ablation fusers.

Glossary: b batch, n query tokens, m key tokens, c channels.

The paper's stages are a bare residual attention, ``x = MHSA(x) + x``. The deviations, a
pre-LayerNorm and a residual feed-forward (``x + FFN(LN(x))`` with ``pre_norm``, ``x + FFN(x)``
without), come from :class:`~g3t.options.BlockOptions`, off by default. A disabled part is
``nn.Identity`` so ``forward`` has no branches.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from g3t.options import BlockOptions
from geometry.layers import FeedForward, MultiHeadAttention

__all__ = ["CrossAttentionBlock", "Residual", "SelfAttentionBlock"]


class Residual(nn.Module):
    """``x + fn(x)``."""

    def __init__(self, fn: nn.Module) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, x: Tensor) -> Tensor:
        return x + self.fn(x)


def _norm(dim: int, options: BlockOptions) -> nn.Module:
    return nn.LayerNorm(dim) if options.pre_norm else nn.Identity()


def _ffn(dim: int, options: BlockOptions) -> nn.Module:
    if not options.ffn:
        return nn.Identity()
    hidden = int(dim * options.mlp_ratio)
    return Residual(nn.Sequential(_norm(dim, options), FeedForward(dim, hidden)))


class SelfAttentionBlock(nn.Module):
    """``x = MHSA(norm(x)) + x``, then optionally ``x = FFN(norm(x)) + x``.

    Args:
        dim: channels ``c``.
        num_heads: attention heads.
        options: :class:`~g3t.options.BlockOptions` (or a dict of its fields).
    """

    def __init__(
        self,
        dim: int,
        *,
        num_heads: int = 8,
        options: BlockOptions | Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        options = BlockOptions.resolve(options, name="options")
        self.norm = _norm(dim, options)
        self.attn = MultiHeadAttention(dim, num_heads=num_heads, fused_attn=options.fused_attn)
        self.ffn = _ffn(dim, options)

    def forward(self, x: Tensor, *, key_mask: Tensor | None = None) -> Tensor:
        """Self-attention over ``x [B, n, C]``.

        Args:
            x: ``[B, n, C]`` tokens.
            key_mask: ``[B, n]`` bool, True = valid key.

        Returns:
            ``[B, n, C]``.
        """
        x = x + self.attn(self.norm(x), key_mask=key_mask)
        return self.ffn(x)


class CrossAttentionBlock(nn.Module):
    """``x = MHA(norm(x), norm_ctx(context)) + x``, then optionally the residual FFN.

    Args:
        dim: channels ``c`` of queries and context.
        num_heads: attention heads.
        options: :class:`~g3t.options.BlockOptions` (or a dict of its fields); ``pre_norm``
            normalises the queries and the context.
    """

    def __init__(
        self,
        dim: int,
        *,
        num_heads: int = 8,
        options: BlockOptions | Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        options = BlockOptions.resolve(options, name="options")
        self.norm = _norm(dim, options)
        self.norm_context = _norm(dim, options)
        self.attn = MultiHeadAttention(dim, num_heads=num_heads, fused_attn=options.fused_attn)
        self.ffn = _ffn(dim, options)

    def forward(self, x: Tensor, context: Tensor, *, key_mask: Tensor | None = None) -> Tensor:
        """Attend from ``x [B, n, C]`` to ``context [B, m, C]``.

        Args:
            x: ``[B, n, C]`` queries.
            context: ``[B, m, C]`` keys and values.
            key_mask: ``[B, m]`` bool, True = valid context token.

        Returns:
            ``[B, n, C]``.
        """
        x = x + self.attn(self.norm(x), self.norm_context(context), key_mask=key_mask)
        return self.ffn(x)
