"""Input embedding of the fusers: the projections ``W_v`` / ``W_z`` and the optional embeddings.

Glossary: b batch, n VGGT tokens, v views, m latent tokens per view, c model channels,
cv VGGT channels, cz latent channels, h / w token-grid height / width (``n = h * w``).

The paper's equations project VGGT tokens with a dedicated ``W_v`` and every view with one shared
``W_z`` and add nothing else. Two options deviate from it, both off by default (fields of
:class:`~g3t.options.EmbeddingOptions`):

- learned *source embeddings*: one vector for the VGGT tokens and one per view, so that attention
  can tell the sources apart (the paper relies on the projections alone);
- fixed 2-D *sin-cos positional embeddings* (MAE style) over the token grids. The grid of a
  stream is given as ``(h, w)`` or inferred from a square token count; anything else raises.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from einops import rearrange
from torch import Tensor, nn

from g3t.options import EmbeddingOptions
from geometry.layers.shapes import check_shape

__all__ = [
    "GridPositionEmbedding",
    "InputEmbedding",
    "LearnedOffset",
    "resolve_grid",
    "sincos_2d_embedding",
]

Grid = tuple[int, int]


def sincos_2d_embedding(
    height: int,
    width: int,
    dim: int,
    *,
    temperature: float = 10000.0,
    device: torch.device | str | None = None,
) -> Tensor:
    """Fixed 2-D sin-cos positional embedding of an ``height x width`` token grid.

    Half of the channels encode the row, half the column; each half is ``[sin, cos]`` over
    ``dim / 4`` frequencies ``temperature ** (-i / (dim / 4))`` (MAE's form).

    Args:
        height: grid rows ``h``.
        width: grid columns ``w``.
        dim: channels ``c``; must be divisible by 4.
        temperature: base of the frequency ladder.
        device: where to build the table.

    Returns:
        ``[h * w, c]`` float32, tokens in row-major ``(h w)`` order.
    """
    if dim % 4:
        raise ValueError(f"2-D sin-cos positional embeddings need dim divisible by 4; got {dim}")
    quarter = dim // 4
    omega = temperature ** (-torch.arange(quarter, dtype=torch.float64, device=device) / quarter)
    rows = torch.arange(height, dtype=torch.float64, device=device)
    cols = torch.arange(width, dtype=torch.float64, device=device)
    yy, xx = torch.meshgrid(rows, cols, indexing="ij")
    ang_y = rearrange(yy, "h w -> (h w) 1") * omega  # [hw, c/4]
    ang_x = rearrange(xx, "h w -> (h w) 1") * omega
    table = torch.cat([ang_y.sin(), ang_y.cos(), ang_x.sin(), ang_x.cos()], dim=-1)
    return table.float()


def resolve_grid(name: str, count: int, grid: Sequence[int] | None, option: str) -> Grid:
    """The ``(h, w)`` grid of ``count`` tokens: ``grid`` if given, else a square.

    Args:
        name: the tensor the tokens come from (for the error message).
        count: number of tokens ``n``.
        grid: the configured ``(h, w)`` or ``None`` to infer a square grid.
        option: the constructor keyword that sets ``grid`` (for the error message).

    Returns:
        ``(h, w)`` with ``h * w == count``.

    Raises:
        ValueError: when ``grid`` does not cover ``count`` tokens, or when ``count`` is not a
            square and no grid was given.
    """
    if grid is not None:
        h, w = grid
        if h * w != count:
            raise ValueError(
                f"{option}=({h}, {w}) covers {h * w} tokens but {name} has {count} tokens"
            )
        return h, w
    side = math.isqrt(count)
    if side * side != count:
        raise ValueError(
            f"{name} has {count} tokens, which is not a square grid; pass {option}=(h, w) "
            "to place the positional embeddings"
        )
    return side, side


class GridPositionEmbedding(nn.Module):
    """Adds :func:`sincos_2d_embedding` over the last two dims ``[..., n, c]``.

    Args:
        dim: channels ``c`` (divisible by 4).
        grid: ``(h, w)`` of the token grid; ``None`` infers a square grid from ``n``.
        name: the tensor the tokens come from, for error messages.
        option: the constructor keyword that sets ``grid``, for error messages.
    """

    def __init__(
        self, dim: int, *, grid: Sequence[int] | None = None, name: str = "x", option: str = "grid"
    ) -> None:
        super().__init__()
        if dim % 4:
            raise ValueError(
                f"pos_embed=True needs dim divisible by 4 (two axes, sin and cos); got dim={dim}"
            )
        self.dim, self.name, self.option = dim, name, option
        self.grid = None if grid is None else (int(grid[0]), int(grid[1]))

    def forward(self, x: Tensor) -> Tensor:
        """``x [..., n, c]`` plus the grid embedding, same shape."""
        h, w = resolve_grid(self.name, x.shape[-2], self.grid, self.option)
        table = sincos_2d_embedding(h, w, self.dim, device=x.device)
        return x + table.to(x.dtype)


class LearnedOffset(nn.Module):
    """A learned tensor added to the input (a source embedding), ``x + offset``.

    Args:
        shape: the offset's shape, broadcast against the input's trailing dims.
        std: standard deviation of the truncated-normal initialisation.
    """

    def __init__(self, *shape: int, std: float = 0.02) -> None:
        super().__init__()
        self.offset = nn.Parameter(torch.empty(*shape))
        nn.init.trunc_normal_(self.offset, std=std, a=-2 * std, b=2 * std)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.offset.to(x.dtype)  # keep the stream's dtype under autocast


class InputEmbedding(nn.Module):
    """``W_v`` for VGGT tokens, one ``W_z`` shared by all views, plus the optional embeddings.

    Args:
        vggt_dim: VGGT channels ``cv``.
        latent_dim: latent channels ``cz``.
        dim: model channels ``c``.
        num_views: number of views ``v`` (sizes the source embeddings).
        options: :class:`~g3t.options.EmbeddingOptions` (or a dict of its fields); with
            ``pos_embed`` every view uses the same latent grid.
    """

    def __init__(
        self,
        vggt_dim: int,
        latent_dim: int,
        dim: int,
        *,
        num_views: int = 2,
        options: EmbeddingOptions | Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        options = EmbeddingOptions.resolve(options, name="options")
        self.vggt_dim, self.latent_dim, self.dim, self.num_views = (
            vggt_dim,
            latent_dim,
            dim,
            num_views,
        )
        self.proj_vggt = nn.Linear(vggt_dim, dim)  # W_v
        self.proj_latent = nn.Linear(latent_dim, dim)  # W_z, shared by all views
        source = options.source_embed
        self.vggt_source = LearnedOffset(dim) if source else nn.Identity()
        self.view_source = LearnedOffset(num_views, 1, dim) if source else nn.Identity()
        if options.pos_embed:
            self.vggt_pos = GridPositionEmbedding(
                dim, grid=options.vggt_grid, name="vggt_tokens", option="vggt_grid"
            )
            self.latent_pos = GridPositionEmbedding(
                dim, grid=options.latent_grid, name="view_latents", option="latent_grid"
            )
        else:
            self.vggt_pos = nn.Identity()
            self.latent_pos = nn.Identity()

    def forward(self, vggt_tokens: Tensor, view_latents: Tensor) -> tuple[Tensor, Tensor]:
        """Project both streams to ``c`` channels.

        Args:
            vggt_tokens: ``[B, N, Cv]``.
            view_latents: ``[B, V, M, Cz]``.

        Returns:
            ``([B, N, C], [B, V, M, C])``.
        """
        dims = check_shape("vggt_tokens", vggt_tokens, ("B", "N", self.vggt_dim))
        check_shape("view_latents", view_latents, ("B", self.num_views, "M", self.latent_dim), dims)
        v = self.vggt_pos(self.vggt_source(self.proj_vggt(vggt_tokens)))
        z = self.latent_pos(self.view_source(self.proj_latent(view_latents)))
        return v, z
