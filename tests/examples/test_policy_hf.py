"""The policy with a real (tiny, random) Qwen-VL as its semantic encoder."""

import pytest
import torch

from examples.policies.multiview.modeling import MultiViewVLAPolicy

from ..hf_tiny import tiny_qwen_vl
from ._tiny import tiny_batch, tiny_policy


@pytest.fixture(scope="module")
def qwen_dir(tmp_path_factory):
    pytest.importorskip("transformers")
    model, processor = tiny_qwen_vl("qwen2_5_vl")
    path = tmp_path_factory.mktemp("qwen")
    model.save_pretrained(path)
    processor.save_pretrained(path)
    return path


def test_policy_with_qwen_vl_trains_and_round_trips(qwen_dir, tmp_path):
    # semantic_dim is replaced by the VLM's hidden size (32 in the tiny model)
    policy = tiny_policy(semantic_encoder="qwen_vl", semantic_path=str(qwen_dir), semantic_dim=7)
    assert policy.semantic.out_dim == 32
    assert policy.cfg.semantic_dim == 32 and policy.config["semantic_dim"] == 32
    assert policy.head.context_dim == 32
    batch = tiny_batch(policy, b=2)
    batch["instruction"] = ["open the drawer", "close the drawer please"]
    with torch.no_grad():  # move the zero-initialised head off its exact-zero start
        for p in policy.head.parameters():
            p.add_(0.02 * torch.randn_like(p))
    loss, _ = policy(batch)
    loss.backward()
    vlm_grads = [p.grad for p in policy.semantic.parameters() if p.requires_grad]
    assert vlm_grads and any(g is not None and g.abs().sum() > 0 for g in vlm_grads)
    policy.eval()
    noise = torch.randn(2, policy.cfg.horizon, policy.cfg.action_dim)
    a = policy.predict_action_chunk(batch, noise=noise)
    policy.save_pretrained(tmp_path / "policy")
    loaded = MultiViewVLAPolicy.from_pretrained(tmp_path / "policy").eval()
    assert loaded.config == policy.config
    torch.testing.assert_close(loaded.predict_action_chunk(batch, noise=noise), a)
    with pytest.raises(ValueError, match="instruction"):
        policy({k: v for k, v in batch.items() if k != "instruction"})
