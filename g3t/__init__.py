"""G3T: the Geometry-Guided Gated Transformer (cross-view alignment, gating, refinement).

:class:`G3T` fuses VGGT patch tokens ``[B, N, Cv]`` with the latents of ``V`` synthesised views
``[B, V, M, Cz]`` into spatial tokens ``[B, N + M, C]``. The three stages are usable alone
(:class:`CrossViewAlignment`, :class:`AdaptiveViewGate`, :class:`ConsistencyRefinement`); the
ablation fusers of the paper share G3T's call and output (:data:`BASELINES`). The options
that deviate from the paper are passed down once, as :class:`BlockOptions` and
:class:`EmbeddingOptions`.
"""

from g3t.alignment import CrossViewAlignment
from g3t.baselines import (
    BASELINES,
    ConcatFuser,
    CrossAttentionFuser,
    InverseCrossAttentionFuser,
    SelfAttentionFuser,
    uniform_gate,
)
from g3t.blocks import CrossAttentionBlock, SelfAttentionBlock
from g3t.embeddings import InputEmbedding, resolve_grid, sincos_2d_embedding
from g3t.gating import AdaptiveViewGate, mix_views, sigmoid_gate, softmax_gate
from g3t.model import G3T, G3TOutput
from g3t.options import BlockOptions, EmbeddingOptions
from g3t.refinement import ConsistencyRefinement
from g3t.visualize import plot_gate_map

__all__ = [
    "BASELINES",
    "G3T",
    "AdaptiveViewGate",
    "BlockOptions",
    "ConcatFuser",
    "ConsistencyRefinement",
    "CrossAttentionBlock",
    "CrossAttentionFuser",
    "CrossViewAlignment",
    "EmbeddingOptions",
    "G3TOutput",
    "InputEmbedding",
    "InverseCrossAttentionFuser",
    "SelfAttentionBlock",
    "SelfAttentionFuser",
    "mix_views",
    "plot_gate_map",
    "resolve_grid",
    "sigmoid_gate",
    "sincos_2d_embedding",
    "softmax_gate",
    "uniform_gate",
]
