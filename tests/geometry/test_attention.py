"""The shared attention helper: SDPA vs reference, hand-computed softmax, masks, errors."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from geometry.layers.attention import MultiHeadAttention, attention


def hand_attention(q, k, v, key_mask=None):
    """Softmax attention with Python loops and math.exp, in float64."""
    b_, h_, n_, d = q.shape
    m_ = k.shape[2]
    out = torch.zeros(b_, h_, n_, v.shape[-1], dtype=torch.float64)
    for b in range(b_):
        valid = [key_mask is None or bool(key_mask[b, j]) for j in range(m_)]
        if not any(valid):
            continue
        for h in range(h_):
            for i in range(n_):
                scores = [
                    sum(float(q[b, h, i, c]) * float(k[b, h, j, c]) for c in range(d))
                    / math.sqrt(d)
                    for j in range(m_)
                ]
                top = max(s for s, ok in zip(scores, valid) if ok)
                weights = [math.exp(s - top) if ok else 0.0 for s, ok in zip(scores, valid)]
                total = sum(weights)
                for j in range(m_):
                    out[b, h, i] += weights[j] / total * v[b, h, j].double()
    return out


@st.composite
def qkv(draw, mask=True):
    b, h = draw(st.integers(1, 2)), draw(st.integers(1, 2))
    n, m, d = draw(st.integers(1, 4)), draw(st.integers(1, 5)), draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**16))
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, h, n, d, generator=g)
    k = torch.randn(b, h, m, d, generator=g)
    v = torch.randn(b, h, m, draw(st.integers(1, 3)), generator=g)
    key_mask = None
    if mask and draw(st.booleans()):
        bits = draw(st.lists(st.booleans(), min_size=b * m, max_size=b * m))
        key_mask = torch.tensor(bits).reshape(b, m)
    return q, k, v, key_mask


@given(qkv())
def test_matches_hand_computed_softmax(args):
    q, k, v, key_mask = args
    want = hand_attention(q, k, v, key_mask).float()
    for fused in (True, False):
        got = attention(q, k, v, key_mask=key_mask, fused=fused)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


@given(qkv())
def test_sdpa_matches_reference(args):
    q, k, v, key_mask = args
    fused = attention(q, k, v, key_mask=key_mask, fused=True)
    ref = attention(q, k, v, key_mask=key_mask, fused=False)
    torch.testing.assert_close(fused, ref, atol=1e-5, rtol=1e-5)


@given(qkv(mask=False), st.data())
def test_masked_keys_get_zero_weight(args, data):
    q, k, v, _ = args
    b, m = k.shape[0], k.shape[2]
    bits = data.draw(st.lists(st.booleans(), min_size=b * m, max_size=b * m))
    key_mask = torch.tensor(bits).reshape(b, m)
    # Changing masked keys and values, by any amount, must not change the output.
    noise_k, noise_v = torch.randn_like(k) * 100, torch.randn_like(v) * 100
    hidden = ~key_mask[:, None, :, None]
    k2, v2 = torch.where(hidden, noise_k, k), torch.where(hidden, noise_v, v)
    for fused in (True, False):
        a = attention(q, k, v, key_mask=key_mask, fused=fused)
        c = attention(q, k2, v2, key_mask=key_mask, fused=fused)
        torch.testing.assert_close(a, c, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("fused", [True, False])
def test_all_masked_gives_zeros_not_nan(fused):
    q, k, v = torch.randn(2, 2, 3, 4), torch.randn(2, 2, 5, 4), torch.randn(2, 2, 5, 4)
    key_mask = torch.tensor([[False] * 5, [True, False, True, False, False]])
    q.requires_grad_(True)
    out = attention(q, k, v, key_mask=key_mask, fused=fused)
    assert torch.isfinite(out).all()
    assert torch.equal(out[0], torch.zeros_like(out[0]))
    assert out[1].abs().sum() > 0
    out.sum().backward()
    assert torch.isfinite(q.grad).all()


def test_shape_errors_name_the_tensor():
    q, k, v = torch.randn(1, 2, 3, 4), torch.randn(1, 2, 5, 4), torch.randn(1, 2, 5, 4)
    with pytest.raises(ValueError, match=r"k must be"):
        attention(q, torch.randn(1, 2, 5, 3), v)
    with pytest.raises(ValueError, match=r"v must be"):
        attention(q, k, torch.randn(1, 2, 6, 4))
    with pytest.raises(ValueError, match=r"key_mask must be"):
        attention(q, k, v, key_mask=torch.ones(1, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"key_mask must be a bool"):
        attention(q, k, v, key_mask=torch.ones(1, 5))


def test_multihead_cross_attention_parity_and_kv_reuse():
    torch.manual_seed(0)
    mha = MultiHeadAttention(8, kv_dim=6, num_heads=2, inner_dim=12, out_dim=5)
    x, ctx = torch.randn(2, 3, 8), torch.randn(2, 7, 6)
    mask = torch.rand(2, 7) > 0.3
    fused = mha(x, ctx, key_mask=mask)
    mha.fused_attn = False
    ref = mha(x, ctx, key_mask=mask)
    torch.testing.assert_close(fused, ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mha(x, kv=mha.project_kv(ctx), key_mask=mask), ref)
    assert fused.shape == (2, 3, 5)
    with pytest.raises(ValueError, match="x must be"):
        mha(torch.randn(2, 3, 7), ctx)
    with pytest.raises(ValueError, match="either context or kv"):
        mha(x, ctx, kv=mha.project_kv(ctx))


def test_concat_masks_joins_along_tokens_and_fills_missing_ones_as_valid():
    from geometry.layers import concat_masks

    first = torch.tensor([[True, False], [False, True]])
    joined = concat_masks((first, None, first[:, :1]), (2, 3, 1), batch=2)
    assert joined.tolist() == [
        [True, False, True, True, True, True],
        [False, True] + [True] * 3 + [False],
    ]
    assert concat_masks((None, None), (2, 3), batch=2) is None
    with pytest.raises(ValueError, match="one size per mask"):
        concat_masks((first,), (2, 3), batch=2)
