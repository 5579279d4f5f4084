"""Stage 3 of G3T: consistency refinement.

Glossary: b batch, n VGGT tokens, m fused latent tokens, c model channels.

The aligned VGGT tokens and the fused latents attend jointly once more:

    phi_geo = MHSA([phi'_vggt ; z_fused]) + [phi'_vggt ; z_fused]      [b, n + m, c]

Masked tokens are removed from the attention keys and returned as zeros.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from g3t._inputs import concat_mask, zero_invalid
from g3t.blocks import SelfAttentionBlock
from geometry.layers.shapes import check_mask, check_shape

__all__ = ["ConsistencyRefinement"]


class ConsistencyRefinement(nn.Module):
    """Residual self-attention over ``[phi'_vggt ; z_fused]``.

    Args:
        dim: channels ``C``.
        num_heads: attention heads.
        qkv_bias: bias in the Q, K, V projections.
        pre_norm: LayerNorm before attention (option; the paper has none).
        ffn: residual feed-forward after attention (option).
        mlp_ratio: FFN hidden channels as a multiple of ``dim``.
        fused_attn: SDPA (True) or the plain-math reference path.

    Attributes:
        block: the residual attention block.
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
    ) -> None:
        super().__init__()
        self.dim = dim
        self.block = SelfAttentionBlock(
            dim,
            num_heads=num_heads,
            qkv_bias=qkv_bias,
            pre_norm=pre_norm,
            ffn=ffn,
            mlp_ratio=mlp_ratio,
            fused_attn=fused_attn,
        )

    def forward(
        self,
        vggt_tokens: Tensor,
        fused_latents: Tensor,
        *,
        vggt_mask: Tensor | None = None,
        latent_mask: Tensor | None = None,
    ) -> Tensor:
        """Refine the joint token set.

        Args:
            vggt_tokens: ``[B, N, C]`` aligned VGGT tokens ``phi'_vggt``.
            fused_latents: ``[B, M, C]`` gated latents ``z_fused``.
            vggt_mask: ``[B, N]`` bool, True = valid token.
            latent_mask: ``[B, M]`` bool, True = valid token.

        Returns:
            ``phi_geo [B, N + M, C]``; masked tokens are zero.
        """
        dims = check_shape("vggt_tokens", vggt_tokens, ("B", "N", self.dim))
        check_shape("fused_latents", fused_latents, ("B", "M", self.dim), dims)
        if vggt_mask is not None:
            check_mask("vggt_mask", vggt_mask, ("B", "N"), dims)
        if latent_mask is not None:
            check_mask("latent_mask", latent_mask, ("B", "M"), dims)
        mask = concat_mask(
            vggt_mask,
            latent_mask,
            batch=dims["B"],
            sizes=(dims["N"], dims["M"]),
            device=vggt_tokens.device,
        )
        x = zero_invalid(torch.cat([vggt_tokens, fused_latents], dim=1), mask)
        return zero_invalid(self.block(x, key_mask=mask), mask)
