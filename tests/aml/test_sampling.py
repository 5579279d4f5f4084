"""Samplers: oracle and ideal denoisers recover the data; call counts; trajectories; errors."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from aml.flow import interpolate
from aml.sampling import euler_sample, heun_sample, time_grid


def _pair(seed, shape=(3, 5, 2)):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=g), torch.randn(shape, generator=g)


def _oracle(a, e, prediction, calls=None):
    """Denoiser that returns the exact quantity of the straight path through (e, a)."""

    def fn(x, t):
        if calls is not None:
            calls.append(t.clone())
        assert torch.all(t < 1.0), "the sampler must never evaluate the network at t = 1"
        # the sampler must keep x on the straight path for an oracle
        torch.testing.assert_close(x, interpolate(a, e, t), rtol=1e-5, atol=1e-5)
        return {"action": a, "velocity": a - e, "noise": e}[prediction]

    return fn


@pytest.mark.parametrize("num_steps", range(1, 11))
@pytest.mark.parametrize("prediction", ["action", "velocity"])
def test_euler_with_oracle_returns_the_data(num_steps, prediction):
    a, e = _pair(num_steps)
    calls = []
    out = euler_sample(_oracle(a, e, prediction, calls), e, num_steps, prediction=prediction)
    torch.testing.assert_close(out, a, rtol=1e-5, atol=1e-5)
    assert len(calls) == num_steps
    if prediction == "action":  # the last step lands exactly on the prediction
        assert torch.equal(out, a)


@pytest.mark.parametrize("num_steps", [1, 2, 4, 7])
def test_heun_with_oracle_returns_the_data_and_counts_calls(num_steps):
    a, e = _pair(num_steps)
    for prediction in ("action", "velocity"):
        calls = []
        out = heun_sample(_oracle(a, e, prediction, calls), e, num_steps, prediction=prediction)
        torch.testing.assert_close(out, a, rtol=1e-5, atol=1e-5)
        assert len(calls) == 2 * num_steps - 1


@given(st.integers(1, 12), st.integers(0, 1000))
def test_euler_is_exact_for_an_affine_field(num_steps, seed):
    """A constant velocity field is integrated exactly by Euler for any N."""
    a, e = _pair(seed, (2, 3))
    v = a - e
    out = euler_sample(lambda x, t: v, e, num_steps, prediction="velocity")
    torch.testing.assert_close(out, e + v, rtol=1e-5, atol=1e-5)


def test_trajectory_and_time_grid():
    a, e = _pair(0)
    out, traj = euler_sample(_oracle(a, e, "action"), e, 4, return_trajectory=True)
    assert traj.shape == (5, *e.shape)
    assert torch.equal(traj[0], e) and torch.equal(traj[-1], out)
    grid = time_grid(4)
    for k in range(5):
        torch.testing.assert_close(traj[k], interpolate(a, e, grid[k].expand(3)), atol=1e-5, rtol=0)


def test_sample_t_eps_clamp_changes_only_late_steps():
    a, e = _pair(1)
    # N = 40 has 1 - t = 1/40 < t_eps at the last step, so the clamped step stops short
    out = euler_sample(lambda x, t: a, e, 40, t_eps=0.05)
    assert not torch.allclose(out, a, atol=1e-4)
    out = euler_sample(lambda x, t: a, e, 10, t_eps=0.05)
    assert torch.equal(out, a)


def test_injected_noise_and_errors():
    a, e = _pair(0)
    f = lambda x, t: a
    with pytest.raises(ValueError, match="num_steps"):
        euler_sample(f, e, 0)
    with pytest.raises(ValueError, match="num_steps"):
        heun_sample(f, e, -1)
    with pytest.raises(ValueError, match="prediction"):
        euler_sample(f, e, 2, prediction="score")
    with pytest.raises(ValueError, match="denoise_fn must return"):
        euler_sample(lambda x, t: a[:, :2], e, 2)


def test_bf16_noise_keeps_float32_arithmetic():
    a, e = _pair(0)
    out = euler_sample(lambda x, t: a.to(x.dtype), e.bfloat16(), 4)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), a, atol=2e-2, rtol=2e-2)


@pytest.mark.parametrize("sampler", [euler_sample, heun_sample])
@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool])
def test_non_floating_noise_is_refused(sampler, dtype):
    noise = torch.ones(2, 3, 4).to(dtype)
    with pytest.raises(TypeError, match=rf"noise must be a floating.*{dtype}"):
        sampler(lambda x, t: x, noise, 2)


@pytest.mark.parametrize("sampler", [euler_sample, heun_sample])
def test_num_steps_accepts_any_integral_and_refuses_the_rest(sampler):
    a, e = _pair(0)
    out = sampler(lambda x, t: a, e, np.int64(3))
    assert torch.equal(out, sampler(lambda x, t: a, e, 3))
    for bad in (0, -2, np.int32(0), 2.0, "4", True):
        with pytest.raises((TypeError, ValueError), match="num_steps"):
            sampler(lambda x, t: a, e, bad)


@pytest.mark.parametrize("t_eps", [1.5, 1.0, -0.05, float("nan")])
def test_sampler_t_eps_outside_the_open_unit_interval_raises(t_eps):
    a, e = _pair(0)
    with pytest.raises(ValueError, match="t_eps"):
        euler_sample(lambda x, t: a, e, 2, t_eps=t_eps)


# ----------------------------------------------------------------------------- ideal denoisers
#
# For a known data law, E[A | x_t] has a closed form; converted to each prediction type it is
# the ideal network, and the ODE it defines carries N(0, 1) at t = 0 to the data law at t = 1.


def _as(prediction, a_hat, x, t):
    """The ideal a-prediction ``a_hat`` written as the output of a ``prediction`` network."""
    tt = t.reshape(-1, *([1] * (x.ndim - 1)))
    if prediction == "action":
        return a_hat
    if prediction == "velocity":
        return (a_hat - x) / (1 - tt)
    return (x - tt * a_hat) / (1 - tt)  # noise


def _point_mass(a, prediction):
    return lambda x, t: _as(prediction, a.expand_as(x), x, t)


def _gaussian(mu, s, prediction):
    """A ~ N(mu, s^2) per entry: E[A | x_t] = mu + t s^2 (x_t - t mu) / (t^2 s^2 + (1 - t)^2)."""

    def fn(x, t):
        tt = t.double().reshape(-1, *([1] * (x.ndim - 1)))
        a_hat = mu + tt * s**2 * (x.double() - tt * mu) / (tt**2 * s**2 + (1 - tt) ** 2)
        return _as(prediction, a_hat, x.double(), tt.flatten()).float()

    return fn


def _two_point(c, p, prediction):
    """A = +c with probability p, -c otherwise: E[A | x_t] = c tanh(t c x/(1-t)^2 + logit(p)/2)."""

    def fn(x, t):
        tt = t.double().reshape(-1, *([1] * (x.ndim - 1)))
        logit = 0.5 * math.log(p / (1 - p))
        a_hat = c * torch.tanh(tt * c * x.double() / (1 - tt) ** 2 + logit)
        return _as(prediction, a_hat, x.double(), tt.flatten()).float()

    return fn


PREDICTIONS = ["action", "velocity", "noise"]


@pytest.mark.parametrize("sampler", [euler_sample, heun_sample])
@pytest.mark.parametrize("prediction", PREDICTIONS)
@pytest.mark.parametrize("num_steps", [1, 2, 3, 4, 10, 50])
def test_ideal_denoiser_of_a_point_mass_lands_on_it(sampler, prediction, num_steps):
    a = torch.tensor([[0.7, -1.3], [2.0, 0.1]])  # [H, D]
    noise = torch.randn(64, 2, 2, generator=torch.Generator().manual_seed(num_steps))
    out = sampler(_point_mass(a, prediction), noise, num_steps, prediction=prediction)
    if prediction == "noise" and num_steps == 1:
        # x_0 is pure noise: an eps-network's only step has zero velocity, so it stays put
        torch.testing.assert_close(out, noise)
    else:
        torch.testing.assert_close(out, a.expand_as(out), atol=1e-5, rtol=1e-5)


def _gaussian_error(sampler, prediction, num_steps, mu=1.5, s=0.4):
    """Largest distance of the samples from the exact flow's image ``mu + s z`` of the noise."""
    z = torch.randn(2000, 3, generator=torch.Generator().manual_seed(0))
    # t_eps only clamps the noise type's 1/t here; keep it below the first grid point
    out = sampler(_gaussian(mu, s, prediction), z, num_steps, prediction=prediction, t_eps=1e-3)
    assert abs(out.mean().item() - mu) < 0.05 and abs(out.std().item() - s) < 0.02
    return (out - (mu + s * z)).abs().max().item()


