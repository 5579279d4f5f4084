"""Boundary checks and mask helpers shared by G3T, its stages and the ablation fusers.

Glossary: b batch, n VGGT tokens, v views, m latent tokens per view, c channels.

Masks are bool with True = valid. ``None`` means "all valid" and is kept as ``None`` all the way
to attention, so the unmasked call takes SDPA's fastest path. Masked entries are replaced by zeros
(:func:`geometry.layers.zero_masked`) before any arithmetic.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from einops import rearrange, repeat
from torch import Tensor

from geometry.layers.masking import concat_masks, zero_masked
from geometry.layers.shapes import check_floating, check_mask, check_shape

ViewLatents = Tensor | Sequence[Tensor]


class FuserInputs(NamedTuple):
    vggt: Tensor  # [B, N, Cv]
    views: Tensor  # [B, V, M, Cz]
    vggt_mask: Tensor | None  # [B, N]
    view_mask: Tensor | None  # [B, V]
    dims: dict[str, int]


def stack_views(
    view_latents: ViewLatents,
    *,
    num_views: int,
    latent_dim: int,
    dims: dict[str, int],
    dtype: torch.dtype,
) -> Tensor:
    """``view_latents`` as one ``[B, V, M, Cz]`` tensor.

    A sequence of per-view ``[B, M, Cz]`` tensors is checked view by view (so views with
    different ``M`` or dtype fail naming ``view_latents[i]``) and stacked.
    """
    if isinstance(view_latents, Tensor):
        check_shape("view_latents", view_latents, ("B", num_views, "M", latent_dim), dims)
        check_floating("view_latents", view_latents, like=dtype)
        return view_latents
    if not isinstance(view_latents, Sequence) or isinstance(view_latents, str):
        raise ValueError(
            f"view_latents must be a [B, {num_views}, M, {latent_dim}] tensor or a sequence of "
            f"{num_views} [B, M, {latent_dim}] tensors; got {type(view_latents)}"
        )
    if len(view_latents) != num_views:
        raise ValueError(
            f"view_latents must hold num_views={num_views} views; got {len(view_latents)}"
        )
    for i, z in enumerate(view_latents):
        check_shape(f"view_latents[{i}]", z, ("B", "M", latent_dim), dims)
        check_floating(f"view_latents[{i}]", z, like=dtype)
    return torch.stack(list(view_latents), dim=1)


def check_fuser_inputs(
    vggt_tokens: Tensor,
    view_latents: ViewLatents,
    *,
    vggt_mask: Tensor | None,
    view_mask: Tensor | None,
    vggt_dim: int,
    latent_dim: int,
    num_views: int,
    dtype: torch.dtype,
) -> FuserInputs:
    """Check shapes, dtypes (against the module's ``dtype``) and masks; zero masked inputs.

    Zeroing at the boundary means padding may hold anything (even NaN or inf) without reaching
    the output or any gradient: the projections never see it.
    """
    dims = check_shape("vggt_tokens", vggt_tokens, ("B", "N", vggt_dim))
    check_floating("vggt_tokens", vggt_tokens, like=dtype)
    views = stack_views(
        view_latents, num_views=num_views, latent_dim=latent_dim, dims=dims, dtype=dtype
    )
    if vggt_mask is not None:
        check_mask("vggt_mask", vggt_mask, ("B", "N"), dims)
    if view_mask is not None:
        check_mask("view_mask", view_mask, ("B", num_views), dims)
    views = zero_masked(views, view_mask)
    return FuserInputs(zero_masked(vggt_tokens, vggt_mask), views, vggt_mask, view_mask, dims)


def joint_mask(
    vggt_mask: Tensor | None,
    view_mask: Tensor | None,
    *,
    batch: int,
    num_vggt: int,
    num_views: int,
    num_latent: int,
    device: torch.device,
) -> Tensor | None:
    """Key mask ``[B, N + V*M]`` of the token concatenation ``[vggt ; view 0 ; ... ; view V-1]``.

    Returns ``None`` when both masks are ``None``.
    """
    tokens = None if view_mask is None else repeat(view_mask, "b v -> b (v m)", m=num_latent)
    sizes = (num_vggt, num_views * num_latent)
    return concat_masks((vggt_mask, tokens), sizes, batch=batch, device=device)


def latent_mask(view_mask: Tensor | None, num_latent: int) -> Tensor | None:
    """``[B, M]`` validity of the fused latent tokens: True where the sample has any valid view."""
    if view_mask is None:
        return None
    return repeat(view_mask.any(dim=1), "b -> b m", m=num_latent)


def cat_tokens(vggt: Tensor, views: Tensor) -> Tensor:
    """``[vggt [B, N, C] ; views [B, V, M, C]]`` along tokens, ``[B, N + V*M, C]``."""
    return torch.cat([vggt, rearrange(views, "b v m c -> b (v m) c")], dim=1)
