"""``AMLHead``: the action expert with its training loss and few-step sampler.

Glossary: B batch, H horizon, D action dim, L context tokens, Cc context channels, Cq state dim.

``prediction="action"`` is Action Manifold Learning: the DiT predicts the clean chunk ``A_hat``
and is trained with the velocity-consistent loss ``w(t) ||A_hat - A||^2``. ``"velocity"`` is
the GR00T N1.5 baseline (target ``A - eps``, Beta(1.5, 1) times) and ``"noise"`` the eps
baseline; all three use the same :class:`~aml.dit.DiT`, so comparisons isolate the target.
Sampling is Euler (or Heun) from ``t = 0`` to ``1`` in ``num_inference_steps`` steps, with the
context keys/values computed once per call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from aml.dit import DiT
from aml.flow import (
    PREDICTIONS,
    BetaTime,
    LogitNormalTime,
    TimeSampler,
    expand_mask,
    flow_matching_loss,
    interpolate,
    time_sampler_from_config,
    to_action,
)
from aml.sampling import euler_sample, heun_sample
from geometry.io.checkpoint import PretrainedMixin
from geometry.layers.shapes import check_shape

__all__ = ["PRESETS", "AMLHead", "AMLOutput", "default_time_sampler"]

#: Architecture presets. ``"paper"`` is the paper's 16-layer action expert of about 0.16B
#: parameters; ``"small"`` trains on a CPU in minutes.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"hidden_dim": 576, "depth": 16, "num_heads": 9},
    "small": {"hidden_dim": 128, "depth": 4, "num_heads": 4},
}

_SAMPLERS = {"euler": euler_sample, "heun": heun_sample}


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


class AMLHead(PretrainedMixin, nn.Module):
    """Action expert ``V_theta(phi, A_t, q)`` with its loss and sampler.

    Args:
        action_dim: ``D``.
        horizon: ``H``, actions per chunk.
        context_dim: ``Cc`` of the conditioning tokens.
        state_dim: ``Cq`` of the robot state (0: none).
        num_state_tokens: state tokens when state is ``[B, S, Cq]``.
        hidden_dim: DiT width.
        depth: DiT blocks.
        num_heads: attention heads.
        mlp_ratio: MLP width over ``hidden_dim``.
        prediction: ``"action"`` (AML), ``"velocity"`` (GR00T) or ``"noise"``.
        time_sampler: training time distribution; ``None`` picks
            :func:`default_time_sampler` for ``prediction``.
        num_inference_steps: default number of sampler steps (paper: 4).
        t_eps: clamp of ``1 - t`` (and ``t``) in the loss (JiT: 0.05).
        sample_t_eps: the same clamp in sampling; ``None`` (default) lands exactly on the last
            prediction.
        sampler: ``"euler"`` (paper) or ``"heun"``.
        loss_space: ``"velocity"`` (default; AML's loss for a-prediction) or ``"target"``
            (plain MSE in the prediction's own space).
        adaln: ``"zero"`` (AdaLN-Zero) or ``"scale_shift"`` (GR00T).
        cross_attention: ``"every"`` block or ``"interleave"`` (GR00T).
        context_norm: LayerNorm on the context (GR00T's ``vlln``).
        dropout: MLP dropout.
        fused_attn: SDPA (True) or the plain-math reference attention.

    Example:
        >>> head = AMLHead(action_dim=7, horizon=8, context_dim=32, state_dim=8, **PRESETS["small"])
        >>> out = head(torch.randn(2, 5, 32), torch.randn(2, 8, 7), state=torch.randn(2, 8))
        >>> head.predict_action(torch.randn(2, 5, 32), state=torch.randn(2, 8)).shape
        torch.Size([2, 8, 7])
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        context_dim: int,
        *,
        state_dim: int = 0,
        num_state_tokens: int = 1,
        hidden_dim: int = 256,
        depth: int = 4,
        num_heads: int = 4,
        mlp_ratio: float = 4.0,
        prediction: str = "action",
        time_sampler: TimeSampler | dict | None = None,
        num_inference_steps: int = 4,
        t_eps: float = 0.05,
        sample_t_eps: float | None = None,
        sampler: str = "euler",
        loss_space: str = "velocity",
        adaln: str = "zero",
        cross_attention: str = "every",
        context_norm: bool = True,
        dropout: float = 0.0,
        fused_attn: bool = True,
    ) -> None:
        super().__init__()
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}; got {prediction!r}")
        if sampler not in _SAMPLERS:
            raise ValueError(f"sampler must be one of {sorted(_SAMPLERS)}; got {sampler!r}")
        if loss_space not in ("velocity", "target"):
            raise ValueError(f"loss_space must be 'velocity' or 'target'; got {loss_space!r}")
        if not isinstance(num_inference_steps, int) or num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be an int >= 1; got {num_inference_steps}")
        if not t_eps > 0:
            raise ValueError(f"t_eps must be positive; got {t_eps}")
        if isinstance(time_sampler, dict):
            time_sampler = time_sampler_from_config(time_sampler)
        self.time_sampler = time_sampler or default_time_sampler(prediction)
        self.config["time_sampler"] = self.time_sampler  # the resolved default is saved
        self.prediction, self.num_inference_steps = prediction, num_inference_steps
        self.t_eps, self.sample_t_eps = t_eps, sample_t_eps
        self.sampler, self.loss_space = sampler, loss_space
        self.action_dim, self.horizon, self.context_dim = action_dim, horizon, context_dim
        self.state_dim = state_dim
        self.model = DiT(
            action_dim,
            horizon,
            context_dim,
            state_dim=state_dim,
            num_state_tokens=num_state_tokens,
            hidden_dim=hidden_dim,
            depth=depth,
            num_heads=num_heads,
            mlp_ratio=mlp_ratio,
            adaln=adaln,
            cross_attention=cross_attention,
            context_norm=context_norm,
            dropout=dropout,
            fused_attn=fused_attn,
        )

    @classmethod
    def from_preset(
        cls, name: str, *, action_dim: int, horizon: int, context_dim: int, **kwargs: Any
    ) -> AMLHead:
        """Build from :data:`PRESETS` (``"paper"`` or ``"small"``); ``kwargs`` override it."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
        return cls(action_dim, horizon, context_dim, **{**PRESETS[name], **kwargs})

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ------------------------------------------------------------------ training

    def _check_inputs(self, context: Tensor, context_mask: Tensor | None) -> dict[str, int]:
        dims = check_shape("context", context, ("B", "L", self.context_dim))
        if context_mask is not None:
            check_shape("context_mask", context_mask, ("B", "L"), dims)
        return dims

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
        generator: torch.Generator | None = None,
    ) -> AMLOutput:
        """Training loss on a batch of action chunks.

        Args:
            context: ``[B, L, Cc]`` conditioning tokens ``phi``.
            actions: ``[B, H, D]`` clean action chunks ``A``.
            state: ``[B, Cq]`` (or ``[B, S, Cq]``) robot state ``q``.
            context_mask: ``[B, L]`` bool, True = valid token.
            action_mask: bool, True = valid: ``[B, H, D]``, ``[B, D]`` (padded action dims) or
                ``[B, H]`` (padded steps, ``~action_is_pad``).
            noise: ``[B, H, D]``; drawn from ``N(0, I)`` when omitted.
            t: ``[B]`` times; drawn from ``time_sampler`` when omitted.
            generator: randomness for ``noise`` and ``t``.

        Returns:
            :class:`AMLOutput` with the scalar ``loss``.
        """
        dims = self._check_inputs(context, context_mask)
        check_shape("actions", actions, ("B", self.horizon, self.action_dim), dims)
        b = dims["B"]
        if noise is None:
            noise = torch.randn(
                actions.shape, generator=generator, device=actions.device, dtype=torch.float32
            )
        else:
            check_shape("noise", noise, ("B", self.horizon, self.action_dim), dims)
        if t is None:
            t = self.time_sampler(b, generator=generator, device=actions.device)
        else:
            check_shape("t", t, ("B",), dims)
        mask = expand_mask(action_mask, actions, "action_mask")
        x_t = interpolate(actions, noise, t)
        pred = self.model(
            x_t.to(context.dtype), t, context=context, context_mask=context_mask, state=state
        )
        loss = flow_matching_loss(
            pred,
            actions,
            noise,
            t,
            prediction=self.prediction,
            mask=mask,
            t_eps=self.t_eps,
            space=self.loss_space,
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
    ) -> Tensor:
        """Sample action chunks.

        Args:
            context: ``[B, L, Cc]``.
            state: ``[B, Cq]`` (or ``[B, S, Cq]``).
            context_mask: ``[B, L]`` bool.
            num_steps: sampler steps (default ``num_inference_steps``).
            noise: ``[B, H, D]`` starting noise (drawn when omitted).
            generator: randomness for ``noise``.

        Returns:
            ``[B, H, D]`` float32 action chunks.
        """
        dims = self._check_inputs(context, context_mask)
        shape = (dims["B"], self.horizon, self.action_dim)
        if noise is None:
            noise = torch.randn(shape, generator=generator, device=context.device)
        else:
            check_shape("noise", noise, ("B", self.horizon, self.action_dim), dims)
        cache = self.model.encode_context(context, context_mask)

        def denoise(x_t: Tensor, t: Tensor) -> Tensor:
            return self.model(x_t.to(context.dtype), t, cache=cache, state=state)

        steps = self.num_inference_steps if num_steps is None else num_steps
        sample = _SAMPLERS[self.sampler](
            denoise, noise.float(), steps, prediction=self.prediction, t_eps=self.sample_t_eps
        )
        return sample
