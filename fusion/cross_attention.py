"""Cross-attention fusion: semantic VLM tokens query the spatial (geometry) tokens.

Glossary: B batch, L semantic tokens, S spatial tokens, Cs semantic channels, Cg spatial
channels, C inner (Q, K, V) channels, h heads, out output channels.

The paper's fusion is plain multi-head cross-attention with no residual and no norm,

    phi = W_O softmax(Q K^T / sqrt(d)) V,  Q = W_Q phi_sem,  K = W_K phi_geo,  V = W_V phi_geo,

and is the default (``variant="paper"``). ``variant="residual"`` is a pre-norm residual block,
``phi = phi_sem + W_O attn(LN(phi_sem), LN(phi_geo))``, an option that deviates from the paper.

Masks are bool with True = valid; masked tokens are replaced by zeros at the boundary
(:func:`geometry.layers.zero_masked`), so padding may hold anything, even NaN. Padded semantic
queries (``semantic_mask`` False) give zero rows. A sample whose spatial keys are all masked has
no geometry to read: its attention term is zero (not NaN and not the output bias), so the paper
form gives zero rows and the residual form passes ``phi_sem`` through.
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor, nn

from geometry.io.checkpoint import PretrainedMixin
from geometry.io.config import retire_options
from geometry.layers.attention import MultiHeadAttention
from geometry.layers.masking import zero_masked
from geometry.layers.shapes import check_floating, check_mask, check_shape

__all__ = ["CrossAttentionFusion"]

Variant = Literal["paper", "residual"]


class CrossAttentionFusion(PretrainedMixin, nn.Module):
    """Semantic tokens attend to spatial tokens: ``[B, L, Cs] x [B, S, Cg] -> [B, L, out]``.

    Args:
        semantic_dim: channels ``Cs`` of the semantic (VLM) tokens, the queries.
        spatial_dim: channels ``Cg`` of the spatial (G3T / VGGT) tokens, keys and values.
        dim: inner channels ``C`` of Q, K and V (defaults to ``semantic_dim``); must divide by
            ``num_heads``.
        num_heads: attention heads ``h``.
        out_dim: output channels (defaults to ``semantic_dim``). The residual variant needs
            ``out_dim == semantic_dim``.
        variant: ``"paper"`` (default) is ``W_O softmax(QK^T/sqrt(d)) V`` alone;
            ``"residual"`` is ``phi_sem + W_O attn(LN(phi_sem), LN(phi_geo))``.
        fused_attn: SDPA (True) or the plain-math reference path.
        norm_layer: norm class for the residual variant, called as ``norm_layer(channels)``.
    """

    @classmethod
    def _upgrade_config(cls, config: dict, *, where: str) -> dict:
        return retire_options(config, {"qkv_bias": True}, owner=cls.__name__, where=where)

    def __init__(
        self,
        semantic_dim: int,
        spatial_dim: int,
        *,
        dim: int | None = None,
        num_heads: int = 8,
        out_dim: int | None = None,
        variant: Variant = "paper",
        fused_attn: bool = True,
        norm_layer: type[nn.Module] = nn.LayerNorm,
    ) -> None:
        super().__init__()
        dim = semantic_dim if dim is None else dim
        out_dim = semantic_dim if out_dim is None else out_dim
        if variant not in ("paper", "residual"):
            raise ValueError(f"variant must be 'paper' or 'residual'; got {variant!r}")
        if variant == "residual" and out_dim != semantic_dim:
            raise ValueError(
                f"variant='residual' adds the input back, so out_dim ({out_dim}) must equal "
                f"semantic_dim ({semantic_dim}); leave out_dim unset or use variant='paper'"
            )
        self.semantic_dim, self.spatial_dim, self.out_dim = semantic_dim, spatial_dim, out_dim
        self.residual = variant == "residual"
        self.norm_semantic = norm_layer(semantic_dim) if self.residual else nn.Identity()
        self.norm_spatial = norm_layer(spatial_dim) if self.residual else nn.Identity()
        self.attn = MultiHeadAttention(
            semantic_dim,
            kv_dim=spatial_dim,
            num_heads=num_heads,
            inner_dim=dim,
            out_dim=out_dim,
            fused_attn=fused_attn,
        )

    @property
    def fused_attn(self) -> bool:
        return self.attn.fused_attn

    @fused_attn.setter
    def fused_attn(self, value: bool) -> None:
        self.attn.fused_attn = value

    def forward(
        self,
        semantic: Tensor,
        spatial: Tensor,
        *,
        semantic_mask: Tensor | None = None,
        spatial_mask: Tensor | None = None,
    ) -> Tensor:
        """Fuse ``semantic [B, L, Cs]`` with ``spatial [B, S, Cg]``.

        Args:
            semantic: ``[B, L, Cs]`` semantic tokens (queries).
            spatial: ``[B, S, Cg]`` spatial tokens (keys and values).
            semantic_mask: ``[B, L]`` bool, True = valid query; padded rows come out zero.
            spatial_mask: ``[B, S]`` bool, True = valid key; masked keys get zero weight.

        Returns:
            ``[B, L, out]`` fused tokens.

        Raises:
            ValueError: on a wrongly shaped input or a non-bool mask, naming the tensor.
            TypeError: on an input whose dtype is not the module's (outside autocast).
        """
        dims = check_shape("semantic", semantic, ("B", "L", self.semantic_dim))
        check_shape("spatial", spatial, ("B", "S", self.spatial_dim), dims)
        check_floating("semantic", semantic, like=self.attn.to_q.weight)
        check_floating("spatial", spatial, like=self.attn.to_k.weight)
        if semantic_mask is not None:
            check_mask("semantic_mask", semantic_mask, ("B", "L"), dims)
        if spatial_mask is not None:
            check_mask("spatial_mask", spatial_mask, ("B", "S"), dims)
        semantic = zero_masked(semantic, semantic_mask)
        spatial = zero_masked(spatial, spatial_mask)
        # the attention layer gives zeros (not the output bias) where no key is valid
        delta = self.attn(
            self.norm_semantic(semantic), self.norm_spatial(spatial), key_mask=spatial_mask
        )
        out = semantic + delta if self.residual else delta
        return zero_masked(out, semantic_mask)
