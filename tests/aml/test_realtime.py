"""Real-time chunking: the two samplers, the head's training-time prefix and its checks.

Properties: without guidance or delay both samplers are the plain Euler sampler bit for bit; the
frozen actions are exactly the given ones; the guidance term is minus the gradient of the
weighted prefix error (finite differences); a clean prefix reaches neither the noisy input nor
the loss; and on a task where only the previous chunk tells the continuation, both modes join
it far better than the plain sampler.
"""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from aml import AMLHead
from aml.dit import DiT
from aml.flow import to_action
from aml.sampling import (
    euler_sample,
    guidance_term,
    guided_euler_sample,
    prefix_euler_sample,
    prefix_weights,
)


def _net(seed=0, state_dim=2, horizon=6, action_dim=3):
    torch.manual_seed(seed)
    m = DiT(action_dim, horizon, 8, state_dim=state_dim, hidden_dim=32, depth=2, num_heads=4)
    for p in m.parameters():  # break the zero initialisation: a network that uses t and x
        torch.nn.init.normal_(p, std=0.2)
    return m


def _denoiser(net, context, state=None):
    return lambda x, t: net(x, t, context=context, state=state)


@given(st.integers(1, 16), st.data())
def test_prefix_weights_shape_of_the_soft_mask(horizon, data):
    p = data.draw(st.integers(0, horizon))
    d = data.draw(st.integers(0, p))
    w = prefix_weights(horizon, p, d)
    assert w.shape == (horizon,)
    assert torch.equal(w[:d], torch.ones(d))
    assert torch.equal(w[p:], torch.zeros(horizon - p))
    overlap = w[d:p]
    assert torch.all((overlap > 0) & (overlap < 1))
    assert torch.all(overlap[1:] < overlap[:-1])  # decays away from the frozen actions
    if p > d:  # exact value at the first free position: c = (p - d) / (p - d + 1)
        c = (p - d) / (p - d + 1)
        assert math.isclose(float(w[d]), c * math.expm1(c) / math.expm1(1), rel_tol=1e-6)


def test_prefix_weights_refuse_inconsistent_lengths():
    with pytest.raises(ValueError, match="delay <= prefix length <= horizon"):
        prefix_weights(8, 3, 4)
    with pytest.raises(ValueError, match="delay <= prefix length <= horizon"):
        prefix_weights(8, 9, 0)


@pytest.mark.parametrize("num_steps", [1, 4])
@pytest.mark.parametrize("prediction", ["action", "velocity"])
def test_without_guidance_or_delay_both_samplers_are_the_plain_one(num_steps, prediction):
    net = _net()
    ctx, state = torch.randn(2, 5, 8), torch.randn(2, 2)
    fn = _denoiser(net, ctx, state)
    noise = torch.randn(2, 6, 3)
    with torch.no_grad():
        plain = euler_sample(fn, noise, num_steps, prediction=prediction)
    prefix = torch.randn(2, 4, 3)
    kw = {"prediction": prediction}
    no_weight = guided_euler_sample(
        fn, noise, num_steps, prefix=prefix[:, :0], delay=0, **kw
    )  # prefix of length 0: every weight is 0
    no_clip = guided_euler_sample(
        fn, noise, num_steps, prefix=prefix, delay=0, max_guidance=0, **kw
    )
    zero = guided_euler_sample(
        fn, noise, num_steps, prefix=prefix, delay=0, weights=torch.zeros(6), **kw
    )
    with torch.no_grad():
        cond = prefix_euler_sample(fn, noise, num_steps, prefix=prefix, delay=0, **kw)
    for out in (no_weight, no_clip, zero, cond):
        assert torch.equal(out, plain)


@given(st.integers(0, 4), st.integers(1, 5), st.integers(0, 10_000))
@settings(max_examples=20, deadline=None)
def test_frozen_actions_are_exactly_the_given_ones(delay, num_steps, seed):
    net = _net(seed % 7)
    g = torch.Generator().manual_seed(seed)
    ctx, state = torch.randn(2, 5, 8, generator=g), torch.randn(2, 2, generator=g)
    noise, prefix = torch.randn(2, 6, 3, generator=g), torch.randn(2, 4, 3, generator=g)
    fn = _denoiser(net, ctx, state)
    guided = guided_euler_sample(fn, noise, num_steps, prefix=prefix, delay=delay)
    with torch.no_grad():
        cond = prefix_euler_sample(fn, noise, num_steps, prefix=prefix, delay=delay)
    for out in (guided, cond):
        assert torch.equal(out[:, :delay], prefix[:, :delay])
        assert torch.isfinite(out).all()


