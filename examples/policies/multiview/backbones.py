"""The paper's own frozen backbones as choices of the example policy, loaded from local weights.

Glossary: B batch, N geometry tokens (``h x w`` patch grid), Cv their width, V = 2 side views,
M latent tokens per view, Cz their width.

=====================  ==========================================  ===========================
option                 choices                                     weights
=====================  ==========================================  ===========================
``geometry_backbone``  ``"depthvit"`` (the small DepthViT stand-   ``geometry_path``: a VGGT
                       in, pre-trained here) or ``"vggt"`` (VGGT's checkpoint (``model.
                       aggregator, :class:`geometry.adapters.      safetensors`` / ``model.pt``,
                       vggt.VGGTEncoder`): ``[B, N, 2048]``        e.g. ``facebook/VGGT-1B``)
``view_source``        ``"rendered"`` / ``"learned"`` (the small   ``view_path``: a diffusers
                       autoencoder on rendered side views, or the  image-edit pipeline folder
                       small synthesiser, both pre-trained here),  (e.g. ``meituan-longcat/
                       ``"edit"`` (a diffusers image-edit pipeline LongCat-Image-Edit``), or
                       on the main view, :class:`geometry.adapters  a folder holding an
                       .views.DiffusersEditViews`) or              ``AutoencoderKL`` (itself or
                       ``"rendered_vae"`` (the rendered side       in its ``vae`` sub-folder:
                       views through a diffusers VAE, :class:`     the edit pipeline's own VAE
                       geometry.adapters.views.EncodedViews`)      gives the same latent space)
=====================  ==========================================  ===========================

A path is a local folder or file, or a Hub repo id whose snapshot is in the local hub cache
(``HF_HUB_CACHE``; nothing is downloaded); a missing one is a ``FileNotFoundError`` naming the
option and the path. The backbones are frozen and are not part of the policy's weights (its
``model.safetensors`` stays the size of what it trains): a saved policy records the option and
the path, and loading it loads the backbone from there again. Their features go through the
latent cache of :mod:`examples.train.features`, so training runs each backbone once per frame.

``geometry_options`` (VGGT): ``image_size`` (a multiple of 14; default 224, a 16 x 16 grid),
``output_grid`` (resample the token grid to it), ``layer`` (default -1, the last), ``model_kwargs``
(``VGGT(...)``'s arguments; ``embed_dim`` sets the width ``2 * embed_dim``), ``strict``.
``view_options`` (edit): ``pipeline_class`` (default ``"LongCatImageEditPipeline"``),
``prompts`` (two, left then right; default LongCat's), ``num_inference_steps`` (2), ``size``
(the output side in pixels, 256), ``seed``, ``guidance_scale``, ``dtype`` (``"bfloat16"``, ...),
``device``; (rendered_vae): ``subfolder`` (``"vae"``), ``size`` (256), ``dtype``, ``device``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from geometry.adapters.vggt import VGGT_PATCH_SIZE, VGGTEncoder
from geometry.adapters.views import (
    HF_INSTALL,
    LONGCAT_PROMPTS,
    DiffusersEditViews,
    EncodedViews,
)
from geometry.io import hub

__all__ = [
    "EXTERNAL_VIEW_SOURCES",
    "GEOMETRY_BACKBONES",
    "VIEW_SOURCES",
    "Backbone",
    "build_geometry_backbone",
    "build_view_backbone",
    "check_backbone_options",
    "resolve_weights",
]

GEOMETRY_BACKBONES = ("depthvit", "vggt")

#: where the side-view latents come from; the last two read external weights (``view_path``)
VIEW_SOURCES = ("rendered", "learned", "edit", "rendered_vae")
EXTERNAL_VIEW_SOURCES = ("edit", "rendered_vae")

_VGGT_DEFAULTS: dict[str, Any] = {
    "image_size": 224,
    "output_grid": None,
    "layer": -1,
    "model_kwargs": {},
    "strict": True,
}
_EDIT_DEFAULTS: dict[str, Any] = {
    "pipeline_class": "LongCatImageEditPipeline",
    "prompts": list(LONGCAT_PROMPTS),
    "num_inference_steps": 2,
    "size": 256,
    "seed": 0,
    "guidance_scale": None,
    "dtype": None,
    "device": None,
}
_VAE_DEFAULTS: dict[str, Any] = {"subfolder": "vae", "size": 256, "dtype": None, "device": None}
_VIEW_DEFAULTS = {"edit": _EDIT_DEFAULTS, "rendered_vae": _VAE_DEFAULTS}


@dataclass
class Backbone:
    """A loaded external backbone: the callable, the image views it reads, and the shape of
    its feature per sample (``(N, Cv)`` or ``(V, M, Cz)``)."""

    module: Any  # VGGTEncoder, DiffusersEditViews or EncodedViews
    views: tuple[str, ...]
    shape: tuple[int, ...]


def _options(name: str, given: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(given) - set(defaults))
    if unknown:
        raise ValueError(f"{name} has unknown keys {unknown}; it takes {sorted(defaults)}")
    return {**defaults, **given}


def check_backbone_options(
    geometry_backbone: str,
    geometry_path: str,
    geometry_options: dict[str, Any],
    view_source: str,
    view_path: str,
    view_options: dict[str, Any],
) -> None:
    """Check the backbone options of :class:`~examples.policies.multiview.configuration.
    PolicyConfig` without loading anything (one-line ``ValueError`` naming the option)."""
    if geometry_backbone not in GEOMETRY_BACKBONES:
        raise ValueError(
            f"geometry_backbone must be one of {GEOMETRY_BACKBONES}; got {geometry_backbone!r}"
        )
    if view_source not in VIEW_SOURCES:
        raise ValueError(f"view_source must be one of {VIEW_SOURCES}; got {view_source!r}")
    if geometry_backbone == "vggt":
        if not geometry_path:
            raise ValueError(
                "geometry_backbone='vggt' needs geometry_path (a VGGT checkpoint: a local "
                "folder or file, or a repo id in the hub cache)"
            )
        opts = _options("geometry_options", geometry_options, _VGGT_DEFAULTS)
        size = opts["image_size"]
        if not isinstance(size, int) or size < VGGT_PATCH_SIZE or size % VGGT_PATCH_SIZE:
            raise ValueError(
                f"geometry_options['image_size'] must be a positive multiple of "
                f"{VGGT_PATCH_SIZE} (VGGT's patch); got {size!r}"
            )
    elif geometry_options:
        raise ValueError(
            "geometry_options configures VGGT (geometry_backbone='vggt'); with "
            f"geometry_backbone={geometry_backbone!r} leave it empty; got {geometry_options}"
        )
    if view_source in EXTERNAL_VIEW_SOURCES:
        if not view_path:
            raise ValueError(
                f"view_source={view_source!r} needs view_path (a diffusers folder, or a repo id "
                "in the hub cache)"
            )
        opts = _options("view_options", view_options, _VIEW_DEFAULTS[view_source])
        size = opts["size"]
        if not isinstance(size, int) or size < 16 or size % 16:
            raise ValueError(
                f"view_options['size'] must be a positive multiple of 16 (VAE factor 8, 2 x 2 "
                f"packing); got {size!r}"
            )
        if view_source == "edit" and len(opts["prompts"]) != 2:
            raise ValueError(
                "view_options['prompts'] must hold two edit prompts (the left and the right "
                f"view); got {opts['prompts']!r}"
            )
    elif view_options:
        raise ValueError(
            f"view_options configures view_source 'edit' or 'rendered_vae'; with "
            f"view_source={view_source!r} leave it empty; got {view_options}"
        )


def resolve_weights(option: str, path: str, *, filenames: list[str]) -> Path:
    """A local folder or file for the weights named by ``option`` (its value ``path``): the
    path itself when it exists, else the snapshot of the repo id ``path`` in the local hub
    cache (never downloaded).

    Raises:
        FileNotFoundError: naming ``option`` and ``path``.
    """
    local = Path(path).expanduser()
    if local.exists():
        return local
    if hub.looks_like_repo_id(path):
        try:
            return hub.snapshot_folder(path, filenames=filenames, local_files_only=True)
        except FileNotFoundError:
            pass
    raise FileNotFoundError(
        f"{option}={path!r}: no such local folder or file, and no snapshot of that repo id in "
        "the local hub cache (HF_HUB_CACHE); download the weights first (e.g. `hf download "
        f"{path}`) or give a local path"
    )


def _dtype(name: str | None, option: str) -> torch.dtype | None:
    if name is None:
        return None
    dtype = getattr(torch, str(name), None)
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"{option}['dtype'] must name a torch floating dtype; got {name!r}")
    return dtype


def build_geometry_backbone(path: str, options: dict[str, Any]) -> Backbone:
    """VGGT's aggregator from ``path`` (``geometry_path``) as a frozen :class:`VGGTEncoder`:
    main image -> ``[B, N, 2 * embed_dim]``."""
    opts = _options("geometry_options", options, _VGGT_DEFAULTS)
    checkpoint = resolve_weights(
        "geometry_path", path, filenames=["model.safetensors", "model.pt", "config.json"]
    )
    model_kwargs = dict(opts["model_kwargs"])
    encoder = VGGTEncoder(
        checkpoint=checkpoint,
        layer=opts["layer"],
        image_size=opts["image_size"],
        output_grid=opts["output_grid"],
        model_kwargs=model_kwargs,
        strict=opts["strict"],
    )
    grid = opts["output_grid"] or opts["image_size"] // VGGT_PATCH_SIZE
    h, w = (grid, grid) if isinstance(grid, int) else tuple(grid)
    dim = 2 * int(model_kwargs.get("embed_dim", 1024))  # frame and global halves
    return Backbone(encoder, ("main",), (h * w, dim))


def _diffusers():
    try:
        import diffusers
    except ImportError as err:
        raise ImportError(
            f"view_source 'edit' / 'rendered_vae' needs diffusers: {HF_INSTALL}"
        ) from err
    return diffusers


def build_view_backbone(source: str, path: str, options: dict[str, Any]) -> Backbone:
    """The side-view latents of ``view_source`` ``source`` from ``path`` (``view_path``):
    ``"edit"``, a diffusers image-edit pipeline on the main view; ``"rendered_vae"``, the
    rendered side views through a diffusers ``AutoencoderKL``. Both give ``[B, 2, M, Cz]``,
    ``M = (size / 16)^2``, ``Cz = 4 * latent_channels``."""
    if source not in EXTERNAL_VIEW_SOURCES:
        raise ValueError(f"source must be one of {EXTERNAL_VIEW_SOURCES}; got {source!r}")
    opts = _options("view_options", options, _VIEW_DEFAULTS[source])
    folder = resolve_weights("view_path", path, filenames=["*"])
    dtype = _dtype(opts["dtype"], "view_options")
    size = opts["size"]
    if source == "edit":
        _diffusers()
        views = DiffusersEditViews.from_pretrained(
            folder,
            pipeline_class=opts["pipeline_class"],
            torch_dtype=dtype,
            device=opts["device"],
            prompts=opts["prompts"],
            num_inference_steps=opts["num_inference_steps"],
            height=size,
            width=size,
            seed=opts["seed"],
            guidance_scale=opts["guidance_scale"],
        )
        channels = int(views.pipeline.vae.config.latent_channels)
        return Backbone(views, ("main",), (views.num_views, views.num_tokens, 4 * channels))
    diffusers = _diffusers()
    sub = opts["subfolder"]
    sub = sub if sub and (folder / sub / "config.json").is_file() else None
    vae = diffusers.AutoencoderKL.from_pretrained(
        str(folder), subfolder=sub, torch_dtype=dtype, local_files_only=True
    )
    if opts["device"] is not None:
        vae = vae.to(opts["device"])
    encoder = EncodedViews(vae, size=size)
    factor = 2 ** (len(vae.config.block_out_channels) - 1)
    if size % (2 * factor):
        raise ValueError(
            f"view_options['size'] ({size}) must be a multiple of {2 * factor} for this VAE "
            f"(factor {factor}, 2 x 2 packing)"
        )
    tokens = (size // (2 * factor)) ** 2
    channels = int(vae.config.latent_channels)
    return Backbone(encoder, ("left", "right"), (2, tokens, 4 * channels))
