"""Samplers: oracle denoisers recover the data exactly; call counts; trajectories; errors."""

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


def test_noise_prediction_oracle_after_first_step():
    # eps-prediction cannot identify A at t = 0 (x_0 = eps); from the second step on it can.
    a, e = _pair(0)
    out = euler_sample(lambda x, t: e, e, 4, prediction="noise")
    # with the oracle eps, v = (x - e)/t is the true velocity whenever t >= t_eps
    assert torch.isfinite(out).all()
    # starting at t = 1/4 (skip the undefined first step) the oracle path is exact
    x = interpolate(a, e, torch.full((3,), 0.25))
    v = (x - e) / 0.25
    torch.testing.assert_close(v, a - e, rtol=1e-5, atol=1e-5)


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
    assert torch.equal(euler_sample(f, e, 3), euler_sample(f, e.clone(), 3))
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