def test_prefix_sampler_feeds_the_prefix_at_every_step():
    prefix, seen = torch.randn(1, 3, 2), []

    def fn(x, t):
        seen.append(x[:, :2].clone())
        return torch.zeros_like(x)

    prefix_euler_sample(fn, torch.randn(1, 5, 2), 4, prefix=prefix, delay=2)
    assert len(seen) == 4 and all(torch.equal(s, prefix[:, :2]) for s in seen)


@pytest.mark.parametrize("prediction", ["action", "velocity", "noise"])
@pytest.mark.parametrize("t", [0.0, 0.3, 0.8])
def test_guidance_term_is_minus_the_gradient_of_the_weighted_error(prediction, t):
    net = _net(3).double()
    ctx, state = torch.randn(1, 5, 8).double(), torch.randn(1, 2).double()
    fn = _denoiser(net, ctx, state)
    x, target = torch.randn(1, 6, 3).double(), torch.randn(1, 6, 3).double()
    w = prefix_weights(6, 4, 1).double()[None, :, None]
    tb = torch.full((1,), t, dtype=torch.float64)

    def loss(xx):
        pred = fn(xx, tb.float().double())
        a = to_action(pred, xx, tb, prediction, 0.05 if prediction == "noise" else None)
        return 0.5 * (w * (target - a).square()).sum()

    _, g = guidance_term(fn, x, t, target, w, prediction=prediction, dtype=torch.float64)
    eps, fd = 1e-6, torch.zeros_like(x)
    for idx in range(x.numel()):
        e = torch.zeros(x.numel(), dtype=torch.float64)
        e[idx] = eps
        e = e.view_as(x)
        fd.view(-1)[idx] = -(loss(x + e) - loss(x - e)) / (2 * eps)
    torch.testing.assert_close(g.double(), fd, rtol=1e-4, atol=1e-6)


def test_sampler_prefix_errors_name_the_argument():
    fn = lambda x, t: x
    noise = torch.randn(2, 6, 3)
    with pytest.raises(ValueError, match=r"prefix must be \[B=2, P <= 6, D=3\]"):
        guided_euler_sample(fn, noise, 2, prefix=torch.randn(2, 7, 3), delay=0)
    with pytest.raises(ValueError, match="delay must be in \\[0, prefix length 3\\]"):
        prefix_euler_sample(fn, noise, 2, prefix=torch.randn(2, 3, 3), delay=4)
    with pytest.raises(ValueError, match="prefix holds inf or NaN"):
        prefix_euler_sample(fn, noise, 2, prefix=torch.full((2, 3, 3), math.nan), delay=1)
    with pytest.raises(ValueError, match="weights must be"):
        guided_euler_sample(
            fn, noise, 2, prefix=torch.randn(2, 3, 3), delay=1, weights=torch.ones(5)
        )


# ---------------------------------------------------------------------- the DiT's clean tokens


def test_dit_clean_tokens_are_modulated_at_time_one():
    net = _net(1, state_dim=0)
    x, ctx, t = torch.randn(2, 6, 3), torch.randn(2, 5, 8), torch.rand(2)
    none_clean = torch.zeros(2, 6, dtype=torch.bool)
    torch.testing.assert_close(net(x, t, context=ctx, clean=none_clean), net(x, t, context=ctx))
    all_clean = torch.ones(2, 6, dtype=torch.bool)
    torch.testing.assert_close(
        net(x, t, context=ctx, clean=all_clean), net(x, torch.ones(2), context=ctx)
    )
    # a mixed mask differs from both
    mixed = torch.arange(6)[None].expand(2, -1) < 2
    out = net(x, t, context=ctx, clean=mixed)
    assert not torch.allclose(out, net(x, t, context=ctx))
    with pytest.raises(TypeError, match="clean must be a bool tensor"):
        net(x, t, context=ctx, clean=mixed.float())


# ---------------------------------------------------------------------- the head


def _head(max_delay=0, **kw):
    torch.manual_seed(0)
    kw = {"hidden_dim": 32, "depth": 2, "num_heads": 4, **kw}
    return AMLHead(1, 8, 4, realtime_max_delay=max_delay, **kw)


def test_training_prefix_reaches_neither_the_noisy_input_nor_the_loss():
    head = _head(3)
    for p in head.parameters():
        torch.nn.init.normal_(p, std=0.2)
    ctx, a = torch.randn(4, 3, 4), torch.randn(4, 8, 1)
    delay, t = torch.tensor([0, 1, 3, 2]), torch.rand(4)
    n1, n2 = torch.randn(4, 8, 1), torch.randn(4, 8, 1)
    # other noise on the clean prefix only: same network input, same loss
    clean = torch.arange(8)[None] < delay[:, None]
    n2 = torch.where(clean[..., None], n2, n1)
    o1 = head(ctx, a, noise=n1, t=t, delay=delay)
    o2 = head(ctx, a, noise=n2, t=t, delay=delay)
    assert torch.equal(o1.loss, o2.loss) and torch.equal(o1.pred, o2.pred)
    # the loss does not look at the prefix positions' outputs
    (grad,) = torch.autograd.grad(o1.loss, o1.pred)
    assert torch.all(grad[clean] == 0) and torch.any(grad[~clean] != 0)


