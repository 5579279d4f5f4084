"""A flow-matching action head laid out as public GR00T-style heads are: the speed reference.

:class:`ReferenceHead` is what :mod:`examples.benchmarks.head_speed` times ``AMLHead``
against. It follows the layout of GR00T N1.5's flow-matching action head (and of the heads
derived from it), written here from that description:

* the sequence is one state token, ``F`` learned *future tokens* and the ``H`` action tokens;
  the action tokens come from an action encoder that mixes the flow time into each token
  (``W3 swish(W2 [W1 a, sinusoid(t)])``) plus a learned position;
* every block is ``x + Attn(AdaLN(x, t))`` then ``x + FF(LN(x))``, where ``Attn`` is
  cross-attention from the tokens to the context (or, with ``interleave=True``, self-attention
  in every second block); the AdaLN scale and shift are regressed from the time embedding;
* the context's keys and values are projected *inside* every forward pass, so a sampler
  re-projects them at each step; nothing is cached across steps;
* the network predicts the velocity ``A - eps`` (training: Beta(1.5, 1) times, as GR00T) and
  the sampler takes ``num_inference_steps`` Euler steps from noise at ``t = 0``.

It is a working head (it trains and samples; ``tests/benchmarks/test_head_speed.py`` checks
that it learns), not a copy of any code base; its parameter count is what the benchmark
matches ``AMLHead``'s width to.
"""

from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from aml.flow import BetaTime
from aml.sampling import check_num_steps, time_grid
from geometry.layers.shapes import check_shape

__all__ = ["ReferenceHead"]


