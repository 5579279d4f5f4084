"""Stage 3 of G3T: consistency refinement.

Glossary: b batch, n VGGT tokens, m fused latent tokens, c model channels.

The aligned VGGT tokens and the fused latents attend jointly once more:

    phi_geo = MHSA([phi'_vggt ; z_fused]) + [phi'_vggt ; z_fused]      [b, n + m, c]

Masked tokens are removed from the attention keys and returned as zeros.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from g3t.blocks import SelfAttentionBlock
from g3t.options import BlockOptions
from geometry.layers.masking import concat_masks, zero_masked
from geometry.layers.shapes import check_mask, check_shape

__all__ = ["ConsistencyRefinement"]


class ConsistencyRefinement(nn.Module):
    """Residual self-attention over ``[phi'_vggt ; z_fused]``.

    Args:
        dim: channels ``C``.
        num_heads: attention heads.
        block: :class:`~g3t.options.BlockOptions` of the attention block (or a dict).

    Attributes:
        block: the residual attention block.
    """

    def __init__(
        self,
        dim: int,
        *,
        num_heads: int = 8,
        block: BlockOptions | Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.block = SelfAttentionBlock(dim, num_heads=num_heads, options=block)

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
        mask = concat_masks(
            (vggt_mask, latent_mask),
            batch=dims["B"],
            sizes=(dims["N"], dims["M"]),
            device=vggt_tokens.device,
        )
        x = zero_masked(torch.cat([vggt_tokens, fused_latents], dim=1), mask)
        return zero_masked(self.block(x, key_mask=mask), mask)
