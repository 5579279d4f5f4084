"""Flow-matching math for action chunks: interpolation, conversions, losses, time samplers.

Glossary: B batch, H action horizon (chunk length), D action dim; ``...`` any trailing dims.

Time convention (the paper's, GR00T's and JiT's), written once here: ``t = 0`` is pure noise,
``t = 1`` is data, and

    x_t = t * A + (1 - t) * eps,        v = dx_t/dt = A - eps.

A network may predict the clean action ``A`` (AML's a-prediction), the velocity ``v``
(GR00T's v-prediction) or the noise ``eps``. Given ``x_t`` and ``t`` any one determines the
other two (JiT's table of nine conversions):

    from A:    v = (A - x_t) / (1 - t)          eps = (x_t - t A) / (1 - t)
    from v:    A = x_t + (1 - t) v              eps = x_t - t v
    from eps:  A = (x_t - (1 - t) eps) / t      v = (x_t - eps) / t

Divisions by ``1 - t`` are clamped at ``t_eps`` (``1 - t >= t_eps``, JiT uses 0.05); divisions
by ``t`` (only needed from noise) are clamped the same way (``t >= t_eps``). Inside
``[t_eps, 1 - t_eps]`` the clamps are inactive and all conversions are exact inverses.
``t_eps=None`` (or 0) disables the clamps.

The AML loss (velocity-consistent, reweighted) compares velocities implied by the predicted and
the true clean action:

    v_hat = (A_hat - x_t) / (1 - t),   v = (A - x_t) / (1 - t),
    L = ||v_hat - v||^2 = w(t) ||A_hat - A||^2,   w(t) = 1 / max(1 - t, t_eps)^2.

All arithmetic here runs in float32 (or float64 when given), also under bf16 autocast. Every
function refuses a ``t`` outside ``[0, 1]`` (or NaN), naming its range.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Literal

import torch
from torch import Tensor

from geometry.layers.masking import zero_masked
from geometry.layers.shapes import check_shape

__all__ = [
    "PREDICTIONS",
    "BetaTime",
    "LogitNormalTime",
    "Prediction",
    "TimeSampler",
    "UniformTime",
    "expand_mask",
    "flow_matching_loss",
    "from_reversed_denoiser",
    "from_reversed_time",
    "interpolate",
    "reversed_velocity",
    "target_for",
    "time_sampler_from_config",
    "to_action",
    "to_noise",
    "to_reversed_time",
    "to_velocity",
    "velocity_consistent_loss",
]

Prediction = Literal["action", "velocity", "noise"]
PREDICTIONS: tuple[str, ...] = ("action", "velocity", "noise")
Reduction = Literal["mean", "sum", "none"]


# ----------------------------------------------------------------------------- helpers


def _check_prediction(prediction: str) -> None:
    if prediction not in PREDICTIONS:
        raise ValueError(f"prediction must be one of {PREDICTIONS}; got {prediction!r}")


def _float(x: Tensor) -> Tensor:
    """Upcast to float32 unless already float32/float64."""
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def _check_time(t: Tensor, name: str = "t") -> None:
    """Raise ``ValueError`` unless every entry of ``t`` lies in ``[0, 1]`` (NaN does not).

    Meta tensors carry no values and pass, as do traces under ``torch.compile``; eagerly the
    check costs one device-to-host sync.
    """
    if t.device.type == "meta" or t.numel() == 0 or torch.compiler.is_compiling():
        return  # no values to read (or, while compiling, no graph break for one)
    if not bool(((t >= 0) & (t <= 1)).all()):
        tf = t.detach().double()
        raise ValueError(
            f"{name} must lie in [0, 1] (0 = noise, 1 = data); got min {tf.min().item():.6g}, "
            f"max {tf.max().item():.6g}, {int(tf.isnan().sum())} NaN"
        )


def _check_t_eps(t_eps: float | None, *, allow_off: bool = True) -> None:
    """``t_eps`` must lie in ``(0, 1)``; ``None`` or 0 (clamps off) only where ``allow_off``."""
    if allow_off and (t_eps is None or t_eps == 0):
        return
    if isinstance(t_eps, bool) or not isinstance(t_eps, int | float) or not 0.0 < t_eps < 1.0:
        off = " (None disables the clamp)" if allow_off else ""
        raise ValueError(f"t_eps must lie in (0, 1){off}; got {t_eps!r}")


def _time(t: Tensor, like: Tensor) -> Tensor:
    """Check ``t [B]`` against ``like [B, ...]`` and reshape to broadcast over ``like``."""
    check_shape("t", t, (like.shape[0],))
    _check_time(t)
    return (
        _float(t)
        .to(like.dtype if like.dtype == torch.float64 else torch.float32)
        .reshape(-1, *([1] * (like.ndim - 1)))
    )


def _one_minus(t: Tensor, t_eps: float | None) -> Tensor:
    s = 1.0 - t
    return s if not t_eps else s.clamp_min(t_eps)


def _t_floor(t: Tensor, t_eps: float | None) -> Tensor:
    return t if not t_eps else t.clamp_min(t_eps)


def _same_shape(name: str, x: Tensor, ref_name: str, ref: Tensor) -> None:
    if x.shape != ref.shape:
        raise ValueError(
            f"{name} must have the shape of {ref_name} {tuple(ref.shape)}; got {tuple(x.shape)}"
        )


# ----------------------------------------------------------------------------- interpolation


def interpolate(actions: Tensor, noise: Tensor, t: Tensor) -> Tensor:
    """Point on the straight path from noise (``t = 0``) to data (``t = 1``).

    Args:
        actions: ``[B, ...]`` clean actions ``A``.
        noise: ``[B, ...]`` noise ``eps``, same shape as ``actions``.
        t: ``[B]`` times in ``[0, 1]``.

    Returns:
        ``x_t = t * A + (1 - t) * eps``, ``[B, ...]`` in float32.
    """
    _same_shape("noise", noise, "actions", actions)
    a, e = _float(actions), _float(noise)
    tt = _time(t, a)
    return tt * a + (1.0 - tt) * e


# ----------------------------------------------------------------------------- conversions


def to_action(
    pred: Tensor, x_t: Tensor, t: Tensor, prediction: str, t_eps: float | None = 0.05
) -> Tensor:
    """Clean action implied by a network output of type ``prediction``.

    Args:
        pred: ``[B, ...]`` network output.
        x_t: ``[B, ...]`` noisy input it was computed from.
        t: ``[B]`` times.
        prediction: ``"action"``, ``"velocity"`` or ``"noise"``: what ``pred`` is.
        t_eps: clamp of the ``1 - t`` and ``t`` denominators; ``None`` disables it.

    Returns:
        ``A_hat``, ``[B, ...]`` float32.
    """
    _check_prediction(prediction)
    _check_t_eps(t_eps)
    _same_shape("pred", pred, "x_t", x_t)
    p, x = _float(pred), _float(x_t)
    tt = _time(t, x)
    if prediction == "action":
        return p
    if prediction == "velocity":
        return x + _one_minus(tt, t_eps) * p
    return (x - _one_minus(tt, t_eps) * p) / _t_floor(tt, t_eps)


def to_velocity(
    pred: Tensor, x_t: Tensor, t: Tensor, prediction: str, t_eps: float | None = 0.05
) -> Tensor:
    """Velocity ``dx_t/dt`` implied by a network output of type ``prediction``.

    Args:
        pred: ``[B, ...]`` network output.
        x_t: ``[B, ...]`` noisy input.
        t: ``[B]`` times.
        prediction: ``"action"``, ``"velocity"`` or ``"noise"``.
        t_eps: clamp of the denominators; ``None`` disables it.

    Returns:
        ``v_hat``, ``[B, ...]`` float32.
    """
    _check_prediction(prediction)
    _check_t_eps(t_eps)
    _same_shape("pred", pred, "x_t", x_t)
    p, x = _float(pred), _float(x_t)
    tt = _time(t, x)
    if prediction == "action":
        return (p - x) / _one_minus(tt, t_eps)
    if prediction == "velocity":
        return p
    return (x - p) / _t_floor(tt, t_eps)


def to_noise(
    pred: Tensor, x_t: Tensor, t: Tensor, prediction: str, t_eps: float | None = 0.05
) -> Tensor:
    """Noise ``eps`` implied by a network output of type ``prediction``.

    Args:
        pred: ``[B, ...]`` network output.
        x_t: ``[B, ...]`` noisy input.
        t: ``[B]`` times.
        prediction: ``"action"``, ``"velocity"`` or ``"noise"``.
        t_eps: clamp of the denominators; ``None`` disables it.

    Returns:
        ``eps_hat``, ``[B, ...]`` float32.
    """
    _check_prediction(prediction)
    _check_t_eps(t_eps)
    _same_shape("pred", pred, "x_t", x_t)
    p, x = _float(pred), _float(x_t)
    tt = _time(t, x)
    if prediction == "action":
        return (x - tt * p) / _one_minus(tt, t_eps)
    if prediction == "velocity":
        return x - tt * p
    return p


def target_for(prediction: str, actions: Tensor, noise: Tensor) -> Tensor:
    """The regression target of a prediction type: ``A``, ``A - eps`` or ``eps``."""
    _check_prediction(prediction)
    _same_shape("noise", noise, "actions", actions)
    a, e = _float(actions), _float(noise)
    return {"action": a, "velocity": a - e, "noise": e}[prediction]


# ----------------------------------------------------------------------------- masks and losses


def expand_mask(mask: Tensor | None, like: Tensor, name: str = "mask") -> Tensor | None:
    """Broadcast a validity mask to the shape of ``like [B, H, D]`` explicitly.

    Accepted shapes: ``[B, H, D]``; ``[B, D]`` (padded action dims, the same for every step);
    ``[B, H]`` (padded chunk steps, LeRobot's ``~action_is_pad``). A 2-D mask is ambiguous when
    ``H == D`` and raises; pass the full ``[B, H, D]`` mask then. For other ranks of ``like``
    the mask must have exactly its shape.

    Raises:
        ValueError: on a non-bool mask or any other shape.
    """
    if mask is None:
        return None
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        got = mask.dtype if isinstance(mask, Tensor) else type(mask)
        raise ValueError(f"{name} must be a bool tensor (True = valid); got {got}")
    shape = tuple(like.shape)
    if mask.shape == like.shape:
        return mask
    if like.ndim == 3 and mask.ndim == 2:
        b, h, d = shape
        if mask.shape[0] == b and h == d and mask.shape[1] == h:
            raise ValueError(
                f"{name} of shape {tuple(mask.shape)} is ambiguous because H == D == {h}; pass "
                f"a [B, H, D] mask (mask[:, :, None] for padded steps, mask[:, None, :] for "
                "padded dims)"
            )
        if mask.shape == (b, d):
            return mask[:, None, :].expand(shape)
        if mask.shape == (b, h):
            return mask[:, :, None].expand(shape)
    expected = f"[B, H, D] = {shape}, [B, D] or [B, H]" if like.ndim == 3 else f"{shape}"
    raise ValueError(f"{name} must be {expected}; got {tuple(mask.shape)}")


def _zero_masked(mask: Tensor | None, *xs: Tensor) -> tuple[Tensor, ...]:
    """Replace padded entries by 0 *before* any arithmetic (:func:`geometry.layers.zero_masked`),
    so that inf/NaN there reach neither the loss nor the gradient (``where`` after the
    arithmetic would still give ``NaN * 0`` gradients)."""
    return tuple(zero_masked(x, mask) for x in xs)


def _reduce(err: Tensor, mask: Tensor | None, reduction: str) -> Tensor:
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"reduction must be 'mean', 'sum' or 'none'; got {reduction!r}")
    if mask is not None:
        # where (not multiply) so that inf/NaN in padded entries cannot leak into the loss
        # or its gradient.
        err = torch.where(mask, err, torch.zeros_like(err))
    if reduction == "none":
        return err
    if reduction == "sum":
        return err.sum()
    count = err.numel() if mask is None else mask.sum()
    return err.sum() / torch.clamp(torch.as_tensor(count, device=err.device), min=1)


def velocity_consistent_loss(
    pred_action: Tensor,
    actions: Tensor,
    x_t: Tensor,
    t: Tensor,
    *,
    mask: Tensor | None = None,
    t_eps: float = 0.05,
    reduction: str = "mean",
) -> Tensor:
    """AML's velocity-consistent loss for a clean-action prediction.

    ``||v_hat - v||^2`` with ``v_hat = (A_hat - x_t)/(1 - t)`` and ``v = (A - x_t)/(1 - t)``,
    the ``1 - t`` clamped at ``t_eps``; equal to ``w(t) ||A_hat - A||^2`` with
    ``w(t) = 1/max(1 - t, t_eps)^2``.

    Args:
        pred_action: ``[B, H, D]`` (or ``[B, ...]``) predicted clean actions ``A_hat``.
        actions: same shape, the data ``A``.
        x_t: same shape, the network's noisy input.
        t: ``[B]`` times.
        mask: bool, True = valid: ``[B, H, D]``, ``[B, D]`` or ``[B, H]``.
        t_eps: clamp of ``1 - t``, in ``(0, 1)``.
        reduction: ``"mean"`` over valid entries, ``"sum"``, or ``"none"`` (elementwise,
            masked entries zero).

    Returns:
        A float32 scalar (or the elementwise loss for ``"none"``).
    """
    _check_t_eps(t_eps, allow_off=False)
    _same_shape("actions", actions, "pred_action", pred_action)
    _same_shape("x_t", x_t, "pred_action", pred_action)
    m = expand_mask(mask, pred_action)
    pred_action, actions, x_t = _zero_masked(m, pred_action, actions, x_t)
    v_hat = to_velocity(pred_action, x_t, t, "action", t_eps)
    v = to_velocity(actions, x_t, t, "action", t_eps)
    return _reduce((v_hat - v).square(), m, reduction)


def flow_matching_loss(
    pred: Tensor,
    actions: Tensor,
    noise: Tensor,
    t: Tensor,
    *,
    prediction: str,
    mask: Tensor | None = None,
    t_eps: float = 0.05,
    reduction: str = "mean",
    space: str = "velocity",
) -> Tensor:
    """Flow-matching loss for any prediction type.

    ``space="velocity"`` (default) converts the prediction to a velocity and compares it with
    the velocity implied by the data at the same ``x_t``; for ``prediction="action"`` this is
    exactly :func:`velocity_consistent_loss`, for ``"velocity"`` it is GR00T's
    ``||v_hat - (A - eps)||^2``, for ``"noise"`` it is ``||eps_hat - eps||^2 / max(t, t_eps)^2``.
    ``space="target"`` is plain MSE in the prediction's own space (``A``, ``A - eps`` or
    ``eps``): the unweighted x-loss and the classic eps-loss baselines.

    Args:
        pred: ``[B, H, D]`` network output.
        actions: same shape, clean actions.
        noise: same shape, the noise used to build ``x_t``.
        t: ``[B]`` times.
        prediction: what ``pred`` is: ``"action"``, ``"velocity"`` or ``"noise"``.
        mask: bool, True = valid: ``[B, H, D]``, ``[B, D]`` or ``[B, H]``.
        t_eps: clamp of the ``1 - t`` (and ``t``) denominators, in ``(0, 1)``.
        reduction: ``"mean"`` over valid entries, ``"sum"`` or ``"none"``.
        space: ``"velocity"`` or ``"target"``.

    Returns:
        A float32 scalar (or the elementwise loss for ``"none"``).
    """
    _check_prediction(prediction)
    _check_t_eps(t_eps, allow_off=False)
    if space not in ("velocity", "target"):
        raise ValueError(f"space must be 'velocity' or 'target'; got {space!r}")
    _same_shape("actions", actions, "pred", pred)
    _same_shape("noise", noise, "pred", pred)
    m = expand_mask(mask, pred)
    pred, actions, noise = _zero_masked(m, pred, actions, noise)
    if space == "target":
        return _reduce(
            (_float(pred) - target_for(prediction, actions, noise)).square(), m, reduction
        )
    x_t = interpolate(actions, noise, t)
    if prediction == "action":
        return velocity_consistent_loss(
            pred, actions, x_t, t, mask=m, t_eps=t_eps, reduction=reduction
        )
    v_hat = to_velocity(pred, x_t, t, prediction, t_eps)
    if prediction == "velocity":
        v = target_for("velocity", actions, noise)
    else:  # the same clamped conversion applied to the true noise
        v = to_velocity(noise, x_t, t, "noise", t_eps)
    return _reduce((v_hat - v).square(), m, reduction)


# ----------------------------------------------------------------------------- time samplers


class TimeSampler:
    """Base class: ``sampler(batch_size, *, generator=None, device=None) -> t [B]`` in ``[0, 1)``.

    Draws happen on the generator's device (CPU without one) and are then moved to ``device``,
    so a CPU generator gives the same times for any target device. Subclasses are dataclasses
    so their configuration round-trips through JSON (:meth:`to_config` /
    :func:`time_sampler_from_config`).
    """

    def __call__(
        self,
        batch_size: int,
        *,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ) -> Tensor:
        batch_size = operator.index(batch_size)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1; got {batch_size}")
        gen_device = generator.device if generator is not None else torch.device("cpu")
        t = self._sample(batch_size, generator, gen_device)
        # Rounding (sigmoid, s * (1 - u) in float32) can reach 1.0: clamp to the largest value
        # below 1 *in t's dtype* (a float64 nextafter would round back to 1.0 in float32).
        one = torch.ones((), dtype=t.dtype, device=t.device)
        t = torch.minimum(t.clamp_min(0.0), torch.nextafter(one, torch.zeros_like(one)))
        return t.to(device=device or gen_device)

    def _sample(self, n: int, generator, device) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def to_config(self) -> dict:
        return {"name": type(self).__name__, **asdict(self)}  # type: ignore[call-overload]


@dataclass(frozen=True)
class UniformTime(TimeSampler):
    """``t ~ U[0, 1)``."""

    def _sample(self, n, generator, device):
        return torch.rand(n, generator=generator, device=device)


@dataclass(frozen=True)
class LogitNormalTime(TimeSampler):
    """``t = sigmoid(mean + std * N(0, 1))`` (SD3/JiT); the defaults skew toward noise."""

    mean: float = -0.8
    std: float = 0.8

    def __post_init__(self) -> None:
        if self.std <= 0:
            raise ValueError(f"std must be positive; got {self.std}")

    def _sample(self, n, generator, device):
        z = torch.randn(n, generator=generator, device=device)
        return torch.sigmoid(self.mean + self.std * z)


_GAMMA_ROUNDS = 64  # Marsaglia-Tsang accepts > 95% per round: 64 rounds never run out


def _log_gamma_sample(shape: float, n: int, generator, device) -> Tensor:
    """``log X`` for ``n`` draws ``X ~ Gamma(shape, 1)``, float64, from ``generator`` only.

    Marsaglia and Tsang's squeeze-free method, vectorised: every round redraws the rejected
    entries. A shape below 1 is boosted, ``Gamma(a) = Gamma(a + 1) U^(1/a)``, in log space
    so that tiny draws do not underflow to 0.
    """
    a = shape + 1.0 if shape < 1.0 else shape
    d = a - 1.0 / 3.0
    c = 1.0 / math.sqrt(9.0 * d)
    out = torch.empty(n, dtype=torch.float64, device=device)
    pending = torch.arange(n, device=device)
    for _ in range(_GAMMA_ROUNDS):
        if pending.numel() == 0:
            break
        x = torch.randn(pending.numel(), generator=generator, device=device, dtype=torch.float64)
        u = torch.rand(pending.numel(), generator=generator, device=device, dtype=torch.float64)
        v = (1.0 + c * x) ** 3
        log_v = torch.log(v.clamp_min(torch.finfo(torch.float64).tiny))
        ok = (v > 0) & (torch.log(u) < 0.5 * x**2 + d - d * v + d * log_v)
        out[pending[ok]] = math.log(d) + log_v[ok]
        pending = pending[~ok]
    if pending.numel():  # pragma: no cover - probability below 1e-80 per draw
        raise RuntimeError(f"Gamma({shape}) rejection sampling did not finish")
    if shape < 1.0:
        u = 1.0 - torch.rand(n, generator=generator, device=device, dtype=torch.float64)
        out = out + torch.log(u) / shape  # u in (0, 1]
    return out


@dataclass(frozen=True)
class BetaTime(TimeSampler):
    """GR00T N1.5 / pi0 time sampling: ``u ~ Beta(alpha, beta)``, ``t = s * (1 - u)``.

    With the defaults ``Beta(1.5, 1)`` puts more mass near ``u = 1``, i.e. near noise
    (``t = 0``), and ``t`` lies in ``[0, s]``. GR00T writes ``t = (s - u) / s``, which is the
    same law up to the factor ``s`` but can fall to ``1 - 1/s < 0``; the pi0 form used here
    keeps ``t`` inside ``[0, 1)``. Draws come from the given generator alone: the inverse CDF
    when ``alpha`` or ``beta`` is 1, else ``X / (X + Y)`` with Gamma draws ``X, Y``.
    """

    alpha: float = 1.5
    beta: float = 1.0
    s: float = 0.999

    def __post_init__(self) -> None:
        if not (self.alpha > 0 and self.beta > 0):
            raise ValueError(f"alpha and beta must be positive; got {self.alpha}, {self.beta}")
        if not 0 < self.s < 1:
            raise ValueError(f"s must lie in (0, 1) so that t < 1; got {self.s}")

    def _sample(self, n, generator, device):
        if self.beta == 1.0 or self.alpha == 1.0:
            r = torch.rand(n, generator=generator, device=device, dtype=torch.float64)
            if self.beta == 1.0:  # inverse CDF of Beta(a, 1) is r^(1/a)
                u = r.pow(1.0 / self.alpha)
            else:  # Beta(1, b): 1 - r^(1/b)
                u = 1.0 - r.pow(1.0 / self.beta)
        else:  # X / (X + Y) = sigmoid(log X - log Y)
            log_x = _log_gamma_sample(self.alpha, n, generator, device)
            log_y = _log_gamma_sample(self.beta, n, generator, device)
            u = torch.sigmoid(log_x - log_y)
        return (self.s * (1.0 - u)).float()


_SAMPLERS = {cls.__name__: cls for cls in (UniformTime, LogitNormalTime, BetaTime)}


def time_sampler_from_config(config: dict) -> TimeSampler:
    """Rebuild a sampler from :meth:`TimeSampler.to_config`."""
    config = dict(config)
    name = config.pop("name", None)
    if name not in _SAMPLERS:
        raise ValueError(f"unknown time sampler {name!r}; expected one of {sorted(_SAMPLERS)}")
    return _SAMPLERS[name](**config)


# ----------------------------------------------------------------------------- reversed time


# Code ported from pi0, SmolVLA or LeRobot's flow policies runs time the other way: ``s = 1`` is
# noise, ``s = 0`` is data, ``x_s = s * eps + (1 - s) * A`` and the velocity target is
# ``u = dx_s/ds = eps - A``. The same point is ``x_t`` here with ``t = 1 - s``, and ``v = -u``.


def _check_reversed_time(s: Tensor, name: str) -> None:
    if not isinstance(s, Tensor) or not s.is_floating_point():
        kind = s.dtype if isinstance(s, Tensor) else type(s).__name__
        raise TypeError(f"{name} must be a floating-point tensor; got {kind}")
    if s.device.type == "meta" or s.numel() == 0:
        return
    if not bool(((s >= 0) & (s <= 1)).all()):
        sd = s.detach().double()
        raise ValueError(
            f"{name} must lie in [0, 1]; got min {sd.min().item():.6g}, "
            f"max {sd.max().item():.6g}, {int(sd.isnan().sum())} NaN"
        )


def from_reversed_time(s: Tensor) -> Tensor:
    """This library's time ``t = 1 - s`` for a reversed-convention time ``s`` (``s = 1`` noise).

    Args:
        s: any-shape floating-point tensor in ``[0, 1]``; ``s = 1`` is noise, ``s = 0`` data.

    Returns:
        ``t`` with the shape and dtype of ``s`` (``t = 0`` noise, ``t = 1`` data). Exact for
        ``s`` in ``[0.5, 1]`` and on dyadic grids ``k / 2^n``; elsewhere within one rounding.

    Raises:
        TypeError: ``s`` not a floating-point tensor.
        ValueError: an entry of ``s`` outside ``[0, 1]`` or NaN.
    """
    _check_reversed_time(s, "s")
    return 1.0 - s


def to_reversed_time(t: Tensor) -> Tensor:
    """The reversed-convention time ``s = 1 - t`` (``s = 1`` noise) for this library's ``t``.

    Args:
        t: any-shape floating-point tensor in ``[0, 1]``; ``t = 0`` is noise, ``t = 1`` data.

    Returns:
        ``s`` with the shape and dtype of ``t``; the inverse of :func:`from_reversed_time`.

    Raises:
        TypeError: ``t`` not a floating-point tensor.
        ValueError: an entry of ``t`` outside ``[0, 1]`` or NaN.
    """
    _check_reversed_time(t, "t")
    return 1.0 - t


def reversed_velocity(v: Tensor) -> Tensor:
    """Velocity in the other convention: ``u = -v`` (its own inverse, so also ``v = -u``).

    With ``x_t = t A + (1 - t) eps`` and ``x_s = s eps + (1 - s) A`` at ``s = 1 - t``,
    ``v = dx/dt = A - eps`` and ``u = dx/ds = eps - A``.

    Args:
        v: ``[B, ...]`` velocity ``A - eps`` (or a reversed velocity ``eps - A``).

    Returns:
        ``-v``, same shape and dtype.
    """
    if not isinstance(v, Tensor):
        raise TypeError(f"v must be a tensor; got {type(v).__name__}")
    return -v


def from_reversed_denoiser(
    denoise_fn: Callable[[Tensor, Tensor], Tensor], prediction: Prediction = "velocity"
) -> Callable[[Tensor, Tensor], Tensor]:
    """Wrap a reversed-convention network ``f(x_s, s)`` as this library's ``denoise_fn(x_t, t)``.

    The state is the same tensor in both conventions; only the time and the velocity's sign
    change: ``f`` is called at ``s = 1 - t`` and a velocity output ``u`` becomes ``v = -u``.
    Action and noise predictions mean the same thing in both conventions and pass unchanged.
    Pass the result to :func:`aml.sampling.euler_sample` with the same ``prediction``.

    Args:
        denoise_fn: ``(x_s [B, ...], s [B]) -> [B, ...]`` with ``s = 1`` noise, e.g. pi0's
            velocity head returning ``u = eps - A``.
        prediction: what ``denoise_fn`` returns: ``"velocity"`` (``eps - A``), ``"action"`` or
            ``"noise"``.

    Returns:
        ``(x_t [B, ...], t [B]) -> [B, ...]`` in this library's convention.

    Raises:
        TypeError: ``denoise_fn`` not callable.
        ValueError: an unknown ``prediction``; at call time, ``t`` outside ``[0, 1]``.
    """
    if not callable(denoise_fn):
        raise TypeError(f"denoise_fn must be callable; got {type(denoise_fn).__name__}")
    _check_prediction(prediction)

    def wrapped(x_t: Tensor, t: Tensor) -> Tensor:
        out = denoise_fn(x_t, to_reversed_time(t))
        return reversed_velocity(out) if prediction == "velocity" else out

    return wrapped
