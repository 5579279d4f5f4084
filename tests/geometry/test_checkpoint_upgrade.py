"""Checkpoints written by the previous version (format 1, options since retired) still load."""

import hashlib
import json

import pytest
import torch
from safetensors.torch import save_model

from aml import AMLHead
from g3t import G3T
from g3t.baselines import BASELINES


def _write_format_1(folder, model, config):
    folder.mkdir()
    save_model(model, str(folder / "model.safetensors"))
    digest = hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()
    meta = {
        "class": type(model).__name__,
        "format_version": 1,
        "config": config,
        "weights_sha256": digest,
    }
    (folder / "config.json").write_text(json.dumps(meta))


def _old_head_config(**changes):
    config = dict(action_dim=3, horizon=4, context_dim=8, state_dim=2, num_state_tokens=1)
    config.update(hidden_dim=16, depth=1, num_heads=2, mlp_ratio=4.0, prediction="action")
    config.update(time_sampler={"type": "uniform"}, num_inference_steps=4, t_eps=0.05)
    config.update(sample_t_eps=None, sampler="euler", loss_space="velocity", adaln="zero")
    config.update(cross_attention="every", context_norm=True, dropout=0.0, fused_attn=False)
    config.update(changes)
    return config


def test_a_previous_version_head_loads_and_predicts_the_same(tmp_path):
    torch.manual_seed(0)
    head = AMLHead(3, 4, 8, state_dim=2, hidden_dim=16, depth=1, num_heads=2)
    for p in head.parameters():
        p.data.normal_()
    config = _old_head_config(time_sampler=head.time_sampler.to_config())
    _write_format_1(tmp_path / "head", head, config)
    loaded = AMLHead.from_pretrained(tmp_path / "head")
    ctx, state, noise = torch.randn(2, 5, 8), torch.randn(2, 2), torch.randn(2, 4, 3)
    want = head.predict_action(ctx, state=state, noise=noise)
    torch.testing.assert_close(loaded.predict_action(ctx, state=state, noise=noise), want)


@pytest.mark.parametrize("option", [{"adaln": "groot"}, {"sampler": "heun"}, {"dropout": 0.1}])
def test_a_retired_option_in_another_form_is_refused_by_name(tmp_path, option):
    head = AMLHead(3, 4, 8, state_dim=2, hidden_dim=16, depth=1, num_heads=2)
    config = _old_head_config(time_sampler=head.time_sampler.to_config(), **option)
    _write_format_1(tmp_path / "head", head, config)
    (name,) = option
    with pytest.raises(ValueError, match=f"{name}=.*no longer supports"):
        AMLHead.from_pretrained(tmp_path / "head")


@pytest.mark.parametrize("cls", [G3T, BASELINES["cross_attention"]])
def test_a_previous_version_g3t_with_flat_options_loads_the_same(tmp_path, cls):
    torch.manual_seed(0)
    flat = dict(pre_norm=True, ffn=True, mlp_ratio=2.0, fused_attn=True, source_embed=True)
    flat.update(pos_embed=True, vggt_grid=[3, 3], latent_grid=[2, 2])
    block = {k: flat[k] for k in ("pre_norm", "ffn", "mlp_ratio", "fused_attn")}
    embedding = {k: flat[k] for k in ("source_embed", "pos_embed", "vggt_grid", "latent_grid")}
    model = cls(12, 8, 16, num_heads=2, block=block, embedding=embedding)
    old = dict(vggt_dim=12, latent_dim=8, dim=16, num_heads=2, num_views=2, qkv_bias=True, **flat)
    if cls is G3T:
        old.update(gate_form=None, gate_hidden_dim=None)
    _write_format_1(tmp_path / "g3t", model, old)
    loaded = cls.from_pretrained(tmp_path / "g3t")
    vggt, views = torch.randn(2, 9, 12), torch.randn(2, 2, 4, 8)
    torch.testing.assert_close(loaded(vggt, views).tokens, model(vggt, views).tokens)
    _write_format_1(tmp_path / "biasless", model, {**old, "qkv_bias": False})
    with pytest.raises(ValueError, match="qkv_bias=False"):
        cls.from_pretrained(tmp_path / "biasless")
