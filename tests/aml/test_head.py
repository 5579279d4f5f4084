"""AMLHead and the DiT: training, sampling, caching, checkpoints, errors."""

import pytest
import torch

from aml import PRESETS, AMLHead
from aml.dit import DiT

B, L, C, H, D, Q = 3, 5, 16, 6, 4, 5


def _head(**kw):
    torch.manual_seed(0)
    cfg = dict(state_dim=Q, hidden_dim=32, depth=2, num_heads=4)
    cfg.update(kw)
    return AMLHead(D, H, C, **cfg)


def _batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randn(B, L, C, generator=g)
    actions = torch.rand(B, H, D, generator=g) * 2 - 1
    state = torch.randn(B, Q, generator=g)
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[1, 3:] = False
    return ctx, actions, state, mask


@pytest.mark.parametrize("prediction", ["action", "velocity", "noise"])
def test_overfits_one_batch(prediction):
    head = _head(prediction=prediction, hidden_dim=64)
    ctx, actions, state, mask = _batch()
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)
    # fixed noise and times make the objective deterministic, so its fall is measurable
    noise = torch.randn(B, H, D, generator=g)
    t = torch.tensor([0.2, 0.5, 0.8])
    first = head(ctx, actions, state=state, context_mask=mask, noise=noise, t=t).loss.item()
    for _ in range(250):
        out = head(ctx, actions, state=state, context_mask=mask, noise=noise, t=t)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    assert out.loss.item() < first / 10, (first, out.loss.item())


def test_predict_action_shape_steps_and_determinism():
    head = _head().eval()
    ctx, _, state, mask = _batch()
    calls = []
    forward = head.model.forward

    def counting(*args, **kw):
        calls.append(1)
        return forward(*args, **kw)

    head.model.forward = counting
    noise = torch.randn(B, H, D)
    for n in (1, 2, 4, 10):
        calls.clear()
        out = head.predict_action(ctx, state=state, context_mask=mask, num_steps=n, noise=noise)
        assert out.shape == (B, H, D)
        assert len(calls) == n
    calls.clear()
    head.predict_action(ctx, state=state, context_mask=mask)
    assert len(calls) == head.num_inference_steps == 4
    a1 = head.predict_action(ctx, state=state, noise=noise)
    a2 = head.predict_action(ctx, state=state, noise=noise.clone())
    assert torch.equal(a1, a2)
    g1 = head.predict_action(ctx, state=state, generator=torch.Generator().manual_seed(3))
    g2 = head.predict_action(ctx, state=state, generator=torch.Generator().manual_seed(3))
    assert torch.equal(g1, g2)


def _trained_head(**kw):
    head = _head(**kw)
    # give every zero-initialised modulation and the output layer some weight so the check
    # below is not trivially true
    with torch.no_grad():
        for p in head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return head.eval()


@pytest.mark.parametrize("cross_attention", ["every", "interleave"])
def test_cached_context_kv_equals_uncached(cross_attention):
    head = _trained_head(cross_attention=cross_attention)
    ctx, _, state, mask = _batch()
    noise = torch.randn(B, H, D)
    cached = head.predict_action(ctx, state=state, context_mask=mask, noise=noise)

    # the same Euler loop, but the DiT re-projects the context at every step
    from aml.sampling import euler_sample

    def uncached(x, t):
        return head.model(x, t, context=ctx, context_mask=mask, state=state)

    ref = euler_sample(uncached, noise, head.num_inference_steps)
    torch.testing.assert_close(cached, ref, atol=1e-5, rtol=1e-5)


def test_masked_context_tokens_do_not_matter():
    head = _trained_head()
    ctx, _, state, mask = _batch()
    noise = torch.randn(B, H, D)
    out = head.predict_action(ctx, state=state, context_mask=mask, noise=noise)
    ctx2 = ctx.clone()
    ctx2[~mask] = 100.0
    out2 = head.predict_action(ctx2, state=state, context_mask=mask, noise=noise)
    torch.testing.assert_close(out, out2, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out, head.predict_action(ctx2, state=state, noise=noise))


def test_fused_attention_equals_reference():
    head = _trained_head()
    ref = AMLHead(**{**head.config, "fused_attn": False})
    ref.load_state_dict(head.state_dict())
    ctx, _, state, mask = _batch()
    noise = torch.randn(B, H, D)
    torch.testing.assert_close(
        head.predict_action(ctx, state=state, context_mask=mask, noise=noise),
        ref.eval().predict_action(ctx, state=state, context_mask=mask, noise=noise),
        atol=1e-5,
        rtol=1e-5,
    )


