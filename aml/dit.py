"""The DiT action expert ``V_theta(phi, A_t, q)``.

Glossary: B batch, H horizon (action tokens), D action dim, L context tokens, C hidden channels,
Cc context channels, Cq state channels.

Token sequence: one state token (when ``state_dim > 0``) then ``H`` action tokens, each with a
learned position. The continuous time ``t`` goes through a sinusoidal embedding and an MLP to
``c [B, C]``, which conditions every sublayer through DiT's AdaLN-Zero,
``x + g * f((1 + s) * LN(x) + b)``, with shift ``b``, scale ``s`` and gate ``g`` regressed from
``c`` by a zero-initialised linear map, so every block starts as the identity. Each block runs
self-attention, cross-attention to the (LayerNorm-ed) context ``phi [B, L, Cc]`` with its key
padding mask, and an MLP.

The context's keys and values do not depend on ``t``: :meth:`DiT.encode_context` computes them
once, and :meth:`DiT.forward` reuses them for every sampler step. The AdaLN modulations depend
on ``t`` alone: :meth:`DiT.modulate` computes them for the times of every sampler step in one
batched call per layer, and each step takes its rows (:meth:`Modulation.select`). A sampler's
times are the same for the whole batch and for every call, so :meth:`DiT.fixed_modulation`
computes them once per time grid (one row per time, shared by the batch) and keeps them while
the weights that make them are unchanged. A batch-shared modulation is a LayerNorm affine, so
each sublayer's norm and modulation run as one ``layer_norm`` call.
"""

from __future__ import annotations

import math
from collections.abc import Hashable
from dataclasses import dataclass
from functools import lru_cache, partial

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from geometry.layers import FeedForward, MultiHeadAttention, zero_masked
from geometry.layers.shapes import check_mask, check_shape

__all__ = [
    "ContextCache",
    "DiT",
    "DiTBlock",
    "Modulation",
    "TimestepEmbedding",
    "timestep_sinusoid",
]

MLP_RATIO = 4.0


def timestep_sinusoid(t: Tensor, dim: int, *, max_period: float = 10_000.0) -> Tensor:
    """Sinusoidal features of continuous times ``t [B]`` in ``[0, 1]`` -> ``[B, dim]``.

    ``t`` is scaled by 1000 first so the frequencies resolve the unit interval as DiT's
    integer timesteps do.
    """
    args = 1000.0 * t.float()[:, None] * _frequencies(dim // 2, max_period, t.device)[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


def _frequencies(half: int, max_period: float, device: torch.device) -> Tensor:
    """``[half]`` float32 ``max_period^(-i / half)``, computed once per size and device (a
    compiled graph computes them itself; the compiler folds them into constants)."""
    if torch.compiler.is_compiling():
        return _frequencies_uncached(half, max_period, device)
    return _frequencies_cached(half, max_period, device)


def _frequencies_uncached(half: int, max_period: float, device: torch.device) -> Tensor:
    i = torch.arange(half, device=device, dtype=torch.float32)
    return torch.exp(-math.log(max_period) * i / half)


@lru_cache(maxsize=16)
def _frequencies_cached(half: int, max_period: float, device: torch.device) -> Tensor:
    with torch.inference_mode(False):  # a first call under inference mode caches a normal tensor
        return _frequencies_uncached(half, max_period, device)


class TimestepEmbedding(nn.Module):
    """``t [B] -> c [B, C]``: sinusoid then ``Linear, SiLU, Linear``."""

    def __init__(self, dim: int, *, freq_dim: int = 256) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: Tensor) -> Tensor:
        return self.mlp(timestep_sinusoid(t, self.freq_dim).to(self.mlp[0].weight.dtype))


@dataclass
class ContextCache:
    """Per-block context keys/values ``[B, heads, L, C / heads]`` and the ``[B, L]`` mask."""

    kv: list[tuple[Tensor, Tensor]]
    mask: Tensor | None
    batch_size: int


