"""Neural layers shared by ``aml``, ``g3t`` and ``fusion``: attention, the feed-forward block,
the masking rule and shape checks."""

from geometry.layers.attention import MultiHeadAttention, attention
from geometry.layers.feedforward import FeedForward
from geometry.layers.masking import concat_masks, zero_masked, zero_rows_without_keys
from geometry.layers.shapes import check_mask, check_shape

__all__ = [
    "FeedForward",
    "MultiHeadAttention",
    "attention",
    "check_mask",
    "check_shape",
    "concat_masks",
    "zero_masked",
    "zero_rows_without_keys",
]
