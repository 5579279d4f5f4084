"""G3T, the Geometry-Guided Gated Transformer: alignment, gated fusion, refinement.

Glossary: b batch, n VGGT tokens, v views, m latent tokens per view, c model channels,
cv VGGT channels, cz latent channels.

    phi'_vggt, z' = CrossViewAlignment(phi_vggt [b, n, cv], z [b, v, m, cz])
    z_fused, gate = AdaptiveViewGate(z' [b, v, m, c])        gate [b, m, v]
    phi_geo       = ConsistencyRefinement(phi'_vggt, z_fused)   [b, n + m, c]

Masks are bool, True = valid. ``vggt_mask [b, n]`` marks padded VGGT tokens, ``view_mask
[b, v]`` missing or known-bad views. Masked inputs never reach a valid output (they are removed
from every attention's keys and from the gate) and masked positions of the outputs are zero. A
sample whose views are all masked falls back to geometry only: its gate row is all zeros, its
fused latents are zero and are left out of the refinement's keys, and ``G3TOutput.mask`` marks
them invalid for the next layer.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from g3t._inputs import ViewLatents, check_fuser_inputs, latent_mask
from g3t.alignment import CrossViewAlignment
from g3t.gating import AdaptiveViewGate
from g3t.options import BlockOptions, EmbeddingOptions, upgrade_flat_options
from g3t.refinement import ConsistencyRefinement
from geometry.io.checkpoint import PretrainedMixin
from geometry.layers.masking import concat_masks

__all__ = ["G3T", "G3TOutput"]


@dataclass
class G3TOutput:
    """What G3T and the ablation fusers return.

    Attributes:
        tokens: ``[B, N + M, C]`` the spatial tokens ``phi_geo`` (VGGT part first).
        gate: ``[B, M, V]`` float32 view weights per latent token (for two views
            ``[G, 1 - G]``); the baselines without a learned gate report the uniform mixture
            they apply.
        aligned_vggt: ``[B, N, C]`` VGGT tokens after the first stage (``phi'_vggt``).
        aligned_views: ``[B, V, M, C]`` view latents after the first stage (``z'``).
        fused_latents: ``[B, M, C]`` the mixture of the views (``z_fused``).
        mask: ``[B, N + M]`` bool validity of ``tokens`` (pass it on as a key mask), or
            ``None`` when no mask was given.
    """

    tokens: Tensor
    gate: Tensor
    aligned_vggt: Tensor
    aligned_views: Tensor
    fused_latents: Tensor
    mask: Tensor | None = None


class G3T(PretrainedMixin, nn.Module):
    """Geometry-Guided Gated Transformer.

    The defaults are the paper's equations: no norms, no feed-forward, no embeddings besides
    the projections ``W_v`` and ``W_z``. The deviations are fields of the two options objects,
    each off by default and documented once there.

    Args:
        vggt_dim: VGGT channels ``Cv`` (2048 for VGGT's last layer).
        latent_dim: latent channels ``Cz`` (64 for packed LongCat latents).
        dim: model channels ``C``.
        num_heads: attention heads of both attention stages.
        num_views: views ``V``.
        gate_form: ``"sigmoid"`` (paper, two views) or ``"softmax"`` (any ``V``); ``None``
            picks sigmoid for two views, softmax otherwise.
        gate_hidden_dim: hidden channels of the gate MLP (defaults to ``dim``).
        block: :class:`~g3t.options.BlockOptions` of both attention blocks (or a dict of its
            fields); ``None`` is the paper's bare ``x = MHSA(x) + x``.
        embedding: :class:`~g3t.options.EmbeddingOptions` of the input embedding (or a dict);
            ``None`` is the paper's projections alone.

    Attributes:
        alignment: :class:`~g3t.alignment.CrossViewAlignment`.
        gate: :class:`~g3t.gating.AdaptiveViewGate`.
        refinement: :class:`~g3t.refinement.ConsistencyRefinement`.

    Example:
        >>> import torch
        >>> from g3t import G3T, BlockOptions
        >>> model = G3T(32, 16, 64, num_heads=4, block=BlockOptions(ffn=True))
        >>> out = model(torch.randn(2, 9, 32), torch.randn(2, 2, 4, 16))
        >>> tuple(out.tokens.shape), tuple(out.gate.shape)
        ((2, 13, 64), (2, 4, 2))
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
        gate_form: str | None = None,
        gate_hidden_dim: int | None = None,
        block: BlockOptions | Mapping[str, Any] | None = None,
        embedding: EmbeddingOptions | Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        block = BlockOptions.resolve(block, name="block")
        embedding = EmbeddingOptions.resolve(embedding, name="embedding")
        self.config.update(block=block, embedding=embedding)  # saved in full
        self.vggt_dim, self.latent_dim, self.dim, self.num_views = (
            vggt_dim,
            latent_dim,
            dim,
            num_views,
        )
        self.alignment = CrossViewAlignment(
            vggt_dim,
            latent_dim,
            dim,
            num_heads=num_heads,
            num_views=num_views,
            block=block,
            embedding=embedding,
        )
        self.gate = AdaptiveViewGate(
            dim, num_views=num_views, form=gate_form, hidden_dim=gate_hidden_dim
        )
        self.refinement = ConsistencyRefinement(dim, num_heads=num_heads, block=block)

    def forward(
        self,
        vggt_tokens: Tensor,
        view_latents: ViewLatents,
        *,
        vggt_mask: Tensor | None = None,
        view_mask: Tensor | None = None,
    ) -> G3TOutput:
        """Fuse VGGT tokens with the latents of ``V`` synthesised views.

        Args:
            vggt_tokens: ``[B, N, Cv]`` VGGT patch tokens ``phi_vggt``.
            view_latents: ``[B, V, M, Cz]`` latent tokens of the views, or a sequence of
                ``V`` tensors ``[B, M, Cz]``.
            vggt_mask: ``[B, N]`` bool, True = valid (not padding).
            view_mask: ``[B, V]`` bool, True = view present.

        Returns:
            :class:`G3TOutput` with ``tokens [B, N + M, C]`` and ``gate [B, M, V]``.

        Raises:
            ValueError: on any wrongly shaped input or a non-bool mask, naming the tensor.
            TypeError: on an input whose dtype is not the module's (outside autocast), naming
                the tensor and both dtypes.
        """
        inp = check_fuser_inputs(
            vggt_tokens,
            view_latents,
            vggt_mask=vggt_mask,
            view_mask=view_mask,
            vggt_dim=self.vggt_dim,
            latent_dim=self.latent_dim,
            num_views=self.num_views,
            dtype=self.alignment.embed.proj_vggt.weight.dtype,
        )
        b, n, m = inp.dims["B"], inp.dims["N"], inp.dims["M"]
        phi_v, z = self.alignment(
            inp.vggt, inp.views, vggt_mask=inp.vggt_mask, view_mask=inp.view_mask
        )
        z_fused, gate = self.gate(z, view_mask=inp.view_mask)
        z_mask = latent_mask(inp.view_mask, m)
        tokens = self.refinement(phi_v, z_fused, vggt_mask=inp.vggt_mask, latent_mask=z_mask)
        mask = concat_masks((inp.vggt_mask, z_mask), batch=b, sizes=(n, m), device=tokens.device)
        return G3TOutput(tokens, gate, phi_v, z, z_fused, mask)
