"""Tiny real diffusers / transformers objects, built from configs (no downloads).

``tiny_longcat_edit`` assembles a real ``diffusers.LongCatImageEditPipeline`` from its real
components: a 4-block ``AutoencoderKL`` (16 latent channels, factor 8), a 1+1-layer
``LongCatImageTransformer2DModel``, ``FlowMatchEulerDiscreteScheduler``, a 1-layer
``Qwen2_5_VLForConditionalGeneration`` text encoder and a ``Qwen2Tokenizer`` over the 256
byte-level symbols plus the Qwen special tokens, inside a real ``Qwen2VLProcessor``.
"""

from __future__ import annotations

import pytest
import torch

from tests.hf_tiny import QWEN_SPECIALS, byte_level_qwen_tokenizer, qwen_vl_processor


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


@pytest.fixture(scope="session")
def tiny_vae():
    return make_tiny_vae()


@pytest.fixture(scope="session")
def vae_factory():
    return make_tiny_vae


@pytest.fixture(scope="session")
def tiny_longcat_edit():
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
