"""A learned latent view synthesiser: main image -> packed latents of V side views.

Glossary: B batch, N data set frames, S image side, g = S/16 latent-token grid side,
M = g*g latent tokens per view, Cz = 64 packed latent channels, V side views, C model width.

The paper's policy never sees its side views: a frozen multi-view image-editing diffusion model
(LongCat-Image-Edit, "rotate the camera view to the left/right") synthesises the latents of V
novel views from the main image, and G3T consumes those latents without decoding them.
:class:`LatentViewSynthesizer` is this project's CPU-scale stand-in for that generator. It is
trained on the simulator's data to map the main view to the latents that the frozen
:class:`examples.policies.multiview.encoders.ImageAutoencoder` (the VAE stand-in) gives the rendered
side views, then frozen, like the paper's frozen generator.

Deviation from the paper: the paper's generator is a *stochastic* diffusion editor (a sample
of the side view given the main view). This is a *deterministic regressor* trained with an L2
loss, so it predicts the conditional mean ``E[z_side | main]``: where the main view leaves the
side view ambiguous (occluded parts) it predicts a blur of the possibilities rather than one
sharp sample. For a policy that consumes latents as features this is the natural stand-in.

Architecture::

    main [B, 3, S, S] --4 stride-2 convs--> [B, C, g, g] --> tokens [B, M, C] (+ position)
    tokens [B, 1, M, C] + view embedding [1, V, 1, C] --> [B, V*M, C]
    transformer blocks (joint attention over all views' tokens) --> LayerNorm
    Linear(C, Cz), zero-initialised, + latent_mean [V, M, Cz] --> z [B, V, M, Cz]

Each view's token ``p`` starts as the main view's token ``p`` plus that view's embedding, and
attention moves content across positions (a camera rotation shifts the scene in the image).
``latent_mean`` is the training set's per-view, per-token mean latent (a buffer, saved with
the weights), set by :func:`train_synthesizer`; with the zero-initialised output layer an
untrained model predicts exactly the mean-latent baseline, and training learns the residual.
The defaults are sized for a two-minute training budget on one CPU thread at S=96.

Integration (the policy's third view-latent source, beside rendered side views and
``DiffusersEditViews``)::

    synthesizer = LatentViewSynthesizer(image_size=96, num_views=2)
    side = encode_side_views(policy.view_encoder, [left_96, right_96])  # [N, 2, M, 64] targets
    train_synthesizer(synthesizer, main_96, side, seconds=120)  # then frozen
    view_latents = synthesizer(images["main"])  # [B, V, M, Cz], in place of the rendered
                                                # side views' encode_side_views latents

In the policy (``PolicyConfig(view_source="learned")``) this is what
``MultiViewVLAPolicy.encode_feature("view_latents", images)`` runs, and, as for the other frozen
features, the latents are pre-computed per frame into a
:class:`geometry.io.LatentCache` keyed by ``"<episode>:<frame>"`` and fingerprinted with
``module_digest(synthesizer)``. The synthesiser never needs the side views at policy time.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from einops import rearrange
from einops.layers.torch import Rearrange
from timm.models.vision_transformer import Block
from torch import Tensor, nn

from examples.policies.multiview.encoders import ImageAutoencoder, to_float_image
from geometry.io.checkpoint import PretrainedMixin
from geometry.io.config import retire_options
from geometry.layers.shapes import check_shape

__all__ = [
    "LatentViewSynthesizer",
    "encode_side_views",
]

TOKEN_STRIDE = 16  # pixels per packed latent token side: a VAE at 8x, packed 2x2


class LatentViewSynthesizer(PretrainedMixin, nn.Module):
    """Main-view image ``[B, 3, S, S]`` -> side-view packed latents ``[B, V, M, Cz]``.

    Args:
        image_size: input side ``S``, a multiple of 16; ``M = (S / 16)^2``.
        num_views: side views ``V``.
        latent_dim: packed latent channels ``Cz`` (64: 16 VAE channels packed 2x2).
        width: channels of the first conv stage (a multiple of 8, for GroupNorm), doubled in
            the next two stages; the fourth projects to ``dim``.
        dim: transformer width ``C``.
        depth: transformer blocks over the ``V*M`` view tokens.
        num_heads: attention heads.
    """

    @classmethod
    def _upgrade_config(cls, config: dict, *, where: str) -> dict:
        return retire_options(config, {"mlp_ratio": 2.0}, owner=cls.__name__, where=where)

    def __init__(
        self,
        *,
        image_size: int = 96,
        num_views: int = 2,
        latent_dim: int = 64,
        width: int = 16,
        dim: int = 96,
        depth: int = 3,
        num_heads: int = 4,
    ) -> None:
        super().__init__()
        if image_size < TOKEN_STRIDE or image_size % TOKEN_STRIDE:
            raise ValueError(f"image_size must be a positive multiple of 16; got {image_size}")
        if num_views < 1:
            raise ValueError(f"num_views must be >= 1; got {num_views}")
        if width < 8 or width % 8:
            raise ValueError(f"width must be a positive multiple of 8 (GroupNorm(8)); got {width}")
        if dim % num_heads:
            raise ValueError(f"dim ({dim}) must be divisible by num_heads ({num_heads})")
        self.image_size, self.num_views, self.latent_dim = image_size, num_views, latent_dim
        self.grid = image_size // TOKEN_STRIDE
        self.num_tokens = self.grid * self.grid

        def down(i: int, o: int) -> nn.Module:
            return nn.Sequential(nn.Conv2d(i, o, 4, 2, 1), nn.GroupNorm(8, o), nn.SiLU())

        chans = [3, width, 2 * width, 4 * width]
        self.stem = nn.Sequential(
            *(down(i, o) for i, o in itertools.pairwise(chans)),
            nn.Conv2d(chans[-1], dim, 4, 2, 1),  # 4 stride-2 stages: S -> S/16
            Rearrange("b c h w -> b (h w) c"),
        )
        self.pos_embed = nn.Parameter(torch.randn(1, 1, self.num_tokens, dim) * 0.02)
        self.view_embed = nn.Parameter(torch.randn(1, num_views, 1, dim) * 0.02)
        self.blocks = nn.Sequential(
            *(Block(dim, num_heads, mlp_ratio=2.0, qkv_bias=True) for _ in range(depth))
        )
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, latent_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        # the training targets' mean latent (set by train_synthesizer): the output's offset
        self.register_buffer("latent_mean", torch.zeros(num_views, self.num_tokens, latent_dim))

    def forward(self, main_images: Tensor) -> Tensor:
        """``main_images [B, 3, S, S]`` uint8 (or float in [0, 1]) -> ``[B, V, M, Cz]``."""
        s = self.image_size
        check_shape("main_images", main_images, ("B", 3, s, s))
        tokens = self.stem(to_float_image(main_images))  # [B, M, C]
        x = tokens[:, None] + self.pos_embed + self.view_embed  # [B, V, M, C]
        x = self.blocks(rearrange(x, "b v m c -> b (v m) c"))
        z = self.out(self.norm(x))
        z = rearrange(z, "b (v m) c -> b v m c", v=self.num_views)
        return z + self.latent_mean


@torch.no_grad()
def encode_side_views(
    autoencoder: ImageAutoencoder, side_images: Sequence[Tensor], *, batch_size: int = 256
) -> Tensor:
    """Training targets: the frozen autoencoder's packed latents of each side view.

    Args:
        autoencoder: the frozen VAE stand-in.
        side_images: V tensors ``[N, 3, S, S]`` uint8, one per side view (e.g. left, right).

    Returns:
        ``[N, V, M, Cz]`` float32.
    """
    if not side_images:
        raise ValueError("side_images must hold at least one view")
    dims: dict[str, int] = {}
    for v, x in enumerate(side_images):
        check_shape(f"side_images[{v}]", x, ("N", 3, "S", "S"), dims)
    autoencoder.eval()
    # every view in one batch (a control-loop step is one encoder call, not one per view)
    x = torch.cat(list(side_images))  # [V*N, 3, S, S]
    z = torch.cat(
        [autoencoder.encode_tokens(x[i : i + batch_size]) for i in range(0, len(x), batch_size)]
    )
    return rearrange(z, "(v n) m c -> n v m c", v=len(side_images))
