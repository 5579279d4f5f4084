"""Geometry: the shared layers and files of the library, adapters for spatial backbones, depth
probes and simulation tools.

- ``geometry.layers``: attention, shape checks (used by ``aml``, ``g3t``, ``fusion``);
- ``geometry.io``: atomic files, safetensors + JSON checkpoints, the latent cache;
- ``geometry.adapters``: VGGT tokens, VAE latent packing, novel-view sources;
- ``geometry.depth``: the DPT probe head and depth metrics;
- ``geometry.sim``: cameras, trimesh scenes, pytorch-kinematics.

The public names are re-exported here. Everything behind an extra (trimesh, pytorch-kinematics,
diffusers, the ``vggt`` package) is imported only when used, so ``import geometry`` stays light.
"""

from geometry.adapters.latents import pack_latents, unpack_latents
from geometry.adapters.vggt import (
    VGGTEncoder,
    prepare_images,
    resample_token_grid,
    vggt_patch_tokens,
)
from geometry.adapters.views import DiffusersEditViews, EncodedViews
from geometry.depth.dpt import DPTHead
from geometry.depth.metrics import DepthMetrics, depth_metrics
from geometry.io.cache import LatentCache, StaleCacheError
from geometry.io.checkpoint import PretrainedMixin
from geometry.layers.attention import MultiHeadAttention, attention
from geometry.layers.shapes import check_mask, check_shape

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
