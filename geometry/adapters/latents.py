"""VAE latents as tokens: 2x2 packing and shift/scale normalisation.

Glossary: B batch, C latent channels (16 for the Flux/LongCat VAE), h x w latent grid (image size
over the VAE's factor 8), M = h * w / 4 packed tokens, Cz = 4 * C packed channels (64).

Packing follows diffusers' Flux / LongCat-Image ``_pack_latents``: each 2 x 2 patch becomes one
token with channels ``(c, dy, dx)``, tokens in row-major patch order, so
``[B, 16, 32, 32] -> [B, 256, 64]`` for a 256 x 256 image.
"""

from __future__ import annotations

from typing import Any

from einops import rearrange
from torch import Tensor

from geometry.layers.shapes import check_floating, check_shape


def pack_latents(z: Tensor) -> Tensor:
    """Pack a latent ``[B, C, h, w]`` into 2x2 patch tokens ``[B, h*w/4, 4C]``.

    Equals diffusers' ``FluxPipeline._pack_latents(z, B, C, h, w)`` (and LongCat-Image's):
    token ``(i, j)`` holds ``z[:, :, 2i:2i+2, 2j:2j+2]`` flattened as ``(c, dy, dx)``.
    """
    check_shape("z", z, ("B", "C", "h", "w"))
    check_floating("z", z)
    h, w = z.shape[-2:]
    if h % 2 or w % 2:
        raise ValueError(f"z must have an even latent height and width to pack 2x2; got {h}x{w}")
    return rearrange(z, "b c (h dy) (w dx) -> b (h w) (c dy dx)", dy=2, dx=2)


def unpack_latents(tokens: Tensor, height: int, width: int) -> Tensor:
    """Inverse of :func:`pack_latents`: ``[B, h*w/4, 4C]`` -> ``[B, C, h, w]``.

    Args:
        tokens: ``[B, M, Cz]`` packed tokens, ``Cz`` divisible by 4.
        height: latent height ``h`` (not pixels: diffusers' ``_unpack_latents`` takes the image
            size and the VAE factor, ``h = image_height // vae_scale_factor``).
        width: latent width ``w``.
    """
    if height % 2 or width % 2 or height < 2 or width < 2:
        raise ValueError(f"height and width must be even latent sizes; got {height}x{width}")
    dims = check_shape("tokens", tokens, ("B", (height // 2) * (width // 2), "Cz"))
    check_floating("tokens", tokens)
    if dims["Cz"] % 4:
        raise ValueError(f"tokens' channels must be divisible by 4; got {dims['Cz']}")
    return rearrange(
        tokens, "b (h w) (c dy dx) -> b c (h dy) (w dx)", h=height // 2, w=width // 2, dy=2, dx=2
    )


# ----------------------------------------------------------------------------- normalisation


def _per_channel(value: float | Tensor, z: Tensor) -> float | Tensor:
    if not isinstance(value, Tensor) or value.ndim == 0:
        return value
    check_shape("shift/scale", value, (z.shape[1],))  # per channel; nothing else broadcasts
    return value.to(z.device, z.dtype)[None, :, None, None]


def normalize_latents(z: Tensor, *, shift: float | Tensor = 0.0, scale: float | Tensor = 1.0):
    """``(z - shift) * scale``: raw VAE latents ``[B, C, h, w]`` -> the diffusion model's space.

    ``shift`` and ``scale`` are floats (Flux/LongCat VAE: ``vae.config.shift_factor`` and
    ``scaling_factor``) or per-channel ``[C]`` tensors.
    """
    check_shape("z", z, ("B", "C", "h", "w"))
    check_floating("z", z)
    return (z - _per_channel(shift, z)) * _per_channel(scale, z)


def denormalize_latents(z: Tensor, *, shift: float | Tensor = 0.0, scale: float | Tensor = 1.0):
    """Inverse of :func:`normalize_latents`: ``z / scale + shift`` (what a decoder takes)."""
    check_shape("z", z, ("B", "C", "h", "w"))
    check_floating("z", z)
    return z / _per_channel(scale, z) + _per_channel(shift, z)


def vae_shift_scale(vae: Any) -> tuple[float, float]:
    """``(shift_factor, scaling_factor)`` from a diffusers VAE's config (0 and 1 when absent)."""
    config = getattr(vae, "config", None)
    get = (
        (lambda k: config.get(k))
        if isinstance(config, dict)
        else (lambda k: getattr(config, k, None))
    )
    shift = get("shift_factor") if config is not None else None
    scale = get("scaling_factor") if config is not None else None
    return float(shift or 0.0), float(1.0 if scale is None else scale)
