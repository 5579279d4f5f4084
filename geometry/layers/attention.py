"""Multi-head attention shared by the DiT action expert, G3T and the fusion layers.

Glossary: b batch, h heads, n queries, m keys, d head dim, c channels.

:func:`attention` runs ``torch.nn.functional.scaled_dot_product_attention`` (``fused=True``) or
a plain-math reference path (``fused=False``); both take a key padding mask (True = valid).
Masked keys and values are zeroed before use (:mod:`geometry.layers.masking`), so a NaN under the
mask never reaches the output; a query whose keys are all masked returns zeros, never NaN.

:class:`MultiHeadAttention` is self-attention when called with one input and cross-attention
when given ``context``; :meth:`MultiHeadAttention.project_kv` computes the keys and values once
so that a caller can reuse them across calls with the same context (the sampler's Euler steps).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from geometry.layers.masking import zero_rows_without_keys
from geometry.layers.shapes import check_mask, check_shape

__all__ = ["MultiHeadAttention", "attention"]


def attention(
    q: Tensor, k: Tensor, v: Tensor, *, key_mask: Tensor | None = None, fused: bool = True
) -> Tensor:
    """Scaled dot-product attention with a key padding mask.

    Args:
        q: ``[B, h, n, d]`` queries.
        k: ``[B, h, m, d]`` keys.
        v: ``[B, h, m, dv]`` values.
        key_mask: ``[B, m]`` bool, True = valid key. Rows of ``B`` with no valid key give zeros.
        fused: use ``F.scaled_dot_product_attention``; False runs the plain-math reference.

    Returns:
        ``[B, h, n, dv]``.
    """
    dims = check_shape("q", q, ("B", "h", "n", "d"))
    check_shape("k", k, ("B", "h", "m", "d"), dims)
    check_shape("v", v, ("B", "h", "m", None), dims)
    if key_mask is not None:
        check_mask("key_mask", key_mask, ("B", "m"), dims)
        valid = key_mask[:, None, :, None]  # [B, 1, m, 1]: replace, so NaN * 0 never happens
        k, v = torch.where(valid, k, 0.0), torch.where(valid, v, 0.0)
        # Rows without a valid key would be NaN under softmax; attend to everything there and
        # zero the result below.
        no_key = ~key_mask.any(dim=-1, keepdim=True)
        out_mask, key_mask = key_mask, key_mask | no_key
    if fused:
        attn_mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
    else:
        scores = torch.einsum("bhnd,bhmd->bhnm", q, k) / math.sqrt(q.shape[-1])
        if key_mask is not None:
            scores = scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))
        out = torch.einsum("bhnm,bhme->bhne", scores.softmax(dim=-1), v)
    return out if key_mask is None else zero_rows_without_keys(out, out_mask)


class MultiHeadAttention(nn.Module):
    """Multi-head self- or cross-attention, ``W_O softmax(Q K^T / sqrt(d)) V``.

    Args:
        dim: query channels ``c``.
        kv_dim: key/value input channels (defaults to ``dim``).
        num_heads: number of heads; ``inner_dim`` must divide by it.
        inner_dim: channels of Q, K, V (defaults to ``dim``).
        out_dim: output channels (defaults to ``dim``).
        qkv_bias: bias in the Q, K, V projections.
        fused_attn: use SDPA (True) or the plain-math reference path.
    """

    def __init__(
        self,
        dim: int,
        *,
        kv_dim: int | None = None,
        num_heads: int = 8,
        inner_dim: int | None = None,
        out_dim: int | None = None,
        qkv_bias: bool = True,
        fused_attn: bool = True,
    ) -> None:
        super().__init__()
        kv_dim = dim if kv_dim is None else kv_dim
        inner_dim = dim if inner_dim is None else inner_dim
        out_dim = dim if out_dim is None else out_dim
        if num_heads < 1 or inner_dim % num_heads:
            raise ValueError(
                f"inner_dim ({inner_dim}) must be divisible by num_heads ({num_heads})"
            )
        self.dim, self.kv_dim, self.num_heads = dim, kv_dim, num_heads
        self.fused_attn = fused_attn
        self.to_q = nn.Linear(dim, inner_dim, bias=qkv_bias)
        self.to_k = nn.Linear(kv_dim, inner_dim, bias=qkv_bias)
        self.to_v = nn.Linear(kv_dim, inner_dim, bias=qkv_bias)
        self.to_out = nn.Linear(inner_dim, out_dim)

    def project_kv(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values of ``context [B, m, kv_dim]`` as ``[B, h, m, d]`` each."""
        check_shape("context", context, ("B", "m", self.kv_dim))
        k = rearrange(self.to_k(context), "b m (h d) -> b h m d", h=self.num_heads)
        v = rearrange(self.to_v(context), "b m (h d) -> b h m d", h=self.num_heads)
        return k, v

    def forward(
        self,
        x: Tensor,
        context: Tensor | None = None,
        *,
        key_mask: Tensor | None = None,
        kv: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """Attend from ``x [B, n, dim]`` to ``context`` (or to ``x`` itself).

        Args:
            x: ``[B, n, dim]`` queries.
            context: ``[B, m, kv_dim]`` keys/values source; ``None`` means self-attention.
            key_mask: ``[B, m]`` bool, True = valid key.
            kv: keys and values from :meth:`project_kv`, instead of ``context``.

        Returns:
            ``[B, n, out_dim]``; zeros for a sample whose keys are all masked.
        """
        dims = check_shape("x", x, ("B", "n", self.dim))
        if kv is not None and context is not None:
            raise ValueError("pass either context or kv, not both")
        if kv is None:
            kv = self.project_kv(x if context is None else context)
        k, v = kv
        check_shape("kv[0]", k, ("B", self.num_heads, "m", None), dims)
        q = rearrange(self.to_q(x), "b n (h d) -> b h n d", h=self.num_heads)
        out = attention(q, k, v, key_mask=key_mask, fused=self.fused_attn)
        out = self.to_out(rearrange(out, "b h n d -> b n (h d)"))
        return zero_rows_without_keys(out, key_mask)  # no valid key: zeros, not the output bias