def _sinusoid(t: Tensor, dim: int) -> Tensor:
    """``[B] -> [B, dim]`` sinusoidal features of ``1000 t`` (the discretised flow time)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=t.device) / half)
    args = 1000.0 * t.float()[:, None] * freqs[None]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class _Attention(nn.Module):
    """Multi-head attention with separate Q, K, V projections (keys/values from ``source``)."""

    def __init__(self, dim: int, source_dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.to_q = nn.Linear(dim, dim)
        self.to_k = nn.Linear(source_dim, dim)
        self.to_v = nn.Linear(source_dim, dim)
        self.to_out = nn.Linear(dim, dim)

    def forward(self, x: Tensor, source: Tensor, key_mask: Tensor | None) -> Tensor:
        q, k, v = self.to_q(x), self.to_k(source), self.to_v(source)
        q, k, v = (rearrange(z, "b n (h d) -> b h n d", h=self.num_heads) for z in (q, k, v))
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.to_out(rearrange(out, "b h n d -> b n (h d)"))


class _Block(nn.Module):
    """``x + Attn(AdaLN(x, temb))``, then ``x + FF(LN(x))``."""

    def __init__(self, dim: int, context_dim: int, num_heads: int, cross: bool) -> None:
        super().__init__()
        self.cross = cross
        self.ada = nn.Linear(dim, 2 * dim)
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = _Attention(dim, context_dim if cross else dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-5)
        self.ff = nn.Sequential(
            nn.Linear(dim, 4 * dim), nn.GELU(approximate="tanh"), nn.Linear(4 * dim, dim)
        )

    def forward(self, x: Tensor, temb: Tensor, context: Tensor, mask: Tensor | None) -> Tensor:
        scale, shift = self.ada(F.silu(temb))[:, None].chunk(2, dim=-1)
        h = self.norm1(x) * (1 + scale) + shift
        x = x + (self.attn(h, context, mask) if self.cross else self.attn(h, h, None))
        return x + self.ff(self.norm2(x))


class ReferenceHead(nn.Module):
    """GR00T-style flow-matching action head (velocity prediction, no context cache).

    Args:
        action_dim: ``D``.
        horizon: ``H``.
        context_dim: ``Cc`` of the context tokens (the cross-attention's key/value input).
        state_dim: ``Cq`` (one state token).
        hidden_dim: width ``C``.
        depth: blocks.
        num_heads: attention heads.
        num_future_tokens: ``F`` learned tokens between the state and the actions (GR00T: 32).
        interleave: self-attention instead of cross-attention in every second block.
        num_inference_steps: Euler steps (GR00T: 4).
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        context_dim: int,
        *,
        state_dim: int,
        hidden_dim: int = 512,
        depth: int = 8,
        num_heads: int = 8,
        num_future_tokens: int = 32,
        interleave: bool = False,
        num_inference_steps: int = 4,
    ) -> None:
        super().__init__()
        if hidden_dim % num_heads:
            raise ValueError(f"hidden_dim ({hidden_dim}) must be divisible by num_heads")
        self.action_dim, self.horizon, self.context_dim = action_dim, horizon, context_dim
        self.state_dim, self.hidden_dim = state_dim, hidden_dim
        self.num_inference_steps = check_num_steps(num_inference_steps, "num_inference_steps")
        c = hidden_dim
        self.state_encoder = nn.Sequential(nn.Linear(state_dim, c), nn.ReLU(), nn.Linear(c, c))
        self.action_w1 = nn.Linear(action_dim, c)
        self.action_w2 = nn.Linear(2 * c, c)
        self.action_w3 = nn.Linear(c, c)
        self.future_tokens = nn.Parameter(0.02 * torch.randn(num_future_tokens, c))
        self.action_pos = nn.Parameter(0.02 * torch.randn(horizon, c))
        self.time_embed = nn.Sequential(nn.Linear(256, c), nn.SiLU(), nn.Linear(c, c))
        self.context_norm = nn.LayerNorm(context_dim)
        self.blocks = nn.ModuleList(
            _Block(c, context_dim, num_heads, cross=not (interleave and i % 2))
            for i in range(depth)
        )
        self.norm_out = nn.LayerNorm(c, elementwise_affine=False, eps=1e-6)
        self.ada_out = nn.Linear(c, 2 * c)
        self.proj_out = nn.Linear(c, c)
        self.action_decoder = nn.Sequential(nn.Linear(c, c), nn.ReLU(), nn.Linear(c, action_dim))
        self.time_sampler = BetaTime()

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def velocity(
        self, x_t: Tensor, t: Tensor, context: Tensor, state: Tensor, mask: Tensor | None = None
    ) -> Tensor:
        """Predicted velocity ``[B, H, D]`` at noisy actions ``x_t`` and times ``t [B]``; the
        context (``[B, L, Cc]``, ``mask [B, L]`` True = valid) is normalised and projected to
        keys and values in every block, every call."""
        b = x_t.shape[0]
        time_feats = _sinusoid(t, self.hidden_dim).to(x_t.dtype)
        a = self.action_w1(x_t)
        a = torch.cat([a, time_feats[:, None].expand_as(a)], dim=-1)
        a = self.action_w3(F.silu(self.action_w2(a)))
        tokens = torch.cat(
            [
                self.state_encoder(state)[:, None],
                self.future_tokens.expand(b, -1, -1),
                a + self.action_pos,
            ],
            dim=1,
        )
        temb = self.time_embed(_sinusoid(t, 256).to(x_t.dtype))
        context = self.context_norm(context)
        for block in self.blocks:
            tokens = block(tokens, temb, context, mask)
        scale, shift = self.ada_out(F.silu(temb))[:, None].chunk(2, dim=-1)
        out = self.proj_out(self.norm_out(tokens) * (1 + scale) + shift)
        return self.action_decoder(out[:, -self.horizon :])

    def forward(
        self,
        context: Tensor,
        actions: Tensor,
        *,
        state: Tensor,
        context_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """The flow-matching loss ``||v_theta(x_t, t) - (A - eps)||^2`` on a batch (a scalar)."""
        dims = check_shape("context", context, ("B", "L", self.context_dim))
        check_shape("actions", actions, ("B", self.horizon, self.action_dim), dims)
        check_shape("state", state, ("B", self.state_dim), dims)
        noise = torch.randn(actions.shape, generator=generator).to(actions)
        t = self.time_sampler(dims["B"], generator=generator, device=actions.device)
        x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * actions
        pred = self.velocity(x_t, t.to(actions.dtype), context, state, context_mask)
        return F.mse_loss(pred, actions - noise)

    @torch.no_grad()
    def predict_action(
        self,
        context: Tensor,
        *,
        state: Tensor,
        context_mask: Tensor | None = None,
        noise: Tensor | None = None,
        num_steps: int | None = None,
    ) -> Tensor:
        """Euler from noise at ``t = 0`` to ``1``; every step runs the whole network."""
        dims = check_shape("context", context, ("B", "L", self.context_dim))
        check_shape("state", state, ("B", self.state_dim), dims)
        x = torch.randn(dims["B"], self.horizon, self.action_dim) if noise is None else noise
        x = x.to(context)
        grid = time_grid(num_steps or self.num_inference_steps, device=context.device)
        for t0, t1 in itertools.pairwise(grid):
            t = t0.expand(dims["B"]).to(context.dtype)
            x = x + (t1 - t0) * self.velocity(x, t, context, state, context_mask)
        return x
