"""Gate-map pictures: the per-token view weights over their token grid, beside the image.

Glossary: b batch, m latent tokens (``m = h * w``), v views, h / w token-grid height / width.

matplotlib is an optional extra (``pip install 'aml-g3t[plot]'``); it is imported only when a
picture is drawn, through the object-oriented API (no pyplot, no global backend change).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
from einops import rearrange

from g3t.embeddings import resolve_grid

__all__ = ["plot_gate_map"]


def _as_numpy(x: Any):
    import numpy as np  # matplotlib's own dependency; imported only when drawing

    if isinstance(x, torch.Tensor):
        return x.detach().float().cpu().numpy()
    return np.asarray(x)


def _image_hwc(image: Any):
    import numpy as np

    img = _as_numpy(image)
    if img.ndim == 3 and img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3):
        img = rearrange(img, "c h w -> h w c")
    if img.ndim not in (2, 3):
        raise ValueError(f"image must be [H, W], [H, W, 3] or [3, H, W]; got {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(img.astype(np.float32), 0.0, 1.0)
    return img


def plot_gate_map(
    gate: Any,
    image: Any = None,
    *,
    sample: int = 0,
    view: int = 0,
    grid: Sequence[int] | None = None,
    view_names: Sequence[str] | None = None,
    overlay: bool = True,
    path: str | os.PathLike | None = None,
    title: str | None = None,
    cmap: str = "coolwarm",
    dpi: int = 150,
) -> Any:
    """Draw one view's gate weights over the latent token grid, beside the image.

    Args:
        gate: ``[B, M, V]`` (as in :class:`~g3t.G3TOutput`) or ``[M, V]`` view weights.
        image: the input image, ``[H, W, 3]``, ``[3, H, W]`` or ``[H, W]``, floats in
            ``[0, 1]`` or uint8; ``None`` draws the heat map alone.
        sample: which batch element of a ``[B, M, V]`` gate.
        view: which view's weight to draw (for two views, 0 is ``G``, the left view).
        grid: ``(h, w)`` of the ``M`` tokens; ``None`` infers a square grid.
        view_names: names of the views for the colour-bar label (default ``left, right`` for
            two views, ``view i`` otherwise).
        overlay: also draw the heat map stretched over the image.
        path: where to write the PNG; ``None`` writes nothing.
        title: figure title.
        cmap: matplotlib colour map; the scale is fixed to ``[0, 1]``.
        dpi: resolution of the PNG.

    Returns:
        The ``matplotlib.figure.Figure``.

    Raises:
        ImportError: when matplotlib is missing (install the ``plot`` extra).
        ValueError: on a wrongly shaped gate or image, or a token count that is no grid.
    """
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError(
            "plot_gate_map needs matplotlib, which is in the optional 'plot' extra: "
            "pip install 'aml-g3t[plot]'"
        ) from err

    g = _as_numpy(gate)
    if g.ndim == 3:
        g = g[sample]
    if g.ndim != 2:
        raise ValueError(f"gate must be [B, M, V] or [M, V]; got {tuple(_as_numpy(gate).shape)}")
    num_tokens, num_views = g.shape
    if not 0 <= view < num_views:
        raise ValueError(f"view must be in [0, {num_views}); got {view}")
    h, w = resolve_grid("gate", num_tokens, grid, "grid")
    heat = rearrange(g[:, view], "(h w) -> h w", h=h, w=w)
    if view_names is None:
        default = ["left", "right"] if num_views == 2 else None
        view_names = default or [f"view {i}" for i in range(num_views)]
    label = f"weight of the {view_names[view]} view"

    img = None if image is None else _image_hwc(image)
    panels = 1 if img is None else (3 if overlay else 2)
    fig = Figure(figsize=(3.6 * panels, 3.4), layout="constrained")
    axes = fig.subplots(1, panels, squeeze=False)[0]
    if img is not None:
        axes[0].imshow(img, cmap="gray" if img.ndim == 2 else None)
        axes[0].set_title("image")
    ax = axes[-1] if img is None else axes[1]
    im = ax.imshow(heat, cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest")
    ax.set_title(f"gate over the {h}x{w} token grid")
    if img is not None and overlay:
        ih, iw = img.shape[:2]
        axes[2].imshow(img, cmap="gray" if img.ndim == 2 else None)
        axes[2].imshow(
            heat,
            cmap=cmap,
            vmin=0.0,
            vmax=1.0,
            alpha=0.5,
            extent=(0, iw, ih, 0),
            interpolation="nearest",
        )
        axes[2].set_title("overlay")
    for a in axes:
        a.set_xticks([])
        a.set_yticks([])
    fig.colorbar(im, ax=list(axes), shrink=0.85, label=label)
    if title:
        fig.suptitle(title)
    if path is not None:
        os.makedirs(os.path.dirname(os.fspath(path)) or ".", exist_ok=True)
        fig.savefig(path, dpi=dpi, format="png")
    return fig
