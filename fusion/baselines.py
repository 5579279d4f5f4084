"""Fusion baselines of the paper's ablation: token concatenation and a Q-Former.

Glossary: B batch, L semantic tokens, S spatial tokens, Q learnable queries, Cs semantic
channels, Cg spatial channels, C inner channels, out output channels.

Both take the call of :class:`fusion.CrossAttentionFusion`,
``module(semantic, spatial, *, semantic_mask=None, spatial_mask=None)``, and return a token
sequence for the action expert to attend to. Their lengths differ from ``L``:

- :class:`ConcatFusion` projects both streams to ``out`` channels and concatenates them along
  the tokens, ``[B, L + S, out]``; :meth:`ConcatFusion.output_mask` gives the matching
  ``[B, L + S]`` mask.
- :class:`QFormerFusion` has ``Q`` learnable queries that self-attend and cross-attend to the
  concatenation of both (projected, stream-tagged) streams, ``[B, Q, out]``; every output token
  is valid.

Masked tokens are replaced by zeros at the boundary (:func:`geometry.layers.zero_masked`), so
padding may hold anything, even NaN, without reaching the output or a gradient.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from geometry.io.checkpoint import PretrainedMixin
from geometry.layers import FeedForward, MultiHeadAttention, concat_masks, zero_masked
from geometry.layers.shapes import check_floating, check_mask, check_shape

__all__ = ["ConcatFusion", "QFormerFusion"]


def _check_inputs(
    semantic: Tensor,
    spatial: Tensor,
    semantic_mask: Tensor | None,
    spatial_mask: Tensor | None,
    *,
    semantic_proj: nn.Linear,
    spatial_proj: nn.Linear,
) -> tuple[Tensor, Tensor, dict[str, int]]:
    """Check shapes, dtypes and masks against the two input projections; zero masked tokens."""
    dims = check_shape("semantic", semantic, ("B", "L", semantic_proj.in_features))
    check_shape("spatial", spatial, ("B", "S", spatial_proj.in_features), dims)
    check_floating("semantic", semantic, like=semantic_proj.weight)
    check_floating("spatial", spatial, like=spatial_proj.weight)
    if semantic_mask is not None:
        check_mask("semantic_mask", semantic_mask, ("B", "L"), dims)
    if spatial_mask is not None:
        check_mask("spatial_mask", spatial_mask, ("B", "S"), dims)
    return zero_masked(semantic, semantic_mask), zero_masked(spatial, spatial_mask), dims


def _joined(
    semantic_mask: Tensor | None, spatial_mask: Tensor | None, length: int, size: int
) -> Tensor | None:
    """``[B, L + S]`` mask of ``[semantic ; spatial]`` (:func:`geometry.layers.concat_masks`)."""
    ref = semantic_mask if semantic_mask is not None else spatial_mask
    batch, device = (0, None) if ref is None else (ref.shape[0], ref.device)
    return concat_masks((semantic_mask, spatial_mask), (length, size), batch=batch, device=device)


class ConcatFusion(PretrainedMixin, nn.Module):
    """Concatenation along tokens: ``[W_s phi_sem ; W_g phi_geo]``, ``[B, L + S, out]``.

    Args:
        semantic_dim: channels ``Cs`` of the semantic tokens.
        spatial_dim: channels ``Cg`` of the spatial tokens.
        out_dim: output channels (defaults to ``semantic_dim``).
        bias: bias in the two projections.
    """

    def __init__(
        self, semantic_dim: int, spatial_dim: int, *, out_dim: int | None = None, bias: bool = True
    ) -> None:
        super().__init__()
        out_dim = semantic_dim if out_dim is None else out_dim
        self.semantic_dim, self.spatial_dim, self.out_dim = semantic_dim, spatial_dim, out_dim
        self.proj_semantic = nn.Linear(semantic_dim, out_dim, bias=bias)
        self.proj_spatial = nn.Linear(spatial_dim, out_dim, bias=bias)

    def output_mask(
        self,
        semantic: Tensor,
        spatial: Tensor,
        *,
        semantic_mask: Tensor | None = None,
        spatial_mask: Tensor | None = None,
    ) -> Tensor:
        """The ``[B, L + S]`` bool mask of :meth:`forward`'s output (True = valid)."""
        batch, length, size = semantic.shape[0], semantic.shape[1], spatial.shape[1]
        mask = _joined(semantic_mask, spatial_mask, length, size)
        if mask is None:
            return torch.ones(batch, length + size, dtype=torch.bool, device=semantic.device)
        return mask

    def forward(
        self,
        semantic: Tensor,
        spatial: Tensor,
        *,
        semantic_mask: Tensor | None = None,
        spatial_mask: Tensor | None = None,
    ) -> Tensor:
        """Project and concatenate along tokens.

        Args:
            semantic: ``[B, L, Cs]``.
            spatial: ``[B, S, Cg]``.
            semantic_mask: ``[B, L]`` bool, True = valid; padded rows come out zero.
            spatial_mask: ``[B, S]`` bool, True = valid; padded rows come out zero.

        Returns:
            ``[B, L + S, out]``.
        """
        semantic, spatial, dims = _check_inputs(
            semantic,
            spatial,
            semantic_mask,
            spatial_mask,
            semantic_proj=self.proj_semantic,
            spatial_proj=self.proj_spatial,
        )
        tokens = torch.cat([self.proj_semantic(semantic), self.proj_spatial(spatial)], dim=1)
        mask = _joined(semantic_mask, spatial_mask, dims["L"], dims["S"])
        return zero_masked(tokens, mask)  # padded rows: zeros, not the projection bias


