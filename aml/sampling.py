"""Few-step ODE samplers over a denoiser, as pure functions.

Glossary: B batch, ``...`` the sample's trailing dims (``H, D`` for action chunks); N steps.

The sampler integrates ``dx/dt = v(x, t)`` from ``t = 0`` (noise) to ``t = 1`` (data) on the
uniform grid ``t_k = k / N``. ``denoise_fn(x_t, t)`` returns the network output of type
``prediction`` for ``x_t`` shaped like ``noise`` and ``t`` a ``[B]`` tensor; the sampler never
evaluates it at ``t = 1``.

With a-prediction the Euler step is ``x <- x + dt (A_hat - x) / (1 - t)``; since the last step
has ``dt = 1 - t`` it lands exactly on ``A_hat``. It is computed as ``lerp(x, A_hat, dt/(1-t))``
so that landing is exact in floating point too.

Real-time chunking (the next chunk is sampled while the previous one executes) has two
samplers here, both over action chunks ``[B, H, D]`` and a ``prefix [B, P, D]``: the previous
chunk's actions that have not run yet, aligned with the new chunk's positions ``0..P-1``. The
first ``delay`` of them execute while the sampler runs, so they are frozen exactly; the rest of
the overlap is a soft target.

* :func:`guided_euler_sample`: training-free guidance (real-time chunking with PiGDM): each step
  pulls the predicted clean chunk towards the prefix with :func:`prefix_weights`, through one
  vector-Jacobian product, its weight clipped at ``max_guidance``.
* :func:`prefix_euler_sample`: for a denoiser trained with a clean prefix (training-time
  real-time chunking, :class:`aml.head.AMLHead` ``realtime_max_delay``): the first ``delay``
  positions hold the prefix at every step, and ``denoise_fn`` is told so by its caller; no extra
  network call.
"""

from __future__ import annotations

import itertools
import math
import operator
from collections.abc import Callable

import torch
from torch import Tensor

from aml.flow import _check_prediction, _check_t_eps, to_action, to_velocity

__all__ = [
    "check_num_steps",
    "euler_sample",
    "guidance_term",
    "guided_euler_sample",
    "heun_sample",
    "prefix_euler_sample",
    "prefix_weights",
    "time_grid",
]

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


# ---------------------------------------------------------------------- real-time chunking


def prefix_weights(horizon: int, prefix_len: int, delay: int) -> Tensor:
    """``[H]`` float32 guidance weights of real-time chunking's soft mask.

    1 at the ``delay`` frozen positions; over the rest of the overlap ``d <= i < P`` the
    exponential decay ``c (e^c - 1) / (e - 1)`` with ``c = (P - i) / (P - d + 1)``; 0 from ``P``
    on, where the previous chunk has no action.
    """
    if not 0 <= delay <= prefix_len <= horizon:
        raise ValueError(
            f"need 0 <= delay <= prefix length <= horizon; got delay {delay}, prefix length "
            f"{prefix_len}, horizon {horizon}"
        )
    i = torch.arange(horizon, dtype=torch.float64)
    c = (prefix_len - i) / (prefix_len - delay + 1)
    decay = c * torch.expm1(c) / math.expm1(1.0)
    w = torch.where(i < delay, torch.ones_like(i), torch.where(i < prefix_len, decay, 0.0 * i))
    return w.float()


