"""The composed policy: forward/backward, inference, the action queue, checkpoints, errors."""

import pytest
import torch

from examples.policy import MultiViewVLAPolicy, PolicyConfig

from ._tiny import TINY, tiny_batch, tiny_policy


@pytest.mark.parametrize("geometry", ["g3t", "tokens", "views", "none"])
@pytest.mark.parametrize("prediction", ["action", "velocity"])
def test_forward_backward_every_ablation(geometry, prediction):
    policy = tiny_policy(geometry=geometry, prediction=prediction)
    batch = tiny_batch(policy)
    loss, info = policy(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    trainable = [p for p in policy.parameters() if p.requires_grad]
    assert all(p.grad is not None for p in trainable)
    # frozen encoders get no gradient and stay frozen
    for enc in (policy.geometry_encoder, policy.view_encoder):
        if enc is not None:
            assert all(p.grad is None and not p.requires_grad for p in enc.parameters())
    assert set(info) >= {"loss", "action_mse"}


def test_cached_features_equal_computed_features():
    policy = tiny_policy().eval()
    batch = tiny_batch(policy)
    feats = policy.geometry_features(batch["images"])
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    a = policy.predict_action_chunk(batch, noise=noise)
    b = policy.predict_action_chunk({**batch, **feats}, noise=noise)
    torch.testing.assert_close(a, b)


def test_geometry_branch_changes_the_actions():
    policy = tiny_policy().eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = tiny_batch(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    a = policy.predict_action_chunk(batch, noise=noise)
    other = {
        **batch,
        "images": {**batch["images"], "left": torch.zeros_like(batch["images"]["left"])},
    }
    assert not torch.allclose(a, policy.predict_action_chunk(other, noise=noise))


def test_select_action_queue():
    policy = tiny_policy().eval()
    batch = tiny_batch(policy, b=2)
    calls = []
    orig = policy.predict_action_chunk

    def counting(b, **kw):
        calls.append(1)
        return orig(b, **kw)

    policy.predict_action_chunk = counting
    assert policy.needs_observation
    torch.manual_seed(0)
    actions = [policy.select_action(batch) for _ in range(2 * policy.cfg.n_action_steps)]
    assert len(calls) == 2 and all(a.shape == (2, policy.cfg.action_dim) for a in actions)
    # the queue hands out the chunk's first n_action_steps actions in order
    torch.manual_seed(0)
    policy.reset()
    chunk = orig(batch)
    torch.testing.assert_close(torch.stack(actions[: policy.cfg.n_action_steps], 1), chunk[:, :2])
    policy.reset()
    assert policy.needs_observation
    with pytest.raises(ValueError, match="observation"):
        policy.select_action(None)


def test_save_load_round_trip(tmp_path):
    policy = tiny_policy().eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.save_pretrained(tmp_path)
    loaded = MultiViewVLAPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config == policy.config
    batch = tiny_batch(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    assert torch.equal(
        policy.predict_action_chunk(batch, noise=noise),
        loaded.predict_action_chunk(batch, noise=noise),
    )


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="geometry"):
        PolicyConfig(geometry="depth")
    with pytest.raises(ValueError, match="view_source"):
        PolicyConfig(view_source="diffusion")
    with pytest.raises(ValueError, match="semantic_path"):
        PolicyConfig(semantic_encoder="qwen_vl")
    with pytest.raises(ValueError, match="n_action_steps"):
        PolicyConfig(horizon=4, n_action_steps=8)
    with pytest.raises(ValueError, match="patch_size"):
        PolicyConfig(image_size=40, patch_size=16)
    with pytest.raises(ValueError, match="unknown PolicyConfig"):
        PolicyConfig.from_dict({"horizn": 3})


def test_mismatched_dims_raise_naming_the_tensor():
    policy = tiny_policy()
    batch = tiny_batch(policy)
    with pytest.raises(ValueError, match="actions"):
        policy({**batch, "actions": batch["actions"][..., :3]})
    with pytest.raises(ValueError, match="state"):
        policy({**batch, "proprio": batch["proprio"][:, :2]})
    with pytest.raises(ValueError, match="wrist"):
        policy({**batch, "images": {"main": batch["images"]["main"]}})
    with pytest.raises(ValueError, match="images"):
        small = {k: v[..., :16, :16] for k, v in batch["images"].items()}
        policy({**batch, "images": small})
    assert TINY["horizon"] == policy.cfg.horizon


def test_learned_view_source_uses_only_the_main_view():
    policy = tiny_policy(view_source="learned", synthesizer={"width": 8, "dim": 16, "depth": 1})
    assert policy.synthesizer is not None and not any(
        p.requires_grad for p in policy.synthesizer.parameters()
    )
    policy.eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = tiny_batch(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    a = policy.predict_action_chunk(batch, noise=noise)
    no_side = {
        **batch,
        "images": {k: v for k, v in batch["images"].items() if k in ("main", "wrist")},
    }
    torch.testing.assert_close(policy.predict_action_chunk(no_side, noise=noise), a)
    other_main = {**batch, "images": {**batch["images"], "main": 255 - batch["images"]["main"]}}
    assert not torch.allclose(policy.predict_action_chunk(other_main, noise=noise), a)
