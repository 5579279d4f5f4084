"""The one feed-forward block of the library: ``Linear -> act -> Dropout -> Linear -> Dropout``.

Parameter names follow timm's ``Mlp`` (``fc1``, ``fc2``), so state dicts written with it load.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor, nn

__all__ = ["FeedForward"]


class FeedForward(nn.Module):
    """Position-wise MLP on ``[..., dim]``.

    Args:
        dim: input channels.
        hidden_dim: hidden channels (default ``4 * dim``).
        out_dim: output channels (default ``dim``).
        act_layer: activation class, e.g. ``nn.GELU`` or ``partial(nn.GELU, approximate="tanh")``.
        dropout: dropout after the activation and after the output projection.
    """

    def __init__(
        self,
        dim: int,
        hidden_dim: int | None = None,
        *,
        out_dim: int | None = None,
        act_layer: Callable[[], nn.Module] = nn.GELU,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        hidden_dim = 4 * dim if hidden_dim is None else hidden_dim
        if dim < 1 or hidden_dim < 1:
            raise ValueError(f"dim and hidden_dim must be >= 1; got {dim} and {hidden_dim}")
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.act = act_layer()
        self.drop1 = nn.Dropout(dropout)
        self.fc2 = nn.Linear(hidden_dim, dim if out_dim is None else out_dim)
        self.drop2 = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        """``[..., dim] -> [..., out_dim]``."""
        return self.drop2(self.fc2(self.drop1(self.act(self.fc1(x)))))
