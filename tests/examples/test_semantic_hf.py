"""QwenVLSemanticEncoder on tiny real Qwen2.5-VL / Qwen3-VL models.

Real classes exercised: ``transformers.Qwen2_5_VLForConditionalGeneration`` and
``transformers.Qwen3VLForConditionalGeneration`` (random weights from tiny configs: 2 decoder
layers, hidden size 32, a 1-layer vision tower), ``Qwen2VLProcessor`` / ``Qwen3VLProcessor``
with ``Qwen2VLImageProcessor`` and a byte-level ``Qwen2Tokenizer`` (see ``tests/hf_tiny.py``);
``AutoModelForImageTextToText`` / ``AutoProcessor`` for the local-folder path.
"""

from __future__ import annotations

import sys

import pytest
import torch

pytest.importorskip("transformers")

from aml import AMLHead
from examples.policies.multiview.semantic import build_semantic_encoder
from examples.policies.multiview.semantic_hf import QWEN_VL_CHAT_TEMPLATE, QwenVLSemanticEncoder
from fusion import CrossAttentionFusion
from tests.hf_tiny import QWEN_VL_KINDS, tiny_qwen_vl

C = 32  # the tiny models' hidden size
TEXTS = ["pick up the red cup", "open"]
SIDES = ("right", "left")


def make_images(b=2, i=2, s=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, i, 3, s, s), generator=g, dtype=torch.uint8)


def encoder(kind="qwen2_5_vl", **kwargs):
    model, processor = tiny_qwen_vl(kind)
    return QwenVLSemanticEncoder(model, processor, **kwargs), model


def valid(tokens, mask, i):
    return tokens[i][mask[i]]


# ----------------------------------------------------------------------------- shapes and mask


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("kind", QWEN_VL_KINDS)
def test_shapes_and_mask(kind, side):
    enc, _ = encoder(kind, padding_side=side)
    assert enc.out_dim == C
    images = make_images(s=40)
    tokens, mask = enc(images, TEXTS)
    lengths = [
        enc.prepare_inputs(images[j : j + 1], TEXTS[j : j + 1])["input_ids"].shape[1]
        for j in (0, 1)
    ]
    assert tokens.shape == (2, max(lengths), C) and mask.shape == (2, max(lengths))
    assert mask.dtype == torch.bool and mask.sum(dim=1).tolist() == lengths
    assert lengths[0] - lengths[1] == len(TEXTS[0]) - len(TEXTS[1])  # one token per byte
    pad = max(lengths) - lengths[1]
    if side == "right":  # the prompt first, then the padding
        assert mask[1, : lengths[1]].all() and not mask[1, lengths[1] :].any()
    else:
        assert not mask[1, :pad].any() and mask[1, pad:].all()
    assert torch.equal(tokens[~mask], torch.zeros(pad, C))  # padded positions are zeros
    assert torch.isfinite(tokens).all()


