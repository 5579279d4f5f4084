"""Attention blocks of the G3T stages and the ablation fusers.

Glossary: b batch, n query tokens, m key tokens, c channels.

The paper's stages are a bare residual attention, ``x = MHSA(x) + x``. Two options deviate from
it, both off by default: a pre-LayerNorm before attention (``pre_norm``) and a residual
feed-forward after it (``ffn``, ``x = x + FFN(LN(x))`` with ``pre_norm``, ``x + FFN(x)``
without). A disabled part is ``nn.Identity`` so ``forward`` has no branches. Attention is
:class:`geometry.layers.MultiHeadAttention`, so every block has its own ``fused_attn`` switch
between SDPA and the plain-math reference path.
"""

from __future__ import annotations

from torch import Tensor, nn

from geometry.layers import FeedForward, MultiHeadAttention

__all__ = ["CrossAttentionBlock", "Residual", "SelfAttentionBlock"]


class Residual(nn.Module):
    """``x + fn(x)``."""

    def __init__(self, fn: nn.Module) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, x: Tensor) -> Tensor:
        return x + self.fn(x)


def _ffn(dim: int, *, ffn: bool, pre_norm: bool, mlp_ratio: float, norm_layer) -> nn.Module:
    if not ffn:
        return nn.Identity()
    norm = norm_layer(dim) if pre_norm else nn.Identity()
    return Residual(nn.Sequential(norm, FeedForward(dim, int(dim * mlp_ratio))))


class SelfAttentionBlock(nn.Module):
    """``x = MHSA(norm(x)) + x``, then optionally ``x = FFN(norm(x)) + x``.

    Args:
        dim: channels ``c``.
        num_heads: attention heads.
        qkv_bias: bias in the Q, K, V projections.
        pre_norm: LayerNorm before attention (and before the FFN).
        ffn: residual feed-forward after attention.
        mlp_ratio: FFN hidden channels as a multiple of ``dim``.
        fused_attn: SDPA (True) or the plain-math reference path.
        norm_layer: the norm class used when ``pre_norm``.
    """

    def __init__(
        self,
        dim: int,
        *,
        num_heads: int = 8,
        qkv_bias: bool = True,
        pre_norm: bool = False,
        ffn: bool = False,
        mlp_ratio: float = 4.0,
        fused_attn: bool = True,
        norm_layer: type[nn.Module] = nn.LayerNorm,
    ) -> None:
        super().__init__()
        self.norm = norm_layer(dim) if pre_norm else nn.Identity()
        self.attn = MultiHeadAttention(
            dim, num_heads=num_heads, qkv_bias=qkv_bias, fused_attn=fused_attn
        )
        self.ffn = _ffn(dim, ffn=ffn, pre_norm=pre_norm, mlp_ratio=mlp_ratio, norm_layer=norm_layer)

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
        qkv_bias: bias in the Q, K, V projections.
        pre_norm: LayerNorm on queries and on the context before attention.
        ffn: residual feed-forward after attention.
        mlp_ratio: FFN hidden channels as a multiple of ``dim``.
        fused_attn: SDPA (True) or the plain-math reference path.
        norm_layer: the norm class used when ``pre_norm``.
    """

    def __init__(
        self,
        dim: int,
        *,
        num_heads: int = 8,
        qkv_bias: bool = True,
        pre_norm: bool = False,
        ffn: bool = False,
        mlp_ratio: float = 4.0,
        fused_attn: bool = True,
        norm_layer: type[nn.Module] = nn.LayerNorm,
    ) -> None:
        super().__init__()
        self.norm = norm_layer(dim) if pre_norm else nn.Identity()
        self.norm_context = norm_layer(dim) if pre_norm else nn.Identity()
        self.attn = MultiHeadAttention(
            dim, num_heads=num_heads, qkv_bias=qkv_bias, fused_attn=fused_attn
        )
        self.ffn = _ffn(dim, ffn=ffn, pre_norm=pre_norm, mlp_ratio=mlp_ratio, norm_layer=norm_layer)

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
