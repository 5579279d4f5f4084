"""Camera images to the policy's square size: letterboxing and area resizing (uint8).

Shared by the policy (:mod:`examples.policies.multiview.modeling`), its feature cache and the
LeRobot import, so that a camera is brought to the policy's size the same way everywhere.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["letterbox", "resize_images"]


def letterbox(images: Tensor) -> Tensor:
    """``[..., H, W]`` -> ``[..., S, S]``, ``S = max(H, W)``: centred, the rest zeros (black),
    so that a non-square camera keeps its aspect ratio."""
    h, w = images.shape[-2:]
    if h == w:
        return images
    s = max(h, w)
    top, left = (s - h) // 2, (s - w) // 2
    return F.pad(images, (left, s - w - left, top, s - h - top))


def resize_images(images: Tensor, size: int) -> Tensor:
    """uint8 ``[B, 3, H, W]`` -> uint8 ``[B, 3, size, size]`` (area interpolation; a
    non-square image is letterboxed first, :func:`letterbox`)."""
    images = letterbox(images)
    if images.shape[-1] == size and images.shape[-2] == size:
        return images
    x = F.interpolate(images.float(), size=(size, size), mode="area")
    return x.round().clamp(0, 255).to(torch.uint8)
