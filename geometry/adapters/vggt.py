"""VGGT token adapter: image preparation, patch-token slicing, token-grid resampling, encoder.

Glossary: B batch, S frames per sample, P tokens per frame (``patch_start_idx`` special tokens,
then ``h * w`` patch tokens), C channels (2048 for VGGT-1B: frame and global attention outputs
concatenated), h x w the patch grid, N = h * w.

VGGT's aggregator (``facebookresearch/vggt``) takes images ``[B, S, 3, H, W]`` in [0, 1] with
``H`` and ``W`` multiples of the patch size 14 and returns ``(aggregated_tokens_list,
patch_start_idx)``: a list of 24 tensors ``[B, S, P, 2048]``, one per alternating-attention
block, each frame's tokens starting with one camera token and four register tokens, so
``patch_start_idx = 5``. The policy's spatial tokens ``phi_vggt [B, N, 2048]`` are the patch
tokens of the last layer and first frame: ``aggregated_tokens_list[-1][:, 0, 5:]``.

- :func:`prepare_images` brings images to multiples of 14 (resize, crop or pad): 224 px gives a
  16 x 16 grid, 518 px 37 x 37.
- :func:`vggt_patch_tokens` slices one layer and frame (or all frames).
- :func:`resample_token_grid` bilinearly resamples a token grid to another grid size.
- :class:`VGGTEncoder` wraps a real VGGT (lazily imported, loaded from a local checkpoint with
  safetensors or ``torch.load(weights_only=True)``), or any callable returning the same format.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from geometry.layers.shapes import check_floating, check_shape

__all__ = [
    "VGGT_DIM",
    "VGGT_NUM_LAYERS",
    "VGGT_PATCH_SIZE",
    "VGGT_PATCH_START_IDX",
    "VGGTEncoder",
    "load_state_dict_file",
    "load_vggt",
    "prepare_images",
    "resample_token_grid",
    "token_grid_size",
    "vggt_patch_tokens",
]

VGGT_PATCH_SIZE = 14
VGGT_PATCH_START_IDX = 5  # one camera token + four register tokens per frame
VGGT_DIM = 2048
VGGT_NUM_LAYERS = 24

VGGT_INSTALL = (
    "VGGTEncoder(checkpoint=...) needs the `vggt` package, which is not on PyPI: "
    "`git clone https://github.com/facebookresearch/vggt && pip install -e vggt`, then download "
    "a checkpoint (e.g. facebook/VGGT-1B: model.safetensors or model.pt) to a local path. "
    "Without it, pass backbone= any callable images [B, S, 3, H, W] -> "
    "(aggregated_tokens_list, patch_start_idx)."
)

ImageMode = Literal["resize", "crop", "pad"]


def token_grid_size(
    height: int, width: int, *, patch_size: int = VGGT_PATCH_SIZE
) -> tuple[int, int]:
    """The patch grid ``(h, w)`` of an image ``height x width``, multiples of ``patch_size``."""
    if height % patch_size or width % patch_size:
        raise ValueError(
            f"image size {height}x{width} is not a multiple of the patch size {patch_size}; "
            "use prepare_images first"
        )
    return height // patch_size, width // patch_size


def _target_size(
    size: int | Sequence[int] | None, height: int, width: int, mode: ImageMode, patch: int
) -> tuple[int, int]:
    if size is None:
        snap = {"resize": round, "crop": math.floor, "pad": math.ceil}[mode]
        return max(patch, snap(height / patch) * patch), max(patch, snap(width / patch) * patch)
    th, tw = (size, size) if isinstance(size, int) else tuple(size)
    if th % patch or tw % patch or th < patch or tw < patch:
        raise ValueError(f"size must be positive multiples of the patch size {patch}; got {size}")
    return th, tw


def _resize(images: Tensor, height: int, width: int) -> Tensor:
    if tuple(images.shape[-2:]) == (height, width):
        return images
    return F.interpolate(
        images, size=(height, width), mode="bilinear", align_corners=False, antialias=True
    )


def prepare_images(
    images: Tensor,
    *,
    size: int | Sequence[int] | None = None,
    mode: ImageMode = "resize",
    patch_size: int = VGGT_PATCH_SIZE,
    pad_value: float = 1.0,
) -> Tensor:
    """Bring images to a size whose sides are multiples of ``patch_size``.

    Args:
        images: ``[B, 3, H, W]`` or ``[B, S, 3, H, W]`` in [0, 1].
        size: target ``(height, width)`` or one int for a square, multiples of ``patch_size``.
            None derives it from the input: the nearest multiple (``resize``), the multiple
            below (``crop``) or the multiple above (``pad``).
        mode: ``"resize"`` resamples to the target (aspect ratio not kept; bilinear with
            antialiasing); ``"crop"`` scales (keeping the aspect ratio) to cover the target,
            then centre-crops; ``"pad"`` scales to fit inside the target, then centre-pads with
            ``pad_value`` (VGGT's own loader pads with white, 1.0). Without ``size``, crop and
            pad do not resample.
        patch_size: VGGT's patch size, 14.
        pad_value: fill value of the ``pad`` mode.

    Returns:
        The same rank as ``images`` with ``H, W`` replaced by the target size: 224 x 224 gives a
        16 x 16 token grid, 518 x 518 a 37 x 37 grid.
    """
    if mode not in ("resize", "crop", "pad"):
        raise ValueError(f"mode must be 'resize', 'crop' or 'pad'; got {mode!r}")
    check_floating("images", images)
    if images.ndim == 5:
        check_shape("images", images, ("B", "S", 3, "H", "W"))
        batch = images.shape[0]
        flat = prepare_images(
            rearrange(images, "b s c h w -> (b s) c h w"),
            size=size,
            mode=mode,
            patch_size=patch_size,
            pad_value=pad_value,
        )
        return rearrange(flat, "(b s) c h w -> b s c h w", b=batch)
    check_shape("images", images, ("B", 3, "H", "W"))
    height, width = images.shape[-2:]
    th, tw = _target_size(size, height, width, mode, patch_size)
    if mode == "resize":
        return _resize(images, th, tw)
    if mode == "crop":
        if size is not None:
            scale = max(th / height, tw / width)
            images = _resize(images, max(th, round(height * scale)), max(tw, round(width * scale)))
        top = (images.shape[-2] - th) // 2
        left = (images.shape[-1] - tw) // 2
        return images[..., top : top + th, left : left + tw]
    if size is not None:
        scale = min(th / height, tw / width)
        images = _resize(
            images, min(th, max(1, round(height * scale))), min(tw, max(1, round(width * scale)))
        )
    dh, dw = th - images.shape[-2], tw - images.shape[-1]
    pad = (dw // 2, dw - dw // 2, dh // 2, dh - dh // 2)
    return F.pad(images, pad, mode="constant", value=pad_value)


def vggt_patch_tokens(
    aggregated_tokens_list: Sequence[Tensor],
    patch_start_idx: int,
    *,
    layer: int = -1,
    frame: int | None = 0,
) -> Tensor:
    """Patch tokens of one layer and frame of VGGT's aggregator output.

    Args:
        aggregated_tokens_list: per-layer tokens, each ``[B, S, P, C]`` (VGGT-1B: 24 layers,
            ``C = 2048``).
        patch_start_idx: index of the first patch token in each frame (5 for VGGT).
        layer: which layer (Python indexing, -1 = last).
        frame: which frame; None keeps all frames, flattened frame-major.

    Returns:
        ``[B, P - patch_start_idx, C]``, or ``[B, S * (P - patch_start_idx), C]`` for
        ``frame=None``. For one frame this is ``aggregated_tokens_list[layer][:, frame,
        patch_start_idx:]``.
    """
    if isinstance(aggregated_tokens_list, Tensor) or len(aggregated_tokens_list) == 0:
        raise ValueError("aggregated_tokens_list must be a non-empty list of [B, S, P, C] tensors")
    depth = len(aggregated_tokens_list)
    if not -depth <= layer < depth:
        raise ValueError(f"layer must be in [{-depth}, {depth - 1}]; got {layer}")
    tokens = aggregated_tokens_list[layer]
    dims = check_shape(f"aggregated_tokens_list[{layer}]", tokens, ("B", "S", "P", "C"))
    check_floating(f"aggregated_tokens_list[{layer}]", tokens)
    if not 0 <= patch_start_idx < dims["P"]:
        raise ValueError(
            f"patch_start_idx must be in [0, {dims['P'] - 1}] for {dims['P']} tokens per frame; "
            f"got {patch_start_idx}"
        )
    if frame is None:
        return rearrange(tokens[:, :, patch_start_idx:], "b s n c -> b (s n) c")
    if not -dims["S"] <= frame < dims["S"]:
        raise ValueError(f"frame must be in [{-dims['S']}, {dims['S'] - 1}]; got {frame}")
    return tokens[:, frame, patch_start_idx:]


def _grid(tokens: Tensor, grid_size: Sequence[int] | None) -> tuple[int, int]:
    n = tokens.shape[1]
    if grid_size is None:
        side = math.isqrt(n)
        if side * side != n:
            raise ValueError(f"{n} tokens are not a square grid; pass grid_size=(h, w)")
        return side, side
    h, w = (int(s) for s in grid_size)
    if h * w != n:
        raise ValueError(f"grid_size {h}x{w} does not match {n} tokens")
    return h, w


def resample_token_grid(
    tokens: Tensor,
    size: int | Sequence[int],
    *,
    grid_size: Sequence[int] | None = None,
    align_corners: bool = False,
) -> Tensor:
    """Bilinearly resample a row-major token grid ``[B, h*w, C]`` to ``[B, h'*w', C]``.

    With ``align_corners=False`` (the default) each token stands for its patch's centre: token
    ``i`` of ``h`` sits at ``(i + 0.5) / h`` of the image, as for patches of one image seen at
    two resolutions (518 px -> 37 x 37 vs 224 px -> 16 x 16). Then a ramp over the image,
    ``a + b * (i + 0.5) / h``, is resampled exactly to the ramp at the new centres whenever
    the new grid is not finer; upsampling clamps at the borders (PyTorch's convention). With
    ``align_corners=True`` the corner tokens map onto each other and a ramp in index
    coordinates, ``a + b * i / (h - 1)``, stays exact both ways. Either way, resampling to the
    same size is the identity and a constant grid stays constant.

    Args:
        tokens: ``[B, h * w, C]`` tokens in row-major (h, w) order.
        size: target grid ``(h', w')`` or one int for a square.
        grid_size: source grid ``(h, w)``; None means square.
        align_corners: see above.

    Returns:
        ``[B, h' * w', C]`` in the dtype of ``tokens`` (computed in float32).
    """
    check_shape("tokens", tokens, ("B", "N", "C"))
    check_floating("tokens", tokens)  # integers would be truncated after resampling
    h, w = _grid(tokens, grid_size)
    th, tw = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if th < 1 or tw < 1:
        raise ValueError(f"size must be positive; got {size}")
    if (th, tw) == (h, w):
        return tokens
    grid = rearrange(tokens.float(), "b (h w) c -> b c h w", h=h, w=w)
    out = F.interpolate(grid, size=(th, tw), mode="bilinear", align_corners=align_corners)
    return rearrange(out, "b c h w -> b (h w) c").to(tokens.dtype)


def load_state_dict_file(path: str | os.PathLike) -> dict[str, Tensor]:
    """Load a state dict from ``.safetensors`` or a torch file (``weights_only=True``).

    A torch file holding ``{"model": state_dict}`` or ``{"state_dict": state_dict}`` (training
    checkpoints) is unwrapped. Nothing is unpickled beyond tensors and containers.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    state: Any = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("model", "state_dict"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ValueError(f"{path} does not hold a state dict; got {type(state)}")
    return state


def _checkpoint_file(checkpoint: str | os.PathLike) -> Path:
    path = Path(checkpoint)
    if path.is_dir():
        for name in ("model.safetensors", "model.pt", "pytorch_model.bin"):
            if (path / name).is_file():
                return path / name
        raise FileNotFoundError(f"no model.safetensors or model.pt in {path}")
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return path


def load_vggt(
    checkpoint: str | os.PathLike, *, strict: bool = True, **model_kwargs: Any
) -> nn.Module:
    """Build ``vggt.models.vggt.VGGT(**model_kwargs)`` and load a local checkpoint into it.

    Args:
        checkpoint: a ``.safetensors`` or torch file, or a folder with ``model.safetensors``
            or ``model.pt`` (the files of ``facebook/VGGT-1B``).
        strict: strict ``load_state_dict``; pass False when ``model_kwargs`` drop heads
            (e.g. ``enable_track=False``) that the checkpoint has.
        **model_kwargs: constructor arguments of ``VGGT``.

    Raises:
        ImportError: when the ``vggt`` package is not importable, saying how to install it.
        FileNotFoundError: when there is no checkpoint at ``checkpoint``.
    """
    try:
        from vggt.models.vggt import VGGT
    except ImportError as err:
        raise ImportError(VGGT_INSTALL) from err
    state = load_state_dict_file(_checkpoint_file(checkpoint))
    model = VGGT(**model_kwargs)
    model.load_state_dict(state, strict=strict)
    return model.eval()


class VGGTEncoder(nn.Module):
    """Spatial tokens ``phi_vggt [B, N, C]`` from images, with VGGT or a stand-in.

    The backbone is called on prepared images ``[B, S, 3, H, W]`` in [0, 1]: a real VGGT
    through its ``aggregator`` (the heads are not run), any other callable directly. It must
    return ``(aggregated_tokens_list, patch_start_idx)`` as VGGT's aggregator does (a list of
    ``[B, S, P, C]`` tensors); older VGGT code returning ``(list, _, patch_start_idx)`` works
    too.

    Args:
        backbone: a VGGT model, or any callable with the aggregator's call and output.
        checkpoint: a local VGGT checkpoint to build a real VGGT from (see :func:`load_vggt`);
            exactly one of ``backbone`` and ``checkpoint``.
        layer: which aggregator layer (-1 = last, the paper's choice).
        frame: which frame (0 = the reference frame); None keeps all frames.
        image_mode: how :func:`prepare_images` brings inputs to multiples of 14; None
            requires inputs that already are.
        image_size: target size for :func:`prepare_images` (None: derived from the input).
        output_grid: resample the token grid to this ``(h', w')`` (e.g. 16 x 16 tokens from
            518 px inputs); None keeps the backbone's grid.
        freeze: no gradients into the backbone, which stays in eval mode.
        align_corners: for :func:`resample_token_grid`.
        model_kwargs: constructor arguments of ``VGGT`` with ``checkpoint``.
        strict: strict loading with ``checkpoint``.
    """

    def __init__(
        self,
        backbone: nn.Module | Callable[[Tensor], Any] | None = None,
        *,
        checkpoint: str | os.PathLike | None = None,
        layer: int = -1,
        frame: int | None = 0,
        image_mode: ImageMode | None = "resize",
        image_size: int | Sequence[int] | None = None,
        output_grid: int | Sequence[int] | None = None,
        freeze: bool = True,
        align_corners: bool = False,
        model_kwargs: dict[str, Any] | None = None,
        strict: bool = True,
    ) -> None:
        super().__init__()
        if (backbone is None) == (checkpoint is None):
            raise ValueError(
                "pass exactly one of backbone= (a VGGT model or any callable images "
                "[B, S, 3, H, W] -> (aggregated_tokens_list, patch_start_idx)) and "
                "checkpoint= (a local VGGT checkpoint)"
            )
        if checkpoint is not None:
            backbone = load_vggt(checkpoint, strict=strict, **(model_kwargs or {}))
        assert backbone is not None
        if not callable(backbone):
            raise ValueError(f"backbone must be callable; got {type(backbone)}")
        self.backbone = backbone
        self.layer, self.frame = layer, frame
        self.image_mode, self.image_size = image_mode, image_size
        self.output_grid = output_grid
        self.freeze, self.align_corners = freeze, align_corners
        if freeze and isinstance(backbone, nn.Module):
            backbone.requires_grad_(False)
            backbone.eval()

    def train(self, mode: bool = True) -> VGGTEncoder:
        super().train(mode)
        if self.freeze and isinstance(self.backbone, nn.Module):
            self.backbone.eval()
        return self

    def _weight_dtype(self) -> torch.dtype | None:
        """The backbone's floating weight dtype (None for a callable without parameters)."""
        params = self.backbone.parameters() if isinstance(self.backbone, nn.Module) else ()
        return next((p.dtype for p in params if p.is_floating_point()), None)

    def prepare(self, images: Tensor) -> Tensor:
        """``images [B, 3, H, W]`` or ``[B, S, 3, H, W]`` -> ``[B, S, 3, H', W']`` for VGGT."""
        if images.ndim == 4:
            images = images[:, None]
        check_shape("images", images, ("B", "S", 3, "H", "W"))
        check_floating("images", images, like=self._weight_dtype())
        if self.image_mode is None:
            token_grid_size(images.shape[-2], images.shape[-1])
            return images
        return prepare_images(images, size=self.image_size, mode=self.image_mode)

    def aggregate(self, images: Tensor) -> tuple[list[Tensor], int]:
        """Run the backbone on prepared ``images [B, S, 3, H, W]``."""
        run = getattr(self.backbone, "aggregator", self.backbone)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            out = run(images)
        if not isinstance(out, (tuple, list)) or len(out) not in (2, 3):
            raise ValueError(
                "the backbone must return (aggregated_tokens_list, patch_start_idx); "
                f"got {type(out)}"
            )
        tokens_list, patch_start_idx = out[0], out[-1]
        return list(tokens_list), int(patch_start_idx)

    def forward(self, images: Tensor) -> Tensor:
        """Spatial tokens of ``images``.

        Args:
            images: ``[B, 3, H, W]`` or ``[B, S, 3, H, W]`` in [0, 1].

        Returns:
            ``[B, N, C]``: ``N = h * w`` of the patch grid (or of ``output_grid``), times ``S``
            for ``frame=None``.
        """
        images = self.prepare(images)
        tokens_list, start = self.aggregate(images)
        tokens = vggt_patch_tokens(tokens_list, start, layer=self.layer, frame=self.frame)
        if self.output_grid is None:
            return tokens
        grid = token_grid_size(images.shape[-2], images.shape[-1])
        if self.frame is None:
            frames = images.shape[1]
            flat = rearrange(tokens, "b (s n) c -> (b s) n c", s=frames)
            out = resample_token_grid(
                flat, self.output_grid, grid_size=grid, align_corners=self.align_corners
            )
            return rearrange(out, "(b s) n c -> b (s n) c", s=frames)
        return resample_token_grid(
            tokens, self.output_grid, grid_size=grid, align_corners=self.align_corners
        )
