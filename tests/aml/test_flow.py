"""Properties of the flow-matching math: conversions, losses, masks, time samplers."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from aml.flow import (
    BetaTime,
    LogitNormalTime,
    UniformTime,
    expand_mask,
    flow_matching_loss,
    interpolate,
    time_sampler_from_config,
    to_action,
    to_noise,
    to_velocity,
    velocity_consistent_loss,
)

T_EPS = 0.05
shapes = st.tuples(st.integers(1, 4), st.integers(1, 6), st.integers(1, 5))


def _draw(shape, seed, t_lo=0.0, t_hi=0.999, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    b = shape[0]
    a = torch.randn(shape, generator=g, dtype=dtype)
    e = torch.randn(shape, generator=g, dtype=dtype)
    t = t_lo + (t_hi - t_lo) * torch.rand(b, generator=g, dtype=dtype)
    return a, e, t


@given(shapes, st.integers(0, 10_000))
def test_interpolate_endpoints_and_path(shape, seed):
    a, e, t = _draw(shape, seed)
    b = shape[0]
    torch.testing.assert_close(interpolate(a, e, torch.zeros(b, dtype=a.dtype)), e)
    torch.testing.assert_close(interpolate(a, e, torch.ones(b, dtype=a.dtype)), a)
    x = interpolate(a, e, t)
    torch.testing.assert_close(x, t.view(-1, 1, 1) * a + (1 - t.view(-1, 1, 1)) * e)


@given(shapes, st.integers(0, 10_000))
def test_nine_conversions_are_exact_inside_the_clamp(shape, seed):
    """From each prediction type, the implied (A, v, eps) are the true ones (JiT's table)."""
    a, e, t = _draw(shape, seed, t_lo=T_EPS, t_hi=1 - T_EPS)
    x = interpolate(a, e, t)
    truth = {"action": a, "velocity": a - e, "noise": e}
    for prediction, pred in truth.items():
        torch.testing.assert_close(to_action(pred, x, t, prediction, T_EPS), a)
        torch.testing.assert_close(to_velocity(pred, x, t, prediction, T_EPS), a - e)
        torch.testing.assert_close(to_noise(pred, x, t, prediction, T_EPS), e)


@given(shapes, st.integers(0, 10_000), st.sampled_from(["action", "velocity", "noise"]))
def test_round_trips_between_prediction_types(shape, seed, src):
    a, e, t = _draw(shape, seed, t_lo=T_EPS, t_hi=1 - T_EPS)
    x = interpolate(a, e, t)
    pred = torch.randn(shape, dtype=a.dtype, generator=torch.Generator().manual_seed(seed + 1))
    conv = {"action": to_action, "velocity": to_velocity, "noise": to_noise}
    for dst in conv:
        there = conv[dst](pred, x, t, src, T_EPS)
        back = conv[src](there, x, t, dst, T_EPS)
        torch.testing.assert_close(back, pred)


def test_clamp_applies_near_data():
    x = torch.randn(2, 3, 4)
    pred = torch.randn(2, 3, 4)
    t = torch.tensor([0.999, 0.5])
    v = to_velocity(pred, x, t, "action", T_EPS)
    torch.testing.assert_close(v[0], (pred[0] - x[0]) / T_EPS)
    torch.testing.assert_close(v[1], (pred[1] - x[1]) / 0.5)
    # the clamp can be disabled
    v_raw = to_velocity(pred, x, t, "action", None)
    torch.testing.assert_close(v_raw[0], (pred[0] - x[0]) / (1 - t[0]))


def _random_mask(shape, kind, seed):
    g = torch.Generator().manual_seed(seed)
    b, h, d = shape
    full = {"bhd": (b, h, d), "bd": (b, d), "bh": (b, h), None: None}[kind]
    if full is None:
        return None
    m = torch.rand(full, generator=g) > 0.4
    m.view(-1)[0] = True  # at least one valid entry
    return m


@given(
    shapes,
    st.integers(0, 10_000),
    st.sampled_from([None, "bhd", "bd", "bh"]),
    st.floats(0.01, 0.2),
)
def test_velocity_consistent_loss_is_reweighted_action_mse(shape, seed, kind, t_eps):
    b, h, d = shape
    if kind in ("bd", "bh") and h == d:
        kind = "bhd"
    a, e, t = _draw(shape, seed)
    x = interpolate(a, e, t)
    a_hat = a + 0.3 * torch.randn(shape, dtype=a.dtype, generator=torch.Generator().manual_seed(1))
    mask = _random_mask(shape, kind, seed)
    loss = velocity_consistent_loss(a_hat, a, x, t, mask=mask, t_eps=t_eps)
    w = 1.0 / torch.clamp(1 - t, min=t_eps) ** 2
    err = w.view(-1, 1, 1) * (a_hat - a) ** 2
    m = torch.ones(shape, dtype=torch.bool) if mask is None else expand_mask(mask, a)
    expected = err[m].mean()
    torch.testing.assert_close(loss, expected.to(loss.dtype), rtol=1e-6, atol=1e-9)
    fm = flow_matching_loss(a_hat, a, e, t, prediction="action", mask=mask, t_eps=t_eps)
    torch.testing.assert_close(fm, loss, rtol=1e-6, atol=1e-9)


def test_loss_mask_semantics_for_each_mask_shape():
    a, e, t = _draw((2, 3, 4), 0)
    x = interpolate(a, e, t)
    a_hat = torch.zeros_like(a)
    steps = torch.tensor([[True, True, False], [True, False, False]])
    dims = torch.tensor([[True, True, True, False], [True, False, False, False]])
    for m2, m3 in (
        (steps, steps[:, :, None].expand(2, 3, 4)),
        (dims, dims[:, None].expand(2, 3, 4)),
    ):
        torch.testing.assert_close(
            velocity_consistent_loss(a_hat, a, x, t, mask=m2),
            velocity_consistent_loss(a_hat, a, x, t, mask=m3),
        )
    # mean divides by the valid count
    total = velocity_consistent_loss(a_hat, a, x, t, mask=steps, reduction="sum")
    mean = velocity_consistent_loss(a_hat, a, x, t, mask=steps)
    torch.testing.assert_close(mean, total / (steps.sum() * 4))


def test_ambiguous_and_wrong_masks_raise():
    a = torch.zeros(2, 4, 4)
    with pytest.raises(ValueError, match="ambiguous"):
        expand_mask(torch.ones(2, 4, dtype=torch.bool), a)
    with pytest.raises(ValueError, match="mask"):
        expand_mask(torch.ones(2, 5, dtype=torch.bool), a)
    with pytest.raises(ValueError, match="bool"):
        expand_mask(torch.ones(2, 4, 4), a)


@given(st.integers(0, 10_000), st.sampled_from(["action", "velocity", "noise"]))
def test_masked_entries_change_neither_loss_nor_gradient(seed, prediction):
    shape = (3, 5, 4)
    a, e, t = _draw(shape, seed, dtype=torch.float32)
    mask = _random_mask(shape, "bhd", seed)
    pred = torch.randn(shape, generator=torch.Generator().manual_seed(seed + 7))
    pred.requires_grad_(True)
    loss = flow_matching_loss(pred, a, e, t, prediction=prediction, mask=mask)
    (grad,) = torch.autograd.grad(loss, pred)
    assert torch.all(grad[~mask] == 0)
    # garbage (even inf / nan) in masked entries of the prediction or the data changes nothing
    pred2 = pred.detach().clone()
    pred2[~mask] = float("nan")
    a2 = a.clone()
    a2[~mask] = float("inf")
    pred2.requires_grad_(True)
    loss2 = flow_matching_loss(pred2, a2, e, t, prediction=prediction, mask=mask)
    (grad2,) = torch.autograd.grad(loss2, pred2)
    torch.testing.assert_close(loss2, loss)
    torch.testing.assert_close(grad2[mask], grad[mask])
    assert torch.all(grad2[~mask] == 0)


def test_flow_matching_loss_baselines_have_their_textbook_form():
    a, e, t = _draw((4, 3, 2), 3, t_lo=0.1, t_hi=0.9, dtype=torch.float32)
    v_hat = torch.randn(4, 3, 2)
    torch.testing.assert_close(
        flow_matching_loss(v_hat, a, e, t, prediction="velocity"), ((v_hat - (a - e)) ** 2).mean()
    )
    eps_hat = torch.randn(4, 3, 2)
    w = 1 / t.view(-1, 1, 1) ** 2
    torch.testing.assert_close(
        flow_matching_loss(eps_hat, a, e, t, prediction="noise"), (w * (eps_hat - e) ** 2).mean()
    )
    torch.testing.assert_close(
        flow_matching_loss(eps_hat, a, e, t, prediction="noise", space="target"),
        ((eps_hat - e) ** 2).mean(),
    )


def test_loss_runs_in_float32_under_bf16_autocast():
    a, e, t = _draw((2, 3, 4), 0, dtype=torch.float32)
    pred = a.bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = flow_matching_loss(pred, a, e, t, prediction="action")
    assert loss.dtype == torch.float32


def test_shape_errors_name_the_argument():
    a = torch.zeros(2, 3, 4)
    with pytest.raises(ValueError, match="t must be"):
        interpolate(a, a, torch.zeros(3))
    with pytest.raises(ValueError, match="noise"):
        interpolate(a, torch.zeros(2, 3, 5), torch.zeros(2))
    with pytest.raises(ValueError, match="prediction"):
        to_action(a, a, torch.zeros(2), "x")
    with pytest.raises(ValueError, match="t_eps"):
        velocity_consistent_loss(a, a, a, torch.zeros(2), t_eps=0)


@pytest.mark.parametrize(
    "sampler", [UniformTime(), LogitNormalTime(), BetaTime(), BetaTime(2.0, 3.0)]
)
def test_time_samplers_range_determinism_and_config(sampler):
    t = sampler(20_000, generator=torch.Generator().manual_seed(0))
    assert t.shape == (20_000,) and t.dtype == torch.float32
    assert float(t.min()) >= 0.0 and float(t.max()) < 1.0
    t2 = sampler(20_000, generator=torch.Generator().manual_seed(0))
    assert torch.equal(t, t2)
    assert time_sampler_from_config(sampler.to_config()) == sampler


def test_time_sampler_distributions():
    g = torch.Generator().manual_seed(0)
    n = 200_000
    # Beta(1.5, 1): u has mean a/(a+b) = 0.6, so t = s(1-u) has mean 0.4 s
    t = BetaTime()(n, generator=g).double()
    assert abs(t.mean().item() - 0.4 * 0.999) < 3e-3
    assert t.max().item() <= 0.999
    # CDF of t: P(t <= x) = 1 - (1 - x/s)^1.5
    x = 0.3
    assert abs((t <= x).double().mean().item() - (1 - (1 - x / 0.999) ** 1.5)) < 4e-3
    # general Beta(2, 3): mean of u is 0.4
    t = BetaTime(2.0, 3.0)(n, generator=g).double()
    assert abs(t.mean().item() - 0.6 * 0.999) < 3e-3
    # logit-normal: logit(t) ~ N(-0.8, 0.8)
    t = LogitNormalTime()(n, generator=g).double()
    z = torch.log(t / (1 - t))
    assert abs(z.mean().item() + 0.8) < 0.01 and abs(z.std().item() - 0.8) < 0.01
    u = UniformTime()(n, generator=g).double()
    assert abs(u.mean().item() - 0.5) < 3e-3
    assert math.isclose(BetaTime().s, 0.999)


# ----------------------------------------------------------------------------- t and t_eps checks

_T_FUNCTIONS = {
    "interpolate": lambda a, t: interpolate(a, a, t),
    "to_action": lambda a, t: to_action(a, a, t, "velocity"),
    "to_velocity": lambda a, t: to_velocity(a, a, t, "action"),
    "to_noise": lambda a, t: to_noise(a, a, t, "action"),
    "velocity_consistent_loss": lambda a, t: velocity_consistent_loss(a, a, a, t),
    "flow_matching_loss": lambda a, t: flow_matching_loss(a, a, a, t, prediction="velocity"),
}


@pytest.mark.parametrize("fn", list(_T_FUNCTIONS), ids=list(_T_FUNCTIONS))
@pytest.mark.parametrize(("bad", "shown"), [(1.5, "1.5"), (-0.25, "-0.25"), (float("nan"), "nan")])
def test_t_outside_the_unit_interval_raises_naming_t(fn, bad, shown):
    a = torch.zeros(3, 2, 2)
    _T_FUNCTIONS[fn](a, torch.tensor([0.0, 0.5, 1.0]))  # both endpoints are legal
    t = torch.tensor([0.2, bad, 0.4])
    with pytest.raises(ValueError, match=rf"t must lie in \[0, 1\].*{shown}"):
        _T_FUNCTIONS[fn](a, t)


@pytest.mark.parametrize("t_eps", [1.5, 1.0, -0.1, float("nan")])
def test_t_eps_outside_the_open_unit_interval_raises(t_eps):
    a, t = torch.zeros(2, 3, 4), torch.full((2,), 0.5)
    with pytest.raises(ValueError, match="t_eps"):
        velocity_consistent_loss(a, a, a, t, t_eps=t_eps)
    with pytest.raises(ValueError, match="t_eps"):
        to_velocity(a, a, t, "action", t_eps)


# ----------------------------------------------------------------------------- sampler extremes


def _forced(monkeypatch, value):
    """Make every uniform and normal draw return ``value`` (the samplers' extreme draws)."""

    def fill(*size, generator=None, device=None, dtype=None, **kw):
        shape = size[0] if len(size) == 1 and isinstance(size[0], tuple | list) else size
        return torch.full(tuple(shape), value, dtype=dtype or torch.float32, device=device)

    monkeypatch.setattr(torch, "rand", fill)
    monkeypatch.setattr(torch, "randn", fill)


_ONE_BELOW_F64 = math.nextafter(1.0, 0.0)


@pytest.mark.parametrize(
    ("sampler", "value"),
    [
        (UniformTime(), 1.0),  # a uniform draw at its supremum
        (LogitNormalTime(), 40.0),  # sigmoid(-0.8 + 0.8 * 40) rounds to 1.0 in float32
        (LogitNormalTime(mean=30.0, std=0.5), 0.0),
        (BetaTime(1.5, 1.0, s=_ONE_BELOW_F64), 0.0),  # u = 0 -> t = s, 1.0 in float32
        (BetaTime(1.0, 2.0, s=_ONE_BELOW_F64), 1.0),  # u = 1 - (1 - r)^(1/b) = 0
    ],
)
def test_every_sampler_stays_strictly_below_one_in_float32(monkeypatch, sampler, value):
    _forced(monkeypatch, value)
    t = sampler(8, generator=torch.Generator().manual_seed(0))
    assert t.dtype == torch.float32
    assert float(t.max()) < 1.0 and float(t.min()) >= 0.0
    assert float(t.max()) == float(torch.nextafter(torch.tensor(1.0), torch.tensor(0.0)))


def test_general_beta_sampler_at_its_extreme_stays_below_one():
    # Beta(0.02, 5) puts almost all mass at u ~ 0, so t = s (1 - u) rounds up to 1 in float32
    t = BetaTime(0.02, 5.0, s=_ONE_BELOW_F64)(4096, generator=torch.Generator().manual_seed(0))
    assert t.dtype == torch.float32 and torch.isfinite(t).all()
    assert float(t.max()) < 1.0 and float(t.min()) >= 0.0


# ----------------------------------------------------------------------------- BetaTime's generator


def test_general_beta_sampler_uses_only_the_generator(monkeypatch):
    sampler = BetaTime(2.0, 3.0)
    expected = sampler(1000, generator=torch.Generator().manual_seed(5))

    def forbidden(*args, **kwargs):
        raise AssertionError("BetaTime touched the global RNG")

    monkeypatch.setattr(torch, "manual_seed", forbidden)
    monkeypatch.setattr(torch.random, "fork_rng", forbidden)
    monkeypatch.setattr(torch.random, "manual_seed", forbidden)
    state = torch.get_rng_state()
    again = sampler(1000, generator=torch.Generator().manual_seed(5))
    other = sampler(1000, generator=torch.Generator().manual_seed(6))
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(again, expected)
    assert not torch.equal(other, expected)


@pytest.mark.parametrize(("alpha", "beta"), [(2.0, 3.0), (0.5, 0.7), (1.5, 4.0), (3.0, 0.4)])
def test_general_beta_sampler_follows_the_beta_law(alpha, beta):
    scipy_stats = pytest.importorskip("scipy.stats")
    n, s = 20_000, 0.999
    t = BetaTime(alpha, beta, s=s)(n, generator=torch.Generator().manual_seed(0)).double()
    u = (1.0 - t / s).numpy()
    # Kolmogorov-Smirnov against the exact Beta CDF: the 0.1% critical value is 1.95 / sqrt(n)
    ks = scipy_stats.kstest(u, scipy_stats.beta(alpha, beta).cdf).statistic
    assert ks < 1.95 / math.sqrt(n), ks
    mean = alpha / (alpha + beta)
    var = alpha * beta / ((alpha + beta) ** 2 * (alpha + beta + 1))
    assert abs(u.mean() - mean) < 4 * math.sqrt(var / n)
    assert abs(u.var() - var) < 0.05 * var
