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

from collections.abc import Sequence

from einops import rearrange
from torch import Tensor, nn

from g3t._inputs import (
    ViewLatents,
    cat_tokens,
    check_fuser_inputs,
    joint_mask,
    zero_invalid,
    zero_masked_views,
)
from g3t.blocks import SelfAttentionBlock
from g3t.embeddings import InputEmbedding

__all__ = ["CrossViewAlignment"]


class CrossViewAlignment(nn.Module):
    """Joint self-attention over VGGT tokens and all views' latent tokens.

    Args:
        vggt_dim: VGGT channels ``Cv``.
        latent_dim: latent channels ``Cz``.
        dim: model channels ``C``.
        num_heads: attention heads.
        num_views: views ``V``.
        qkv_bias: bias in the Q, K, V projections.
        pre_norm: LayerNorm before attention (option; the paper has none).
        ffn: residual feed-forward after attention (option).
        mlp_ratio: FFN hidden channels as a multiple of ``dim``.
        source_embed: learned embedding per source, VGGT and each view (option).
        pos_embed: 2-D sin-cos positional embeddings over the token grids (option).
        vggt_grid: ``(h, w)`` of the VGGT tokens; ``None`` infers a square grid.
        latent_grid: ``(h, w)`` of each view's latent tokens; ``None`` infers a square grid.
        fused_attn: SDPA (True) or the plain-math reference path.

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
        qkv_bias: bool = True,
        pre_norm: bool = False,
        ffn: bool = False,
        mlp_ratio: float = 4.0,
        source_embed: bool = False,
        pos_embed: bool = False,
        vggt_grid: Sequence[int] | None = None,
        latent_grid: Sequence[int] | None = None,
        fused_attn: bool = True,
    ) -> None:
        super().__init__()
        if num_views < 1:
            raise ValueError(f"num_views must be >= 1; got {num_views}")
        self.vggt_dim, self.latent_dim, self.dim, self.num_views = (
            vggt_dim,
            latent_dim,
            dim,
            num_views,
        )
        self.embed = InputEmbedding(
            vggt_dim,
            latent_dim,
            dim,
            num_views=num_views,
            source_embed=source_embed,
            pos_embed=pos_embed,
            vggt_grid=vggt_grid,
            latent_grid=latent_grid,
        )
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
        )
        b, n, m = inp.dims["B"], inp.dims["N"], inp.dims["M"]
        v, z = self.embed(inp.vggt, inp.views)
        x = self.block(
            cat_tokens(v, z),
            key_mask=joint_mask(
                inp.vggt_mask,
                inp.view_mask,
                batch=b,
                num_vggt=n,
                num_views=self.num_views,
                num_latent=m,
                device=v.device,
            ),
        )
        v = zero_invalid(x[:, :n], inp.vggt_mask)
        z = rearrange(x[:, n:], "b (v m) c -> b v m c", v=self.num_views)
        return v, zero_masked_views(z, inp.view_mask)
