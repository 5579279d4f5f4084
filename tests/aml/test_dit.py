"""The DiT's per-chunk caches (modulations of every step, sinusoid frequencies) and bf16 weights."""

import math

import pytest
import torch

from aml import AMLHead
from aml.dit import timestep_sinusoid
from aml.sampling import euler_sample, time_grid

B, L, C, H, D, Q = 3, 5, 16, 6, 4, 5


def _head(**kw):
    torch.manual_seed(0)
    cfg = dict(state_dim=Q, hidden_dim=32, depth=2, num_heads=4) | kw
    head = AMLHead(D, H, C, **cfg)
    # move every zero-initialised modulation off zero, or the time would not matter at all
    with torch.no_grad():
        for p in head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return head.eval()


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randn(B, L, C, generator=g)
    state = torch.randn(B, Q, generator=g)
    noise = torch.randn(B, H, D, generator=g)
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[1, 3:] = False
    return ctx, state, noise, mask


def _rel(a, b):
    return ((a - b).abs().max() / b.abs().max()).item()


@pytest.mark.parametrize("num_steps", [1, 3, 4])
def test_predict_action_with_every_steps_modulation_ahead_equals_the_stepwise_loop(num_steps):
    head = _head()
    ctx, state, noise, mask = _inputs()
    fast = head.predict_action(
        ctx, state=state, context_mask=mask, noise=noise, num_steps=num_steps
    )

    # the reference: the DiT modulates from t (and projects the context) inside every step
    def stepwise(x, t):
        return head.model(x, t, context=ctx, context_mask=mask, state=state)

    with torch.no_grad():
        ref = euler_sample(stepwise, noise, num_steps)
    assert _rel(fast, ref) <= 1e-6


def test_modulation_rows_of_one_step_are_that_steps_times():
    model = _head().model
    grid = time_grid(4)[:-1]
    every = model.modulate(grid.repeat_interleave(B))
    with torch.no_grad():
        for k, t in enumerate(grid):
            one = model.modulate(t.repeat(B))
            rows = every.select(k * B, (k + 1) * B)
            for got, want in zip([*rows.blocks, rows.final], [*one.blocks, one.final]):
                assert _rel(got, want) <= 1e-6
    # the steps differ, so a wrong row choice would show
    assert not torch.allclose(every.select(0, B).final, every.select(B, 2 * B).final)


def test_a_modulation_of_another_batch_size_is_refused():
    model = _head().model
    ctx, state, noise, _ = _inputs()
    t = torch.full((B,), 0.25)
    with pytest.raises(ValueError, match="modulation batch size 2"):
        model(noise, t, context=ctx, state=state, modulation=model.modulate(t[:2]))


@pytest.mark.parametrize("dim", [8, 9, 256])
def test_sinusoid_matches_its_closed_form(dim):
    t = torch.tensor([0.0, 0.3, 0.999])
    half = dim // 2
    i = torch.arange(half, dtype=torch.float64)
    args = 1000.0 * t.double()[:, None] * torch.exp(-math.log(10_000.0) * i / half)[None]
    want = torch.cat([args.cos(), args.sin()], dim=-1)
    got = timestep_sinusoid(t, dim)
    assert got.shape == (3, dim) and got.dtype == torch.float32
    torch.testing.assert_close(got[:, : 2 * half].double(), want, atol=2e-4, rtol=0)
    if dim % 2:
        assert (got[:, -1] == 0).all()
    # another size gets its own frequencies (the cache is keyed by size)
    assert not torch.allclose(timestep_sinusoid(t, 8), timestep_sinusoid(t, 10)[:, :8])


def test_sinusoid_frequencies_cached_under_inference_mode_still_train():
    with torch.inference_mode():
        timestep_sinusoid(torch.rand(2), 14)  # the first call of this size caches them
    t = torch.rand(2, requires_grad=True)
    timestep_sinusoid(t, 14).sum().backward()
    assert t.grad is not None and torch.isfinite(t.grad).all()


