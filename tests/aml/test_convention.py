"""Converters for code whose time runs the other way (s = 1 noise, pi0 / SmolVLA / LeRobot)."""

import pytest
import torch

from aml import (
    euler_sample,
    from_reversed_denoiser,
    from_reversed_time,
    interpolate,
    reversed_velocity,
    to_reversed_time,
)
from aml.sampling import time_grid


def _reversed_point(actions, noise, s):
    """The reversed convention's interpolant x_s = s eps + (1 - s) A, written independently."""
    s = s.reshape(-1, *([1] * (actions.ndim - 1)))
    return s * noise + (1 - s) * actions


def test_time_maps_are_exact_on_dyadic_grids_and_invert_each_other():
    t = time_grid(64)  # k / 64: exact in float32, so 1 - t is exact too
    s = to_reversed_time(t)
    assert torch.equal(s, torch.flip(t, [0]))
    assert torch.equal(from_reversed_time(s), t)
    assert torch.equal(to_reversed_time(torch.tensor([0.0, 1.0])), torch.tensor([1.0, 0.0]))


def test_time_round_trip_is_within_one_rounding():
    s = torch.rand(1000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(to_reversed_time(from_reversed_time(s)), s, rtol=0, atol=1e-15)
    torch.testing.assert_close(from_reversed_time(s) + s, torch.ones_like(s), rtol=0, atol=1e-15)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_dtype_and_shape_are_kept(dtype):
    s = torch.full((3, 4, 1), 0.25, dtype=dtype)
    for out in (from_reversed_time(s), to_reversed_time(s), reversed_velocity(s)):
        assert out.dtype == dtype and out.shape == s.shape
    assert torch.equal(from_reversed_time(s), torch.full_like(s, 0.75))


def test_same_point_and_opposite_velocity_in_both_conventions():
    g = torch.Generator().manual_seed(1)
    actions, noise = torch.randn(5, 4, 3, generator=g), torch.randn(5, 4, 3, generator=g)
    t = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0])
    s = to_reversed_time(t)
    torch.testing.assert_close(interpolate(actions, noise, t), _reversed_point(actions, noise, s))
    # v = A - eps here, u = eps - A there; negation is exact.
    assert torch.equal(reversed_velocity(noise - actions), actions - noise)
    assert torch.equal(reversed_velocity(reversed_velocity(noise)), noise)
    # and u really is dx/ds: a finite difference in s of the reversed interpolant.
    h = 1e-3
    s_mid = torch.full((5,), 0.5, dtype=torch.float64)
    a64, n64 = actions.double(), noise.double()
    du = (_reversed_point(a64, n64, s_mid + h) - _reversed_point(a64, n64, s_mid - h)) / (2 * h)
    torch.testing.assert_close(reversed_velocity(du), a64 - n64)


def test_reversed_ideal_velocity_field_lands_on_a_point_mass():
    g = torch.Generator().manual_seed(2)
    target = torch.randn(1, 4, 3, generator=g)
    noise = torch.randn(6, 4, 3, generator=g)
    seen = []

    def reversed_net(x_s, s):
        # The ideal reversed-convention field for data = target: u = eps - A = (x_s - A) / s.
        seen.append(s.clone())
        return (x_s - target) / s.reshape(-1, 1, 1)

    fn = from_reversed_denoiser(reversed_net)
    out, traj = euler_sample(fn, noise, 8, prediction="velocity", return_trajectory=True)
    # the sampler steps in float32: the landing is exact up to float32 rounding
    torch.testing.assert_close(out, target.expand_as(out), rtol=0, atol=1e-5)
    # every state is on the straight path x_t = t A + (1 - t) eps
    for k, x in enumerate(traj):
        t = torch.full((6,), k / 8)
        expected = interpolate(target.expand_as(noise), noise, t)
        torch.testing.assert_close(x, expected, rtol=0, atol=1e-5)
    # the network saw s = 1, 7/8, ..., 1/8: noise first, never the data end
    assert [float(s[0]) for s in seen] == [1 - k / 8 for k in range(8)]


def test_the_wrapper_with_the_wrong_sign_misses_the_data():
    target = torch.ones(1, 2, 2)
    noise = torch.zeros(3, 2, 2)

    def reversed_net(x_s, s):
        return (x_s - target) / s.reshape(-1, 1, 1)

    def unwrapped(x, t):  # t passed on as if it were s
        return reversed_net(x, t)

    wrong = euler_sample(unwrapped, noise, 8, prediction="velocity")
    right = euler_sample(from_reversed_denoiser(reversed_net), noise, 8, prediction="velocity")
    assert not torch.allclose(wrong, target.expand_as(wrong), atol=0.5)
    torch.testing.assert_close(right, target.expand_as(right), rtol=0, atol=1e-6)


@pytest.mark.parametrize("prediction", ["action", "noise"])
def test_action_and_noise_predictions_pass_unchanged(prediction):
    x, t = torch.randn(2, 3, 4), torch.tensor([0.25, 0.5])
    fn = from_reversed_denoiser(lambda x_s, s: x_s * s.reshape(-1, 1, 1), prediction=prediction)
    assert torch.equal(fn(x, t), x * torch.tensor([0.75, 0.5]).reshape(-1, 1, 1))
    neg = from_reversed_denoiser(lambda x_s, s: x_s * s.reshape(-1, 1, 1))
    assert torch.equal(neg(x, t), -fn(x, t))


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan")])
def test_times_outside_unit_interval_are_refused(bad):
    x = torch.tensor([0.5, bad])
    with pytest.raises(ValueError, match=r"s must lie in \[0, 1\]"):
        from_reversed_time(x)
    with pytest.raises(ValueError, match=r"t must lie in \[0, 1\]"):
        to_reversed_time(x)
    fn = from_reversed_denoiser(lambda x_s, s: x_s)
    with pytest.raises(ValueError, match=r"t must lie in \[0, 1\]"):
        fn(torch.zeros(2, 1), x)


def test_bad_types_and_predictions_are_refused():
    with pytest.raises(TypeError, match=r"s must be a floating-point tensor; got torch\.int64"):
        from_reversed_time(torch.tensor([0, 1]))
    with pytest.raises(TypeError, match="t must be a floating-point tensor; got float"):
        to_reversed_time(0.5)
    with pytest.raises(TypeError, match="v must be a tensor"):
        reversed_velocity(1.0)
    with pytest.raises(TypeError, match="denoise_fn must be callable"):
        from_reversed_denoiser(3)
    with pytest.raises(ValueError, match="prediction must be one of"):
        from_reversed_denoiser(lambda x, s: x, prediction="score")
