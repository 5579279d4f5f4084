"""Tiny real Qwen-VL objects for tests, built from their config classes (no downloads).

* :func:`byte_level_qwen_tokenizer`: a real ``Qwen2Tokenizer`` over the 256 byte-level symbols
  (no merges, so one token per byte) plus the Qwen special tokens.
* :func:`qwen_vl_processor`: the real ``Qwen2VLProcessor`` (Qwen2-VL / Qwen2.5-VL, patch 14) or
  ``Qwen3VLProcessor`` (patch 16) around that tokenizer.
* :func:`tiny_qwen_vl`: a randomly initialised ``Qwen2_5_VLForConditionalGeneration`` or
  ``Qwen3VLForConditionalGeneration`` (hidden size 32, a 1-layer vision tower) whose special
  token ids are the tokenizer's, with its processor.

* :func:`make_tiny_vae`: a random 4-block ``diffusers.AutoencoderKL`` (16 latent channels,
  factor 8).
* :func:`tiny_longcat_edit_pipeline`: a real ``diffusers.LongCatImageEditPipeline`` assembled
  from its real components: that VAE, a 1+1-layer ``LongCatImageTransformer2DModel``,
  ``FlowMatchEulerDiscreteScheduler``, a 1-layer ``Qwen2_5_VLForConditionalGeneration`` text
  encoder and the byte-level tokenizer inside a real ``Qwen2VLProcessor``.

Each builder calls ``pytest.importorskip`` on the package it needs.
"""

from __future__ import annotations

from typing import Any

import pytest
import torch

QWEN_SPECIALS = (
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

QWEN_VL_KINDS = ("qwen2_5_vl", "qwen3_vl")


def byte_level_qwen_tokenizer():
    """A ``Qwen2Tokenizer``: ``<|endoftext|>`` (id 0, also padding), 256 byte symbols, specials."""
    transformers = pytest.importorskip("transformers")
    from tokenizers import pre_tokenizers

    vocab = {"<|endoftext|>": 0}
    for symbol in sorted(pre_tokenizers.ByteLevel.alphabet()):
        vocab[symbol] = len(vocab)
    tokenizer = transformers.Qwen2Tokenizer(vocab=vocab, merges=[])
    tokenizer.add_special_tokens({"additional_special_tokens": list(QWEN_SPECIALS)})
    return tokenizer


def qwen_vl_processor(kind: str = "qwen2_5_vl", tokenizer: Any = None, **image_kwargs: Any):
    """The real processor of ``kind`` (``"qwen2_5_vl"`` or ``"qwen3_vl"``), no chat template."""
    transformers = pytest.importorskip("transformers")
    tokenizer = byte_level_qwen_tokenizer() if tokenizer is None else tokenizer
    if kind == "qwen3_vl":
        if not hasattr(transformers, "Qwen3VLProcessor"):
            pytest.skip("this transformers has no Qwen3-VL")
        return transformers.Qwen3VLProcessor(
            image_processor=transformers.Qwen2VLImageProcessor(patch_size=16, **image_kwargs),
            tokenizer=tokenizer,
            video_processor=transformers.Qwen3VLVideoProcessor(),
        )
    return transformers.Qwen2VLProcessor(
        image_processor=transformers.Qwen2VLImageProcessor(**image_kwargs),
        tokenizer=tokenizer,
        video_processor=transformers.Qwen2VLVideoProcessor(),
    )


def tiny_qwen_vl(kind: str = "qwen2_5_vl", *, num_layers: int = 2, seed: int = 0):
    """``(model, processor)``: a random tiny Qwen-VL of ``kind`` and its real processor."""
    transformers = pytest.importorskip("transformers")
    if kind not in QWEN_VL_KINDS:
        raise ValueError(f"kind must be one of {QWEN_VL_KINDS}; got {kind!r}")
    processor = qwen_vl_processor(kind)
    tokenizer = processor.tokenizer
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIALS}
    text = dict(
        vocab_size=len(tokenizer),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=num_layers,
        num_attention_heads=2,
        num_key_value_heads=1,
        bos_token_id=None,
        eos_token_id=0,
        pad_token_id=0,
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
    special_ids = dict(
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
    )
    torch.manual_seed(seed)
    if kind == "qwen3_vl":
        rope = dict(rope_type="default", rope_theta=10000.0, mrope_section=[2, 3, 3])
        config = transformers.Qwen3VLConfig(
            text_config=dict(
                text, head_dim=16, rope_parameters={**rope, "mrope_interleaved": True}
            ),
            vision_config=dict(
                vision, patch_size=16, num_position_embeddings=64, deepstack_visual_indexes=[0]
            ),
            vision_end_token_id=ids["<|vision_end|>"],
            **special_ids,
        )
        model = transformers.Qwen3VLForConditionalGeneration(config)
    else:
        config = transformers.Qwen2_5_VLConfig(
            text_config=dict(text, rope_scaling={"type": "mrope", "mrope_section": [2, 2, 4]}),
            vision_config=dict(vision, patch_size=14, fullatt_block_indexes=[0], window_size=112),
            **special_ids,
        )
        model = transformers.Qwen2_5_VLForConditionalGeneration(config)
    return model.eval(), processor


def make_tiny_vae(*, latent_channels: int = 16, seed: int = 0):
    diffusers = pytest.importorskip("diffusers")
    torch.manual_seed(seed)
    return diffusers.AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(8, 8, 8, 8),
        layers_per_block=1,
        latent_channels=latent_channels,
        norm_num_groups=4,
        shift_factor=0.1159,
        scaling_factor=0.3611,
    ).eval()


def tiny_longcat_edit_pipeline():
    """A real ``diffusers.LongCatImageEditPipeline`` from tiny random components (see above)."""
    diffusers = pytest.importorskip("diffusers")
    transformers = pytest.importorskip("transformers")

    torch.manual_seed(0)
    tokenizer = byte_level_qwen_tokenizer()
    processor = qwen_vl_processor("qwen2_5_vl", tokenizer)
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIALS}
    config = transformers.Qwen2_5_VLConfig(
        text_config=dict(
            vocab_size=len(tokenizer),
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=1,
            num_attention_heads=2,
            num_key_value_heads=1,
            rope_scaling={"type": "mrope", "mrope_section": [2, 2, 4]},
            bos_token_id=None,
            eos_token_id=0,
            pad_token_id=0,
        ),
        vision_config=dict(
            depth=1,
            hidden_size=32,
            intermediate_size=64,
            num_heads=2,
            out_hidden_size=32,
            patch_size=14,
            spatial_merge_size=2,
            temporal_patch_size=2,
            fullatt_block_indexes=[0],
            window_size=112,
        ),
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
    )
    text_encoder = transformers.Qwen2_5_VLForConditionalGeneration(config).eval()
    transformer = diffusers.LongCatImageTransformer2DModel(
        patch_size=1,
        in_channels=64,
        num_layers=1,
        num_single_layers=1,
        attention_head_dim=16,
        num_attention_heads=2,
        joint_attention_dim=32,
        pooled_projection_dim=32,
        axes_dims_rope=[4, 6, 6],
    )
    pipe = diffusers.LongCatImageEditPipeline(
        scheduler=diffusers.FlowMatchEulerDiscreteScheduler(),
        vae=make_tiny_vae(),
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        text_processor=processor,
        transformer=transformer,
    )
    pipe.set_progress_bar_config(disable=True)
    return pipe
