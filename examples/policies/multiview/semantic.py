"""The policy's semantic encoders: the small VLM stand-in and the factory that picks one by name.

Glossary: B batch, I images (main, wrist), S image side, P patches per image, T instruction
tokens, C channels.

``build_semantic_encoder("small" | "qwen_vl", ...)`` is the one place the policy's
``semantic_encoder`` switch is resolved. The dependency runs one way: policy -> this module ->
:mod:`examples.policies.multiview.semantic_hf` (which imports ``transformers`` only when a model is
loaded).
"""

from __future__ import annotations

from typing import Any

import torch
from timm.layers import PatchEmbed
from timm.models.vision_transformer import Block
from torch import Tensor, nn

from examples.policies.multiview.encoders import to_float_image
from examples.policies.multiview.semantic_hf import QwenVLSemanticEncoder
from geometry.io.config import ConfigMixin
from geometry.layers.shapes import check_shape

__all__ = [
    "SEMANTIC_ENCODERS",
    "SEMANTIC_STEMS",
    "ConvStem",
    "SemanticEncoder",
    "build_semantic_encoder",
]

SEMANTIC_ENCODERS = ("small", "qwen_vl")
SEMANTIC_STEMS = ("patch", "conv")


class ConvStem(nn.Module):
    """A convolutional patch embedding: ``log2(patch_size)`` stride-2 3x3 convolutions (each
    with GroupNorm and GELU) and a 1x1 projection, in place of one ``patch_size`` x
    ``patch_size`` linear projection (early convolutions in a ViT, Xiao et al. 2021).

    It gives the same token grid as :class:`timm.layers.PatchEmbed` (``image_size //
    patch_size`` per side, row-major), so it is a drop-in replacement, but each token sees its
    patch through a local, translation-equivariant filter bank first: a target of a few pixels
    that a linear patch projection mixes with the rest of its patch is found by the first 3x3
    filters wherever it lies. Channels double from ``dim / 2**(n-1)`` (at least 16) to ``dim``.

    ``images [N, 3, S, S]`` float -> ``tokens [N, (S / patch_size)**2, dim]``.
    """

    def __init__(self, image_size: int, patch_size: int, dim: int) -> None:
        super().__init__()
        n = patch_size.bit_length() - 1
        if patch_size < 2 or 2**n != patch_size:
            raise ValueError(
                f"patch_size must be a power of 2 >= 2 for the conv stem; got {patch_size}"
            )
        if image_size % patch_size:
            raise ValueError(f"image_size ({image_size}) must divide by patch_size ({patch_size})")
        self.image_size, self.num_patches = image_size, (image_size // patch_size) ** 2
        widths = [max(16, dim // 2 ** (n - 1 - i)) for i in range(n)]
        layers: list[nn.Module] = []
        c_in = 3
        for c in widths:
            layers += [
                nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False),
                nn.GroupNorm(1, c),
                nn.GELU(),
            ]
            c_in = c
        layers.append(nn.Conv2d(c_in, dim, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, images: Tensor) -> Tensor:
        s = self.image_size
        check_shape("images", images, ("N", 3, s, s))
        return self.net(images).flatten(2).transpose(1, 2)


class SemanticEncoder(ConfigMixin, nn.Module):
    """A small VLM stand-in: ViT patches of each image plus instruction tokens, jointly
    encoded by transformer blocks; returns the last layer's tokens.

    ``images [B, I, 3, S, S]`` uint8, ``ids [B, T]``, ``mask [B, T]`` ->
    ``(tokens [B, T + I*P, C], mask [B, T + I*P])``.

    ``stem`` embeds the patches: ``"patch"`` (the default, one linear projection of each
    ``patch_size`` patch, timm's ``PatchEmbed``) or ``"conv"`` (:class:`ConvStem`, the same grid).
    ``self.config`` holds the constructor's arguments, so that a released encoder
    (:mod:`examples.train.priors`) is checked against the policy's before it loads.
    """

    def __init__(
        self,
        *,
        image_size: int,
        patch_size: int,
        dim: int,
        depth: int,
        num_heads: int,
        num_images: int,
        vocab_size: int,
        max_text_len: int,
        stem: str = "patch",
    ) -> None:
        super().__init__()
        if stem not in SEMANTIC_STEMS:
            raise ValueError(f"stem must be one of {SEMANTIC_STEMS}; got {stem!r}")
        self.num_images, self.max_text_len, self.out_dim = num_images, max_text_len, dim
        self.image_size = image_size
        if stem == "patch":
            self.patch_embed = PatchEmbed(image_size, patch_size, 3, dim)
        else:
            self.patch_embed = ConvStem(image_size, patch_size, dim)
        p = self.patch_embed.num_patches
        self.image_pos = nn.Parameter(torch.randn(1, 1, p, dim) * 0.02)
        self.camera_embed = nn.Parameter(torch.randn(1, num_images, 1, dim) * 0.02)
        self.text_embed = nn.Embedding(vocab_size, dim)
        self.text_pos = nn.Parameter(torch.randn(1, max_text_len, dim) * 0.02)
        self.blocks = nn.ModuleList(Block(dim, num_heads, qkv_bias=True) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)

    def forward(self, images: Tensor, ids: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        s = self.image_size
        dims = check_shape("images", images, ("B", self.num_images, 3, s, s))
        check_shape("instruction_ids", ids, ("B", "T"), dims)
        check_shape("instruction_mask", mask, ("B", "T"), dims)
        if dims["T"] > self.max_text_len:
            raise ValueError(
                f"instruction_ids has {dims['T']} tokens > max_text_len {self.max_text_len}"
            )
        b = dims["B"]
        x = self.patch_embed(to_float_image(images.flatten(0, 1)))
        x = x.unflatten(0, (b, self.num_images)) + self.image_pos + self.camera_embed
        text = self.text_embed(ids) + self.text_pos[:, : ids.shape[1]]
        tokens = torch.cat([text, x.flatten(1, 2)], dim=1)
        valid = torch.cat([mask, mask.new_ones(b, x.shape[1] * x.shape[2])], dim=1)
        attn_mask = valid[:, None, None, :]
        for blk in self.blocks:
            tokens = blk(tokens, attn_mask=attn_mask)
        return self.norm(tokens), valid


def build_semantic_encoder(kind: str, **kwargs: Any) -> nn.Module:
    """Build a semantic encoder by name (the policy config's switch).

    Args:
        kind: ``"small"``: :class:`SemanticEncoder` (token ids in; ``kwargs`` are its
            constructor's); ``"qwen_vl"``:
            :class:`examples.policies.multiview.semantic_hf.QwenVLSemanticEncoder`
            (texts in), from ``path=`` (a local checkpoint folder, through its
            ``from_pretrained``) or from ``model=`` and ``processor=`` objects; the other
            ``kwargs`` go to that call.

    Returns:
        The encoder; its ``out_dim`` is the width ``C`` of its tokens.

    Raises:
        ValueError: on an unknown ``kind``, or ``"qwen_vl"`` without exactly one of ``path``
            and ``model``.
    """
    if kind == "small":
        return SemanticEncoder(**kwargs)
    if kind == "qwen_vl":
        path = kwargs.pop("path", None)
        if (path is None) == ("model" not in kwargs):
            raise ValueError(
                "build_semantic_encoder('qwen_vl', ...) needs path= (a local checkpoint folder) "
                "or model= and processor=, not both"
            )
        if path is not None:
            return QwenVLSemanticEncoder.from_pretrained(path, **kwargs)
        return QwenVLSemanticEncoder(**kwargs)
    raise ValueError(f"kind must be one of {SEMANTIC_ENCODERS}; got {kind!r}")
