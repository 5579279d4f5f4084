"""AMLHead and the DiT: training, sampling, caching, checkpoints, errors."""

import numpy as np
import pytest
import torch
import torch.utils._device

from aml import AMLHead
from aml.dit import DiT
from aml.sampling import MAX_NUM_STEPS
from geometry.layers import MultiHeadAttention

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


def test_cached_context_kv_equals_uncached():
    head = _trained_head()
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
    ctx, _, state, mask = _batch()
    noise = torch.randn(B, H, D)
    fused = head.predict_action(ctx, state=state, context_mask=mask, noise=noise)
    attns = [m for m in head.modules() if isinstance(m, MultiHeadAttention)]
    assert len(attns) == 2 * len(head.model.blocks)  # self- and cross-attention per block
    for m in attns:
        m.fused_attn = False  # the plain-math reference path
    reference = head.predict_action(ctx, state=state, context_mask=mask, noise=noise)
    torch.testing.assert_close(fused, reference, atol=1e-5, rtol=1e-5)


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


def test_save_load_round_trip(tmp_path):
    head = _trained_head(prediction="velocity", num_inference_steps=np.int64(3))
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
    for t_eps in (1.5, 1.0, 0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="t_eps"):
            AMLHead(D, H, C, t_eps=t_eps)
    with pytest.raises(ValueError, match="state_dim"):
        AMLHead(D, H, C, state_dim=-1)
    for steps in (0, -3):
        with pytest.raises(ValueError, match="num_inference_steps"):
            AMLHead(D, H, C, num_inference_steps=steps)
    with pytest.raises(TypeError, match="num_inference_steps"):
        AMLHead(D, H, C, num_inference_steps=2.5)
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


def test_integral_step_counts_of_any_type_are_accepted():
    head = _head(num_inference_steps=np.int64(3)).eval()
    assert head.num_inference_steps == 3 and type(head.num_inference_steps) is int
    ctx, _, state, _ = _batch()
    calls = []
    forward = head.model.forward
    head.model.forward = lambda *a, **kw: calls.append(1) or forward(*a, **kw)
    head.predict_action(ctx, state=state)
    head.predict_action(ctx, state=state, num_steps=np.int32(2))
    assert len(calls) == 3 + 2


# ----------------------------------------------------------------------------- poisoned inputs


def _masked_actions(kind):
    g = torch.Generator().manual_seed(1)
    full = {"steps": (B, H), "dims": (B, D), "entries": (B, H, D)}[kind]
    m = torch.rand(full, generator=g) > 0.4
    m.view(-1)[0] = True
    return m


def _loss_and_grads(head, *args, **kw):
    head.zero_grad()
    out = head(*args, **kw)
    out.loss.backward()
    return out.loss.detach(), [p.grad.clone() for p in head.parameters() if p.grad is not None]


@pytest.mark.parametrize("kind", ["steps", "dims", "entries"])
@pytest.mark.parametrize("prediction", ["action", "velocity", "noise"])
def test_nan_in_masked_actions_reaches_neither_loss_nor_gradient(kind, prediction):
    head = _trained_head(prediction=prediction).train()
    ctx, actions, state, cmask = _batch()
    mask = _masked_actions(kind)
    full = mask if kind == "entries" else (mask[:, :, None] if kind == "steps" else mask[:, None])
    full = full.expand(B, H, D)
    kw = dict(state=state, context_mask=cmask, action_mask=mask, noise=torch.randn(B, H, D))
    kw["t"] = torch.tensor([0.1, 0.5, 0.9])
    poisoned, other = actions.clone(), actions.clone()
    poisoned[~full] = float("nan")
    other[~full] = 7.0
    loss, grads = _loss_and_grads(head, ctx, poisoned, **kw)
    ref_loss, ref_grads = _loss_and_grads(head, ctx, other, **kw)
    assert torch.isfinite(loss) and all(torch.isfinite(g).all() for g in grads)
    assert torch.equal(loss, ref_loss)
    for g, r in zip(grads, ref_grads):
        assert torch.equal(g, r)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("where", ["actions", "context", "state", "noise"])