def test_training_prefix_checks_and_draws():
    head = _head(2)
    ctx, a = torch.randn(3, 3, 4), torch.randn(3, 8, 1)
    with pytest.raises(ValueError, match=r"delay must be in \[0, realtime_max_delay 2\]"):
        head(ctx, a, delay=torch.tensor([0, 3, 1]))
    with pytest.raises(TypeError, match="delay must be an integer tensor"):
        head(ctx, a, delay=torch.tensor([0.0, 1.0, 1.0]))
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(head(ctx, a, generator=g1).loss, head(ctx, a, generator=g2).loss)
    with pytest.raises(ValueError, match="trains without real-time chunking"):
        _head(0)(ctx, a, delay=torch.tensor([0, 1, 1]))
    with pytest.raises(ValueError, match=r"realtime_max_delay must be in \[0, horizon 8\)"):
        _head(8)


def test_predict_action_realtime_checks():
    head = _head(0)
    ctx = torch.randn(2, 3, 4)
    prefix = torch.randn(2, 5, 1)
    with pytest.raises(ValueError, match="needs the prefix it freezes"):
        head.predict_action(ctx, delay=2)
    with pytest.raises(ValueError, match="needs a head trained with realtime_max_delay >= 2"):
        head.predict_action(ctx, prefix=prefix, delay=2, realtime="conditioned")
    with pytest.raises(ValueError, match="more than the horizon 8"):
        head.predict_action(ctx, prefix=torch.randn(2, 9, 1), delay=1)
    with pytest.raises(ValueError, match=r"prefix must be \[B, P, 1\] with B=2; got \(3, 5, 1\)"):
        head.predict_action(ctx, prefix=torch.randn(3, 5, 1), delay=1)
    with pytest.raises(ValueError, match="realtime must be"):
        head.predict_action(ctx, prefix=prefix, delay=1, realtime="fast")
    with pytest.raises(ValueError, match="prefix has 1 non-finite"):
        bad = prefix.clone()
        bad[0, 0, 0] = math.inf
        head.predict_action(ctx, prefix=bad, delay=1)
    noise = torch.randn(2, 8, 1)
    plain = head.predict_action(ctx, noise=noise)
    assert torch.equal(head.predict_action(ctx, noise=noise, prefix=prefix[:, :0]), plain)
    out = head.predict_action(ctx, noise=noise, prefix=prefix, delay=3)
    assert torch.equal(out[:, :3], prefix[:, :3])


def test_realtime_option_survives_a_checkpoint(tmp_path):
    head = _head(3)
    head.save_pretrained(tmp_path / "h")
    back = AMLHead.from_pretrained(tmp_path / "h")
    assert back.realtime_max_delay == 3


def _ramps(n, g, horizon=8):
    """Chunks ``a_i = c + s i`` whose offset and slope nothing in the context tells: only the
    previous chunk's actions do."""
    c = torch.randn(n, 1, 1, generator=g)
    s = 0.3 * torch.randn(n, 1, 1, generator=g)
    return c + s * torch.arange(horizon, dtype=torch.float32)[None, :, None]


def _train(head, steps=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    ctx = torch.zeros(64, 1, 4)
    for _ in range(steps):
        out = head(ctx, _ramps(64, g), generator=g)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    return head.eval()


@pytest.fixture(scope="module")
def ramp_heads():
    return {"plain": _train(_head(0)), "trained": _train(_head(3))}


def test_both_modes_continue_the_previous_chunk(ramp_heads):
    """The seam error (free positions against the true ramp) is far below the plain
    sampler's, whose chunks start anywhere."""
    g = torch.Generator().manual_seed(1)
    truth = _ramps(128, g)
    noise = torch.randn(128, 8, 1, generator=g)
    ctx = torch.zeros(128, 1, 4)
    prefix, delay = truth[:, :5], 3

    def seam(out):
        return float((out[:, delay:] - truth[:, delay:]).square().mean())

    plain = seam(ramp_heads["plain"].predict_action(ctx, noise=noise))
    guided = seam(ramp_heads["plain"].predict_action(ctx, noise=noise, prefix=prefix, delay=delay))
    cond = seam(
        ramp_heads["trained"].predict_action(
            ctx, noise=noise, prefix=prefix, delay=delay, realtime="conditioned"
        )
    )
    assert guided < 0.3 * plain, (guided, plain)
    assert cond < 0.3 * plain, (cond, plain)
