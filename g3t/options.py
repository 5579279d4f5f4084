"""The options G3T passes down to its stages, documented once (timm's ``block_kwargs``, typed).

:class:`BlockOptions` configures every attention block, :class:`EmbeddingOptions` the input
embedding. Every default is the paper's equation; each field that deviates from it is off by
default. :class:`~g3t.G3T`, its stages and the ablation fusers take them as ``block=`` and
``embedding=``: an options object, a plain ``dict`` of its fields (as a saved config holds) or
``None`` for the defaults. ``to_config()`` is what :class:`~geometry.io.config.ConfigMixin`
saves.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from geometry.io.config import retire_options

__all__ = ["BlockOptions", "EmbeddingOptions", "upgrade_flat_options"]

OptionsT = TypeVar("OptionsT", bound="_Options")


class _Options:
    """``resolve`` and ``to_config`` shared by the option dataclasses."""

    @classmethod
    def resolve(
        cls: type[OptionsT], value: OptionsT | Mapping[str, Any] | None, *, name: str
    ) -> OptionsT:
        """``value`` as ``cls``: ``None`` gives the defaults, a mapping its fields.

        Raises:
            TypeError: for any other type, or a mapping with a key that is not a field, naming
                ``name``, the key and the fields.
        """
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            fields = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
            unknown = sorted(set(value) - set(fields))
            if unknown:
                raise TypeError(f"{name} has no option(s) {unknown}; {cls.__name__} has {fields}")
            return cls(**value)
        raise TypeError(
            f"{name} must be {cls.__name__}, a dict of its fields or None; "
            f"got {type(value).__name__}"
        )

    def to_config(self) -> dict[str, Any]:
        """The fields as a plain dict (what a saved config holds)."""
        return dataclasses.asdict(self)  # type: ignore[call-overload]


def _check_bools(options: object, names: Sequence[str]) -> None:
    for name in names:
        value = getattr(options, name)
        if not isinstance(value, bool):
            raise TypeError(f"{name} must be a bool; got {value!r} ({type(value).__name__})")


def _grid(name: str, grid: Sequence[int] | None) -> tuple[int, int] | None:
    if grid is None:
        return None
    if isinstance(grid, str) or not isinstance(grid, Sequence) or len(grid) != 2:
        raise ValueError(f"{name} is a (height, width) token grid; got {grid!r}")
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in grid):
        raise ValueError(f"{name} must hold two positive ints; got {tuple(grid)}")
    return int(grid[0]), int(grid[1])


@dataclass(frozen=True)
class BlockOptions(_Options):
    """Options of every attention block (the paper's block is a bare ``x = MHSA(x) + x``).

    Args:
        pre_norm: LayerNorm before attention (and before the FFN); the paper has none.
        ffn: residual feed-forward after attention, ``x + FFN(x)``; the paper has none.
        mlp_ratio: FFN hidden channels as a multiple of the block's channels.
        fused_attn: SDPA (True) or the plain-math reference path (same math).
    """

    pre_norm: bool = False
    ffn: bool = False
    mlp_ratio: float = 4.0
    fused_attn: bool = True

    def __post_init__(self) -> None:
        _check_bools(self, ("pre_norm", "ffn", "fused_attn"))
        if isinstance(self.mlp_ratio, bool) or not isinstance(self.mlp_ratio, int | float):
            raise TypeError(f"mlp_ratio must be a number; got {type(self.mlp_ratio).__name__}")
        if not self.mlp_ratio > 0:
            raise ValueError(f"mlp_ratio must be > 0; got {self.mlp_ratio}")


@dataclass(frozen=True)
class EmbeddingOptions(_Options):
    """Options of the input embedding (the paper projects with ``W_v`` and ``W_z`` only).

    Args:
        source_embed: a learned embedding per source, the VGGT tokens and each view.
        pos_embed: fixed 2-D sin-cos positional embeddings over the token grids (needs
            channels divisible by 4).
        vggt_grid: ``(h, w)`` of the VGGT tokens for ``pos_embed``; ``None`` infers a square.
        latent_grid: ``(h, w)`` of each view's latent tokens; ``None`` infers a square.
    """

    source_embed: bool = False
    pos_embed: bool = False
    vggt_grid: tuple[int, int] | None = None
    latent_grid: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        _check_bools(self, ("source_embed", "pos_embed"))
        # a saved config holds lists; keep tuples so that equal options compare equal
        object.__setattr__(self, "vggt_grid", _grid("vggt_grid", self.vggt_grid))
        object.__setattr__(self, "latent_grid", _grid("latent_grid", self.latent_grid))


def upgrade_flat_options(config: dict[str, Any], *, owner: str, where: str) -> dict[str, Any]:
    """A config saved before the options objects (flat ``pre_norm=...``) in today's form."""
    config = retire_options(config, {"qkv_bias": True}, owner=owner, where=where)
    for key, cls in (("block", BlockOptions), ("embedding", EmbeddingOptions)):
        flat = {f.name: config.pop(f.name) for f in dataclasses.fields(cls) if f.name in config}
        if flat:
            config[key] = {**(config.get(key) or {}), **flat}
    return config