def test_a_non_finite_valid_input_is_refused_with_its_name_and_index(where, value):
    head = _head()
    ctx, actions, state, cmask = _batch()
    inputs = dict(
        actions=actions.clone(),
        context=ctx.clone(),
        state=state.clone(),
        noise=torch.randn(B, H, D),
    )
    index = {"state": (1, 2), "context": (1, 0, 3)}.get(where, (1, 2, 3))
    assert where != "context" or cmask[1, 0]  # a valid token
    inputs[where][index] = value
    kind = "NaN" if value != value else "inf"
    kw = dict(state=inputs["state"], noise=inputs["noise"], context_mask=cmask)
    with pytest.raises(ValueError) as err:
        head(inputs["context"], inputs["actions"], **kw)
    text = str(err.value)
    assert f"{where} has 1 non-finite entries of {inputs[where].numel()}" in text
    assert ("(1 NaN, 0 inf)" if kind == "NaN" else "(0 NaN, 1 inf)") in text
    assert f"first at index {index}" in text and text.count("non-finite") == 1
    if where == "actions":
        return
    with pytest.raises(ValueError, match=f"{where} has 1 non-finite"):
        head.predict_action(inputs["context"], **kw)


def test_non_finite_context_without_a_mask_is_refused():
    head = _head()
    ctx, _, state, _ = _batch()
    ctx[0, -1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"context has 1 non-finite .* index \(0, \d+, 0\)"):
        head.predict_action(ctx, state=state)


@pytest.mark.parametrize("steps", [MAX_NUM_STEPS + 1, 10**12])
def test_a_step_count_past_the_bound_is_refused_before_any_allocation(steps):
    head = _head()
    ctx, _, state, cmask = _batch()
    with pytest.raises(
        ValueError, match=rf"num_steps must be an integer in \[1, {MAX_NUM_STEPS}\]"
    ):
        head.predict_action(ctx, state=state, context_mask=cmask, num_steps=steps)
    with pytest.raises(ValueError, match="num_inference_steps"):
        AMLHead(D, H, C, num_inference_steps=steps)


def test_every_non_finite_input_is_named_in_one_error():
    head = _head()
    ctx, actions, state, cmask = _batch()
    actions[0, 0, 0], state[2, 1] = float("nan"), float("inf")
    with pytest.raises(ValueError, match=r"actions has 1 .*; state has 1 "):
        head(ctx, actions, state=state, context_mask=cmask)


def test_nan_in_masked_context_tokens_reaches_nothing():
    head = _trained_head().train()
    ctx, actions, state, mask = _batch()
    kw = dict(state=state, context_mask=mask, noise=torch.randn(B, H, D), t=torch.rand(B))
    poisoned, other = ctx.clone(), ctx.clone()
    poisoned[~mask] = float("nan")
    other[~mask] = -3.0
    poisoned.requires_grad_(True)
    loss, grads = _loss_and_grads(head, poisoned, actions, **kw)
    ref_loss, ref_grads = _loss_and_grads(head, other, actions, **kw)
    assert torch.isfinite(loss) and torch.equal(loss, ref_loss)
    for g, r in zip(grads, ref_grads):
        assert torch.isfinite(g).all()
        torch.testing.assert_close(g, r, rtol=1e-6, atol=1e-7)
    # an upstream module that produced the tokens gets finite gradients, zero under the mask
    assert torch.isfinite(poisoned.grad).all() and torch.all(poisoned.grad[~mask] == 0)
    noise = torch.randn(B, H, D)
    head.eval()
    out = head.predict_action(poisoned.detach(), state=state, context_mask=mask, noise=noise)
    ref = head.predict_action(other, state=state, context_mask=mask, noise=noise)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("bad", "shown"), [(1.5, "1.5"), (-0.2, "-0.2"), (float("nan"), "nan")])
def test_t_outside_the_unit_interval_is_refused(bad, shown):
    head = _head()
    ctx, actions, state, _ = _batch()
    with pytest.raises(ValueError, match=rf"t must lie in \[0, 1\].*{shown}"):
        head(ctx, actions, state=state, t=torch.tensor([0.3, bad, 0.5]))


# ----------------------------------------------------------------------------- dtypes