def test_batch_elements_are_independent():
    head = _trained_head()
    ctx, _, state, mask = _batch()
    noise = torch.randn(B, H, D)
    full = head.predict_action(ctx, state=state, context_mask=mask, noise=noise)
    for i in range(B):
        one = head.predict_action(
            ctx[i : i + 1],
            state=state[i : i + 1],
            context_mask=mask[i : i + 1],
            noise=noise[i : i + 1],
        )
        torch.testing.assert_close(one, full[i : i + 1], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kw", [{}, {"adaln": "scale_shift", "cross_attention": "interleave"}])
def test_save_load_round_trip(tmp_path, kw):
    head = _trained_head(prediction="velocity", **kw)
    head.save_pretrained(tmp_path / "ckpt")
    loaded = AMLHead.from_pretrained(tmp_path / "ckpt").eval()
    assert loaded.config == head.config
    assert loaded.time_sampler == head.time_sampler
    ctx, actions, state, mask = _batch()
    noise = torch.randn(B, H, D)
    assert torch.equal(
        head.predict_action(ctx, state=state, noise=noise),
        loaded.predict_action(ctx, state=state, noise=noise),
    )
    t = torch.full((B,), 0.3)
    assert torch.equal(
        head(ctx, actions, state=state, noise=noise, t=t).loss,
        loaded(ctx, actions, state=state, noise=noise, t=t).loss,
    )


def test_torn_checkpoint_is_detected(tmp_path):
    head = _head()
    head.save_pretrained(tmp_path)
    other = _head(hidden_dim=32)
    with torch.no_grad():
        next(other.parameters()).add_(1.0)
    from safetensors.torch import save_model

    save_model(other, str(tmp_path / "model.safetensors"))
    with pytest.raises(ValueError, match="does not match"):
        AMLHead.from_pretrained(tmp_path)


def test_action_mask_excludes_padded_steps_from_the_loss():
    head = _trained_head()
    ctx, actions, state, _ = _batch()
    pad = torch.zeros(B, H, dtype=torch.bool)
    pad[:, -2:] = True  # LeRobot's action_is_pad
    noise, t = torch.randn(B, H, D), torch.full((B,), 0.4)
    out = head(ctx, actions, state=state, action_mask=~pad, noise=noise, t=t)
    w = 1 / (1 - 0.4) ** 2
    expected = (w * (out.pred_action - actions) ** 2)[~pad].mean()
    torch.testing.assert_close(out.loss, expected, rtol=1e-5, atol=1e-6)
    (grad,) = torch.autograd.grad(out.loss, out.pred)
    assert torch.all(grad[pad] == 0) and torch.any(grad[~pad] != 0)


def test_wrong_shapes_raise_naming_the_argument():
    head = _head()
    ctx, actions, state, mask = _batch()
    cases = [
        ("context", lambda: head(ctx[..., :-1], actions, state=state)),
        ("actions", lambda: head(ctx, actions[:, :-1], state=state)),
        ("actions", lambda: head(ctx, actions[:2], state=state)),
        ("state", lambda: head(ctx, actions, state=state[:, :-1])),
        ("state", lambda: head(ctx, actions)),
        ("context_mask", lambda: head(ctx, actions, state=state, context_mask=mask[:, :-1])),
        ("noise", lambda: head(ctx, actions, state=state, noise=torch.randn(B, H, D + 1))),
        ("t", lambda: head(ctx, actions, state=state, t=torch.rand(B + 1))),
        (
            "action_mask",
            lambda: head(ctx, actions, state=state, action_mask=torch.ones(B, 9, dtype=torch.bool)),
        ),
        ("noise", lambda: head.predict_action(ctx, state=state, noise=torch.randn(B, H + 1, D))),
        ("num_steps", lambda: head.predict_action(ctx, state=state, num_steps=0)),
    ]
    for name, call in cases:
        with pytest.raises(ValueError, match=name):
            call()


def test_bad_config_raises():
    with pytest.raises(ValueError, match="prediction"):
        AMLHead(D, H, C, prediction="x0")
    with pytest.raises(ValueError, match="adaln"):
        AMLHead(D, H, C, adaln="film")
    with pytest.raises(ValueError, match="cross_attention"):
        AMLHead(D, H, C, cross_attention="sometimes")
    with pytest.raises(ValueError, match="num_heads"):
        AMLHead(D, H, C, hidden_dim=30, num_heads=4)
    with pytest.raises(ValueError, match="preset"):
        AMLHead.from_preset("huge", action_dim=D, horizon=H, context_dim=C)


def test_paper_preset_parameter_count():
    # built on the meta device: no memory, exact count
    with torch.device("meta"):
        head = AMLHead.from_preset(
            "paper", action_dim=32, horizon=16, context_dim=2048, state_dim=64
        )
    n = head.num_parameters()
    assert len(head.model.blocks) == 16
    assert 0.15e9 < n < 0.17e9, n
    assert set(PRESETS) == {"paper", "small"}


def test_dit_blocks_start_as_identity_and_time_conditions_output():
    torch.manual_seed(0)
    dit = DiT(D, H, C, state_dim=Q, hidden_dim=32, depth=2, num_heads=4)
    ctx, actions, state, mask = _batch()
    # AdaLN-Zero: zero gates and zero output layer give an exact zero prediction at init
    out = dit(actions, torch.rand(B), context=ctx, state=state)
    assert torch.equal(out, torch.zeros_like(out))
    with torch.no_grad():
        for p in dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    o1 = dit(actions, torch.full((B,), 0.1), context=ctx, state=state)
    o2 = dit(actions, torch.full((B,), 0.9), context=ctx, state=state)
    assert not torch.allclose(o1, o2)


def test_bf16_autocast_training_step_is_finite_and_loss_float32():
    head = _head()
    ctx, actions, state, mask = _batch()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = head(ctx, actions, state=state, context_mask=mask)
    assert out.loss.dtype == torch.float32 and torch.isfinite(out.loss)
    out.loss.backward()