@dataclass
class Modulation:
    """AdaLN outputs for times ``t [B]``: ``[B, 9 C]`` per block and ``[B, 2 C]`` for the last
    layer (shift, scale, gate of each sublayer; shift, scale of the final norm). A modulation
    of batch size 1 given to a forward pass of a larger batch is one time shared by the whole
    batch (a sampler step)."""

    blocks: list[Tensor]
    final: Tensor

    def select(self, start: int, stop: int) -> Modulation:
        """Rows ``start:stop``, e.g. one sampler step of a modulation of every step's times."""
        return Modulation([m[start:stop] for m in self.blocks], self.final[start:stop])

    def per_token(self, clean: Tensor, clean_modulation: Modulation) -> Modulation:
        """Per-token modulations ``[B, T, .]``: ``clean_modulation``'s rows (of time 1) at the
        tokens where ``clean [B, T]`` is True, this one's elsewhere."""
        mask = clean[..., None]

        def pick(noisy: Tensor, given: Tensor) -> Tensor:
            return torch.where(mask, given[:, None], noisy[:, None])

        blocks = [pick(m, c) for m, c in zip(self.blocks, clean_modulation.blocks)]
        return Modulation(blocks, pick(self.final, clean_modulation.final))


def _split(modulation: Tensor, parts: int) -> Tensor:
    """``[B, (k p C)]`` or per token ``[B, T, (k p C)]`` -> ``[k, p, B, 1 | T, C]``, p = 3
    (shift, scale, gate) when ``parts`` is 3 sublayers, else ``[p, B, 1 | T, C]`` with p 2."""
    if parts == 3:
        pattern = "b (k p d) -> k p b 1 d" if modulation.ndim == 2 else "b t (k p d) -> k p b t d"
        return rearrange(modulation, pattern, k=3, p=3)
    pattern = "b (p d) -> p b 1 d" if modulation.ndim == 2 else "b t (p d) -> p b t d"
    return rearrange(modulation, pattern, p=2)


def _modulated_norm(
    x: Tensor, norm: nn.LayerNorm, shift: Tensor, scale: Tensor, shared: bool
) -> Tensor:
    """``norm(x) * (1 + scale) + shift``; one ``layer_norm`` call when the modulation is
    ``shared`` by the batch (``[1, 1, C]``: it is then the norm's affine)."""
    if shared:  # (under autocast the modulation may be bf16 while x is float32)
        weight, bias = (1 + scale[0, 0]).to(x.dtype), shift[0, 0].to(x.dtype)
        return F.layer_norm(x, norm.normalized_shape, weight, bias, norm.eps)
    return torch.addcmul(shift, norm(x), 1 + scale)


class DiTBlock(nn.Module):
    """Self-attention, cross-attention to the context, then an MLP; each AdaLN-Zero modulated.

    Each sublayer is pre-norm (LayerNorm without affine) modulated by ``c``. The attention
    layers' ``fused_attn`` attribute selects SDPA or the plain-math reference path.
    """

    def __init__(self, dim: int, *, num_heads: int, context_dim: int) -> None:
        super().__init__()
        self.self_attn = MultiHeadAttention(dim, num_heads=num_heads)
        self.cross_attn = MultiHeadAttention(dim, kv_dim=context_dim, num_heads=num_heads)
        self.mlp = FeedForward(
            dim, int(dim * MLP_RATIO), act_layer=partial(nn.GELU, approximate="tanh")
        )
        self.norms = nn.ModuleList(
            nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6) for _ in range(3)
        )
        # shift, scale and gate for each of the three sublayers
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * 3 * dim))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(
        self,
        x: Tensor,
        c: Tensor | None,
        *,
        kv: tuple[Tensor, Tensor],
        context_mask: Tensor | None = None,
        modulation: Tensor | None = None,
    ) -> Tensor:
        """``x [B, T, C]``, ``c [B, C]``, context keys/values from :meth:`DiT.encode_context`.

        ``modulation``, ``self.modulation(c)`` computed ahead, replaces ``c``: ``[B, 9 C]``, or
        ``[B, T, 9 C]`` per token (:meth:`Modulation.per_token`).
        """
        if modulation is None:
            modulation = self.modulation(c)
        mods = _split(modulation, 3)
        # one time for the whole batch (a sampler step): the modulation is the norm's affine
        shared = modulation.ndim == 2 and modulation.shape[0] == 1
        sublayers = (
            self.self_attn,
            lambda h: self.cross_attn(h, kv=kv, key_mask=context_mask),
            self.mlp,
        )
        for (shift, scale, gate), norm, f in zip(mods, self.norms, sublayers):
            x = torch.addcmul(x, gate, f(_modulated_norm(x, norm, shift, scale, shared)))
        return x