def test_dtype_errors_name_the_tensor_and_both_dtypes():
    head = _head()
    ctx, actions, state, _ = _batch()
    long = torch.int64
    cases = [
        ("context", "int64", lambda: head(ctx.to(long), actions, state=state)),
        ("context", "float64", lambda: head(ctx.double(), actions, state=state)),
        ("state", "int64", lambda: head(ctx, actions, state=state.to(long))),
        ("state", "float64", lambda: head(ctx, actions, state=state.double())),
        ("actions", "int64", lambda: head(ctx, actions.to(long), state=state)),
        ("noise", "int64", lambda: head(ctx, actions, state=state, noise=actions.to(long))),
        ("t", "int64", lambda: head(ctx, actions, state=state, t=torch.zeros(B, dtype=long))),
        ("context", "float64", lambda: head.predict_action(ctx.double(), state=state)),
        ("state", "int64", lambda: head.predict_action(ctx, state=state.to(long))),
        ("noise", "int64", lambda: head.predict_action(ctx, state=state, noise=actions.to(long))),
    ]
    for name, dtype, call in cases:
        with pytest.raises(TypeError, match=rf"{name} .*torch\.{dtype}.*torch\.float32"):
            call()
    bf16 = _head().to(torch.bfloat16)
    with pytest.raises(TypeError, match=r"context .*torch\.float32.*torch\.bfloat16"):
        bf16(ctx, actions, state=state.bfloat16())
    with pytest.raises(TypeError, match=r"state .*torch\.float32.*torch\.bfloat16"):
        bf16.predict_action(ctx.bfloat16(), state=state)


@pytest.mark.parametrize(
    ("head_dtype", "input_dtype"), [("float32", "bfloat16"), ("bfloat16", "float32")]
)
def test_autocast_accepts_mixed_dtypes(head_dtype, input_dtype):
    head = _trained_head().to(getattr(torch, head_dtype))
    ctx, actions, state, mask = _batch()
    ctx, state = ctx.to(getattr(torch, input_dtype)), state.to(getattr(torch, input_dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = head(ctx, actions, state=state, context_mask=mask)
        sample = head.predict_action(ctx, state=state, context_mask=mask)
    assert out.loss.dtype == torch.float32 and torch.isfinite(out.loss)
    assert sample.dtype == torch.float32 and torch.isfinite(sample).all()


# ----------------------------------------------------------------------------- devices


def _strict_generator_devices(monkeypatch):
    """Make CPU random draws refuse a generator of another device, as CUDA's do."""
    # `with torch.device(...)` caches the set of factory functions on first use; build it from
    # the real functions before they are patched, or later device contexts miss torch.randn.
    torch.utils._device._device_constructors()
    for name in ("randn", "rand"):
        original = getattr(torch, name)

        def strict(*size, generator=None, device=None, _original=original, **kw):
            want = torch.device(device if device is not None else "cpu")
            if generator is not None and want.type != generator.device.type:
                raise RuntimeError(f"a {generator.device} generator cannot draw on {want}")
            return _original(*size, generator=generator, device=device, **kw)

        monkeypatch.setattr(torch, name, strict)


def test_a_cpu_generator_draws_for_tensors_on_another_device(monkeypatch):
    _strict_generator_devices(monkeypatch)
    head = _head().to("meta")
    ctx, actions, state = (torch.randn(*s, device="meta") for s in ((B, L, C), (B, H, D), (B, Q)))
    out = head(ctx, actions, state=state, generator=torch.Generator().manual_seed(0))
    assert out.loss.device.type == "meta" and out.noise.device.type == "meta"
    assert out.t.device.type == "meta"
    sample = head.predict_action(ctx, state=state, generator=torch.Generator().manual_seed(0))
    assert sample.device.type == "meta" and sample.shape == (B, H, D)


def test_the_draws_of_a_cpu_generator_do_not_depend_on_the_device():
    head = _head()
    ctx, actions, state, _ = _batch()
    out = head(ctx, actions, state=state, generator=torch.Generator().manual_seed(4))
    g = torch.Generator().manual_seed(4)
    torch.testing.assert_close(out.noise, torch.randn(B, H, D, generator=g), rtol=0, atol=0)
    torch.testing.assert_close(out.t, head.time_sampler(B, generator=g), rtol=0, atol=0)


def test_inputs_on_another_device_than_the_context_are_named():
    head, ctx = _head().to("meta"), torch.randn(B, L, C, device="meta")
    actions, state = torch.randn(B, H, D), torch.randn(B, Q)
    with pytest.raises(ValueError, match=r"actions .*cpu.*meta"):
        head(ctx, actions, state=state.to("meta"))
    with pytest.raises(ValueError, match=r"state .*cpu.*meta"):
        head.predict_action(ctx, state=state)
