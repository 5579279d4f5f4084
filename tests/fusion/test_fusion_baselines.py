"""Fusion baselines: token concatenation and the Q-Former, under the same call."""

from __future__ import annotations

import functools

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from safetensors.torch import load_file

from fusion import ConcatFusion, QFormerFusion
from geometry.layers import concat_masks
from tests.fusion._helpers import assert_masked_values_unseen, dtype_error


def test_concat_is_the_two_projections_side_by_side():
    torch.manual_seed(0)
    module = ConcatFusion(6, 4, out_dim=5)
    semantic, spatial = torch.randn(2, 3, 6), torch.randn(2, 7, 4)
    out = module(semantic, spatial)
    assert out.shape == (2, 10, 5)
    torch.testing.assert_close(out[:, :3], module.proj_semantic(semantic))
    torch.testing.assert_close(out[:, 3:], module.proj_spatial(spatial))
    assert module.output_mask(semantic, spatial).all()


def test_concat_masks_padded_rows():
    torch.manual_seed(0)
    module = ConcatFusion(6, 4)
    semantic, spatial = torch.randn(2, 3, 6), torch.randn(2, 4, 4)
    spatial_mask = torch.tensor([[True, True, False, False], [True] * 4])
    out = module(semantic, spatial, spatial_mask=spatial_mask)
    mask = module.output_mask(semantic, spatial, spatial_mask=spatial_mask)
    assert mask.shape == (2, 7) and mask[:, :3].all()
    assert torch.equal(mask[:, 3:], spatial_mask)
    assert torch.equal(out[~mask], torch.zeros(2, 6))
    assert concat_masks((None, None), (3, 4), batch=2) is None
    with pytest.raises(ValueError, match="spatial must be"):
        module(semantic, torch.randn(2, 4, 5))


@st.composite
def qformer_case(draw):
    b, length, size = draw(st.integers(1, 2)), draw(st.integers(1, 4)), draw(st.integers(1, 4))
    masks = []
    for n in (length, size):
        if draw(st.booleans()):
            bits = draw(st.lists(st.booleans(), min_size=b * n, max_size=b * n))
            masks.append(torch.tensor(bits).reshape(b, n))
        else:
            masks.append(None)
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    return torch.randn(b, length, 8, generator=g), torch.randn(b, size, 6, generator=g), *masks


@functools.cache
def qformer():
    torch.manual_seed(0)
    return QFormerFusion(8, 6, dim=8, num_queries=3, num_heads=2, depth=2, out_dim=5).eval()


@given(qformer_case())
def test_qformer_ignores_masked_tokens_and_fused_matches_reference(case):
    semantic, spatial, semantic_mask, spatial_mask = case
    module = qformer()
    kwargs = dict(semantic_mask=semantic_mask, spatial_mask=spatial_mask)
    with torch.no_grad():
        out = module(semantic, spatial, **kwargs)
        assert out.shape == (semantic.shape[0], 3, 5) and torch.isfinite(out).all()
        moved_sem, moved_sp = semantic, spatial
        if semantic_mask is not None:
            moved_sem = torch.where(semantic_mask[..., None], semantic, semantic * 30 + 1)
        if spatial_mask is not None:
            moved_sp = torch.where(spatial_mask[..., None], spatial, spatial * 30 - 1)
        torch.testing.assert_close(module(moved_sem, moved_sp, **kwargs), out)
        for block in module.blocks:
            block.self_attn.fused_attn = block.cross_attn.fused_attn = False
        ref = module(semantic, spatial, **kwargs)
        for block in module.blocks:
            block.self_attn.fused_attn = block.cross_attn.fused_attn = True
        torch.testing.assert_close(ref, out, atol=1e-5, rtol=1e-5)


def test_qformer_batch_independence_gradients_and_round_trip(tmp_path):
    torch.manual_seed(0)
    module = QFormerFusion(8, 6, num_queries=4, num_heads=2, depth=1)
    semantic, spatial = torch.randn(3, 5, 8), torch.randn(3, 7, 6)
    out = module(semantic, spatial)
    assert out.shape == (3, 4, 8)
    torch.testing.assert_close(module(semantic[1:2], spatial[1:2]), out[1:2])
    out.sum().backward()
    assert module.queries.grad is not None and module.stream_embed.grad.abs().sum() > 0
    module.save_pretrained(tmp_path)
    saved = load_file(tmp_path / "model.safetensors")
    assert {"blocks.0.mlp.fc1.weight", "blocks.0.mlp.fc2.bias"} <= saved.keys()  # FeedForward
    assert saved.keys() == module.state_dict().keys()
    loaded = QFormerFusion.from_pretrained(tmp_path)
    assert all(torch.equal(saved[k], v) for k, v in loaded.state_dict().items())
    assert torch.equal(loaded(semantic, spatial), out.detach())
    with pytest.raises(ValueError, match="num_queries and depth"):
        QFormerFusion(8, 6, num_queries=0)
    with pytest.raises(ValueError, match="semantic_mask must be"):
        module(semantic, spatial, semantic_mask=torch.ones(3, 4, dtype=torch.bool))


def test_concat_nan_and_inf_under_masks_never_reach_output_or_gradients():
    torch.manual_seed(0)
    module = ConcatFusion(6, 4, out_dim=5)
    semantic, spatial = torch.randn(2, 3, 6), torch.randn(2, 4, 4)
    semantic_mask = torch.tensor([[True, False, True], [True] * 3])
    spatial_mask = torch.tensor([[True, True, False, False], [False] * 4])
    assert_masked_values_unseen(module, semantic, spatial, semantic_mask, spatial_mask)


@pytest.mark.parametrize("fused", [True, False])
def test_qformer_nan_and_inf_under_masks_never_reach_output_or_gradients(fused):
    torch.manual_seed(0)
    module = QFormerFusion(8, 6, num_queries=3, num_heads=2, depth=2, fused_attn=fused)
    semantic, spatial = torch.randn(3, 4, 8), torch.randn(3, 5, 6)
    semantic_mask = torch.tensor([[True, False, True, True], [True] * 4, [False] * 4])
    spatial_mask = torch.tensor([[True, False, True, False, True], [False] * 5, [False] * 5])
    assert_masked_values_unseen(module, semantic, spatial, semantic_mask, spatial_mask)


@pytest.mark.parametrize("cls", [ConcatFusion, QFormerFusion])
def test_dtype_mismatch_names_the_tensor_and_both_dtypes(cls):
    module = cls(8, 6)
    semantic, spatial = torch.randn(2, 3, 8), torch.randn(2, 4, 6)
    with pytest.raises(TypeError, match=dtype_error("semantic", torch.float64)):
        module(semantic.double(), spatial)
    with pytest.raises(TypeError, match=dtype_error("spatial", torch.int64)):
        module(semantic, spatial.long())
