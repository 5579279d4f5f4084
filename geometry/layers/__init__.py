"""Neural layers shared by ``aml``, ``g3t`` and ``fusion``: attention, shape checks."""

from geometry.layers.attention import MultiHeadAttention, attention
from geometry.layers.shapes import check_mask, check_shape

__all__ = ["MultiHeadAttention", "attention", "check_mask", "check_shape"]