def test_bf16_weights_run_end_to_end_near_float32():
    """``head.to(torch.bfloat16)``: bf16 inputs, float32 samples, losses and time arithmetic.

    Tolerance: bf16 keeps 8 bits of mantissa (relative step 2^-8 = 0.4%); through two blocks and
    four steps the chunk stays within 5% of the float32 chunk's scale.
    """
    head = _head(hidden_dim=64)
    ctx, state, noise, mask = _inputs()
    ref = head.predict_action(ctx, state=state, context_mask=mask, noise=noise)
    actions = torch.rand(B, H, D, generator=torch.Generator().manual_seed(1)) * 2 - 1
    t = torch.tensor([0.2, 0.5, 0.8])
    ref_loss = head(ctx, actions, state=state, context_mask=mask, noise=noise, t=t).loss
    bf16 = head.to(torch.bfloat16)
    ctx, state = ctx.bfloat16(), state.bfloat16()
    out = bf16.predict_action(ctx, state=state, context_mask=mask, noise=noise)
    assert out.dtype == torch.float32
    assert 0 < _rel(out, ref) <= 0.05
    loss = bf16(ctx, actions, state=state, context_mask=mask, noise=noise, t=t).loss
    assert loss.dtype == torch.float32
    assert abs(loss.item() - ref_loss.item()) <= 0.05 * ref_loss.item()
    loss.backward()
    assert all(p.grad is not None and p.grad.dtype == torch.bfloat16 for p in bf16.parameters())


def test_fixed_modulation_equals_modulate_and_is_reused_until_the_weights_change():
    model = _head().model
    times = (0.0, 0.25, 0.5, 0.75, 1.0)
    with torch.no_grad():
        first = model.fixed_modulation(times, "cpu")
        fresh = model.modulate(torch.tensor(times))
        for got, want in zip([*first.blocks, first.final], [*fresh.blocks, fresh.final]):
            assert torch.equal(got, want)
        assert model.fixed_modulation(times, "cpu") is first  # computed once
        assert model.fixed_modulation(times[:2], "cpu") is not first  # other times: own entry
    # an optimizer step on a time weight changes its version: the next call recomputes
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    model.blocks[0].modulation[1].weight.grad = torch.ones_like(
        model.blocks[0].modulation[1].weight
    )
    opt.step()
    with torch.no_grad():
        after = model.fixed_modulation(times, "cpu")
        assert after is not first and not torch.equal(after.blocks[0], first.blocks[0])
        assert torch.equal(after.blocks[0], model.modulate(torch.tensor(times)).blocks[0])
        # so does loading other weights, in place
        other = _head().model
        with torch.no_grad():
            other.final_modulation[1].bias.add_(1.0)
        model.load_state_dict(other.state_dict())
        loaded = model.fixed_modulation(times, "cpu")
        assert torch.equal(loaded.final, other.modulate(torch.tensor(times)).final)
    # with gradients on (training through a sampler) nothing is cached
    grad_on = model.fixed_modulation(times, "cpu")
    assert grad_on.final.requires_grad and grad_on is not model.fixed_modulation(times, "cpu")


def test_a_batch_shared_modulation_equals_the_same_rows_per_sample():
    # one row shared by the batch runs the fused norm-affine path; the same row repeated per
    # sample runs the per-sample path: the same maths
    model = _head().model
    ctx, state, noise, mask = _inputs()
    t = torch.full((B,), 0.5)
    with torch.no_grad():
        cache = model.encode_context(ctx, mask)
        one = model.modulate(t[:1])
        rows = model.modulate(t)
        shared = model(noise, t, cache=cache, state=state, modulation=one)
        per_sample = model(noise, t, cache=cache, state=state, modulation=rows)
        inside = model(noise, t, cache=cache, state=state)
    assert _rel(shared, per_sample) <= 1e-6 and torch.equal(per_sample, inside)
    # and so under a clean prefix (per-token modulations from a shared row)
    clean = torch.zeros(B, H, dtype=torch.bool)
    clean[:, :2] = True
    with torch.no_grad():
        ones = model.modulate(torch.ones(1))
        a = model(noise, t, cache=cache, state=state, modulation=one, clean=clean,
                  clean_modulation=ones)  # fmt: skip
        b = model(noise, t, cache=cache, state=state, clean=clean)
    assert _rel(a, b) <= 1e-6


def test_modulations_cached_under_inference_mode_serve_a_later_guided_call():
    # the guided sampler runs autograd through the step modulations; a cache filled by an
    # earlier call under inference mode must not hand it inference tensors
    head = _head()
    ctx, state, noise, _ = _inputs()
    with torch.inference_mode():
        plain = head.predict_action(ctx, state=state, noise=noise)
    prefix = plain[:, :4]
    guided = head.predict_action(
        ctx, state=state, noise=noise, prefix=prefix, delay=2, realtime="guided"
    )
    assert torch.equal(guided[:, :2], prefix[:, :2])
    assert torch.equal(head.predict_action(ctx, state=state, noise=noise), plain)
