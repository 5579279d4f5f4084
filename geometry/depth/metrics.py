"""Depth-estimation metrics: the standard error and accuracy measures, per image then averaged.

Glossary: B images, H x W pixels, ``p`` predicted and ``g`` ground-truth depth at the valid
pixels of one image, ``n`` their count, ``d = ln p - ln g``.

Per image (over its valid pixels):

=============  ==========================================================
``abs_rel``    ``mean(|p - g| / g)``
``sq_rel``     ``mean((p - g)^2 / g)``
``rmse``       ``sqrt(mean((p - g)^2))``
``rmse_log``   ``sqrt(mean(d^2))``
``log10``      ``mean(|log10 p - log10 g|)``
``silog``      ``100 * sqrt(mean(d^2) - lambda * mean(d)^2)``, ``lambda = 1`` by default (the
               KITTI benchmark's and BTS / AdaBins / ZoeDepth / Depth-Anything's convention;
               Eigen et al.'s loss uses ``lambda = 0.5`` without the root)
``delta{k}``   ``mean(max(p / g, g / p) < 1.25^k)``, ``k = 1, 2, 3``
=============  ==========================================================

Each metric is computed per image and then averaged over the images that have at least
``min_valid_pixels`` valid pixels (the ZoeDepth / Depth-Anything evaluation protocol); images
with fewer are skipped and counted in ``num_skipped``. A pixel is valid where the mask (if given)
is True and the ground truth is finite and within ``[min_depth, max_depth]``. Predictions are
clamped to ``[min_depth, max_depth]`` after alignment (non-finite ones first become
``min_depth``, ``+inf`` becomes ``max_depth``), so every logarithm is defined.

Alignment, fitted per image on its valid pixels:

- ``"none"``: metric depth as predicted;
- ``"median"``: ``p <- p * median(g) / median(p)`` (median scaling, for scale-ambiguous
  predictions);
- ``"scale_shift"``: least squares ``min_{s,t} sum (s x + t - y)^2`` with ``x, y`` the
  predicted and true depth (``space="depth"``) or their inverses (``space="disparity"``,
  MiDaS's protocol for affine-invariant inverse depth; the aligned disparity is floored at
  ``1 / max_depth``, or at ``1e-6`` when there is no ``max_depth``, before inversion).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from geometry.layers.shapes import check_mask, check_shape

__all__ = [
    "ALIGNMENTS",
    "METRICS",
    "DepthMetrics",
    "align_depth",
    "depth_metrics",
]

METRICS = (
    "abs_rel",
    "sq_rel",
    "rmse",
    "rmse_log",
    "log10",
    "silog",
    "delta1",
    "delta2",
    "delta3",
)
LOWER_IS_BETTER = METRICS[:6]
ALIGNMENTS = ("none", "median", "scale_shift")
SPACES = ("depth", "disparity")


class DepthMetrics(dict):
    """The metrics as a ``dict[str, float]`` that also states how they were computed.

    Keys: the nine ``METRICS`` (means over the evaluated images; NaN when all were skipped),
    ``num_images`` (evaluated) and ``num_skipped``. Attributes: ``alignment`` and ``space``
    (``"depth"`` or ``"disparity"``), also part of its ``repr`` and of :meth:`to_json`.
    """

    def __init__(self, values: dict[str, float], *, alignment: str, space: str) -> None:
        super().__init__(values)
        self.alignment, self.space = alignment, space

    def to_json(self) -> dict[str, float | str]:
        """The metrics and the alignment as one JSON-able dict."""
        return {"alignment": self.alignment, "space": self.space, **self}

    def __repr__(self) -> str:
        body = ", ".join(f"{k}={v:.4g}" for k, v in self.items())
        return f"DepthMetrics(alignment={self.alignment!r}, space={self.space!r}, {body})"


def _as_bhw(name: str, x: Tensor, dims: dict[str, int]) -> Tensor:
    if isinstance(x, Tensor) and x.ndim == 4:
        check_shape(name, x, ("B", 1, "H", "W"), dims)
        return x[:, 0]
    check_shape(name, x, ("B", "H", "W"), dims)
    return x


def _median(x: Tensor) -> Tensor:
    # the mean of the two middle values (NumPy's median), not torch's lower median
    return torch.quantile(x, 0.5) if x.numel() < 2**24 else x.median()


def align_depth(
    pred: Tensor,
    gt: Tensor,
    *,
    alignment: str = "median",
    space: str = "depth",
    max_depth: float | None = None,
) -> Tensor:
    """Align one image's predicted depth to the ground truth (see the module docstring).

    Args:
        pred: ``[n]`` positive predicted depth at the valid pixels.
        gt: ``[n]`` ground-truth depth there.
        alignment: ``"none"``, ``"median"`` or ``"scale_shift"``.
        space: ``"depth"`` or ``"disparity"``: where the alignment is fitted.
        max_depth: floors the aligned disparity at ``1 / max_depth``.

    Returns:
        ``[n]`` the aligned depth (not yet clamped).
    """
    if alignment not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}; got {alignment!r}")
    if space not in SPACES:
        raise ValueError(f"space must be one of {SPACES}; got {space!r}")
    if alignment == "none":
        return pred
    x, y = (pred, gt) if space == "depth" else (1.0 / pred, 1.0 / gt)
    if alignment == "median":
        x = x * (_median(y) / _median(x))
    else:
        a = torch.stack([x, torch.ones_like(x)], dim=-1)
        s, t = torch.linalg.lstsq(a, y[:, None]).solution[:, 0]
        x = s * x + t
    if space == "depth":
        return x
    floor = 1.0 / max_depth if max_depth is not None else 1e-6
    return 1.0 / torch.clamp(x, min=floor)


def _image_metrics(p: Tensor, g: Tensor, silog_lambda: float) -> dict[str, float]:
    d = torch.log(p) - torch.log(g)
    ratio = torch.maximum(p / g, g / p)
    silog_var = torch.clamp(torch.mean(d**2) - silog_lambda * torch.mean(d) ** 2, min=0.0)
    out = {
        "abs_rel": torch.mean(torch.abs(p - g) / g),
        "sq_rel": torch.mean((p - g) ** 2 / g),
        "rmse": torch.sqrt(torch.mean((p - g) ** 2)),
        "rmse_log": torch.sqrt(torch.mean(d**2)),
        "log10": torch.mean(torch.abs(torch.log10(p) - torch.log10(g))),
        "silog": 100.0 * torch.sqrt(silog_var),
    }
    for k in (1, 2, 3):
        out[f"delta{k}"] = torch.mean((ratio < 1.25**k).double())
    return {k: float(v) for k, v in out.items()}


def depth_metrics(
    pred: Tensor,
    gt: Tensor,
    *,
    valid_mask: Tensor | None = None,
    min_depth: float = 1e-3,
    max_depth: float | None = None,
    alignment: str = "none",
    space: str = "depth",
    min_valid_pixels: int = 1,
    silog_lambda: float = 1.0,
) -> DepthMetrics:
    """Depth metrics per image, then the mean over images (formulas: module docstring).

    Args:
        pred: ``[B, H, W]`` or ``[B, 1, H, W]`` predicted depth.
        gt: ground-truth depth, shaped like ``pred``.
        valid_mask: bool, shaped like ``pred``, True = evaluate this pixel.
        min_depth: smallest valid ground truth and the floor of the predictions.
        max_depth: largest valid ground truth and the cap of the predictions (``None``: none).
        alignment: ``"none"``, ``"median"`` or ``"scale_shift"``, fitted per image.
        space: ``"depth"`` or ``"disparity"``, where ``"median"`` / ``"scale_shift"`` are
            fitted.
        min_valid_pixels: images with fewer valid pixels are skipped (``"scale_shift"`` needs
            at least 2).
        silog_lambda: the ``lambda`` of ``silog``.

    Returns:
        :class:`DepthMetrics`: ``abs_rel, sq_rel, rmse, rmse_log, log10, silog, delta1,
        delta2, delta3`` (means over the evaluated images), ``num_images``, ``num_skipped``;
        ``.alignment`` and ``.space`` say how they were computed.

    Raises:
        ValueError: on mismatched shapes, a non-bool mask or an unknown option.

    Example:
        >>> import torch
        >>> gt = torch.rand(2, 8, 8) + 1
        >>> m = depth_metrics(2 * gt, gt, alignment="median")
        >>> round(m["abs_rel"], 6), m["delta1"], m.alignment
        (0.0, 1.0, 'median')
    """
    if alignment not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}; got {alignment!r}")
    if space not in SPACES:
        raise ValueError(f"space must be one of {SPACES}; got {space!r}")
    if not min_depth > 0:
        raise ValueError(f"min_depth must be > 0; got {min_depth}")
    if max_depth is not None and not max_depth > min_depth:
        raise ValueError(f"max_depth must exceed min_depth={min_depth}; got {max_depth}")
    dims: dict[str, int] = {}
    p_all = _as_bhw("pred", pred, dims)
    g_all = _as_bhw("gt", gt, dims)
    if isinstance(valid_mask, Tensor) and valid_mask.ndim == 4:
        check_mask("valid_mask", valid_mask, ("B", 1, "H", "W"), dims)
        valid_mask = valid_mask[:, 0]
    if valid_mask is not None:
        check_mask("valid_mask", valid_mask, ("B", "H", "W"), dims)
    need = max(int(min_valid_pixels), 2 if alignment == "scale_shift" else 1)
    hi = math.inf if max_depth is None else float(max_depth)
    p_all = p_all.detach().double()
    g_all = g_all.detach().double()
    p_all = torch.nan_to_num(p_all, nan=min_depth, posinf=max_depth)
    valid = torch.isfinite(g_all) & (g_all >= min_depth) & (g_all <= hi)
    if valid_mask is not None:
        valid &= valid_mask.to(valid.device)
    rows: list[dict[str, float]] = []
    for b in range(dims["B"]):
        v = valid[b]
        if int(v.sum()) < need:
            continue
        g = g_all[b][v]
        p = torch.clamp(p_all[b][v], min=min_depth)
        p = align_depth(p, g, alignment=alignment, space=space, max_depth=max_depth)
        p = torch.clamp(torch.nan_to_num(p, nan=min_depth), min=min_depth, max=hi)
        rows.append(_image_metrics(p, g, silog_lambda))
    values = {k: float(np.mean([r[k] for r in rows])) if rows else math.nan for k in METRICS}
    values["num_images"] = len(rows)
    values["num_skipped"] = dims["B"] - len(rows)
    return DepthMetrics(values, alignment=alignment, space=space)
