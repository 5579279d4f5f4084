"""Stage 1 of G3T: cross-view alignment.

Glossary: b batch, n VGGT tokens, v views, m latent tokens per view, c model channels,
cv VGGT channels, cz latent channels.

VGGT tokens get a dedicated projection ``W_v``, every view the one shared ``W_z``; the streams
are concatenated along tokens and attend jointly:

    x = [W_v phi_vggt ; W_z z_1 ; ... ; W_z z_V]      [b, n + v*m, c]
    x = MHSA(x) + x
    phi'_vggt, z'_1, ..., z'_V = split(x)

Masked VGGT tokens and masked views are removed from the attention keys, so they cannot change
any valid token, and are returned as zeros.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from einops import rearrange
from torch import Tensor, nn

from g3t._inputs import ViewLatents, cat_tokens, check_fuser_inputs, joint_mask
from g3t.blocks import SelfAttentionBlock
from g3t.embeddings import InputEmbedding
from g3t.options import BlockOptions, EmbeddingOptions
from geometry.layers.masking import zero_masked

__all__ = ["CrossViewAlignment"]


class CrossViewAlignment(nn.Module):
    """Joint self-attention over VGGT tokens and all views' latent tokens.

    Args:
        vggt_dim: VGGT channels ``Cv``.
        latent_dim: latent channels ``Cz``.
        dim: model channels ``C``.
        num_heads: attention heads.
        num_views: views ``V``.
        block: :class:`~g3t.options.BlockOptions` of the attention block (or a dict).
        embedding: :class:`~g3t.options.EmbeddingOptions` of the input embedding (or a dict).

    Attributes:
        embed: :class:`~g3t.embeddings.InputEmbedding` holding ``W_v`` (``embed.proj_vggt``)
            and ``W_z`` (``embed.proj_latent``).
        block: the residual attention block.
    """

    def __init__(
        self,
        vggt_dim: int,
        latent_dim: int,
        dim: int,
        *,
        num_heads: int = 8,
        num_views: int = 2,
        block: BlockOptions | Mapping[str, Any] | None = None,
        embedding: EmbeddingOptions | Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        if num_views < 1:
            raise ValueError(f"num_views must be >= 1; got {num_views}")
        self.vggt_dim, self.latent_dim, self.num_views = vggt_dim, latent_dim, num_views
        self.embed = InputEmbedding(
            vggt_dim, latent_dim, dim, num_views=num_views, options=embedding
        )
        self.block = SelfAttentionBlock(dim, num_heads=num_heads, options=block)

    def forward(
        self,
        vggt_tokens: Tensor,
        view_latents: ViewLatents,
        *,
        vggt_mask: Tensor | None = None,
        view_mask: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Align VGGT tokens and view latents in one attention.

        Args:
            vggt_tokens: ``[B, N, Cv]`` VGGT patch tokens.
            view_latents: ``[B, V, M, Cz]`` latent tokens of every view, or a sequence of
                ``V`` tensors ``[B, M, Cz]``.
            vggt_mask: ``[B, N]`` bool, True = valid token.
            view_mask: ``[B, V]`` bool, True = view present.

        Returns:
            ``(phi'_vggt [B, N, C], z' [B, V, M, C])``; masked tokens and views are zero.
        """
        inp = check_fuser_inputs(
            vggt_tokens,
            view_latents,
            vggt_mask=vggt_mask,
            view_mask=view_mask,
            vggt_dim=self.vggt_dim,
            latent_dim=self.latent_dim,
            num_views=self.num_views,
            dtype=self.embed.proj_vggt.weight.dtype,
        )
        b, n, m = inp.dims["B"], inp.dims["N"], inp.dims["M"]
        v, z = self.embed(inp.vggt, inp.views)
        key_mask = joint_mask(
            inp.vggt_mask,
            inp.view_mask,
            batch=b,
            num_vggt=n,
            num_views=self.num_views,
            num_latent=m,
            device=v.device,
        )
        x = self.block(cat_tokens(v, z), key_mask=key_mask)
        z = rearrange(x[:, n:], "b (v m) c -> b v m c", v=self.num_views)
        return zero_masked(x[:, :n], inp.vggt_mask), zero_masked(z, inp.view_mask)
