"""Stage 2 of G3T: adaptive gated fusion of the aligned views.

Glossary: b batch, v views, m latent tokens per view, c model channels, k gate logits per token.

The paper's two-view gate reads both aligned views at each latent token, concatenated along
channels, and mixes them with one scalar per token:

    G = sigmoid(MLP([z'_l ; z'_r]))              [b, m, 1]
    z_fused = G * z'_l + (1 - G) * z'_r          [b, m, c]

For ``V`` views the MLP gives ``V`` logits per token and the gate is their softmax. With two
views, a softmax over ``[s, 0]`` is ``[sigmoid(s), 1 - sigmoid(s)]``: :func:`softmax_gate` on
logits padded with a zero equals :func:`sigmoid_gate`, which the tests check. The gate map is
always returned as ``[b, m, v]`` weights (for two views ``[G, 1 - G]``).

A ``view_mask [b, v]`` removes views from the mixture: a masked view gets weight exactly 0 and
is zeroed before the MLP reads it, so it changes nothing. When every view of a sample is
masked, all its weights are 0 and its ``z_fused`` is 0 (no NaN); G3T then also drops those
latent tokens from the refinement's attention keys.
"""

from __future__ import annotations

import torch
from einops import rearrange
from torch import Tensor, nn

from geometry.layers.masking import zero_masked
from geometry.layers.shapes import check_mask, check_shape

__all__ = ["AdaptiveViewGate", "mix_views", "sigmoid_gate", "softmax_gate"]

GATE_FORMS = ("sigmoid", "softmax")


def sigmoid_gate(logit: Tensor, view_mask: Tensor | None = None) -> Tensor:
    """The paper's two-view gate ``[G, 1 - G]`` with ``G = sigmoid(logit)``.

    Args:
        logit: ``[B, M, 1]`` one logit per latent token.
        view_mask: ``[B, 2]`` bool, True = view present. With one view masked the other gets
            weight 1; with both masked both get 0.

    Returns:
        ``[B, M, 2]`` weights of (left, right).
    """
    dims = check_shape("logit", logit, ("B", "M", 1))
    g = torch.sigmoid(logit)
    weights = torch.cat([g, 1 - g], dim=-1)
    if view_mask is None:
        return weights
    check_mask("view_mask", view_mask, ("B", 2), dims)
    # The gate's own rule, not zero_masked: the surviving view takes weight 1, not G or 1 - G.
    both = view_mask.all(dim=-1)[:, None, None]
    return torch.where(both, weights, view_mask[:, None, :].to(weights.dtype))


def softmax_gate(logits: Tensor, view_mask: Tensor | None = None) -> Tensor:
    """Per-token softmax over ``V`` view logits; masked views get exactly 0.

    Args:
        logits: ``[B, M, V]`` one logit per view and latent token.
        view_mask: ``[B, V]`` bool, True = view present. A sample with no valid view gets all
            zeros (not NaN, also in the gradient).

    Returns:
        ``[B, M, V]`` weights, summing to 1 over valid views.
    """
    dims = check_shape("logits", logits, ("B", "M", "V"))
    if view_mask is None:
        return logits.softmax(dim=-1)
    check_mask("view_mask", view_mask, ("B", "V"), dims)
    valid = view_mask[:, None, :]
    any_valid = view_mask.any(dim=-1)[:, None, None]
    # The gate's own rule: masked views leave the softmax (-inf logits); a sample with no valid
    # view takes a finite softmax over all views, zeroed below, so no NaN reaches the gradient.
    safe = valid | ~any_valid
    weights = logits.masked_fill(~safe, float("-inf")).softmax(dim=-1)
    return torch.where(valid, weights, 0)


def mix_views(gate: Tensor, views: Tensor) -> Tensor:
    """``sum_v gate[..., v] * views[:, v]``.

    Args:
        gate: ``[B, M, V]`` weights.
        views: ``[B, V, M, C]`` aligned view tokens.

    Returns:
        ``[B, M, C]``.
    """
    dims = check_shape("gate", gate, ("B", "M", "V"))
    check_shape("views", views, ("B", "V", "M", None), dims)
    return torch.einsum("bmv,bvmc->bmc", gate.to(views.dtype), views)


class AdaptiveViewGate(nn.Module):
    """Per-token gate over the views, from an MLP on their channel concatenation.

    Args:
        dim: channels ``C`` of each aligned view.
        num_views: views ``V``.
        form: ``"sigmoid"`` (the paper's, one logit per token; needs ``V = 2``) or
            ``"softmax"`` (``V`` logits per token); ``None`` picks sigmoid for two views and
            softmax otherwise.
        hidden_dim: MLP hidden channels (defaults to ``dim``).

    Attributes:
        mlp: ``Linear(V*C, hidden) -> GELU -> Linear(hidden, K)`` with ``K = 1`` (sigmoid) or
            ``V`` (softmax); ``mlp[-1]`` is the last gate layer.
    """

    def __init__(
        self,
        dim: int,
        *,
        num_views: int = 2,
        form: str | None = None,
        hidden_dim: int | None = None,
    ) -> None:
        super().__init__()
        form = ("sigmoid" if num_views == 2 else "softmax") if form is None else form
        if form not in GATE_FORMS:
            raise ValueError(f"form must be one of {GATE_FORMS}; got {form!r}")
        if form == "sigmoid" and num_views != 2:
            raise ValueError(
                f"the sigmoid gate mixes exactly two views; got num_views={num_views}. "
                "Use form='softmax' (or form=None) for other view counts"
            )
        if num_views < 1:
            raise ValueError(f"num_views must be >= 1; got {num_views}")
        hidden_dim = dim if hidden_dim is None else hidden_dim
        self.dim, self.num_views, self.form = dim, num_views, form
        self.mlp = nn.Sequential(
            nn.Linear(num_views * dim, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, 1 if form == "sigmoid" else num_views),
        )

    def logits(self, aligned_views: Tensor, *, view_mask: Tensor | None = None) -> Tensor:
        """Gate logits in float32, ``[B, M, K]`` (``K = 1`` sigmoid, ``V`` softmax).

        Args:
            aligned_views: ``[B, V, M, C]``.
            view_mask: ``[B, V]`` bool; masked views are read as zeros.

        Returns:
            ``[B, M, K]`` float32.
        """
        dims = check_shape("aligned_views", aligned_views, ("B", self.num_views, "M", self.dim))
        if view_mask is not None:
            check_mask("view_mask", view_mask, ("B", self.num_views), dims)
        z = zero_masked(aligned_views, view_mask)
        return self.mlp(rearrange(z, "b v m c -> b m (v c)")).float()

    def forward(
        self, aligned_views: Tensor, *, view_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Fuse the views token by token.

        Args:
            aligned_views: ``[B, V, M, C]`` the aligned views ``z'``.
            view_mask: ``[B, V]`` bool, True = view present.

        Returns:
            ``(z_fused [B, M, C], gate [B, M, V])``; gate is float32.
        """
        logits = self.logits(aligned_views, view_mask=view_mask)
        if self.form == "sigmoid":
            gate = sigmoid_gate(logits, view_mask)
        else:
            gate = softmax_gate(logits, view_mask)
        z = zero_masked(aligned_views, view_mask)
        return mix_views(gate, z), gate
