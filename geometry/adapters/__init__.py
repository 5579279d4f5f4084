"""Adapters for real backbones: VGGT spatial tokens, VAE latents, novel-view sources."""

from geometry.adapters.latents import (
    denormalize_latents,
    normalize_latents,
    pack_latents,
    unpack_latents,
    vae_shift_scale,
)
from geometry.adapters.vggt import (
    VGGTEncoder,
    prepare_images,
    resample_token_grid,
    token_grid_size,
    vggt_patch_tokens,
)
from geometry.adapters.views import LONGCAT_PROMPTS, DiffusersEditViews, EncodedViews, ViewSource

__all__ = [
    "LONGCAT_PROMPTS",
    "DiffusersEditViews",
    "EncodedViews",
    "VGGTEncoder",
    "ViewSource",
    "denormalize_latents",
    "normalize_latents",
    "pack_latents",
    "prepare_images",
    "resample_token_grid",
    "token_grid_size",
    "unpack_latents",
    "vae_shift_scale",
    "vggt_patch_tokens",
]
