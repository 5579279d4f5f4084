"""Geometry: adapters for spatial backbones, depth probes, scenes, kinematics, shared layers.

The core (attention, shape checks, checkpoints) needs only torch, einops and safetensors.
Modules behind an extra (trimesh scenes, pytorch-kinematics) are imported only when used, so
``import geometry`` stays light.
"""

from geometry.attention import MultiHeadAttention, attention
from geometry.checkpoint import PretrainedMixin
from geometry.shapes import check_mask, check_shape

__all__ = [
    "MultiHeadAttention",
    "PretrainedMixin",
    "attention",
    "check_mask",
    "check_shape",
]
