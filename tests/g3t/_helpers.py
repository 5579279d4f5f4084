"""Shared builders and a plain-math reference attention for the g3t tests."""

from __future__ import annotations

import dataclasses
import math

import torch
from hypothesis import strategies as st

from g3t import BlockOptions, EmbeddingOptions
from geometry.layers.attention import MultiHeadAttention

BLOCK_FIELDS = {f.name for f in dataclasses.fields(BlockOptions)}
EMBEDDING_FIELDS = {f.name for f in dataclasses.fields(EmbeddingOptions)}


def split_options(kw: dict) -> dict:
    """Flat option keywords as ``block=`` and ``embedding=`` dicts; other keys unchanged."""
    rest = {k: v for k, v in kw.items() if k not in BLOCK_FIELDS | EMBEDDING_FIELDS}
    block = {k: v for k, v in kw.items() if k in BLOCK_FIELDS}
    embedding = {k: v for k, v in kw.items() if k in EMBEDDING_FIELDS}
    return {**rest, "block": block, "embedding": embedding}


def dtype_error(name: str, dtype: torch.dtype, module_dtype: torch.dtype = torch.float32) -> str:
    """The message of a dtype mismatch at a module boundary, naming the tensor and both dtypes."""
    if not dtype.is_floating_point:
        return rf"{name} must be a floating-point tensor; got dtype {dtype}"
    return rf"{name} has dtype {dtype} but the module computes in {module_dtype}"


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


def poison(x: torch.Tensor, mask: torch.Tensor, value: float) -> torch.Tensor:
    """``x`` with the entries where ``mask`` (a prefix of its shape) is False set to ``value``."""
    mask = mask.reshape(*mask.shape, *(1,) * (x.ndim - mask.ndim))
    return torch.where(mask, x, torch.full_like(x, value))


def masked_value_run(module, vggt, views, vggt_mask, view_mask, fill):
    """Output tokens and the gradients of inputs and parameters, with masked entries = ``fill``."""
    module.zero_grad(set_to_none=True)
    vggt = poison(vggt, vggt_mask, fill).requires_grad_()
    views = poison(views, view_mask, fill).requires_grad_()
    out = module(vggt, views, vggt_mask=vggt_mask, view_mask=view_mask)
    out.tokens.square().sum().backward()
    params = {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}
    return out, vggt.grad, views.grad, params


def assert_masked_values_unseen(module, vggt, views, vggt_mask, view_mask):
    """NaN or inf in masked entries: the same finite output and gradients as zeros there."""
    ref, ref_gv, ref_gz, ref_params = masked_value_run(
        module, vggt, views, vggt_mask, view_mask, 0.0
    )
    assert torch.isfinite(ref.tokens).all()
    for fill in (float("nan"), float("inf"), float("-inf")):
        out, gv, gz, params = masked_value_run(module, vggt, views, vggt_mask, view_mask, fill)
        for field in ("tokens", "gate", "aligned_vggt", "aligned_views", "fused_latents"):
            assert torch.equal(getattr(out, field), getattr(ref, field)), (fill, field)
        assert torch.equal(gv, ref_gv) and torch.equal(gz, ref_gz), fill
        assert params.keys() == ref_params.keys()
        for name, grad in params.items():
            assert torch.isfinite(grad).all() and torch.equal(grad, ref_params[name]), (fill, name)
