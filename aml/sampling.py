"""Few-step ODE samplers over a denoiser, as pure functions.

Glossary: B batch, ``...`` the sample's trailing dims (``H, D`` for action chunks); N steps.

The sampler integrates ``dx/dt = v(x, t)`` from ``t = 0`` (noise) to ``t = 1`` (data) on the
uniform grid ``t_k = k / N``. ``denoise_fn(x_t, t)`` returns the network output of type
``prediction`` for ``x_t`` shaped like ``noise`` and ``t`` a ``[B]`` tensor; the sampler never
evaluates it at ``t = 1``.

With a-prediction the Euler step is ``x <- x + dt (A_hat - x) / (1 - t)``; since the last step
has ``dt = 1 - t`` it lands exactly on ``A_hat``. It is computed as ``lerp(x, A_hat, dt/(1-t))``
so that landing is exact in floating point too.
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Callable

import torch
from torch import Tensor

from aml.flow import _check_prediction, _check_t_eps, to_velocity

__all__ = ["check_num_steps", "euler_sample", "heun_sample", "time_grid"]

DenoiseFn = Callable[[Tensor, Tensor], Tensor]


#: The most sampler steps a call may ask for: the step count sizes allocations (the time grid,
#: per-step modulation), so a typo such as ``10**12`` raises instead of exhausting memory.
MAX_NUM_STEPS = 10_000


def check_num_steps(num_steps: int, name: str = "num_steps") -> int:
    """``num_steps`` as an ``int`` (any integral type, e.g. ``numpy.int64``) in
    ``[1, MAX_NUM_STEPS]``."""
    try:
        if isinstance(num_steps, bool):
            raise TypeError
        n = operator.index(num_steps)
    except TypeError:
        raise TypeError(
            f"{name} must be an integer >= 1; got {num_steps!r} ({type(num_steps).__name__})"
        ) from None
    if not 1 <= n <= MAX_NUM_STEPS:
        raise ValueError(f"{name} must be an integer in [1, {MAX_NUM_STEPS}]; got {n}")
    return n


def time_grid(num_steps: int, *, device=None) -> Tensor:
    """``[N + 1]`` float32 times ``0, 1/N, ..., 1``."""
    num_steps = check_num_steps(num_steps)
    return torch.arange(num_steps + 1, device=device, dtype=torch.float64).div(num_steps).float()


def _call(denoise_fn: DenoiseFn, x: Tensor, t: float, dtype: torch.dtype) -> Tensor:
    tb = torch.full((x.shape[0],), t, device=x.device, dtype=torch.float32)
    out = denoise_fn(x.to(dtype), tb)
    if out.shape != x.shape:
        raise ValueError(
            f"denoise_fn must return the shape of x_t {tuple(x.shape)}; got {tuple(out.shape)}"
        )
    return out.float()


def _one_minus(t: float, t_eps: float | None) -> float:
    return 1.0 - t if not t_eps else max(1.0 - t, t_eps)


def _velocity(pred: Tensor, x: Tensor, t: float, prediction: str, t_eps: float | None) -> Tensor:
    if prediction == "action":
        return (pred - x) / _one_minus(t, t_eps)
    tb = torch.full((x.shape[0],), t, device=x.device)
    # velocity needs no clamp; noise divides by t, which is 0 at the first step.
    return to_velocity(pred, x, tb, prediction, t_eps or 0.05)


def _euler_step(
    pred: Tensor, x: Tensor, t: float, dt: float, prediction: str, t_eps: float | None
) -> Tensor:
    if prediction == "action":
        return torch.lerp(x, pred, min(dt / _one_minus(t, t_eps), 1.0))
    return x + dt * _velocity(pred, x, t, prediction, t_eps)


def _setup(noise: Tensor, num_steps: int, prediction: str, t_eps: float | None) -> list[float]:
    _check_prediction(prediction)
    _check_t_eps(t_eps)
    if not isinstance(noise, Tensor) or noise.ndim < 1:
        raise ValueError(f"noise must be a tensor [B, ...]; got {getattr(noise, 'shape', noise)}")
    if not noise.is_floating_point():
        raise TypeError(f"noise must be a floating-point tensor; got dtype {noise.dtype}")
    return time_grid(num_steps).tolist()


def euler_sample(
    denoise_fn: DenoiseFn,
    noise: Tensor,
    num_steps: int,
    *,
    prediction: str = "action",
    t_eps: float | None = None,
    return_trajectory: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Euler integration from noise (``t = 0``) to data (``t = 1``) in ``num_steps`` steps.

    Args:
        denoise_fn: ``(x_t [B, ...], t [B]) -> prediction [B, ...]``; called ``num_steps``
            times at ``t = 0, 1/N, ..., (N-1)/N``.
        noise: ``[B, ...]`` floating-point starting point ``x_0``.
        num_steps: ``N >= 1``, any integral type.
        prediction: what ``denoise_fn`` returns: ``"action"``, ``"velocity"`` or ``"noise"``.
        t_eps: clamp ``1 - t >= t_eps``, in ``(0, 1)``, in the a-prediction step (``None``: no
            clamp, so the last step lands exactly on the prediction). Noise prediction always
            clamps the ``t`` denominator (at ``t_eps`` or 0.05), since ``x_0`` is pure noise.
        return_trajectory: also return the ``[N + 1, B, ...]`` states.

    Returns:
        The sample ``[B, ...]`` in ``noise``'s dtype, or ``(sample, trajectory)``.

    Raises:
        TypeError: integer or bool ``noise`` (it would be truncated), non-integral ``num_steps``.
        ValueError: ``num_steps < 1``, ``t_eps`` outside ``(0, 1)``, an unknown ``prediction``.
    """
    grid = _setup(noise, num_steps, prediction, t_eps)
    x = noise.float()
    traj = [x]
    for t, t_next in itertools.pairwise(grid):
        pred = _call(denoise_fn, x, t, noise.dtype)
        x = _euler_step(pred, x, t, t_next - t, prediction, t_eps)
        traj.append(x)
    out = x.to(noise.dtype)
    return (out, torch.stack(traj).to(noise.dtype)) if return_trajectory else out


def heun_sample(
    denoise_fn: DenoiseFn,
    noise: Tensor,
    num_steps: int,
    *,
    prediction: str = "action",
    t_eps: float | None = None,
    return_trajectory: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Heun's second-order method; the last step is an Euler step (as in EDM).

    Each step but the last averages the velocity at ``(x, t)`` and at the Euler proposal
    ``(x', t + dt)``; the last step would need the network at ``t = 1``, where a-prediction's
    velocity is undefined, so it is a plain Euler step. The network is called ``2N - 1`` times.
    Arguments and return as in :func:`euler_sample`.
    """
    grid = _setup(noise, num_steps, prediction, t_eps)
    x = noise.float()
    traj = [x]
    for i, (t, t_next) in enumerate(itertools.pairwise(grid)):
        dt = t_next - t
        pred = _call(denoise_fn, x, t, noise.dtype)
        x_euler = _euler_step(pred, x, t, dt, prediction, t_eps)
        if i == len(grid) - 2:
            x = x_euler
        else:
            v1 = _velocity(pred, x, t, prediction, t_eps)
            pred2 = _call(denoise_fn, x_euler, t_next, noise.dtype)
            v2 = _velocity(pred2, x_euler, t_next, prediction, t_eps)
            x = x + 0.5 * dt * (v1 + v2)
        traj.append(x)
    out = x.to(noise.dtype)
    return (out, torch.stack(traj).to(noise.dtype)) if return_trajectory else out