def _check_prefix(noise: Tensor, prefix: Tensor, delay: int) -> tuple[Tensor, int]:
    if not isinstance(prefix, Tensor) or not prefix.is_floating_point():
        raise TypeError(f"prefix must be a floating-point tensor [B, P, D]; got {prefix!r:.80}")
    if noise.ndim != 3:
        raise ValueError(f"noise must be [B, H, D] with a prefix; got {tuple(noise.shape)}")
    b, h, d = noise.shape
    if prefix.ndim != 3 or prefix.shape[0] != b or prefix.shape[2] != d or prefix.shape[1] > h:
        raise ValueError(
            f"prefix must be [B={b}, P <= {h}, D={d}] (the previous chunk's unexecuted actions); "
            f"got {tuple(prefix.shape)}"
        )
    if prefix.device != noise.device:
        raise ValueError(f"prefix is on {prefix.device} but noise on {noise.device}")
    try:
        if isinstance(delay, bool):
            raise TypeError
        delay = operator.index(delay)
    except TypeError:
        raise TypeError(f"delay must be an integer; got {delay!r}") from None
    if not 0 <= delay <= prefix.shape[1]:
        raise ValueError(
            f"delay must be in [0, prefix length {prefix.shape[1]}]; got {delay} (the frozen "
            "actions come from the prefix)"
        )
    if not torch.isfinite(prefix).all():
        raise ValueError("prefix holds inf or NaN")
    return prefix.float(), delay


def _freeze(x: Tensor, prefix: Tensor, delay: int) -> Tensor:
    if delay == 0:
        return x
    return torch.cat([prefix[:, :delay], x[:, delay:]], dim=1)


def _guidance_weight(t: float, max_guidance: float) -> float:
    # PiGDM's (1 - t) / (t r^2) with r^2 = (1 - t)^2 / (t^2 + (1 - t)^2), clipped; infinite at t = 0
    if t <= 0.0:
        return max_guidance
    r2 = (1.0 - t) ** 2 / (t**2 + (1.0 - t) ** 2)
    return min(max_guidance, (1.0 - t) / (t * r2))


def guidance_term(
    denoise_fn: DenoiseFn,
    x: Tensor,
    t: float,
    target: Tensor,
    weights: Tensor,
    *,
    prediction: str = "action",
    t_eps: float | None = None,
    dtype: torch.dtype | None = None,
) -> tuple[Tensor, Tensor]:
    """The network output at ``(x, t)`` and the guidance ``J^T (w * (target - A_hat))``.

    ``A_hat`` is the clean chunk the output implies and ``J = dA_hat/dx``: one vector-Jacobian
    product, so the term is minus the gradient of ``0.5 sum w (target - A_hat(x))^2`` in ``x``.
    ``target`` is ``[B, H, D]`` (zeros where ``weights`` is 0), ``weights`` broadcasts to it.
    Noise prediction clamps ``t`` at ``t_eps`` (0.05 when ``None``), as :func:`euler_sample`.
    """
    if torch.is_inference_mode_enabled():
        raise RuntimeError(
            "guided sampling needs autograd (a vector-Jacobian product per step): call it "
            "under torch.no_grad(), not torch.inference_mode()"
        )
    with torch.enable_grad():
        x_in = x.detach().float().requires_grad_(True)
        pred = _call(denoise_fn, x_in, t, dtype or x.dtype)
        tb = torch.full((x.shape[0],), t, device=x.device)
        # as in the Euler step, noise prediction always clamps its t denominator
        eps = (t_eps or 0.05) if prediction == "noise" else t_eps
        a_hat = pred if prediction == "action" else to_action(pred, x_in, tb, prediction, eps)
        err = (target - a_hat) * weights
        (g,) = torch.autograd.grad(a_hat, x_in, grad_outputs=err.detach())
    return pred.detach(), g