@pytest.mark.parametrize("prediction", PREDICTIONS)
def test_euler_with_the_ideal_gaussian_denoiser_converges_at_first_order(prediction):
    """The exact flow sends z to mu + s z; Euler's error there halves when N doubles."""
    e1, e2 = (_gaussian_error(euler_sample, prediction, n) for n in (200, 400))
    assert e2 < 1e-2
    assert 1.8 < e1 / e2 < 2.2, (e1, e2)


@pytest.mark.parametrize("prediction", ["action", "velocity"])
def test_heun_with_the_ideal_gaussian_denoiser_converges_at_second_order(prediction):
    e1, e2 = (_gaussian_error(heun_sample, prediction, n) for n in (40, 80))
    assert e2 < 1e-3
    assert 3.5 < e1 / e2 < 4.5, (e1, e2)


def test_heun_with_noise_prediction_is_first_order_from_the_undefined_first_step():
    # x_0 is pure noise, so an eps-network's velocity at t = 0 is 0: one half step is lost
    e1, e2 = (_gaussian_error(heun_sample, "noise", n) for n in (40, 80))
    assert e2 < 2e-2
    assert 1.6 < e1 / e2 < 2.4, (e1, e2)


@pytest.mark.parametrize("sampler", [euler_sample, heun_sample])
@pytest.mark.parametrize("prediction", PREDICTIONS)
def test_ideal_denoiser_of_two_points_reproduces_the_modes(sampler, prediction):
    """Samples sit on the two points, in the data's proportions, with the noise's order."""
    c, p, n = 1.0, 0.3, 4000
    z = torch.randn(n, 1, generator=torch.Generator().manual_seed(1))
    out = sampler(_two_point(c, p, prediction), z, 100, prediction=prediction, t_eps=1e-3)
    assert ((out.abs() - c).abs() < 0.05).float().mean() > 0.97
    frac = (out > 0).float().mean().item()
    assert abs(frac - p) < 4 * math.sqrt(p * (1 - p) / n), frac
    # the flow is monotone: the (1 - p) lowest noise draws go to -c
    cut = torch.quantile(z.flatten(), 1 - p).item()
    far = (z.flatten() - cut).abs() > 0.1
    assert torch.equal((out.flatten() > 0)[far], (z.flatten() > cut)[far])
