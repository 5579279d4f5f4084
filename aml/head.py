"""``AMLHead``: the action expert with its training loss and few-step sampler.

Glossary: B batch, H horizon, D action dim, L context tokens, Cc context channels, Cq state dim.

``prediction="action"`` is Action Manifold Learning: the DiT predicts the clean chunk ``A_hat``
and is trained with the velocity-consistent loss ``w(t) ||A_hat - A||^2``. ``"velocity"`` is
the GR00T N1.5 baseline (target ``A - eps``, Beta(1.5, 1) times) and ``"noise"`` the eps
baseline; all three use the same :class:`~aml.dit.DiT`, so comparisons isolate the target.
Sampling is Euler from ``t = 0`` to ``1`` in ``num_inference_steps`` steps, with the context
keys/values computed once per call.

The head checks its inputs at the boundary: shapes, devices (every tensor on the context's)
and dtypes (context and state in the parameters' dtype unless ``torch.autocast`` is on; noise
and times floating point). Randomness comes from ``generator``, drawn on its own device and
moved, so a CPU generator gives the same noise and times whatever the context's device.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from aml.dit import DiT, Modulation
from aml.flow import (
    PREDICTIONS,
    BetaTime,
    LogitNormalTime,
    TimeSampler,
    _check_t_eps,
    expand_mask,
    flow_matching_loss,
    interpolate,
    time_sampler_from_config,
    to_action,
)
from aml.sampling import (
    check_num_steps,
    euler_sample,
    guided_euler_sample,
    prefix_euler_sample,
)
from geometry.io.checkpoint import PretrainedMixin
from geometry.io.config import ANY, retire_options
from geometry.layers import zero_masked
from geometry.layers.shapes import check_finite, check_shape

__all__ = ["PRESETS", "AMLHead", "AMLOutput", "default_time_sampler"]

#: Architecture presets. ``"paper"`` is the paper's 16-layer action expert of about 0.16B
#: parameters; ``"groot"`` the width of public GR00T-style action heads (512 wide, 8 layers,
#: 8 heads); ``"small"`` trains on a CPU in minutes.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"hidden_dim": 576, "depth": 16, "num_heads": 9},
    "groot": {"hidden_dim": 512, "depth": 8, "num_heads": 8},
    "small": {"hidden_dim": 128, "depth": 4, "num_heads": 4},
}


def default_time_sampler(prediction: str) -> TimeSampler:
    """JiT's logit-normal(-0.8, 0.8) for action and noise; GR00T's Beta(1.5, 1) for velocity."""
    return BetaTime() if prediction == "velocity" else LogitNormalTime()


@dataclass
class AMLOutput:
    """Result of a training forward pass.

    Attributes:
        loss: scalar training loss.
        pred: ``[B, H, D]`` raw network output (in the prediction space).
        pred_action: ``[B, H, D]`` the clean action it implies.
        t: ``[B]`` sampled times.
        noise: ``[B, H, D]`` noise used.
        action_mse: unweighted masked MSE of ``pred_action`` against the data (detached).
    """

    loss: Tensor
    pred: Tensor
    pred_action: Tensor
    t: Tensor
    noise: Tensor
    action_mse: Tensor

    def metrics(self) -> dict[str, float]:
        """Scalars for logging."""
        return {
            "loss": float(self.loss.detach()),
            "action_mse": float(self.action_mse),
            "t_mean": float(self.t.mean()),
        }


def _valid_tokens(context: Tensor, context_mask: Tensor | None) -> Tensor:
    """``context`` with its masked tokens zeroed: what the finiteness check looks at (a masked
    token may hold anything)."""
    return context if context_mask is None else zero_masked(context, context_mask)


class AMLHead(PretrainedMixin, nn.Module):
    """Action expert ``V_theta(phi, A_t, q)`` with its loss and sampler.

    Args:
        action_dim: ``D``.
        horizon: ``H``, actions per chunk.
        context_dim: ``Cc`` of the conditioning tokens.
        state_dim: ``Cq`` of the robot state, one token (0: none).
        hidden_dim: DiT width.
        depth: DiT blocks.
        num_heads: attention heads.
        prediction: ``"action"`` (AML), ``"velocity"`` (GR00T) or ``"noise"``.
        time_sampler: training time distribution (a :class:`~aml.flow.TimeSampler` or its
            config); ``None`` picks :func:`default_time_sampler` for ``prediction``.
        num_inference_steps: default number of Euler steps (paper: 4), any integral type.
        t_eps: clamp of ``1 - t`` (and ``t``) in the loss, in ``(0, 1)`` (JiT: 0.05).
            Sampling does not clamp, so the last step lands exactly on the prediction.
        realtime_max_delay: beyond the paper, training-time real-time chunking: each training
            chunk's first ``d ~ U{0..realtime_max_delay}`` actions are given clean (flow time
            1) and left out of the loss, so that :meth:`predict_action` can condition on the
            previous chunk's frozen actions with no extra network call. 0 (the default): off,
            the paper's training.

    Example:
        >>> head = AMLHead(action_dim=7, horizon=8, context_dim=32, state_dim=8, **PRESETS["small"])
        >>> out = head(torch.randn(2, 5, 32), torch.randn(2, 8, 7), state=torch.randn(2, 8))
        >>> head.predict_action(torch.randn(2, 5, 32), state=torch.randn(2, 8)).shape
        torch.Size([2, 8, 7])
    """

    @classmethod
    def _upgrade_config(cls, config: dict, *, where: str) -> dict:
        # options of earlier versions, each kept only in the one form that remains
        retired = dict(num_state_tokens=1, mlp_ratio=4.0, adaln="zero", cross_attention="every")
        retired.update(context_norm=True, dropout=0.0, sampler="euler", loss_space="velocity")
        retired.update(sample_t_eps=None, fused_attn=ANY)
        return retire_options(config, retired, owner=cls.__name__, where=where)

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        context_dim: int,
        *,
        state_dim: int = 0,
        hidden_dim: int = 256,
        depth: int = 4,
        num_heads: int = 4,
        prediction: str = "action",
        time_sampler: TimeSampler | dict | None = None,
        num_inference_steps: int = 4,
        t_eps: float = 0.05,
        realtime_max_delay: int = 0,
    ) -> None:
        super().__init__()
        if not 0 <= realtime_max_delay < horizon:
            raise ValueError(
                f"realtime_max_delay must be in [0, horizon {horizon}); got {realtime_max_delay}"
            )
        self.realtime_max_delay = realtime_max_delay
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}; got {prediction!r}")
        steps = check_num_steps(num_inference_steps, "num_inference_steps")
        _check_t_eps(t_eps, allow_off=False)
        if isinstance(time_sampler, dict):
            time_sampler = time_sampler_from_config(time_sampler)
        if time_sampler is not None and not isinstance(time_sampler, TimeSampler):
            raise TypeError(
                "time_sampler must be a TimeSampler, its config dict or None; got "
                f"{type(time_sampler).__name__}"
            )
        self.time_sampler = time_sampler or default_time_sampler(prediction)
        # the resolved values are saved, so that a checkpoint rebuilds exactly
        self.config["time_sampler"] = self.time_sampler
        self.config["num_inference_steps"] = steps
        self.prediction, self.num_inference_steps, self.t_eps = prediction, steps, t_eps
        self.action_dim, self.horizon, self.context_dim = action_dim, horizon, context_dim
        self.state_dim = state_dim
        self.model = DiT(
            action_dim,
            horizon,
            context_dim,
            state_dim=state_dim,
            hidden_dim=hidden_dim,
            depth=depth,
            num_heads=num_heads,
        )

    @classmethod
    def from_preset(
        cls, name: str, *, action_dim: int, horizon: int, context_dim: int, **kwargs: Any
    ) -> AMLHead:
        """Build from :data:`PRESETS` (``"paper"``, ``"groot"``, ``"small"``); ``kwargs`` win."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
        return cls(action_dim, horizon, context_dim, **{**PRESETS[name], **kwargs})

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @property
    def dtype(self) -> torch.dtype:
        """The parameters' dtype."""
        return self.model.action_in.weight.dtype

    # ------------------------------------------------------------------ boundary checks

    def _check_inputs(
        self,
        context: Tensor,
        context_mask: Tensor | None,
        state: Tensor | None,
        **others: Tensor | None,
    ) -> tuple[dict[str, int], Tensor, Tensor | None]:
        """Shapes of ``context``/``context_mask``; devices and dtypes of every tensor.

        Returns the bound sizes and ``context``/``state`` in the parameters' dtype (a cast
        happens only under autocast, where mixed dtypes are legal).
        """
        dims = check_shape("context", context, ("B", "L", self.context_dim))
        if context_mask is not None:
            check_shape("context_mask", context_mask, ("B", "L"), dims)
        tensors = {"context": context, "context_mask": context_mask, "state": state, **others}
        for name, x in tensors.items():
            if x is None:
                continue
            if not isinstance(x, Tensor):
                raise TypeError(f"{name} must be a torch.Tensor; got {type(x).__name__}")
            if x.device != context.device:
                raise ValueError(
                    f"{name} is on {x.device} but context is on {context.device}; "
                    "pass every input on one device"
                )
            if name.endswith("_mask"):
                continue  # bool, checked with its shape
            if not x.is_floating_point():
                raise TypeError(
                    f"{name} must be a floating-point tensor; got {x.dtype} "
                    f"(this head's parameters are {self.dtype})"
                )
        autocast = context.device.type != "meta" and torch.is_autocast_enabled(context.device.type)
        if autocast:
            return dims, context.to(self.dtype), None if state is None else state.to(self.dtype)
        for name, x in (("context", context), ("state", state)):
            if x is not None and x.dtype != self.dtype:
                raise TypeError(
                    f"{name} is {x.dtype} but this head's parameters are {self.dtype}; cast it "
                    f"(.to({self.dtype})) or run under torch.autocast"
                )
        return dims, context, state

    def _draw_noise(self, shape: tuple[int, ...], generator, device: torch.device) -> Tensor:
        """``N(0, I)`` float32 noise, drawn on the generator's device and moved to ``device``."""
        where = device if generator is None else generator.device
        return torch.randn(shape, generator=generator, device=where).to(device)

    # ------------------------------------------------------------------ training

    def forward(
        self,
        context: Tensor,
        actions: Tensor,
        *,
        state: Tensor | None = None,
        context_mask: Tensor | None = None,
        action_mask: Tensor | None = None,
        noise: Tensor | None = None,
        t: Tensor | None = None,
        delay: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> AMLOutput:
        """Training loss on a batch of action chunks.

        Args:
            context: ``[B, L, Cc]`` conditioning tokens ``phi``.
            actions: ``[B, H, D]`` clean action chunks ``A``, floating point.
            state: ``[B, Cq]`` robot state ``q``.
            context_mask: ``[B, L]`` bool, True = valid token.
            action_mask: bool, True = valid: ``[B, H, D]``, ``[B, D]`` (padded action dims) or
                ``[B, H]`` (padded steps, ``~action_is_pad``). Padded entries are replaced by
                zeros first, so inf/NaN there reach neither the loss nor any gradient; an
                inf/NaN in a valid entry raises.
            noise: ``[B, H, D]``; drawn from ``N(0, I)`` when omitted.
            t: ``[B]`` times in ``[0, 1]``; drawn from ``time_sampler`` when omitted.
            delay: ``[B]`` integer clean-prefix lengths in ``[0, realtime_max_delay]``
                (training-time real-time chunking only); drawn uniformly when omitted.
            generator: randomness for ``noise``, ``t`` and ``delay``.

        Returns:
            :class:`AMLOutput` with the scalar ``loss``.

        Raises:
            ValueError: a wrong shape, a tensor on another device than ``context``, ``t``
                outside ``[0, 1]``, an inf or NaN in ``actions`` (valid entries), ``context``
                (valid tokens), ``state`` or ``noise`` (one device-to-host sync; skipped under
                ``torch.compile``).
            TypeError: a non-floating tensor; ``context`` or ``state`` in another dtype than
                the parameters outside autocast.
        """
        dims, context, state = self._check_inputs(
            context, context_mask, state, actions=actions, noise=noise, t=t
        )
        check_shape("actions", actions, ("B", self.horizon, self.action_dim), dims)
        b = dims["B"]
        given_noise = noise  # drawn noise is finite: only the caller's is checked
        if noise is None:
            noise = self._draw_noise(tuple(actions.shape), generator, actions.device)
        else:
            check_shape("noise", noise, ("B", self.horizon, self.action_dim), dims)
        if t is None:
            t = self.time_sampler(b, generator=generator, device=actions.device)
        else:
            check_shape("t", t, ("B",), dims)
        mask = expand_mask(action_mask, actions, "action_mask")
        if mask is not None and mask.device != actions.device:
            raise ValueError(f"action_mask is on {mask.device} but actions on {actions.device}")
        actions = zero_masked(actions, mask)
        check_finite(
            actions=actions, context=_valid_tokens(context, context_mask), state=state,
            noise=given_noise,
        )  # fmt: skip
        x_t = interpolate(actions, noise, t)
        clean = self._training_prefix(delay, b, generator, actions.device)
        if clean is not None:
            # the prefix is given clean and is not learned: the loss sees only the rest
            x_t = torch.where(clean[..., None], actions.to(x_t.dtype), x_t)
            free = (~clean)[..., None].expand_as(actions)
            mask = free if mask is None else mask & free
        pred = self.model(
            x_t.to(self.dtype), t, context=context, context_mask=context_mask, state=state,
            clean=clean,
        )  # fmt: skip
        loss = flow_matching_loss(
            pred, actions, noise, t, prediction=self.prediction, mask=mask, t_eps=self.t_eps
        )
        pred_action = to_action(pred, x_t, t, self.prediction, self.t_eps)
        with torch.no_grad():
            err = (pred_action - actions.float()).square()
            if mask is not None:
                err = torch.where(mask, err, torch.zeros_like(err))
                mse = err.sum() / mask.sum().clamp(min=1)
            else:
                mse = err.mean()
        return AMLOutput(
            loss=loss, pred=pred, pred_action=pred_action, t=t, noise=noise, action_mse=mse
        )

    def _training_prefix(
        self, delay: Tensor | None, b: int, generator, device: torch.device
    ) -> Tensor | None:
        """``[B, H]`` bool, True on each chunk's clean prefix; ``None`` when off."""
        if self.realtime_max_delay == 0:
            if delay is not None:
                raise ValueError(
                    "delay was given but this head trains without real-time chunking "
                    "(realtime_max_delay=0)"
                )
            return None
        if delay is None:
            where = device if generator is None else generator.device
            high = self.realtime_max_delay + 1
            delay = torch.randint(0, high, (b,), generator=generator, device=where).to(device)
        else:
            check_shape("delay", delay, (b,))
            if delay.dtype.is_floating_point or delay.dtype == torch.bool:
                raise TypeError(f"delay must be an integer tensor; got {delay.dtype}")
            if delay.device != device:
                raise ValueError(f"delay is on {delay.device} but actions on {device}")
            lo, hi = int(delay.min()), int(delay.max())
            if lo < 0 or hi > self.realtime_max_delay:
                raise ValueError(
                    f"delay must be in [0, realtime_max_delay {self.realtime_max_delay}]; got "
                    f"values in [{lo}, {hi}]"
                )
        return torch.arange(self.horizon, device=device)[None] < delay[:, None]

    # ------------------------------------------------------------------ inference

    @torch.no_grad()
    def predict_action(
        self,
        context: Tensor,
        *,
        state: Tensor | None = None,
        context_mask: Tensor | None = None,
        num_steps: int | None = None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        prefix: Tensor | None = None,
        delay: int = 0,
        realtime: str = "auto",
        max_guidance: float = 5.0,
    ) -> Tensor:
        """Sample action chunks with Euler steps from ``t = 0`` to ``1``.

        With ``prefix`` (real-time chunking) the chunk continues the previous one: its first
        ``delay`` actions are ``prefix[:, :delay]`` exactly (they execute while this chunk is
        inferred) and the rest joins the overlap. ``realtime`` picks how:

        * ``"conditioned"``: the frozen actions are given to the network clean (flow time 1),
          which needs a head trained with ``realtime_max_delay >= delay``; one network call a
          step, as the plain sampler (:func:`~aml.sampling.prefix_euler_sample`).
        * ``"guided"``: training-free guidance towards the whole prefix with
          :func:`~aml.sampling.prefix_weights`, ``max_guidance`` its clip; a forward and a
          backward pass a step (:func:`~aml.sampling.guided_euler_sample`).
        * ``"auto"``: conditioned when this head was trained for ``delay``, else guided.

        Args:
            context: ``[B, L, Cc]``.
            state: ``[B, Cq]``.
            context_mask: ``[B, L]`` bool.
            num_steps: sampler steps, any integral type (default ``num_inference_steps``).
            noise: ``[B, H, D]`` floating-point starting noise (drawn when omitted).
            generator: randomness for ``noise``.
            prefix: ``[B, P, D]``, ``P <= H``, the previous chunk's unexecuted actions aligned
                with this chunk's first positions, in the same (normalised) action space.
            delay: ``d`` in ``[0, P]``, the actions that execute during inference.
            realtime: ``"auto"``, ``"conditioned"`` or ``"guided"`` (with ``prefix``).
            max_guidance: the guided mode's clip of the guidance weight (0: no guidance).

        Returns:
            ``[B, H, D]`` float32 action chunks.

        Raises:
            ValueError, TypeError: as :meth:`forward` (an inf or NaN in a valid ``context``
                token, ``state`` or ``noise`` raises rather than reaching the robot as NaN
                actions); ``num_steps`` outside ``[1, MAX_NUM_STEPS]`` or not integral; a
                ``delay`` without ``prefix``, outside ``[0, P]``, or above
                ``realtime_max_delay`` in the conditioned mode.
        """
        dims, context, state = self._check_inputs(
            context, context_mask, state, noise=noise, prefix=prefix
        )
        mode = self._realtime_mode(prefix, delay, realtime)
        if prefix is not None:
            check_shape("prefix", prefix, ("B", "P", self.action_dim), dims)
            if dims["P"] > self.horizon:
                raise ValueError(
                    f"prefix holds {dims['P']} actions, more than the horizon {self.horizon}"
                )
        steps = self.num_inference_steps if num_steps is None else check_num_steps(num_steps)
        shape = (dims["B"], self.horizon, self.action_dim)
        if noise is not None:
            check_shape("noise", noise, ("B", self.horizon, self.action_dim), dims)
        # drawn noise is finite: only the caller's is checked
        check_finite(
            context=_valid_tokens(context, context_mask), state=state, noise=noise, prefix=prefix
        )
        if noise is None:
            noise = self._draw_noise(shape, generator, context.device)
        cache = self.model.encode_context(context, context_mask)
        # the sampler's times are known ahead and shared by the batch: their modulations (and
        # time 1's, for a clean prefix) are one row each, computed once per grid
        b = dims["B"]
        every_step = self.step_modulations(steps, context.device)
        step = iter(range(steps))
        clean = clean_mod = None
        if mode == "conditioned" and delay > 0:
            clean = (torch.arange(self.horizon, device=context.device) < delay).expand(b, -1)
            clean_mod = every_step.select(steps, steps + 1)

        def denoise(x_t: Tensor, t: Tensor) -> Tensor:
            k = next(step)
            mod = every_step.select(k, k + 1)
            return self.model(
                x_t.to(self.dtype), t, cache=cache, state=state, modulation=mod, clean=clean,
                clean_modulation=clean_mod,
            )  # fmt: skip

        x0, kind = noise.float(), self.prediction
        if mode == "conditioned":
            return prefix_euler_sample(
                denoise, x0, steps, prefix=prefix, delay=delay, prediction=kind
            )
        if mode == "guided":
            return guided_euler_sample(
                denoise, x0, steps, prefix=prefix, delay=delay, prediction=kind,
                max_guidance=max_guidance,
            )  # fmt: skip
        return euler_sample(denoise, x0, steps, prediction=kind)

    def step_modulations(self, num_steps: int, device: torch.device | str) -> Modulation:
        """The modulations :meth:`predict_action` gives each Euler step: one row per step time
        ``k / num_steps`` and a last row of time 1 (a clean prefix), shared by the batch and
        computed once per ``num_steps`` while the weights are unchanged
        (:meth:`~aml.dit.DiT.fixed_modulation`)."""
        steps = check_num_steps(num_steps)
        return self.model.fixed_modulation((*(k / steps for k in range(steps)), 1.0), device)

    def _realtime_mode(self, prefix: Tensor | None, delay: int, realtime: str) -> str | None:
        """The sampler a call asks for: ``None`` (plain), ``"conditioned"`` or ``"guided"``."""
        if realtime not in ("auto", "conditioned", "guided"):
            raise ValueError(
                f"realtime must be 'auto', 'conditioned' or 'guided'; got {realtime!r}"
            )
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise ValueError(f"delay must be an integer >= 0; got {delay!r}")
        if prefix is None:
            if delay:
                raise ValueError(f"delay {delay} needs the prefix it freezes; got prefix=None")
            return None
        trained = delay <= self.realtime_max_delay and self.realtime_max_delay > 0
        if realtime == "conditioned" and not trained:
            raise ValueError(
                f"realtime='conditioned' with delay {delay} needs a head trained with "
                f"realtime_max_delay >= {delay}; this one has {self.realtime_max_delay} (use "
                "realtime='guided')"
            )
        if realtime == "auto":
            return "conditioned" if trained else "guided"
        return realtime