def guided_euler_sample(
    denoise_fn: DenoiseFn,
    noise: Tensor,
    num_steps: int,
    *,
    prefix: Tensor,
    delay: int,
    weights: Tensor | None = None,
    max_guidance: float = 5.0,
    prediction: str = "action",
    t_eps: float | None = None,
) -> Tensor:
    """Euler sampling guided to continue ``prefix`` (training-free real-time chunking).

    Each step adds ``dt * min(max_guidance, (1 - t) / (t r_t^2)) * J^T (W (Y - A_hat))`` to the
    plain Euler step (:func:`guidance_term`), ``Y`` the prefix padded to ``H`` and ``W``
    :func:`prefix_weights`; the first ``delay`` actions of the result are the prefix's exactly.
    With all weights 0 (or ``max_guidance`` 0) it is :func:`euler_sample`, bit for bit. Costs
    one forward and one backward pass of ``denoise_fn`` per step.

    Args:
        denoise_fn: as in :func:`euler_sample`; it must be differentiable in ``x_t``.
        noise: ``[B, H, D]``.
        num_steps: ``N >= 1``.
        prefix: ``[B, P, D]``, ``P <= H``, finite: the previous chunk's unexecuted actions.
        delay: ``d`` in ``[0, P]``: the actions that execute while this chunk is sampled.
        weights: ``[H]`` or ``[B, H]`` guidance weights (default :func:`prefix_weights`).
        max_guidance: the clip ``beta >= 0`` of the guidance weight (5 in real-time chunking).
        prediction: as in :func:`euler_sample`.
        t_eps: as in :func:`euler_sample`.

    Returns:
        ``[B, H, D]`` in ``noise``'s dtype.
    """
    grid = _setup(noise, num_steps, prediction, t_eps)
    prefix, delay = _check_prefix(noise, prefix, delay)
    b, h, d = noise.shape
    if not max_guidance >= 0.0 or not math.isfinite(max_guidance):
        raise ValueError(f"max_guidance must be finite and >= 0; got {max_guidance}")
    if weights is None:
        weights = prefix_weights(h, prefix.shape[1], delay)
    weights = weights.to(noise.device, torch.float32)
    if weights.shape not in ((h,), (b, h)):
        raise ValueError(f"weights must be [H={h}] or [B={b}, H={h}]; got {tuple(weights.shape)}")
    weights = (weights if weights.ndim == 2 else weights.expand(b, h))[..., None]
    target = torch.cat([prefix, prefix.new_zeros(b, h - prefix.shape[1], d)], dim=1)
    guided = max_guidance > 0.0 and bool((weights != 0).any())
    x = noise.float()
    for t, t_next in itertools.pairwise(grid):
        if guided:
            pred, g = guidance_term(
                denoise_fn, x, t, target, weights, prediction=prediction, t_eps=t_eps,
                dtype=noise.dtype,
            )  # fmt: skip
            step = _euler_step(pred, x, t, t_next - t, prediction, t_eps)
            x = step + ((t_next - t) * _guidance_weight(t, max_guidance)) * g
        else:
            pred = _call(denoise_fn, x, t, noise.dtype)
            x = _euler_step(pred, x, t, t_next - t, prediction, t_eps)
    return _freeze(x, prefix, delay).to(noise.dtype)


def prefix_euler_sample(
    denoise_fn: DenoiseFn,
    noise: Tensor,
    num_steps: int,
    *,
    prefix: Tensor,
    delay: int,
    prediction: str = "action",
    t_eps: float | None = None,
) -> Tensor:
    """Euler sampling with the first ``delay`` actions given clean (training-time real-time
    chunking).

    At every step the first ``delay`` positions of ``x_t`` are the prefix's actions, and only
    the others move; ``denoise_fn`` must be one trained with such clean prefixes and told of
    them by its caller (:meth:`aml.head.AMLHead.predict_action` passes the DiT a ``clean``
    mask). With ``delay`` 0 it is :func:`euler_sample`, bit for bit. One network call per step.

    Args:
        denoise_fn: as in :func:`euler_sample`, told of the clean prefix by its caller.
        noise: ``[B, H, D]``.
        num_steps: ``N >= 1``.
        prefix: ``[B, P, D]``, ``P <= H``; only its first ``delay`` actions are read.
        delay: ``d`` in ``[0, P]``.
        prediction: as in :func:`euler_sample`.
        t_eps: as in :func:`euler_sample`.

    Returns:
        ``[B, H, D]`` in ``noise``'s dtype.
    """
    grid = _setup(noise, num_steps, prediction, t_eps)
    prefix, delay = _check_prefix(noise, prefix, delay)
    x = _freeze(noise.float(), prefix, delay)
    for t, t_next in itertools.pairwise(grid):
        pred = _call(denoise_fn, x, t, noise.dtype)
        x = _freeze(_euler_step(pred, x, t, t_next - t, prediction, t_eps), prefix, delay)
    return x.to(noise.dtype)
