"""Geometry: adapters for spatial backbones, depth probes, scenes, kinematics, shared layers.

The core (attention, shape checks, checkpoints, the VGGT and latent adapters) needs only torch,
einops and safetensors. Modules behind an extra (trimesh scenes, pytorch-kinematics; diffusers for
``DiffusersEditViews.from_pretrained``; the ``vggt`` package for ``VGGTEncoder(checkpoint=...)``)
are imported only when used, so ``import geometry`` stays light.
"""

from geometry.attention import MultiHeadAttention, attention
from geometry.checkpoint import PretrainedMixin
from geometry.dpt import DPTHead
from geometry.latents import (
    DiffusersEditViews,
    EncodedViews,
    LatentCache,
    StaleCacheError,
    pack_latents,
    unpack_latents,
)
from geometry.metrics import DepthMetrics, depth_metrics
from geometry.shapes import check_mask, check_shape
from geometry.vggt import VGGTEncoder, prepare_images, resample_token_grid, vggt_patch_tokens

__all__ = [
    "DPTHead",
    "DepthMetrics",
    "DiffusersEditViews",
    "EncodedViews",
    "LatentCache",
    "MultiHeadAttention",
    "PretrainedMixin",
    "StaleCacheError",
    "VGGTEncoder",
    "attention",
    "check_mask",
    "check_shape",
    "depth_metrics",
    "pack_latents",
    "prepare_images",
    "resample_token_grid",
    "unpack_latents",
    "vggt_patch_tokens",
]
