"""DPT head: dense prediction (depth) from the token maps of a vision transformer.

Glossary: b batch, s frames per sample, n tokens per frame (``patch_start_idx`` special tokens,
then ``h * w`` patch tokens), c token channels, h x w the patch grid, p the patch size,
H x W the output (image) size, f ``features``, k ``out_dim``.

The architecture is DPT's (Ranftl et al., 2021, "Vision Transformers for Dense Prediction") as
VGGT's and Depth-Anything's heads build it:

1. four token maps (four chosen layers, or one layer used four times), optionally LayerNorm-ed,
   reshaped to their ``h x w`` grid ``[b, c, h, w]``;
2. per level a 1x1 projection to ``out_channels[i]``, then a resize to four scales: transposed
   conv x4, transposed conv x2, identity, stride-2 3x3 conv (grids ``4h, 2h, h, ceil(h/2)``);
3. per level a 3x3 conv (no bias) to ``features`` channels;
4. four fusion blocks, coarsest first, each ``x = RCU(x + RCU(skip))``, ``x = RCU(x)``,
   bilinear upsampling (``align_corners=True``) to the *explicit* size of the next level (the
   finest block to twice its own size), then a 1x1 conv. Residual conv units are
   ``x + conv(relu(conv(relu(x))))`` with a ReLU that is *not* in place: the reference code's
   ``nn.ReLU(inplace=True)`` overwrites ``x`` and so turns the skip into ``relu(x)``;
5. the head: 3x3 conv ``f -> f/2``, bilinear upsampling to ``(H, W)``, 3x3 conv
   ``f/2 -> head_dim``, ReLU, 1x1 conv ``head_dim -> k``, then the output activation
   (``"relu"`` for relative depth as Depth-Anything, ``"exp"`` for log-depth, ``"sigmoid"``
   times ``max_depth`` for bounded metric depth as Depth-Anything-Metric, or ``"identity"``).

With ``feature_only=True`` the head stops after the upsampling to ``(H, W)`` and the first conv
keeps ``f`` channels, as VGGT's ``feature_only`` does.

Input interface (as VGGT's heads: a list of per-layer tokens plus ``patch_start_idx``):

- ``tokens`` is one tensor or a sequence of tensors, each ``[B, N, C]`` (one frame) or
  ``[B, S, N, C]`` (``S`` frames, VGGT's ``aggregated_tokens_list`` entries);
- the first ``patch_start_idx`` tokens of each frame (camera, register, class tokens) are
  dropped, the remaining ``h * w`` are the patch grid in row-major order;
- a single tensor, or a sequence of one, is used at all four levels; a sequence of four is used
  in order; a longer sequence needs ``layers=`` (four indices into it, VGGT uses
  ``(4, 11, 17, 23)`` of 24);
- the grid ``(h, w)`` is given, or follows from ``image_size // patch_size``, or (neither
  given) is taken square; the output size is ``image_size`` or ``(h * p, w * p)``;
- frames (``B * S`` of them) are processed in chunks of ``frames_chunk_size`` to bound memory.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from geometry.io.checkpoint import PretrainedMixin
from geometry.layers.shapes import check_floating, check_shape

__all__ = [
    "ACTIVATIONS",
    "DPTHead",
    "FeatureFusionBlock",
    "ResidualConvUnit",
    "output_activation",
]

ACTIVATIONS = ("relu", "exp", "sigmoid", "identity")


def output_activation(x: Tensor, activation: str, *, max_depth: float | None = None) -> Tensor:
    """The head's output activation.

    Args:
        x: ``[..]`` raw head output.
        activation: ``"relu"``, ``"exp"``, ``"sigmoid"`` (times ``max_depth``) or
            ``"identity"``.
        max_depth: the bound of ``"sigmoid"``.

    Returns:
        A tensor shaped like ``x``.
    """
    if activation == "relu":
        return F.relu(x)
    if activation == "exp":
        return torch.exp(x)
    if activation == "sigmoid":
        if max_depth is None:
            raise ValueError('activation="sigmoid" needs max_depth=...')
        return torch.sigmoid(x) * max_depth
    if activation == "identity":
        return x
    raise ValueError(f"activation must be one of {ACTIVATIONS}; got {activation!r}")


class ResidualConvUnit(nn.Module):
    """``x + conv2(relu(conv1(relu(x))))``, 3x3 convs with bias, ReLU not in place.

    Args:
        features: channels in and out.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        """``x: [b, f, h, w] -> [b, f, h, w]``."""
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FeatureFusionBlock(nn.Module):
    """DPT's fusion block: add the refined skip, refine, upsample to ``size``, 1x1 conv.

    Args:
        features: channels in and out.
        has_skip: whether a skip input is fused (the coarsest block has none).
    """

    def __init__(self, features: int, *, has_skip: bool = True) -> None:
        super().__init__()
        self.skip_unit = ResidualConvUnit(features) if has_skip else None
        self.unit = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, kernel_size=1)

    def forward(self, x: Tensor, skip: Tensor | None = None, *, size: Sequence[int]) -> Tensor:
        """Fuse.

        Args:
            x: ``[b, f, h, w]`` the coarser path.
            skip: ``[b, f, h, w]`` this level's features (required iff ``has_skip``).
            size: ``(h', w')`` the output size.

        Returns:
            ``[b, f, h', w']``.
        """
        if (skip is None) != (self.skip_unit is None):
            raise ValueError("skip must be given exactly when the block was built with has_skip")
        if self.skip_unit is not None:
            x = x + self.skip_unit(skip)
        x = self.unit(x)
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)
        return self.out_conv(x)