def test_prompt_layout_and_templates():
    enc, _ = encoder()
    prompt = "<|vision_start|><|image_pad|><|vision_end|>"
    assert enc.prompts(2, ["go"]) == [f"<|im_start|>user\n{prompt}{prompt}go<|im_end|>\n"]
    enc.add_generation_prompt = True
    assert enc.prompts(1, ["go"])[0].endswith("go<|im_end|>\n<|im_start|>assistant\n")

    # one <|image_pad|> per merged 2x2 patch block of each image, in the order given
    inputs = enc.prepare_inputs(make_images(b=1, i=3, s=56), ["x"])
    image_id = enc.processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert inputs["image_grid_thw"].tolist() == [[1, 4, 4]] * 3
    assert int((inputs["input_ids"] == image_id).sum()) == 3 * 4

    # the processor's own template wins over the built-in one; an explicit one over both
    model, processor = tiny_qwen_vl()
    processor.chat_template = "SYSTEM" + QWEN_VL_CHAT_TEMPLATE
    own = QwenVLSemanticEncoder(model, processor)
    assert own.prompts(1, ["go"])[0].startswith("SYSTEM<|im_start|>")
    custom = QwenVLSemanticEncoder(model, processor, chat_template="X" + QWEN_VL_CHAT_TEMPLATE)
    assert custom.prompts(1, ["go"])[0].startswith("X<|im_start|>")


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("kind", QWEN_VL_KINDS)
def test_batch_independence(kind, side):
    enc, _ = encoder(kind, padding_side=side)
    images = make_images()
    with torch.no_grad():
        tokens, mask = enc(images, TEXTS)
        # sample 1 gets another, longer text (so sample 0 is now padded) and other images
        other = images.clone()
        other[1] = make_images(b=1, seed=1)[0]
        tokens2, mask2 = enc(other, [TEXTS[0], "close the drawer, then open the door"])
        alone, alone_mask = enc(images[:1], TEXTS[:1])
        swapped, _ = enc(images[:1].flip(1), TEXTS[:1])  # wrist first, then main
    assert mask2.shape[1] > mask.shape[1] and not mask2[0].all()
    ref = valid(tokens, mask, 0)
    torch.testing.assert_close(valid(tokens2, mask2, 0), ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(valid(alone, alone_mask, 0), ref, atol=1e-5, rtol=1e-5)
    assert valid(tokens2, mask2, 1).shape[0] > valid(tokens, mask, 1).shape[0]
    assert not torch.allclose(swapped[0], alone[0], atol=1e-3)  # the image order matters


# ----------------------------------------------------------------------------- hidden states


@pytest.mark.parametrize("kind", QWEN_VL_KINDS)
def test_selection_modes_match_the_model(kind):
    model, processor = tiny_qwen_vl(kind)
    last = QwenVLSemanticEncoder(model, processor)
    images = make_images()
    inputs = last.prepare_inputs(images, TEXTS)
    mask = inputs["attention_mask"].bool()[..., None]
    with torch.no_grad():
        full = model(**inputs, output_hidden_states=True)  # the ForConditionalGeneration
        base = model.model(**inputs)
        hs = full.hidden_states
        assert len(hs) == 3  # embeddings + 2 layers

        def run(**kw):
            return QwenVLSemanticEncoder(model, processor, **kw)(images, TEXTS)[0]

        tokens = last(images, TEXTS)[0]
        torch.testing.assert_close(tokens, hs[-1] * mask)
        torch.testing.assert_close(tokens, base.last_hidden_state * mask)
        torch.testing.assert_close(run(layer_mode="intermediate", layer_index=1), hs[1] * mask)
        torch.testing.assert_close(run(layer_mode="intermediate", layer_index=0), hs[0] * mask)
        mean = (hs[-1] + hs[-2]) / 2 * mask
        torch.testing.assert_close(run(layer_mode="mean_last_k", layer_k=2), mean)
    assert not torch.allclose(hs[1], hs[-1])


def test_selection_is_validated_at_construction():
    model, processor = tiny_qwen_vl()
    with pytest.raises(ValueError, match=r"index must be in \[-3, 2\]"):
        QwenVLSemanticEncoder(model, processor, layer_mode="intermediate", layer_index=3)
    with pytest.raises(ValueError, match="needs index"):
        QwenVLSemanticEncoder(model, processor, layer_mode="intermediate")
    with pytest.raises(ValueError, match=r"k must be in \[1, 3\]"):
        QwenVLSemanticEncoder(model, processor, layer_mode="mean_last_k", layer_k=4)
    with pytest.raises(ValueError, match="mode must be"):
        QwenVLSemanticEncoder(model, processor, layer_mode="first")


# ----------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("kind", QWEN_VL_KINDS)
def test_gradients_reach_the_vlm(kind):
    enc, model = encoder(kind)
    tokens, mask = enc(make_images(), TEXTS)
    (tokens.square().sum(-1) * mask).sum().backward()
    params = dict(enc.named_parameters())
    assert not any(p is model.lm_head.weight for p in params.values())  # the LM head is dropped
    missing = [name for name, p in params.items() if p.grad is None or not p.grad.abs().sum()]
    assert missing == []  # text embeddings, every decoder layer and the whole vision tower
    assert any(name.startswith("vlm.visual.") for name in params)


@pytest.mark.parametrize("kind", QWEN_VL_KINDS)
def test_end_to_end_with_fusion_and_aml_head(kind):
    enc, model = encoder(kind, num_images=2)
    fusion = CrossAttentionFusion(enc.out_dim, 16, num_heads=2)
    head = AMLHead(4, 4, enc.out_dim, state_dim=4, hidden_dim=32, depth=1, num_heads=2)
    with torch.no_grad():  # as after some training: the DiT's zero-initialised (adaLN-zero)
        for p in head.parameters():  # gates and output would block the context's gradient
            if not p.any():
                p.normal_(std=0.02)
    g = torch.Generator().manual_seed(0)
    spatial = torch.randn(2, 9, 16, generator=g)
    actions, state = torch.randn(2, 4, 4, generator=g), torch.randn(2, 4, generator=g)
    tokens, mask = enc(make_images(), TEXTS)
    phi = fusion(tokens, spatial, semantic_mask=mask)
    out = head(phi, actions, state=state, context_mask=mask, generator=g)
    assert out.loss.ndim == 0 and torch.isfinite(out.loss)
    out.loss.backward()
    for module in (model.model.language_model.layers[-1], model.model.visual, fusion, head):
        grads = [p.grad for p in module.parameters()]
        assert all(gr is not None for gr in grads) and sum(gr.abs().sum() for gr in grads) > 0
    with torch.no_grad():
        chunk = head.predict_action(phi, state=state, context_mask=mask, generator=g)
    assert chunk.shape == (2, 4, 4)


# ----------------------------------------------------------------------------- errors


def test_input_errors():
    enc, _ = encoder(num_images=2)
    good = make_images()
    for bad, what in (
        (good[:, 0], r"images must be \[B, 2, 3, S, S\]"),  # [B, 3, S, S]: no image axis
        (good[:, :1], r"images must be \[B, 2, 3, S, S\]"),  # one image, two expected
        (good[..., :30], r"images must be \[B, 2, 3, S, S\]"),  # not square
        (good[:, :, :1], r"images must be \[B, 2, 3, S, S\]"),  # one channel
        (good.float() / 255, "images must be uint8"),
        (good.numpy(), "images must be a torch.Tensor"),
    ):
        with pytest.raises(ValueError, match=what):
            enc(bad, TEXTS)
    with pytest.raises(ValueError, match="texts must hold one instruction per sample"):
        enc(good, TEXTS[:1])
    for bad_texts in ("open", None, ["open", 3]):
        with pytest.raises(ValueError, match="texts must be a list of 2 strings"):
            enc(good, bad_texts)
    any_count, _ = encoder()
    with pytest.raises(ValueError, match="at least one image"):
        any_count(good[:, :0], TEXTS)


def test_construction_errors():
    model, processor = tiny_qwen_vl()
    with pytest.raises(ValueError, match="padding_side"):
        QwenVLSemanticEncoder(model, processor, padding_side="middle")
    with pytest.raises(ValueError, match="model must be a transformers Qwen-VL model"):
        QwenVLSemanticEncoder(torch.nn.Linear(2, 2), processor)
    with pytest.raises(ValueError, match="processor must be"):
        QwenVLSemanticEncoder(model, object())
    if "qwen3_vl" in QWEN_VL_KINDS:
        qwen3, _ = tiny_qwen_vl("qwen3_vl")
        with pytest.raises(ValueError, match="patch_size is 14 but the model's"):
            QwenVLSemanticEncoder(qwen3, processor)  # a Qwen2.5-VL processor on Qwen3-VL


# ----------------------------------------------------------------------------- loading


def test_from_pretrained_and_the_qwen_vl_builder(tmp_path):
    model, processor = tiny_qwen_vl("qwen2_5_vl")
    model.save_pretrained(tmp_path)
    processor.save_pretrained(tmp_path)
    images = make_images()
    direct = QwenVLSemanticEncoder(model, processor, layer_mode="intermediate", layer_index=1)
    loaded = QwenVLSemanticEncoder.from_pretrained(
        tmp_path, layer_mode="intermediate", layer_index=1, dtype=torch.float32, num_images=2
    )
    built = build_semantic_encoder("qwen_vl", path=tmp_path, padding_side="left")
    assert loaded.num_images == 2 and built.padding_side == "left"
    with torch.no_grad():
        want, want_mask = direct(images, TEXTS)
        got, got_mask = loaded(images, TEXTS)
        left, left_mask = built(images, TEXTS)
    torch.testing.assert_close(got, want)
    assert torch.equal(got_mask, want_mask) and left_mask.sum() == want_mask.sum()
    assert type(loaded.vlm).__name__ == "Qwen2_5_VLModel"

    from_objects = build_semantic_encoder("qwen_vl", model=model, processor=processor)
    assert isinstance(from_objects, QwenVLSemanticEncoder) and from_objects.vlm is model.model
    with pytest.raises(ValueError, match="needs path="):
        build_semantic_encoder("qwen_vl")
    with pytest.raises(ValueError, match="not both"):
        build_semantic_encoder("qwen_vl", path=tmp_path, model=model, processor=processor)


def test_from_pretrained_without_transformers(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "transformers", None)  # import transformers -> ImportError
    with pytest.raises(ImportError, match=r"hf extra: pip install 'aml-g3t\[hf\]'"):
        QwenVLSemanticEncoder.from_pretrained(tmp_path)


def test_from_pretrained_passes_the_processor_and_attention_options(tmp_path):
    model, processor = tiny_qwen_vl("qwen2_5_vl")
    model.save_pretrained(tmp_path)
    processor.save_pretrained(tmp_path)
    images, texts = make_images(i=1, s=56), TEXTS
    image_id = processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")

    def image_tokens(enc):
        return int((enc.prepare_inputs(images, texts)["input_ids"] == image_id).sum())

    default = QwenVLSemanticEncoder.from_pretrained(tmp_path, dtype=torch.float32)
    pixels = 28 * 28  # one merged 2x2 block of 14-px patches per image
    fewer = QwenVLSemanticEncoder.from_pretrained(
        tmp_path, processor_kwargs={"size": {"shortest_edge": pixels, "longest_edge": pixels}}
    )
    eager = QwenVLSemanticEncoder.from_pretrained(
        tmp_path, dtype=torch.float32, attn_implementation="eager", device="cpu"
    )
    assert image_tokens(default) == 2 * 4 and image_tokens(fewer) == 2 * 1
    assert eager.vlm.config._attn_implementation == "eager"
    assert default.vlm.config._attn_implementation != "eager"
    with torch.no_grad():  # the same model either way
        torch.testing.assert_close(eager(images, texts)[0], default(images, texts)[0])