class QFormerBlock(nn.Module):
    """One pre-norm Q-Former layer: query self-attention, cross-attention, MLP.

    Args:
        dim: query and context channels ``C``.
        num_heads: attention heads.
        mlp_ratio: hidden width of the MLP as a multiple of ``dim``.
        fused_attn: SDPA (True) or the plain-math reference path.
        norm_layer: norm class, called as ``norm_layer(dim)``.
    """

    def __init__(
        self,
        dim: int,
        *,
        num_heads: int = 8,
        mlp_ratio: float = 4.0,
        fused_attn: bool = True,
        norm_layer: type[nn.Module] = nn.LayerNorm,
    ) -> None:
        super().__init__()
        self.norm1 = norm_layer(dim)
        self.self_attn = MultiHeadAttention(dim, num_heads=num_heads, fused_attn=fused_attn)
        self.norm2 = norm_layer(dim)
        self.norm_context = norm_layer(dim)
        self.cross_attn = MultiHeadAttention(dim, num_heads=num_heads, fused_attn=fused_attn)
        self.norm3 = norm_layer(dim)
        self.mlp = FeedForward(dim, int(dim * mlp_ratio))

    def forward(self, queries: Tensor, context: Tensor, *, context_mask: Tensor | None) -> Tensor:
        """``queries [B, Q, C]`` attend to ``context [B, m, C]`` (``context_mask [B, m]``)."""
        queries = queries + self.self_attn(self.norm1(queries))
        # no valid context token: the attention layer returns zeros, so the queries pass through
        queries = queries + self.cross_attn(
            self.norm2(queries), self.norm_context(context), key_mask=context_mask
        )
        return queries + self.mlp(self.norm3(queries))


class QFormerFusion(PretrainedMixin, nn.Module):
    """Learnable queries attending to both streams (BLIP-2's Q-Former): ``[B, Q, out]``.

    Each stream is projected to ``dim`` channels and tagged with a learned stream embedding;
    the queries then run ``depth`` pre-norm blocks of self-attention, cross-attention to the
    concatenated streams and an MLP; a final norm and projection give ``out`` channels.

    Args:
        semantic_dim: channels ``Cs`` of the semantic tokens.
        spatial_dim: channels ``Cg`` of the spatial tokens.
        dim: query channels ``C`` (defaults to ``semantic_dim``).
        num_queries: number of learnable queries ``Q``.
        num_heads: attention heads.
        depth: number of Q-Former blocks.
        mlp_ratio: MLP hidden width as a multiple of ``dim``.
        out_dim: output channels (defaults to ``semantic_dim``).
        fused_attn: SDPA (True) or the plain-math reference path.
        norm_layer: norm class, called as ``norm_layer(dim)``.
    """

    def __init__(
        self,
        semantic_dim: int,
        spatial_dim: int,
        *,
        dim: int | None = None,
        num_queries: int = 32,
        num_heads: int = 8,
        depth: int = 2,
        mlp_ratio: float = 4.0,
        out_dim: int | None = None,
        fused_attn: bool = True,
        norm_layer: type[nn.Module] = nn.LayerNorm,
    ) -> None:
        super().__init__()
        dim = semantic_dim if dim is None else dim
        out_dim = semantic_dim if out_dim is None else out_dim
        if num_queries < 1 or depth < 1:
            raise ValueError(f"num_queries and depth must be >= 1; got {num_queries}, {depth}")
        self.semantic_dim, self.spatial_dim, self.out_dim = semantic_dim, spatial_dim, out_dim
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * 0.02)
        self.stream_embed = nn.Parameter(torch.zeros(2, dim))
        self.proj_semantic = nn.Linear(semantic_dim, dim)
        self.proj_spatial = nn.Linear(spatial_dim, dim)
        self.blocks = nn.ModuleList(
            QFormerBlock(
                dim,
                num_heads=num_heads,
                mlp_ratio=mlp_ratio,
                fused_attn=fused_attn,
                norm_layer=norm_layer,
            )
            for _ in range(depth)
        )
        self.norm = norm_layer(dim)
        self.proj_out = nn.Linear(dim, out_dim)

    def forward(
        self,
        semantic: Tensor,
        spatial: Tensor,
        *,
        semantic_mask: Tensor | None = None,
        spatial_mask: Tensor | None = None,
    ) -> Tensor:
        """Summarise both streams into ``Q`` tokens.

        Args:
            semantic: ``[B, L, Cs]``.
            spatial: ``[B, S, Cg]``.
            semantic_mask: ``[B, L]`` bool, True = valid; masked tokens are never attended.
            spatial_mask: ``[B, S]`` bool, True = valid; masked tokens are never attended.

        Returns:
            ``[B, Q, out]``.
        """
        semantic, spatial, dims = _check_inputs(
            semantic,
            spatial,
            semantic_mask,
            spatial_mask,
            semantic_proj=self.proj_semantic,
            spatial_proj=self.proj_spatial,
        )
        context = torch.cat(
            [
                self.proj_semantic(semantic) + self.stream_embed[0],
                self.proj_spatial(spatial) + self.stream_embed[1],
            ],
            dim=1,
        )
        mask = _joined(semantic_mask, spatial_mask, dims["L"], dims["S"])
        queries = self.queries.expand(dims["B"], -1, -1)
        for block in self.blocks:
            queries = block(queries, context, context_mask=mask)
        return self.proj_out(self.norm(queries))