def _pair(name: str, value: Sequence[int] | int | None) -> tuple[int, int] | None:
    if value is None:
        return None
    if isinstance(value, int):
        return (value, value)
    value = tuple(int(v) for v in value)
    if len(value) != 2 or min(value) < 1:
        raise ValueError(f"{name} must be (height, width) of positive ints; got {value}")
    return value


class DPTHead(PretrainedMixin, nn.Module):
    """DPT dense-prediction head over ViT token maps (see the module docstring).

    Args:
        in_dim: token channels ``C``.
        features: fusion channels ``f`` (DPT/VGGT 256; Depth-Anything ViT-S 64).
        out_channels: the four projection widths; default ``(f, 2f, 4f, 4f)``
            (VGGT's ``(256, 512, 1024, 1024)`` at ``f = 256``).
        out_dim: output channels ``k`` (1 for depth).
        patch_size: pixels per token ``p`` (VGGT/DINOv2 14).
        activation: output activation, one of ``ACTIVATIONS``; ``"exp"`` (VGGT's depth head)
            by default, since a ReLU output can start dead (all pixels negative).
        max_depth: the bound of ``activation="sigmoid"`` (required for it, refused otherwise).
        head_dim: hidden channels of the last conv pair (32 in DPT, VGGT, Depth-Anything).
        token_norm: LayerNorm on the tokens before reshaping (VGGT: yes; Depth-Anything takes
            the backbone's normed outputs: no).
        feature_only: return the ``[.., f, H, W]`` features instead of the prediction.
        layers: four indices into a longer token list (``None``: use a list of one or four).
        frames_chunk_size: frames per chunk (``None``: all at once).

    Example:
        >>> import torch
        >>> head = DPTHead(32, features=16, patch_size=8)
        >>> head(torch.randn(2, 24, 32), grid=(4, 6)).shape
        torch.Size([2, 1, 32, 48])
    """

    def __init__(
        self,
        in_dim: int,
        *,
        features: int = 256,
        out_channels: Sequence[int] | None = None,
        out_dim: int = 1,
        patch_size: int = 14,
        activation: str = "exp",
        max_depth: float | None = None,
        head_dim: int = 32,
        token_norm: bool = True,
        feature_only: bool = False,
        layers: Sequence[int] | None = None,
        frames_chunk_size: int | None = 8,
    ) -> None:
        super().__init__()
        sizes = dict(
            in_dim=in_dim,
            features=features,
            out_dim=out_dim,
            patch_size=patch_size,
            head_dim=head_dim,
        )
        for name, value in sizes.items():
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"{name} must be an int; got {type(value).__name__} {value!r}")
            if value < 1:
                raise ValueError(f"{name} must be a positive int; got {value}")
        out_channels = (
            (features, 2 * features, 4 * features, 4 * features)
            if out_channels is None
            else tuple(int(c) for c in out_channels)
        )
        if len(out_channels) != 4 or min(out_channels) < 1:
            raise ValueError(f"out_channels must be four positive ints; got {out_channels}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}; got {activation!r}")
        if (activation == "sigmoid") != (max_depth is not None):
            raise ValueError(
                'max_depth goes with activation="sigmoid" and only with it: '
                'DPTHead(..., activation="sigmoid", max_depth=10.0)'
            )
        if features % 2:
            raise ValueError(f"features must be even (the head halves it); got {features}")
        if layers is not None:
            layers = tuple(int(i) for i in layers)
            if len(layers) != 4:
                raise ValueError(f"layers must be four indices; got {layers}")
        if frames_chunk_size is not None and frames_chunk_size < 1:
            raise ValueError(f"frames_chunk_size must be >= 1 or None; got {frames_chunk_size}")
        self.in_dim, self.features, self.out_dim = in_dim, features, out_dim
        self.patch_size, self.activation, self.max_depth = patch_size, activation, max_depth
        self.feature_only, self.layers, self.frames_chunk_size = (
            feature_only,
            layers,
            frames_chunk_size,
        )

        self.norm = nn.LayerNorm(in_dim) if token_norm else nn.Identity()
        self.projects = nn.ModuleList(nn.Conv2d(in_dim, c, kernel_size=1) for c in out_channels)
        c1, c2, _, c4 = out_channels
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(c1, c1, kernel_size=4, stride=4),
                nn.ConvTranspose2d(c2, c2, kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(c4, c4, kernel_size=3, stride=2, padding=1),
            ]
        )
        self.layer_rn = nn.ModuleList(
            nn.Conv2d(c, features, kernel_size=3, padding=1, bias=False) for c in out_channels
        )
        # refine[i] fuses level i (0 = finest); refine[3] starts the path without a skip
        self.refine = nn.ModuleList(
            [FeatureFusionBlock(features, has_skip=i < 3) for i in range(4)]
        )
        head_in = features if feature_only else features // 2
        self.output_conv1 = nn.Conv2d(features, head_in, kernel_size=3, padding=1)
        self.output_conv2 = (
            nn.Identity()
            if feature_only
            else nn.Sequential(
                nn.Conv2d(head_in, head_dim, kernel_size=3, padding=1),
                nn.ReLU(),
                nn.Conv2d(head_dim, out_dim, kernel_size=1),
            )
        )

    # ------------------------------------------------------------------ inputs

    def _select(self, tokens: Tensor | Sequence[Tensor]) -> list[Tensor]:
        if isinstance(tokens, Tensor):
            return [tokens] * 4
        tokens = list(tokens)
        if self.layers is not None:
            n = len(tokens)
            if any(not -n <= i < n for i in self.layers):
                raise ValueError(f"layers {self.layers} index a token list of length {n}")
            return [tokens[i] for i in self.layers]
        if len(tokens) == 1:
            return tokens * 4
        if len(tokens) == 4:
            return tokens
        raise ValueError(
            f"tokens must be one tensor or a list of 1 or 4; got a list of {len(tokens)} "
            "(pass layers=(i1, i2, i3, i4) to pick four)"
        )

    def _grid(
        self, n_patch: int, grid: tuple[int, int] | None, image: tuple[int, int] | None
    ) -> tuple[int, int]:
        if grid is None and image is not None:
            grid = (image[0] // self.patch_size, image[1] // self.patch_size)
        if grid is None:
            side = math.isqrt(n_patch)
            if side * side != n_patch:
                raise ValueError(f"{n_patch} patch tokens are not a square grid: pass grid=(h, w)")
            grid = (side, side)
        if grid[0] * grid[1] != n_patch:
            raise ValueError(
                f"grid {grid} holds {grid[0] * grid[1]} tokens; got {n_patch} patch tokens"
            )
        return grid

    # ------------------------------------------------------------------ forward

    def forward(
        self,
        tokens: Tensor | Sequence[Tensor],
        *,
        grid: Sequence[int] | None = None,
        image_size: Sequence[int] | None = None,
        patch_start_idx: int = 0,
    ) -> Tensor:
        """Predict a dense map from token maps.

        Args:
            tokens: ``[B, N, C]`` or ``[B, S, N, C]``, or a list of them (all alike), with
                ``N = patch_start_idx + h * w``.
            grid: ``(h, w)`` patch grid.
            image_size: ``(H, W)`` output size (default ``(h * p, w * p)``).
            patch_start_idx: special tokens before the patch tokens of each frame.

        Returns:
            ``[B, k, H, W]`` (``[B, S, k, H, W]`` for frame inputs); with ``feature_only``
            ``k = features``. An empty batch (``B = 0``) gives an empty output of that shape.

        Raises:
            ValueError: on a wrongly shaped token tensor, a grid that does not match the
                token count, or a token list of the wrong length.
            TypeError: on non-floating tokens, or tokens of another dtype than the head's
                weights outside autocast.
        """
        maps = self._select(tokens)
        frames = maps[0].ndim == 4
        spec = ("B", "S", "N", self.in_dim) if frames else ("B", "N", self.in_dim)
        dims: dict[str, int] = {}
        for i, t in enumerate(maps):
            check_shape(f"tokens[{i}]", t, spec, dims)
            check_floating(f"tokens[{i}]", t, like=self.projects[0].weight)
        if not 0 <= patch_start_idx < dims["N"]:
            raise ValueError(f"patch_start_idx must be in [0, {dims['N']}); got {patch_start_idx}")
        grid_hw = self._grid(
            dims["N"] - patch_start_idx, _pair("grid", grid), _pair("image_size", image_size)
        )
        out_hw = _pair("image_size", image_size) or (
            grid_hw[0] * self.patch_size,
            grid_hw[1] * self.patch_size,
        )
        flat = [t[..., patch_start_idx:, :] for t in maps]
        if frames:
            flat = [rearrange(t, "b s n c -> (b s) n c") for t in flat]
        total = flat[0].shape[0]
        chunk = self.frames_chunk_size or max(total, 1)
        out = torch.cat(
            [  # an empty batch runs once, giving an empty output [0, k, H, W]
                self._forward_frames([t[i : i + chunk] for t in flat], grid_hw, out_hw)
                for i in range(0, max(total, 1), chunk)
            ]
        )
        if frames:
            out = out.reshape(
                dims["B"], dims["S"], *out.shape[1:]
            )  # [B, S, k, H, W]; B or S may be 0
        return out

    def _forward_frames(
        self, maps: list[Tensor], grid: tuple[int, int], out_hw: tuple[int, int]
    ) -> Tensor:
        """``maps``: four ``[b, h*w, c]`` -> ``[b, k, H, W]``."""
        levels = []
        for i, x in enumerate(maps):
            x = rearrange(self.norm(x), "b (h w) c -> b c h w", h=grid[0], w=grid[1])
            x = self.resize_layers[i](self.projects[i](x))
            levels.append(self.layer_rn[i](x))
        sizes = [lv.shape[-2:] for lv in levels]
        finest = (2 * sizes[0][0], 2 * sizes[0][1])
        x = self.refine[3](levels[3], size=sizes[2])
        x = self.refine[2](x, levels[2], size=sizes[1])
        x = self.refine[1](x, levels[1], size=sizes[0])
        x = self.refine[0](x, levels[0], size=finest)
        x = self.output_conv1(x)
        x = F.interpolate(x, size=out_hw, mode="bilinear", align_corners=True)
        if self.feature_only:
            return x
        x = self.output_conv2(x)
        return output_activation(x, self.activation, max_depth=self.max_depth)
