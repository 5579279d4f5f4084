"""CrossAttentionFusion: the paper's equation by hand, masks, the residual variant, errors."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from fusion import CrossAttentionFusion
from tests.fusion._helpers import assert_masked_values_unseen, dtype_error


def hand_fusion(module: CrossAttentionFusion, semantic, spatial, spatial_mask=None):
    """``W_O softmax(Q K^T / sqrt(d)) V`` with loops and math.exp, float64, from the weights."""
    attn = module.attn
    wq, bq = attn.to_q.weight.detach().double(), attn.to_q.bias.detach().double()
    wk, bk = attn.to_k.weight.detach().double(), attn.to_k.bias.detach().double()
    wv, bv = attn.to_v.weight.detach().double(), attn.to_v.bias.detach().double()
    wo, bo = attn.to_out.weight.detach().double(), attn.to_out.bias.detach().double()
    heads, inner = attn.num_heads, wq.shape[0]
    d = inner // heads
    batch, length, size = semantic.shape[0], semantic.shape[1], spatial.shape[1]
    out = torch.zeros(batch, length, wo.shape[0], dtype=torch.float64)
    for b in range(batch):
        valid = [spatial_mask is None or bool(spatial_mask[b, j]) for j in range(size)]
        if not any(valid):
            continue  # no geometry to read: zero rows
        q = semantic[b].double() @ wq.T + bq
        k = spatial[b].double() @ wk.T + bk
        v = spatial[b].double() @ wv.T + bv
        for i in range(length):
            mixed = torch.zeros(inner, dtype=torch.float64)
            for h in range(heads):
                sl = slice(h * d, (h + 1) * d)
                scores = [float(q[i, sl] @ k[j, sl]) / math.sqrt(d) for j in range(size)]
                top = max(s for s, ok in zip(scores, valid) if ok)
                w = [math.exp(s - top) if ok else 0.0 for s, ok in zip(scores, valid)]
                for j in range(size):
                    mixed[sl] += w[j] / sum(w) * v[j, sl]
            out[b, i] = wo @ mixed + bo
    return out.float()


@st.composite
def fusion_case(draw):
    heads = draw(st.integers(1, 2))
    module = CrossAttentionFusion(
        draw(st.integers(1, 5)),
        draw(st.integers(1, 5)),
        dim=heads * draw(st.integers(1, 3)),
        num_heads=heads,
        out_dim=draw(st.integers(1, 4)),
    )
    b, length, size = draw(st.integers(1, 2)), draw(st.integers(1, 3)), draw(st.integers(1, 4))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    semantic = torch.randn(b, length, module.semantic_dim, generator=g)
    spatial = torch.randn(b, size, module.spatial_dim, generator=g)
    mask = None
    if draw(st.booleans()):
        bits = draw(st.lists(st.booleans(), min_size=b * size, max_size=b * size))
        mask = torch.tensor(bits).reshape(b, size)
    return module, semantic, spatial, mask


@given(fusion_case())
def test_equals_hand_computed_softmax(case):
    module, semantic, spatial, mask = case
    want = hand_fusion(module, semantic, spatial, mask)
    with torch.no_grad():
        for fused in (True, False):
            module.fused_attn = fused
            got = module(semantic, spatial, spatial_mask=mask)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


@given(fusion_case(), st.data())
def test_masked_keys_get_zero_weight(case, data):
    module, semantic, spatial, _ = case
    b, size = spatial.shape[:2]
    bits = data.draw(st.lists(st.booleans(), min_size=b * size, max_size=b * size))
    mask = torch.tensor(bits).reshape(b, size)
    moved = torch.where(mask[..., None], spatial, torch.randn_like(spatial) * 50)
    with torch.no_grad():
        a = module(semantic, spatial, spatial_mask=mask)
        c = module(semantic, moved, spatial_mask=mask)
    torch.testing.assert_close(a, c, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("variant", ["paper", "residual"])
@pytest.mark.parametrize("fused", [True, False])
def test_all_keys_masked_gives_zeros_not_nan(variant, fused):
    torch.manual_seed(0)
    module = CrossAttentionFusion(6, 4, num_heads=2, variant=variant, fused_attn=fused)
    semantic = torch.randn(2, 3, 6, requires_grad=True)
    spatial = torch.randn(2, 5, 4)
    mask = torch.tensor([[False] * 5, [True] * 5])
    out = module(semantic, spatial, spatial_mask=mask)
    assert torch.isfinite(out).all()
    expected = torch.zeros(3, 6) if variant == "paper" else semantic[0].detach()
    torch.testing.assert_close(out[0], expected)
    out.sum().backward()
    assert torch.isfinite(semantic.grad).all()


@pytest.mark.parametrize("variant", ["paper", "residual"])
def test_padded_semantic_queries_give_zero_rows(variant):
    torch.manual_seed(0)
    module = CrossAttentionFusion(6, 4, num_heads=2, out_dim=None, variant=variant)
    semantic, spatial = torch.randn(2, 4, 6), torch.randn(2, 5, 4)
    semantic_mask = torch.tensor([[True, True, False, False], [True, True, True, True]])
    out = module(semantic, spatial, semantic_mask=semantic_mask)
    full = module(semantic, spatial)
    assert torch.equal(out[0, 2:], torch.zeros(2, 6))
    torch.testing.assert_close(out[semantic_mask], full[semantic_mask])


@given(fusion_case())
def test_residual_variant_adds_hand_computed_attention_on_normed_inputs(case):
    """phi = phi_sem + W_O attn(LN(phi_sem), LN(phi_geo)); a zero W_O passes phi_sem through."""
    paper, semantic, spatial, mask = case
    residual = CrossAttentionFusion(
        paper.semantic_dim,
        paper.spatial_dim,
        dim=paper.attn.to_q.out_features,
        num_heads=paper.attn.num_heads,
        variant="residual",
    )
    ln_sem = torch.nn.functional.layer_norm(semantic, (paper.semantic_dim,))
    ln_spa = torch.nn.functional.layer_norm(spatial, (paper.spatial_dim,))
    with torch.no_grad():
        want = semantic + hand_fusion(residual, ln_sem, ln_spa, mask)
        torch.testing.assert_close(residual(semantic, spatial, spatial_mask=mask), want)
        residual.attn.to_out.weight.zero_()
        residual.attn.to_out.bias.zero_()
        torch.testing.assert_close(residual(semantic, spatial, spatial_mask=mask), semantic)


def test_shapes_defaults_and_errors():
    module = CrossAttentionFusion(16, 12, dim=8, num_heads=2, out_dim=10)
    assert module(torch.randn(2, 3, 16), torch.randn(2, 7, 12)).shape == (2, 3, 10)
    assert CrossAttentionFusion(16, 12, num_heads=4)(
        torch.randn(1, 2, 16), torch.randn(1, 3, 12)
    ).shape == (1, 2, 16)
    with pytest.raises(ValueError, match=r"semantic must be \[B, L, 16\]"):
        module(torch.randn(2, 3, 15), torch.randn(2, 7, 12))
    with pytest.raises(ValueError, match=r"spatial must be \[B, S, 12\] with B=2"):
        module(torch.randn(2, 3, 16), torch.randn(3, 7, 12))
    with pytest.raises(ValueError, match="spatial_mask must be"):
        module(torch.randn(2, 3, 16), torch.randn(2, 7, 12), spatial_mask=torch.ones(2, 6).bool())
    with pytest.raises(ValueError, match="semantic_mask must be a bool"):
        module(torch.randn(2, 3, 16), torch.randn(2, 7, 12), semantic_mask=torch.ones(2, 3))
    with pytest.raises(ValueError, match=r"out_dim .* must equal"):
        CrossAttentionFusion(16, 12, out_dim=8, variant="residual")
    with pytest.raises(ValueError, match="variant must be"):
        CrossAttentionFusion(16, 12, variant="gated")
    with pytest.raises(ValueError, match="divisible by num_heads"):
        CrossAttentionFusion(16, 12, dim=10, num_heads=4)


def test_save_and_load_round_trip(tmp_path):
    torch.manual_seed(0)
    module = CrossAttentionFusion(8, 6, num_heads=2, out_dim=4, variant="paper")
    module.save_pretrained(tmp_path)
    loaded = CrossAttentionFusion.from_pretrained(tmp_path)
    semantic, spatial = torch.randn(2, 3, 8), torch.randn(2, 4, 6)
    torch.testing.assert_close(loaded(semantic, spatial), module(semantic, spatial))


@pytest.mark.parametrize("variant", ["paper", "residual"])
@pytest.mark.parametrize("fused", [True, False])
def test_nan_and_inf_under_masks_never_reach_output_or_gradients(variant, fused):
    torch.manual_seed(0)
    module = CrossAttentionFusion(6, 4, num_heads=2, variant=variant, fused_attn=fused)
    semantic, spatial = torch.randn(3, 4, 6), torch.randn(3, 5, 4)
    semantic_mask = torch.tensor([[True, True, False, True], [True] * 4, [False, True, True, True]])
    spatial_mask = torch.tensor([[True, False, True, False, True], [False] * 5, [True] * 5])
    assert_masked_values_unseen(module, semantic, spatial, semantic_mask, spatial_mask)
    assert_masked_values_unseen(module, semantic, spatial, None, spatial_mask)


@pytest.mark.parametrize(
    ("which", "dtype"), [("semantic", torch.float64), ("spatial", torch.int64)]
)
def test_dtype_mismatch_names_the_tensor_and_both_dtypes(which, dtype):
    module = CrossAttentionFusion(6, 4, num_heads=2)
    inputs = {"semantic": torch.randn(2, 3, 6), "spatial": torch.randn(2, 5, 4)}
    inputs[which] = inputs[which].to(dtype)
    with pytest.raises(TypeError, match=dtype_error(which, dtype)):
        module(inputs["semantic"], inputs["spatial"])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half = module(torch.randn(2, 3, 6).half(), torch.randn(2, 5, 4))
    assert half.dtype == torch.bfloat16
