"""VLM feature selection and action queries, on synthetic and on real (tiny) Qwen-VL states.

Real classes exercised: ``transformers.Qwen3VLForConditionalGeneration`` and
``transformers.Qwen2_5_VLForConditionalGeneration``, randomly initialised from tiny configs
(2 decoder layers, hidden size 32, a 1-layer vision tower), run on text plus one image each.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from fusion import ActionQueries, CrossAttentionFusion, HiddenStateSelector, select_hidden_states

IMAGE, VIDEO, VISION_START, VISION_END, PLACEHOLDER, PAD = 60, 61, 62, 63, 59, 0


def fake_hidden_states(layers=4, b=2, length=3, c=5, dtype=torch.float32):
    return tuple(torch.full((b, length, c), float(i), dtype=dtype) for i in range(layers + 1))


# ----------------------------------------------------------------------------- selection


def test_select_modes_on_known_values():
    hs = fake_hidden_states(layers=4)
    assert select_hidden_states(hs) is hs[-1]
    assert select_hidden_states(list(hs), "last") is hs[-1]
    assert select_hidden_states(hs, "intermediate", index=0) is hs[0]  # embeddings
    assert select_hidden_states(hs, "intermediate", index=-2) is hs[3]
    torch.testing.assert_close(
        select_hidden_states(hs, "mean_last_k", k=3), torch.full((2, 3, 5), 3.0)
    )
    bf16 = fake_hidden_states(dtype=torch.bfloat16)
    assert select_hidden_states(bf16, "mean_last_k", k=2).dtype == torch.bfloat16
    assert HiddenStateSelector("intermediate", index=2)(hs) is hs[2]


@given(layers=st.integers(1, 6), data=st.data())
def test_mean_last_k_is_the_mean_of_the_last_k(layers, data):
    g = torch.Generator().manual_seed(data.draw(st.integers(0, 1000)))
    hs = [torch.randn(1, 2, 3, generator=g) for _ in range(layers + 1)]
    k = data.draw(st.integers(1, layers + 1))
    want = sum(hs[-k:]) / k
    torch.testing.assert_close(select_hidden_states(hs, "mean_last_k", k=k), want)
    torch.testing.assert_close(select_hidden_states(hs, "mean_last_k", k=1), hs[-1])
    index = data.draw(st.integers(-(layers + 1), layers))
    assert select_hidden_states(hs, "intermediate", index=index) is hs[index]


def test_select_errors():
    hs = fake_hidden_states(layers=2)
    with pytest.raises(ValueError, match="mode must be"):
        select_hidden_states(hs, "first")
    with pytest.raises(ValueError, match="needs index"):
        select_hidden_states(hs, "intermediate")
    with pytest.raises(ValueError, match=r"index must be in \[-3, 2\]"):
        select_hidden_states(hs, "intermediate", index=3)
    with pytest.raises(ValueError, match=r"k must be in \[1, 3\]"):
        select_hidden_states(hs, "mean_last_k", k=4)
    with pytest.raises(ValueError, match="needs k"):
        select_hidden_states(hs, "mean_last_k")
    with pytest.raises(ValueError, match="index applies"):
        select_hidden_states(hs, "last", index=1)
    with pytest.raises(ValueError, match="tuple/list"):
        select_hidden_states(torch.zeros(3, 2, 3, 5))
    with pytest.raises(ValueError, match="empty"):
        select_hidden_states(())
    with pytest.raises(ValueError, match=r"hidden_states\[1\] must be"):
        select_hidden_states((hs[0], hs[1][:, :2], hs[2]), "mean_last_k", k=2)
    with pytest.raises(ValueError, match="needs index"):
        HiddenStateSelector("intermediate")


# ----------------------------------------------------------------------------- action queries


def test_action_queries_embeds_path():
    queries = ActionQueries(3, 4)
    embeds = torch.randn(2, 5, 4)
    mask = torch.tensor([[0, 1, 1, 1, 1], [1, 1, 1, 1, 1]])
    out, out_mask = queries.append(embeds, mask)
    assert out.shape == (2, 8, 4) and out_mask.dtype == mask.dtype
    assert out_mask[:, 5:].all() and torch.equal(out_mask[:, :5], mask)
    torch.testing.assert_close(out[:, 5:], queries.queries.expand(2, -1, -1))
    torch.testing.assert_close(queries.extract(out), out[:, 5:])
    assert queries.append(embeds)[1].dtype == torch.long
    with pytest.raises(ValueError, match="inputs_embeds must be"):
        queries.append(torch.randn(2, 5, 3))
    with pytest.raises(ValueError, match="fewer than num_queries"):
        queries.extract(torch.randn(2, 2, 4))


def test_action_queries_ids_path_with_a_hook():
    torch.manual_seed(0)
    queries = ActionQueries(2, 4)
    embedding = torch.nn.Embedding(10, 4)
    ids = torch.tensor([[1, 2, 3], [4, 5, 6]])
    ids2, mask2 = queries.append_ids(ids, None, token_id=9)
    assert ids2[:, 3:].eq(9).all() and mask2.shape == (2, 5)
    handle = queries.attach(embedding, token_id=9)
    out = embedding(ids2)
    torch.testing.assert_close(out[:, 3:], queries.queries.expand(2, -1, -1))
    torch.testing.assert_close(out[:, :3], embedding.weight[ids])
    torch.testing.assert_close(queries.extract(out, input_ids=ids2, token_id=9), out[:, 3:])
    out.sum().backward()
    assert queries.queries.grad is not None
    with pytest.raises(ValueError, match="exactly 2 placeholder"):
        embedding(ids)
    handle.remove()
    torch.testing.assert_close(embedding(ids2)[:, 3:], embedding.weight[[9, 9]].expand(2, -1, -1))
    with pytest.raises(ValueError, match="already contain"):
        queries.append_ids(ids2, None, token_id=9)


# ----------------------------------------------------------------------------- real Qwen-VL


def tiny_vlm(kind: str):
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    text = dict(
        vocab_size=64,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        pad_token_id=PAD,
    )
    ids = dict(
        image_token_id=IMAGE,
        video_token_id=VIDEO,
        vision_start_token_id=VISION_START,
    )
    vision = dict(
        depth=1,
        hidden_size=32,
        intermediate_size=64,
        num_heads=2,
        out_hidden_size=32,
        spatial_merge_size=2,
        temporal_patch_size=2,
    )
    if kind == "qwen3_vl":
        if not hasattr(transformers, "Qwen3VLConfig"):
            pytest.skip("this transformers has no Qwen3-VL")
        rope = dict(rope_type="default", rope_theta=10000.0, mrope_section=[2, 3, 3])
        config = transformers.Qwen3VLConfig(
            text_config=dict(
                text, head_dim=16, rope_parameters={**rope, "mrope_interleaved": True}
            ),
            vision_config=dict(
                vision, patch_size=16, num_position_embeddings=64, deepstack_visual_indexes=[0]
            ),
            vision_end_token_id=VISION_END,
            **ids,
        )
        return transformers.Qwen3VLForConditionalGeneration(config), 16
    config = transformers.Qwen2_5_VLConfig(
        text_config=dict(text, rope_scaling={"type": "mrope", "mrope_section": [2, 2, 4]}),
        vision_config=dict(vision, patch_size=14, fullatt_block_indexes=[0], window_size=112),
        **ids,
    )
    return transformers.Qwen2_5_VLForConditionalGeneration(config), 14


def vlm_batch(patch: int):
    """Two samples with one 4x4-patch image (4 merged tokens); the second left-padded by 2."""
    seq = [VISION_START, IMAGE, IMAGE, IMAGE, IMAGE, VISION_END, 7, 8, 9, 10, 11, 12]
    ids = torch.tensor([seq, [PAD, PAD, *seq[:-2]]])
    mask = torch.ones_like(ids)
    mask[1, :2] = 0
    pixels = torch.randn(2 * 16, 3 * 2 * patch * patch)
    grid = torch.tensor([[1, 4, 4], [1, 4, 4]])
    return ids, mask, pixels, grid


def run_vlm(model, ids, mask, pixels, grid):
    return model(
        input_ids=ids,
        attention_mask=mask,
        pixel_values=pixels,
        image_grid_thw=grid,
        mm_token_type_ids=(ids == IMAGE).long(),
        output_hidden_states=True,
    )


@pytest.mark.parametrize("kind", ["qwen3_vl", "qwen2_5_vl"])
def test_real_qwen_vl_hidden_states_into_cross_attention_fusion(kind):
    model, patch = tiny_vlm(kind)
    ids, mask, pixels, grid = vlm_batch(patch)
    out = run_vlm(model, ids, mask, pixels, grid)
    hs = out.hidden_states
    assert isinstance(hs, tuple) and len(hs) == model.config.text_config.num_hidden_layers + 1
    last = select_hidden_states(hs, "last")
    with torch.no_grad():
        base = model.model(
            input_ids=ids,
            attention_mask=mask,
            pixel_values=pixels,
            image_grid_thw=grid,
            mm_token_type_ids=(ids == IMAGE).long(),
        )
    torch.testing.assert_close(last, base.last_hidden_state)  # post-norm, as documented
    assert select_hidden_states(hs, "intermediate", index=1) is hs[1]
    torch.testing.assert_close(select_hidden_states(hs, "mean_last_k", k=2), (hs[-1] + hs[-2]) / 2)

    fusion = CrossAttentionFusion(32, 16, num_heads=2)
    spatial = torch.randn(2, 9, 16)
    phi = fusion(last, spatial, semantic_mask=mask.bool())
    assert phi.shape == (2, 12, 32)
    assert torch.equal(phi[1, :2], torch.zeros(2, 32))  # left padding
    phi.sum().backward()
    assert model.get_input_embeddings().weight.grad.abs().sum() > 0
    assert fusion.attn.to_q.weight.grad.abs().sum() > 0


def test_real_qwen3_vl_with_action_queries():
    model, patch = tiny_vlm("qwen3_vl")
    ids, mask, pixels, grid = vlm_batch(patch)
    queries = ActionQueries(3, 32)
    ids2, mask2 = queries.append_ids(ids, mask, token_id=PLACEHOLDER)
    handle = queries.attach(model.get_input_embeddings(), token_id=PLACEHOLDER)
    out = run_vlm(model, ids2, mask2, pixels, grid)
    cond = queries.extract(out.hidden_states[-1], input_ids=ids2, token_id=PLACEHOLDER)
    assert cond.shape == (2, 3, 32)
    torch.testing.assert_close(cond, out.hidden_states[-1][:, -3:])
    cond.sum().backward()
    assert queries.queries.grad.abs().sum() > 0
    handle.remove()
    with torch.no_grad():
        plain = run_vlm(model, ids2, mask2, pixels, grid).hidden_states[-1][:, -3:]
    assert not torch.allclose(plain, cond)

    # the inputs_embeds path (text only)
    embeds = model.get_input_embeddings()(ids[:, 6:])
    embeds2, mask3 = queries.append(embeds, mask[:, 6:])
    with torch.no_grad():
        text = model(inputs_embeds=embeds2, attention_mask=mask3, output_hidden_states=True)
    assert queries.extract(text.hidden_states[-1]).shape == (2, 3, 32)
