"""Shared builders and a plain-math reference attention for the g3t tests."""

from __future__ import annotations

import math

import torch
from hypothesis import strategies as st

from geometry.layers.attention import MultiHeadAttention


def make_inputs(b=2, n=6, m=4, v=2, cv=12, cz=8, *, seed=0):
    """Random ``vggt_tokens [b, n, cv]`` and ``view_latents [b, v, m, cz]``."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, cv, generator=g), torch.randn(b, v, m, cz, generator=g)


def random_mask(shape, *, seed=0, p=0.6):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g) < p


def reference_mhsa(attn: MultiHeadAttention, x: torch.Tensor, key_mask=None) -> torch.Tensor:
    """``W_O softmax(Q K^T / sqrt(d)) V`` written out with plain tensor ops."""
    b, n, _ = x.shape
    h = attn.num_heads
    q, k, v = attn.to_q(x), attn.to_k(x), attn.to_v(x)
    d = q.shape[-1] // h
    q, k, v = (t.reshape(b, n, h, d).transpose(1, 2) for t in (q, k, v))
    scores = q @ k.transpose(-1, -2) / math.sqrt(d)
    if key_mask is not None:
        scores = scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))
    out = scores.softmax(dim=-1) @ v
    return attn.to_out(out.transpose(1, 2).reshape(b, n, h * d))


@st.composite
def sizes(draw, *, max_views=4):
    """Drawn sizes: batch, VGGT tokens, latent tokens, views, channels, heads."""
    heads = draw(st.sampled_from([1, 2, 4]))
    return dict(
        b=draw(st.integers(1, 3)),
        n=draw(st.integers(1, 9)),
        m=draw(st.integers(1, 7)),
        v=draw(st.integers(1, max_views)),
        cv=draw(st.integers(1, 12)),
        cz=draw(st.integers(1, 10)),
        heads=heads,
        dim=heads * draw(st.sampled_from([2, 4])),
    )
