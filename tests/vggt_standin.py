"""A stand-in for the ``vggt`` package, which is not on PyPI (no VGGT can be built here).

:class:`StandInAggregator` has VGGT's aggregator call and output format; :class:`FakeVGGT`
stands in for ``vggt.models.vggt.VGGT`` (``VGGT(embed_dim=..., depth=...)``: an ``aggregator``
plus a head that must not run); :func:`install_fake_vggt` puts a ``vggt.models.vggt`` module
holding it into ``sys.modules`` (through pytest's ``monkeypatch``, undone after the test).
"""

from __future__ import annotations

import sys
import types

import pytest
import torch
from einops import rearrange
from torch import nn

from geometry.adapters.vggt import VGGT_PATCH_START_IDX


class StandInAggregator(nn.Module):
    """VGGT's aggregator call and output: ``images [B, S, 3, H, W] -> (list, 5)``.

    A 14 x 14 patch embedding, 5 special tokens per frame, and per-layer tokens
    ``2 * embed_dim`` wide (frame and global halves, as VGGT concatenates them).
    """

    def __init__(self, embed_dim: int = 4, depth: int = 3) -> None:
        super().__init__()
        self.patch_embed = nn.Conv2d(3, embed_dim, kernel_size=14, stride=14)
        self.special = nn.Parameter(torch.randn(VGGT_PATCH_START_IDX, embed_dim))
        self.layers = nn.ModuleList(nn.Linear(embed_dim, embed_dim) for _ in range(depth))

    def forward(self, images):
        b, s = images.shape[:2]
        x = self.patch_embed(rearrange(images, "b s c h w -> (b s) c h w"))
        x = rearrange(x, "n c h w -> n (h w) c")
        x = torch.cat([self.special.expand(x.shape[0], -1, -1), x], dim=1)
        out = []
        for layer in self.layers:
            x = x + torch.tanh(layer(x))
            both = torch.cat([x, 2 * x], dim=-1)
            out.append(rearrange(both, "(b s) p c -> b s p c", b=b, s=s))
        return out, VGGT_PATCH_START_IDX


class FakeVGGT(nn.Module):
    """Stands in for ``vggt.models.vggt.VGGT``: an ``aggregator`` plus a head."""

    def __init__(self, embed_dim: int = 4, depth: int = 3) -> None:
        super().__init__()
        self.aggregator = StandInAggregator(embed_dim, depth)
        self.depth_head = nn.Linear(2 * embed_dim, 1)

    def forward(self, images):
        raise AssertionError("VGGTEncoder must call the aggregator, not the heads")


def install_fake_vggt(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    """``vggt``, ``vggt.models`` and ``vggt.models.vggt`` (with ``VGGT = FakeVGGT``)."""
    pkg, models, module = (types.ModuleType(n) for n in ("vggt", "vggt.models", "vggt.models.vggt"))
    module.VGGT = FakeVGGT
    pkg.models, models.vggt = models, module
    for name, mod in (("vggt", pkg), ("vggt.models", models), ("vggt.models.vggt", module)):
        monkeypatch.setitem(sys.modules, name, mod)
    return module
