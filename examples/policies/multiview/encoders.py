"""Small frozen encoders that stand in for VGGT and the diffusion VAE at CPU scale.

Glossary: B batch, H x W image, h x w patch/latent grid, N = h*w tokens, C channels.

* :class:`DepthViT` is the monocular geometry encoder (the VGGT stand-in): a timm
  ``VisionTransformer`` trained from scratch on metric depth of the simulator's renders with a
  :class:`geometry.depth.dpt.DPTHead`, then frozen. Its last-layer patch tokens are ``phi_vggt``.
* :class:`ImageAutoencoder` is the latent space of the views (the VAE stand-in): a small
  convolutional autoencoder with a 16-channel latent at 1/8 resolution, trained to reconstruct
  scene images, then frozen. Its latents are packed 2x2 into ``[B, hw/4, 64]`` tokens with
  :func:`geometry.adapters.pack_latents`, exactly as FLUX/LongCat latents are.

Both train in a minute or two on 2 CPU cores (their training loops are in
:mod:`examples.train.pretrain`: ``train_depth_encoder``, ``train_autoencoder``).
"""

from __future__ import annotations

import torch
from timm.models.vision_transformer import VisionTransformer
from torch import Tensor, nn

from geometry.adapters.latents import pack_latents
from geometry.depth.dpt import DPTHead
from geometry.io.checkpoint import PretrainedMixin
from geometry.io.config import retire_options
from geometry.layers.shapes import check_shape

__all__ = [
    "DepthViT",
    "ImageAutoencoder",
    "to_float_image",
]


MAX_DEPTH = 4.0  # metres: the DPT head's sigmoid bound (the tabletop scenes lie within 2 m)


def to_float_image(images: Tensor) -> Tensor:
    """uint8 ``[..., 3, H, W]`` in 0..255 (or float in [0, 1]) -> float32 in [-1, 1]."""
    x = images.float()
    if images.dtype == torch.uint8:
        x = x / 255.0
    return x * 2.0 - 1.0


class DepthViT(PretrainedMixin, nn.Module):
    """Monocular geometry encoder: ViT tokens plus a DPT depth head used for pre-training.

    Args:
        image_size: input side ``H = W``.
        patch_size: ViT patch size; the grid is ``image_size // patch_size``.
        dim: token channels ``Cv``.
        depth: transformer blocks.
        num_heads: attention heads.
    """

    @classmethod
    def _upgrade_config(cls, config: dict, *, where: str) -> dict:
        return retire_options(config, {"max_depth": MAX_DEPTH}, owner=cls.__name__, where=where)

    def __init__(
        self,
        *,
        image_size: int = 96,
        patch_size: int = 16,
        dim: int = 128,
        depth: int = 4,
        num_heads: int = 4,
    ) -> None:
        super().__init__()
        self.image_size, self.dim = image_size, dim
        self.grid = image_size // patch_size
        self.vit = VisionTransformer(
            img_size=image_size,
            patch_size=patch_size,
            embed_dim=dim,
            depth=depth,
            num_heads=num_heads,
            num_classes=0,
            global_pool="",
            class_token=False,
            qkv_bias=True,
        )
        self.depth_head = DPTHead(
            dim,
            features=32,
            out_channels=(16, 32, 64, 64),
            patch_size=patch_size,
            activation="sigmoid",
            max_depth=MAX_DEPTH,
        )

    def tokens(self, images: Tensor) -> Tensor:
        """``images [B, 3, H, W]`` (uint8 or float in [0, 1]) -> patch tokens ``[B, N, Cv]``."""
        check_shape("images", images, ("B", 3, self.image_size, self.image_size))
        return self.vit.forward_features(to_float_image(images))

    def forward(self, images: Tensor) -> Tensor:
        """Metric depth ``[B, 1, H, W]`` predicted from the last layer's tokens."""
        tok = self.tokens(images)
        return self.depth_head(
            tok, grid=(self.grid, self.grid), image_size=(self.image_size, self.image_size)
        )


class ImageAutoencoder(PretrainedMixin, nn.Module):
    """Convolutional autoencoder with a ``[16, H/8, W/8]`` latent (a VAE stand-in, no KL).

    Args:
        latent_channels: latent channels (16 as FLUX/LongCat's VAE).
        width: channels of the first conv stage.
    """

    def __init__(self, *, latent_channels: int = 16, width: int = 32) -> None:
        super().__init__()
        self.latent_channels = latent_channels
        w = width

        def down(i: int, o: int) -> nn.Module:
            return nn.Sequential(nn.Conv2d(i, o, 4, 2, 1), nn.GroupNorm(8, o), nn.SiLU())

        def up(i: int, o: int) -> nn.Module:
            return nn.Sequential(nn.ConvTranspose2d(i, o, 4, 2, 1), nn.GroupNorm(8, o), nn.SiLU())

        self.encoder = nn.Sequential(
            down(3, w), down(w, 2 * w), down(2 * w, 4 * w), nn.Conv2d(4 * w, latent_channels, 1)
        )
        self.decoder = nn.Sequential(
            nn.Conv2d(latent_channels, 4 * w, 1),
            up(4 * w, 2 * w),
            up(2 * w, w),
            up(w, w),
            nn.Conv2d(w, 3, 3, padding=1),
        )
        # latent normalisation (as a VAE's shift/scale), set from data after training
        self.register_buffer("latent_shift", torch.zeros(()))
        self.register_buffer("latent_scale", torch.ones(()))

    def encode(self, images: Tensor) -> Tensor:
        """``[B, 3, H, W]`` -> normalised latent ``[B, 16, H/8, W/8]``."""
        check_shape("images", images, ("B", 3, None, None))
        z = self.encoder(to_float_image(images))
        return (z - self.latent_shift) / self.latent_scale

    def decode(self, z: Tensor) -> Tensor:
        """Normalised latent -> image in [-1, 1]."""
        return self.decoder(z * self.latent_scale + self.latent_shift)

    def encode_tokens(self, images: Tensor) -> Tensor:
        """``[B, 3, H, W]`` -> packed latent tokens ``[B, (H/16)(W/16), 64]``."""
        return pack_latents(self.encode(images))

    def forward(self, images: Tensor) -> Tensor:
        return self.decode(self.encode(images))
