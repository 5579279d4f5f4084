"""The fusers of the paper's G3T ablation, with G3T's call and output.

Glossary: b batch, n VGGT tokens, v views, m latent tokens per view, c model channels,
cv VGGT channels, cz latent channels.

Every fuser projects with ``W_v`` and a shared ``W_z`` (the same :class:`InputEmbedding` as G3T,
with the same :class:`~g3t.options.EmbeddingOptions`; its attention blocks take G3T's
:class:`~g3t.options.BlockOptions`), mixes the views with a *uniform* weight over the valid
views (none of them has a learned gate; ``G3TOutput.gate`` reports that uniform mixture) and
returns ``tokens [b, n + m, c]``:

- :class:`ConcatFuser`: no interaction, ``[W_v phi ; mean_v W_z z_v]``.
- :class:`CrossAttentionFuser`: VGGT tokens query all views' latents,
  ``phi' = MHA(phi, z) + phi``; ``[phi' ; mean_v z_v]``.
- :class:`InverseCrossAttentionFuser`: each view's latents query the VGGT tokens,
  ``z'_v = MHA(z_v, phi) + z_v``; ``[phi ; mean_v z'_v]``.
- :class:`SelfAttentionFuser`: G3T's alignment and refinement with the gate replaced by the
  uniform mean ("self-attention without gating").

Masks behave as in :class:`~g3t.model.G3T`: masked inputs never reach a valid output, masked
positions are zero, a sample with no valid view keeps only its VGGT tokens.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from einops import rearrange, repeat
from torch import Tensor, nn

from g3t._inputs import FuserInputs, ViewLatents, check_fuser_inputs, latent_mask
from g3t.alignment import CrossViewAlignment
from g3t.blocks import CrossAttentionBlock
from g3t.embeddings import InputEmbedding
from g3t.gating import mix_views, softmax_gate
from g3t.model import G3TOutput
from g3t.options import BlockOptions, EmbeddingOptions, upgrade_flat_options
from g3t.refinement import ConsistencyRefinement
from geometry.io.checkpoint import PretrainedMixin
from geometry.layers.masking import concat_masks, zero_masked

__all__ = [
    "BASELINES",
    "ConcatFuser",
    "CrossAttentionFuser",
    "InverseCrossAttentionFuser",
    "SelfAttentionFuser",
    "uniform_gate",
]


def uniform_gate(
    view_mask: Tensor | None,
    *,
    batch: int,
    num_latent: int,
    num_views: int,
    device: torch.device | str | None = None,
) -> Tensor:
    """Equal weights over the valid views: :func:`~g3t.gating.softmax_gate` of zero logits.

    Args:
        view_mask: ``[B, V]`` bool, True = view present, or ``None`` (all present).
        batch: ``B``.
        num_latent: ``M``.
        num_views: ``V``.
        device: where to build the weights.

    Returns:
        ``[B, M, V]`` float32, ``1 / (valid views)`` per valid view, zeros for a sample with no
        valid view.
    """
    logits = torch.zeros(batch, num_latent, num_views, device=device)
    return softmax_gate(logits, view_mask)


class _Fuser(PretrainedMixin, nn.Module):
    """Shared constructor, boundary checks and output assembly of the ablation fusers.

    The arguments are :class:`~g3t.G3T`'s without the gate's. Subclasses build their layers in
    ``_build`` and implement ``_align`` (first stage) and optionally ``_refine`` (after the
    uniform view mixture).
    """

    @classmethod
    def _upgrade_config(cls, config: dict, *, where: str) -> dict:
        return upgrade_flat_options(config, owner=cls.__name__, where=where)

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
        block = BlockOptions.resolve(block, name="block")
        embedding = EmbeddingOptions.resolve(embedding, name="embedding")
        self.config.update(block=block, embedding=embedding)  # saved in full
        self.vggt_dim, self.latent_dim, self.dim, self.num_views = (
            vggt_dim,
            latent_dim,
            dim,
            num_views,
        )
        self._build(num_heads=num_heads, block=block, embedding=embedding)

    def _build(self, *, num_heads: int, block: BlockOptions, embedding: EmbeddingOptions) -> None:
        raise NotImplementedError

    def _embedding(self, embedding: EmbeddingOptions) -> InputEmbedding:
        return InputEmbedding(
            self.vggt_dim, self.latent_dim, self.dim, num_views=self.num_views, options=embedding
        )

    def _align(self, inp: FuserInputs) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def _refine(
        self, vggt: Tensor, fused: Tensor, vggt_mask: Tensor | None, z_mask: Tensor | None
    ) -> Tensor:
        b, n, m = vggt.shape[0], vggt.shape[1], fused.shape[1]
        mask = concat_masks((vggt_mask, z_mask), batch=b, sizes=(n, m), device=vggt.device)
        return zero_masked(torch.cat([vggt, fused], dim=1), mask)

    def forward(
        self,
        vggt_tokens: Tensor,
        view_latents: ViewLatents,
        *,
        vggt_mask: Tensor | None = None,
        view_mask: Tensor | None = None,
    ) -> G3TOutput:
        """Fuse VGGT tokens with the view latents (same contract as :class:`~g3t.G3T`).

        Args:
            vggt_tokens: ``[B, N, Cv]`` VGGT patch tokens.
            view_latents: ``[B, V, M, Cz]`` view latents, or a sequence of ``V`` tensors
                ``[B, M, Cz]``.
            vggt_mask: ``[B, N]`` bool, True = valid.
            view_mask: ``[B, V]`` bool, True = view present.

        Returns:
            :class:`~g3t.G3TOutput`; ``gate [B, M, V]`` is the uniform mixture over valid
            views.
        """
        inp = check_fuser_inputs(
            vggt_tokens,
            view_latents,
            vggt_mask=vggt_mask,
            view_mask=view_mask,
            vggt_dim=self.vggt_dim,
            latent_dim=self.latent_dim,
            num_views=self.num_views,
            dtype=next(self.parameters()).dtype,
        )
        b, n, m = inp.dims["B"], inp.dims["N"], inp.dims["M"]
        v, z = self._align(inp)
        v, z = zero_masked(v, inp.vggt_mask), zero_masked(z, inp.view_mask)
        gate = uniform_gate(
            inp.view_mask, batch=b, num_latent=m, num_views=self.num_views, device=v.device
        )
        fused = mix_views(gate, z)
        z_mask = latent_mask(inp.view_mask, m)
        tokens = self._refine(v, fused, inp.vggt_mask, z_mask)
        mask = concat_masks((inp.vggt_mask, z_mask), batch=b, sizes=(n, m), device=v.device)
        return G3TOutput(tokens, gate, v, z, fused, mask)


class ConcatFuser(_Fuser):
    """Concatenation: ``[W_v phi ; mean_v W_z z_v]``, no attention.

    Args are those of :class:`~g3t.G3T` without the gate's; ``num_heads`` and ``block`` are
    accepted (and unused) so every fuser builds from one config.
    """

    def _build(self, *, num_heads: int, block: BlockOptions, embedding: EmbeddingOptions) -> None:
        self.embed = self._embedding(embedding)

    def _align(self, inp: FuserInputs) -> tuple[Tensor, Tensor]:
        return self.embed(inp.vggt, inp.views)


class CrossAttentionFuser(_Fuser):
    """Cross-attention: VGGT tokens query the latents of all views.

    ``phi' = MHA(W_v phi, [W_z z_1 ; ... ; W_z z_V]) + W_v phi``; output
    ``[phi' ; mean_v W_z z_v]``. Args are those of :class:`~g3t.G3T` without the gate's.
    """

    def _build(self, *, num_heads: int, block: BlockOptions, embedding: EmbeddingOptions) -> None:
        self.embed = self._embedding(embedding)
        self.block = CrossAttentionBlock(self.dim, num_heads=num_heads, options=block)

    def _align(self, inp: FuserInputs) -> tuple[Tensor, Tensor]:
        v, z = self.embed(inp.vggt, inp.views)
        key_mask = None
        if inp.view_mask is not None:
            key_mask = repeat(inp.view_mask, "b v -> b (v m)", m=z.shape[2])
        context = rearrange(z, "b v m c -> b (v m) c")
        return self.block(v, context, key_mask=key_mask), z


class InverseCrossAttentionFuser(_Fuser):
    """Inverse cross-attention: each view's latents query the VGGT tokens.

    ``z'_v = MHA(W_z z_v, W_v phi) + W_z z_v``; output ``[W_v phi ; mean_v z'_v]``. Args are
    those of :class:`~g3t.G3T` without the gate's.
    """

    def _build(self, *, num_heads: int, block: BlockOptions, embedding: EmbeddingOptions) -> None:
        self.embed = self._embedding(embedding)
        self.block = CrossAttentionBlock(self.dim, num_heads=num_heads, options=block)

    def _align(self, inp: FuserInputs) -> tuple[Tensor, Tensor]:
        v, z = self.embed(inp.vggt, inp.views)
        queries = rearrange(z, "b v m c -> b (v m) c")
        z = self.block(queries, v, key_mask=inp.vggt_mask)
        return v, rearrange(z, "b (v m) c -> b v m c", v=self.num_views)


class SelfAttentionFuser(_Fuser):
    """Self-attention without gating: G3T's stages 1 and 3 around a uniform view mean.

    Args are those of :class:`~g3t.G3T` without the gate's.

    Attributes:
        alignment: :class:`~g3t.alignment.CrossViewAlignment`.
        refinement: :class:`~g3t.refinement.ConsistencyRefinement`.
    """

    def _build(self, *, num_heads: int, block: BlockOptions, embedding: EmbeddingOptions) -> None:
        self.alignment = CrossViewAlignment(
            self.vggt_dim,
            self.latent_dim,
            self.dim,
            num_heads=num_heads,
            num_views=self.num_views,
            block=block,
            embedding=embedding,
        )
        self.refinement = ConsistencyRefinement(self.dim, num_heads=num_heads, block=block)

    def _align(self, inp: FuserInputs) -> tuple[Tensor, Tensor]:
        return self.alignment(inp.vggt, inp.views, vggt_mask=inp.vggt_mask, view_mask=inp.view_mask)

    def _refine(
        self, vggt: Tensor, fused: Tensor, vggt_mask: Tensor | None, z_mask: Tensor | None
    ) -> Tensor:
        return self.refinement(vggt, fused, vggt_mask=vggt_mask, latent_mask=z_mask)


BASELINES: dict[str, type[_Fuser]] = {
    "concat": ConcatFuser,
    "cross_attention": CrossAttentionFuser,
    "inverse_cross_attention": InverseCrossAttentionFuser,
    "self_attention": SelfAttentionFuser,
}
"""The ablation fusers by name; each builds as ``cls(vggt_dim, latent_dim, dim, **options)``."""