class DiT(nn.Module):
    """Diffusion-transformer action expert.

    Args:
        action_dim: ``D``.
        horizon: ``H``, the chunk length.
        context_dim: ``Cc`` of the conditioning tokens ``phi``.
        state_dim: ``Cq``; 0 means no state token.
        hidden_dim: ``C``.
        depth: number of blocks.
        num_heads: attention heads; must divide ``hidden_dim``.
    """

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
    ) -> None:
        super().__init__()
        sizes = {"action_dim": action_dim, "horizon": horizon, "context_dim": context_dim}
        sizes |= {"hidden_dim": hidden_dim, "depth": depth}
        for name, v in sizes.items():
            if v < 1:
                raise ValueError(f"{name} must be >= 1; got {v}")
        if state_dim < 0:
            raise ValueError(f"state_dim must be >= 0 (0: no state); got {state_dim}")
        self.action_dim, self.horizon, self.context_dim = action_dim, horizon, context_dim
        self.state_dim, self.hidden_dim = state_dim, hidden_dim
        self.num_state_tokens = int(state_dim > 0)
        self.action_in = nn.Linear(action_dim, hidden_dim)
        self.state_in = nn.Linear(state_dim, hidden_dim) if state_dim > 0 else None
        self.pos_embed = nn.Parameter(torch.zeros(self.num_state_tokens + horizon, hidden_dim))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.time_embed = TimestepEmbedding(hidden_dim)
        self.context_norm = nn.LayerNorm(context_dim)
        self.blocks = nn.ModuleList(
            DiTBlock(hidden_dim, num_heads=num_heads, context_dim=context_dim) for _ in range(depth)
        )
        self.final_norm = nn.LayerNorm(hidden_dim, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_dim, 2 * hidden_dim))
        self.action_out = nn.Linear(hidden_dim, action_dim)
        self._init_weights()
        self._fixed_modulations: dict[Hashable, Modulation] = {}

    def _init_weights(self) -> None:
        # DiT's scheme: xavier linears, zero modulations and output (blocks start as identity).
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        zero = [b.modulation[1] for b in self.blocks] + [self.final_modulation[1], self.action_out]
        for lin in zero:
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)
        nn.init.normal_(self.time_embed.mlp[0].weight, std=0.02)
        nn.init.normal_(self.time_embed.mlp[2].weight, std=0.02)

    # ------------------------------------------------------------------ context

    def encode_context(self, context: Tensor, context_mask: Tensor | None = None) -> ContextCache:
        """Keys/values of ``context [B, L, Cc]`` for every block.

        Masked tokens are replaced by zeros first, so that inf/NaN there reach neither the
        output nor any gradient (the LayerNorm and the projections would otherwise carry
        them into the weights' gradients).

        Args:
            context: ``[B, L, Cc]`` conditioning tokens.
            context_mask: ``[B, L]`` bool, True = valid token.
        """
        dims = check_shape("context", context, ("B", "L", self.context_dim))
        if context_mask is not None:
            check_mask("context_mask", context_mask, ("B", "L"), dims)
        ctx = self.context_norm(zero_masked(context, context_mask))
        kv = [b.cross_attn.project_kv(ctx) for b in self.blocks]
        return ContextCache(kv=kv, mask=context_mask, batch_size=dims["B"])

    # ------------------------------------------------------------------ time

    def modulate(self, t: Tensor) -> Modulation:
        """AdaLN modulations of every layer for times ``t [B]``, one batched call per layer.

        A sampler passes the times of all its steps at once (``[N * B]``) and gives each step
        its rows, so every modulation weight is read once per chunk instead of once per step.
        """
        check_shape("t", t, ("B",))
        c = self.time_embed(t)
        return Modulation([b.modulation(c) for b in self.blocks], self.final_modulation(c))

    def fixed_modulation(self, times: tuple[float, ...], device: torch.device | str) -> Modulation:
        """:meth:`modulate` of known times (one row each, e.g. a sampler's grid), computed once
        and reused while the weights that make it are unchanged.

        The cache is keyed by the times, the device, autocast and each time weight's storage
        and version counter (an optimizer step, ``load_state_dict`` or ``.to()`` changes
        them), so a reused modulation always equals a fresh one. It is used only with
        gradients off; with them on (training through the sampler) this is :meth:`modulate`.

        Args:
            times: Python floats in ``[0, 1]``.
            device: where the modulation lives.
        """
        device = torch.device(device)

        def compute() -> Modulation:
            t = torch.tensor(times, dtype=torch.float64, device=device).float()
            return self.modulate(t)

        if torch.is_grad_enabled() or device.type == "meta":
            return compute()
        autocast = torch.is_autocast_enabled(device.type)
        cast = torch.get_autocast_dtype(device.type) if autocast else None
        weights = tuple((p.data_ptr(), p._version, p.dtype) for p in self._time_parameters())
        key = (tuple(times), device, cast, weights)
        hit = self._fixed_modulations.get(key)
        if hit is None:
            # entries of other weights can never be hit again
            stale = [k for k in self._fixed_modulations if k[3] != weights]
            for k in stale:
                del self._fixed_modulations[k]
            # normal tensors even under inference mode: a later call may run autograd through
            # them (the guided sampler's vector-Jacobian product)
            with torch.inference_mode(False), torch.no_grad():
                hit = self._fixed_modulations[key] = compute()
        return hit

    def _time_parameters(self) -> list[Tensor]:
        """The weights a modulation is made of: the time embedding and every AdaLN map."""
        layers = [self.time_embed, *(b.modulation for b in self.blocks), self.final_modulation]
        return [p for layer in layers for p in layer.parameters()]

    # ------------------------------------------------------------------ forward

    def forward(
        self,
        x_t: Tensor,
        t: Tensor,
        *,
        context: Tensor | None = None,
        context_mask: Tensor | None = None,
        state: Tensor | None = None,
        cache: ContextCache | None = None,
        modulation: Modulation | None = None,
        clean: Tensor | None = None,
        clean_modulation: Modulation | None = None,
    ) -> Tensor:
        """Network output for noisy actions ``x_t [B, H, D]`` at times ``t [B]``.

        Args:
            x_t: ``[B, H, D]``.
            t: ``[B]`` times in ``[0, 1)``.
            context: ``[B, L, Cc]``; or give ``cache`` from :meth:`encode_context`.
            context_mask: ``[B, L]`` bool, True = valid (ignored when ``cache`` is given).
            state: ``[B, Cq]``; required iff ``state_dim > 0``.
            cache: precomputed context keys/values.
            modulation: :meth:`modulate` of ``t``, computed ahead (the caller vouches that it
                is of these times), of batch size ``B`` or 1 (one time shared by the batch);
                ``None`` computes it here.
            clean: ``[B, H]`` bool, True where the action is given clean (flow time 1, a
                real-time chunking prefix): those tokens are modulated with time 1, the others
                (and the state token) with ``t``. ``None``: every token at ``t``.
            clean_modulation: :meth:`modulate` of ones ``[B]`` (or ``[1]``), computed ahead
                (with ``clean``).

        Returns:
            ``[B, H, D]`` in the prediction space the head trains it for.
        """
        dims = check_shape("x_t", x_t, ("B", self.horizon, self.action_dim))
        check_shape("t", t, ("B",), dims)
        if (context is None) == (cache is None):
            raise ValueError("pass exactly one of context or cache")
        if cache is None:
            cache = self.encode_context(context, context_mask)
        if cache.batch_size != dims["B"]:
            raise ValueError(
                f"context batch size {cache.batch_size} does not match x_t batch size {dims['B']}"
            )
        tokens = self.action_in(x_t)
        if self.state_in is not None:
            if state is None:
                raise ValueError(f"state [B, {self.state_dim}] is required (state_dim > 0)")
            check_shape("state", state, ("B", self.state_dim), dims)
            tokens = torch.cat([self.state_in(state)[:, None], tokens], dim=1)
        elif state is not None:
            raise ValueError("state was given but this model has state_dim=0")
        x = tokens + self.pos_embed
        if modulation is None:
            modulation = self.modulate(t)
        elif modulation.final.shape[0] not in (1, dims["B"]):
            raise ValueError(
                f"modulation batch size {modulation.final.shape[0]} does not match x_t batch "
                f"size {dims['B']} (or 1: one time for the whole batch)"
            )
        if clean is not None:
            check_shape("clean", clean, ("B", self.horizon), dims)
            if clean.dtype != torch.bool:
                raise TypeError(f"clean must be a bool tensor (True = clean); got {clean.dtype}")
            if clean_modulation is None:
                clean_modulation = self.modulate(torch.ones_like(t))
            state_token = clean.new_zeros(dims["B"], self.num_state_tokens)
            modulation = modulation.per_token(torch.cat([state_token, clean], 1), clean_modulation)
        for block, kv, mod in zip(self.blocks, cache.kv, modulation.blocks):
            x = block(x, None, kv=kv, context_mask=cache.mask, modulation=mod)
        shift, scale = _split(modulation.final, 2)
        shared = modulation.final.ndim == 2 and modulation.final.shape[0] == 1
        x = _modulated_norm(x, self.final_norm, shift, scale, shared)
        return self.action_out(x[:, self.num_state_tokens :])
