"""Fusion of semantic VLM tokens with spatial tokens (cross-attention and baselines).

Imports only torch, einops and the shared ``geometry`` helpers; Hugging Face models are the
caller's (see :func:`fusion.select_hidden_states`).
"""

from fusion.baselines import ConcatFusion, QFormerFusion
from fusion.cross_attention import CrossAttentionFusion
from fusion.layers import ActionQueries, HiddenStateSelector, select_hidden_states

__all__ = [
    "ActionQueries",
    "ConcatFusion",
    "CrossAttentionFusion",
    "HiddenStateSelector",
    "QFormerFusion",
    "select_hidden_states",
]
