"""BlockOptions / EmbeddingOptions: validated once, passed down to every block, saved in full."""

import json

import pytest
import torch
from torch import nn

from g3t import BASELINES, G3T, BlockOptions, EmbeddingOptions
from geometry.io.config import decode_config, encode_config
from geometry.layers import FeedForward, MultiHeadAttention


def test_defaults_are_the_paper():
    assert BlockOptions() == BlockOptions(pre_norm=False, ffn=False, mlp_ratio=4.0, fused_attn=True)
    assert EmbeddingOptions() == EmbeddingOptions(False, False, None, None)
    plain = G3T(12, 8, 16, num_heads=2)
    kinds = {type(m) for m in plain.modules()}
    assert nn.LayerNorm not in kinds and FeedForward not in kinds


def test_json_round_trip_of_a_config():
    options = BlockOptions(pre_norm=True, ffn=True, mlp_ratio=1.5, fused_attn=False)
    embedding = EmbeddingOptions(source_embed=True, pos_embed=True, vggt_grid=(2, 3))
    config = {"block": options, "embedding": embedding}
    saved = json.loads(json.dumps(encode_config(config)))
    assert saved["embedding"]["vggt_grid"] == [2, 3]
    loaded = decode_config(saved)
    assert BlockOptions.resolve(loaded["block"], name="block") == options
    assert EmbeddingOptions.resolve(loaded["embedding"], name="embedding") == embedding


def test_resolve_and_validation_name_the_option():
    assert BlockOptions.resolve(None, name="block") == BlockOptions()
    assert BlockOptions.resolve({"ffn": True}, name="block") == BlockOptions(ffn=True)
    with pytest.raises(TypeError, match=r"block has no option\(s\) \['qkv_bias'\]"):
        BlockOptions.resolve({"qkv_bias": False}, name="block")
    with pytest.raises(
        TypeError, match="block must be BlockOptions, a dict of its fields or None; got bool"
    ):
        BlockOptions.resolve(True, name="block")
    with pytest.raises(TypeError, match="embedding must be EmbeddingOptions, a dict"):
        G3T(12, 8, 16, embedding=BlockOptions())
    with pytest.raises(TypeError, match=r"pre_norm must be a bool; got 1 \(int\)"):
        BlockOptions(pre_norm=1)
    with pytest.raises(ValueError, match="mlp_ratio must be > 0; got 0"):
        BlockOptions(mlp_ratio=0)
    with pytest.raises(ValueError, match=r"vggt_grid must hold two positive ints; got \(2, 0\)"):
        EmbeddingOptions(vggt_grid=(2, 0))
    with pytest.raises(ValueError, match=r"latent_grid is a \(height, width\) token grid"):
        EmbeddingOptions(latent_grid=(4,))
    with pytest.raises(AttributeError):
        BlockOptions().ffn = True  # frozen: one object may be shared by every block


def _blocks(module):
    return [m for m in module.modules() if type(m).__name__.endswith("AttentionBlock")]


@pytest.mark.parametrize("name", ["g3t", *sorted(BASELINES)])
def test_block_options_reach_every_block(name):
    cls = G3T if name == "g3t" else BASELINES[name]
    block = BlockOptions(pre_norm=True, ffn=True, mlp_ratio=0.5, fused_attn=False)
    module = cls(12, 8, 16, num_heads=4, block=block)
    attns = [m for m in module.modules() if isinstance(m, MultiHeadAttention)]
    expected = {"g3t": 2, "concat": 0, "self_attention": 2}.get(name, 1)
    assert len(_blocks(module)) == len(attns) == expected
    assert not any(m.fused_attn for m in attns) and all(m.num_heads == 4 for m in attns)
    for b in _blocks(module):
        assert isinstance(b.norm, nn.LayerNorm)
        assert [m.fc1.out_features for m in b.modules() if isinstance(m, FeedForward)] == [8]


@pytest.mark.parametrize("name", ["g3t", *sorted(BASELINES)])
def test_dict_options_equal_objects_and_rebuild_from_config(name):
    cls = G3T if name == "g3t" else BASELINES[name]
    torch.manual_seed(0)
    a = cls(12, 8, 16, num_heads=2, block=dict(ffn=True), embedding=dict(source_embed=True))
    torch.manual_seed(0)
    b = cls(12, 8, 16, num_heads=2, block=BlockOptions(ffn=True), embedding=EmbeddingOptions(True))
    assert a.config == b.config and a.config["block"] == BlockOptions(ffn=True)
    rebuilt = cls(**decode_config(json.loads(json.dumps(encode_config(a.config)))))
    assert rebuilt.config == a.config
    assert a.state_dict().keys() == rebuilt.state_dict().keys()
    x, z = torch.randn(2, 4, 12), torch.randn(2, 2, 9, 8)
    rebuilt.load_state_dict(a.state_dict())
    assert torch.equal(a(x, z).tokens, rebuilt(x, z).tokens)
