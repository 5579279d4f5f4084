"""The multi-view VLA policy, composed from the library's four packages.

Glossary: B batch, I = 2 images for the semantic encoder (main, wrist), T instruction
tokens, L = T + I*P semantic tokens, P patches per image, N geometry tokens, V views, M latent
tokens per view, H horizon, D action dim.

Data flow, as in the paper::

    images + instruction --SemanticEncoder--> phi_sem [B, L, Cs]
    main image --frozen DepthViT (VGGT stand-in) or VGGT--> phi_vggt [B, N, Cv]
    side views --frozen autoencoder (VAE stand-in) or synthesiser, or the paper's
                image-edit generator / a diffusers VAE--> z [B, V, M, Cz]
    (phi_vggt, z) --G3T--> phi_geo [B, N+M, C]
    CrossAttentionFusion(phi_sem, phi_geo) --> phi [B, L, Cs]
    AMLHead(phi, proprio) --> action chunk [B, H, D]

Ablation switches (``PolicyConfig.geometry``): ``"g3t"`` (full), ``"tokens"`` (geometry tokens
only, no views), ``"views"`` (view latents only), ``"none"`` (semantic tokens only); and
``prediction="velocity"`` for the GR00T-style head instead of AML; ``fuser`` replaces G3T by
one of the ablation fusers of ``g3t.BASELINES``; ``view_source`` takes the side-view latents
from the learned synthesiser (``"learned"``, the paper's setting and the default) or from
rendered side cameras (``"rendered"``, an oracle). The paper's own backbones are choices too
(``geometry_backbone="vggt"``, ``view_source="edit"`` or ``"rendered_vae"``, with
``semantic_encoder="qwen_vl"``): see :mod:`examples.policies.multiview.backbones`.

The policy API follows LeRobot: ``forward(batch) -> (loss, info)``,
``predict_action_chunk(batch) -> [B, H, D]``, ``select_action(batch)`` from a queue of
``n_action_steps``, ``reset()``; ``save_pretrained`` / ``from_pretrained`` (safetensors + JSON).

LeRobot's batches are taken as they come (:meth:`MultiViewVLAPolicy.from_lerobot`):
``observation.images.<camera>`` (uint8, or float in [0, 1], ``[B, 3, H, W]``),
``observation.state`` (raw), ``task`` (the instruction texts), and for training ``action``
(raw) and ``action_is_pad``; the policy normalises and tokenises them with the statistics and
vocabulary it was trained with (part of its config, so a saved policy is self-contained), and
``select_action`` on such a batch returns actions in the environment's units.

A batch is a dict: ``images`` (view name -> uint8 ``[B, 3, S, S]``), ``instruction_ids`` /
``instruction_mask`` ``[B, T]``, ``proprio`` ``[B, Cq]`` (normalised), and for training
``actions`` ``[B, H, D]`` (normalised) with ``action_is_pad`` ``[B, H]``. Precomputed frozen
features may be passed as ``vggt_tokens`` ``[B, N, Cv]`` and ``view_latents`` ``[B, V, M, Cz]``
(the cache path, shape-checked); a missing one is computed from ``images`` by
:meth:`MultiViewVLAPolicy.encode_feature`, the one feature path (the cache builder in
:mod:`examples.train.features` calls it too).
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict
from typing import Any

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from aml import AMLHead
from examples.datasets.chunks import Normalizer
from examples.datasets.images import letterbox, resize_images
from examples.datasets.tokenizer import InstructionTokenizer
from examples.policies.multiview.backbones import (
    EXTERNAL_VIEW_SOURCES,
    Backbone,
    build_geometry_backbone,
    build_view_backbone,
)
from examples.policies.multiview.configuration import (
    FEATURE_NAMES,
    IMAGE_VIEWS,
    SIDE_VIEWS,
    PolicyConfig,
)
from examples.policies.multiview.encoders import DepthViT, ImageAutoencoder
from examples.policies.multiview.semantic import SemanticEncoder, build_semantic_encoder
from examples.policies.multiview.synthesizer import LatentViewSynthesizer, encode_side_views
from fusion import CrossAttentionFusion
from g3t import BASELINES, G3T
from geometry.io.checkpoint import PretrainedMixin
from geometry.layers.shapes import check_shape

__all__ = [
    "MultiViewVLAPolicy",
    "SemanticEncoder",
    "StateProbe",
    "letterbox",
    "resize_images",
    "small_semantic_encoder",
]

LEROBOT_STATE, LEROBOT_TASK, LEROBOT_ACTION = "observation.state", "task", "action"


def is_lerobot_batch(batch: dict[str, Any] | None) -> bool:
    """Whether ``batch`` uses LeRobot's keys (``observation.*``) rather than this policy's."""
    return batch is not None and any(str(k).startswith("observation.") for k in batch)


_FEATURES = {
    "g3t": FEATURE_NAMES,
    "tokens": ("vggt_tokens",),
    "views": ("view_latents",),
    "none": (),
}


class StateProbe(nn.Module):
    """Attention pooling of the fused context by one learned query, then an MLP: ``[B, L, C]``
    tokens (``mask [B, L]``, True = valid) -> ``[B, K]`` (the auxiliary state estimate)."""

    def __init__(self, dim: int, out_dim: int, *, num_heads: int = 4) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, out_dim)
        )

    def forward(self, tokens: Tensor, mask: Tensor | None = None) -> Tensor:
        kv = self.norm(tokens)
        q = self.query.expand(len(tokens), -1, -1)
        pad = None if mask is None else ~mask.bool()
        pooled, _ = self.attn(q, kv, kv, key_padding_mask=pad, need_weights=False)
        return self.mlp(pooled[:, 0])


def small_semantic_encoder(cfg: PolicyConfig) -> SemanticEncoder:
    """The policy's own semantic encoder (``semantic_encoder="small"``) as ``cfg`` sizes it:
    main and wrist images and the instruction's token ids to tokens. Pre-training builds it
    here too (``examples.train.semantic_prior``), so that its weights load into the policy."""
    return build_semantic_encoder(
        "small",
        image_size=cfg.image_size,
        patch_size=cfg.patch_size,
        dim=cfg.semantic_dim,
        depth=cfg.semantic_depth,
        num_heads=cfg.semantic_heads,
        num_images=len(IMAGE_VIEWS),
        vocab_size=cfg.vocab_size,
        max_text_len=cfg.max_text_len,
        stem=cfg.semantic_stem,
    )


class MultiViewVLAPolicy(PretrainedMixin, nn.Module):
    """Images + instruction + proprioception -> action chunks (see the module docstring).

    Args:
        **config: the fields of :class:`PolicyConfig`.
    """

    def __init__(self, **config: Any) -> None:
        super().__init__()
        cfg = PolicyConfig.from_dict(config)
        # parameters from cfg.seed alone, without touching the caller's RNG state
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self._build(cfg)
        self.cfg = cfg
        self.config = asdict(cfg)  # the resolved config (semantic_dim, time_sampler)
        self._queue: deque[Tensor] = deque()
        self._executor = None  # configure_realtime
        self._raw = False

    def _build(self, cfg: PolicyConfig) -> None:
        if cfg.semantic_encoder == "qwen_vl":
            self.semantic = build_semantic_encoder(
                "qwen_vl", path=cfg.semantic_path, num_images=len(IMAGE_VIEWS)
            )
            cfg.semantic_dim = self.semantic.out_dim
        else:
            self.semantic = small_semantic_encoder(cfg)
        names = _FEATURES[cfg.geometry]
        needs_tokens, needs_views = "vggt_tokens" in names, "view_latents" in names
        external_tokens = needs_tokens and cfg.geometry_backbone == "vggt"
        external_views = needs_views and cfg.view_source in EXTERNAL_VIEW_SOURCES
        if (external_tokens or external_views) and torch.empty(()).device.type == "meta":
            # the checkpoint loader's allocation-free probe: external weights are not loaded
            raise RuntimeError("a policy with external backbones is not built on the meta device")
        # external backbones (frozen, loaded from their paths): not submodules, so their weights
        # stay out of the policy's state dict and checkpoint; _apply moves them with the policy
        self._external: dict[str, Backbone] = {}
        if external_tokens:
            self._external["vggt_tokens"] = build_geometry_backbone(
                cfg.geometry_path, cfg.geometry_options
            )
        if external_views:
            self._external["view_latents"] = build_view_backbone(
                cfg.view_source, cfg.view_path, cfg.view_options
            )
        geo_cfg = {**cfg.geometry_encoder, "image_size": cfg.image_size}
        own_tokens, own_views = (
            needs_tokens and not external_tokens,
            needs_views and not external_views,
        )
        self.geometry_encoder = DepthViT(**geo_cfg) if own_tokens else None
        self.view_encoder = ImageAutoencoder(**cfg.view_encoder) if own_views else None
        grid = self.geometry_encoder.grid if self.geometry_encoder else 0
        vggt_dim = self.geometry_encoder.dim if self.geometry_encoder else 0
        latent_dim = 4 * self.view_encoder.latent_channels if self.view_encoder else 0
        # what a cached feature must look like: [B, N, Cv] and [B, V, M, Cz]
        self._feature_shapes = {
            "vggt_tokens": ("B", grid * grid, vggt_dim),
            "view_latents": ("B", len(SIDE_VIEWS), (cfg.image_size // 16) ** 2, latent_dim),
        }
        for name, backbone in self._external.items():
            self._feature_shapes[name] = ("B", *backbone.shape)
        vggt_dim = self._feature_shapes["vggt_tokens"][-1]
        latent_dim = self._feature_shapes["view_latents"][-1]
        self.synthesizer = None
        if own_views and cfg.view_source == "learned":
            self.synthesizer = LatentViewSynthesizer(
                **{
                    "latent_dim": latent_dim,
                    **cfg.synthesizer,
                    "image_size": cfg.image_size,
                    "num_views": len(SIDE_VIEWS),
                }
            )
        for enc in self.frozen_modules():
            enc.requires_grad_(False)
        if cfg.freeze_semantic:
            self.semantic.requires_grad_(False)
        fuser = G3T if cfg.fuser == "g3t" else BASELINES[cfg.fuser]
        self.g3t = (
            fuser(
                vggt_dim,
                latent_dim,
                cfg.g3t_dim,
                num_heads=cfg.g3t_heads,
                num_views=len(SIDE_VIEWS),
            )
            if cfg.geometry == "g3t"
            else None
        )
        self.token_proj = nn.Linear(vggt_dim, cfg.g3t_dim) if cfg.geometry == "tokens" else None
        self.view_proj = nn.Linear(latent_dim, cfg.g3t_dim) if cfg.geometry == "views" else None
        self.fusion = (
            CrossAttentionFusion(
                cfg.semantic_dim,
                cfg.g3t_dim,
                num_heads=cfg.fusion_heads,
                variant=cfg.fusion_variant,
            )
            if cfg.geometry != "none"
            else None
        )
        self.head = AMLHead(
            cfg.action_dim,
            cfg.horizon,
            cfg.semantic_dim,
            state_dim=cfg.proprio_dim,
            hidden_dim=cfg.head_hidden_dim,
            depth=cfg.head_depth,
            num_heads=cfg.head_heads,
            prediction=cfg.prediction,
            time_sampler=cfg.time_sampler,
            num_inference_steps=cfg.num_inference_steps,
            realtime_max_delay=cfg.realtime_max_delay,
        )
        cfg.time_sampler = self.head.time_sampler.to_config()  # None resolved to the default
        self.aux_head = (
            StateProbe(cfg.semantic_dim, len(cfg.aux_state_dims), num_heads=cfg.head_heads)
            if cfg.aux_state_dims
            else None
        )

    # ------------------------------------------------------------------ parameters

    def frozen_modules(self) -> list[nn.Module]:
        """The frozen, pre-trained parts (geometry encoder, view autoencoder, synthesiser)."""
        mods = (self.geometry_encoder, self.view_encoder, self.synthesizer)
        return [m for m in mods if m is not None]

    def external_backbones(self) -> dict[str, Any]:
        """The frozen backbones loaded from outside the policy's weights (VGGT, a diffusers
        pipeline or VAE), by the feature each computes; empty for the stand-ins."""
        return {name: b.module for name, b in self._external.items()}

    def train(self, mode: bool = True) -> MultiViewVLAPolicy:
        super().train(mode)
        frozen = [*self.frozen_modules(), *self.external_backbones().values()]
        if self.cfg.freeze_semantic:
            frozen.append(self.semantic)
        for enc in frozen:  # frozen: always in eval mode
            if isinstance(enc, nn.Module):
                enc.eval()
        return self

    def _apply(self, fn: Any, recurse: bool = True) -> MultiViewVLAPolicy:
        super()._apply(fn, recurse)  # .to(), .cuda(), .half(): the external modules follow
        for backbone in getattr(self, "_external", {}).values():
            if isinstance(backbone.module, nn.Module):
                backbone.module._apply(fn, recurse)
        return self

    def param_groups(self, *, lr: float, semantic_lr: float | None = None) -> list[dict]:
        """AdamW groups: the semantic encoder (the VLM's place) and the rest (the action expert
        and fusion layers), with separate learning rates; frozen encoders excluded."""
        sem = [p for p in self.semantic.parameters() if p.requires_grad]
        sem_ids = {id(p) for p in sem}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in sem_ids]
        return [
            {"params": sem, "lr": semantic_lr or lr, "name": "semantic"},
            {"params": rest, "lr": lr, "name": "action_expert"},
        ]

    # ------------------------------------------------------------------ features

    @property
    def feature_names(self) -> tuple[str, ...]:
        """The frozen features this policy consumes (a subset of :data:`FEATURE_NAMES`)."""
        return _FEATURES[self.cfg.geometry]

    @property
    def required_views(self) -> tuple[str, ...]:
        """The camera images the policy reads at run time: the main and wrist views, and the
        rendered side views when its view latents come from them."""
        sides = {v for n in self.feature_names for v in self.feature_source(n)[1]}
        return (*IMAGE_VIEWS, *(v for v in SIDE_VIEWS if v in sides))

    def feature_source(self, name: str) -> tuple[nn.Module, tuple[str, ...]]:
        """The frozen module that computes feature ``name`` and the image views it reads:
        ``vggt_tokens`` from the main view (DepthViT, or VGGT with ``geometry_backbone="vggt"``);
        ``view_latents`` from the side views (ImageAutoencoder, ``view_source="rendered"``; a
        diffusers VAE, ``"rendered_vae"``) or the main view (LatentViewSynthesizer,
        ``"learned"``; a diffusers image-edit pipeline, ``"edit"``). A cache fingerprints the
        module."""
        if name not in self.feature_names:
            raise ValueError(
                f"feature must be one of {self.feature_names} (geometry={self.cfg.geometry!r}); "
                f"got {name!r}"
            )
        if name in self._external:
            return self._external[name].module, self._external[name].views
        if name == "vggt_tokens":
            return self.geometry_encoder, ("main",)
        if self.synthesizer is not None:
            return self.synthesizer, ("main",)
        return self.view_encoder, SIDE_VIEWS

    @torch.no_grad()
    def encode_feature(self, name: str, images: dict[str, Tensor]) -> Tensor:
        """Feature ``name`` of ``images`` (view -> uint8 ``[B, 3, S, S]``): ``vggt_tokens``
        ``[B, N, Cv]`` or ``view_latents`` ``[B, V, M, Cz]``. The one path for the policy, its
        feature cache and the pipeline."""
        module, views = self.feature_source(name)
        missing = [v for v in views if v not in images]
        if missing:
            raise ValueError(f"{name} needs the image views {views}; missing {missing}")
        if name in self._external:  # real backbones read floats in [0, 1]
            x = torch.stack([images[v] for v in views], dim=1).float() / 255
            weight = next(module.parameters(), None) if isinstance(module, nn.Module) else None
            if weight is not None:
                x = x.to(weight.device, weight.dtype)
            out = module(x if views == SIDE_VIEWS else x[:, 0])
            return out.float().to(images[views[0]].device)
        if module is self.view_encoder:
            return encode_side_views(module, [images[v] for v in views])
        if module is self.synthesizer:
            return module(images["main"])
        return module.tokens(images["main"])

    def geometry_features(self, images: dict[str, Tensor]) -> dict[str, Tensor]:
        """Every frozen feature the policy consumes, ``{name: encode_feature(name, images)}``;
        what a cache stores."""
        return {name: self.encode_feature(name, images) for name in self.feature_names}

    @torch.no_grad()
    def fused_context(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        """The context tokens ``[B, L, C]`` and their mask ``[B, L]`` that the action head
        reads for ``batch`` (semantic tokens fused with the spatial ones)."""
        return self._context(batch)

    def _context(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        images = batch["images"]
        for name in IMAGE_VIEWS:
            if name not in images:
                raise ValueError(f"batch['images'] needs view {name!r}; has {sorted(images)}")
        stacked = torch.stack([images[n] for n in IMAGE_VIEWS], dim=1)
        if self.cfg.semantic_encoder == "qwen_vl":
            if "instruction" not in batch:
                raise ValueError("a qwen_vl policy needs batch['instruction'] (a list of str)")
            phi_sem, sem_mask = self.semantic(stacked, list(batch["instruction"]))
            phi_sem = phi_sem.float()
        else:
            phi_sem, sem_mask = self.semantic(
                stacked, batch["instruction_ids"], batch["instruction_mask"]
            )
        if self.cfg.geometry == "none":
            return phi_sem, sem_mask
        dims = {"B": phi_sem.shape[0]}
        feats = {}
        for name in self.feature_names:  # cached features where given, else computed
            if name in batch:
                check_shape(name, batch[name], self._feature_shapes[name], dims)
                feats[name] = batch[name]
            else:
                feats[name] = self.encode_feature(name, images)
        if self.cfg.geometry == "g3t":
            phi_geo = self.g3t(feats["vggt_tokens"], feats["view_latents"]).tokens
        elif self.cfg.geometry == "tokens":
            phi_geo = self.token_proj(feats["vggt_tokens"])
        else:
            phi_geo = self.view_proj(rearrange(feats["view_latents"], "b v m c -> b (v m) c"))
        phi = self.fusion(phi_sem, phi_geo, semantic_mask=sem_mask)
        return phi, sem_mask

    # ------------------------------------------------------------------ LeRobot API

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """Training loss; ``batch`` as in the module docstring (or a LeRobot batch)."""
        if is_lerobot_batch(batch):
            batch = self.from_lerobot(batch)
        context, context_mask = self._context(batch)
        pad = batch.get("action_is_pad")
        actions = batch["actions"]
        # padded chunk steps -> an explicit [B, H, D] mask (a [B, H] one is ambiguous if H == D)
        mask = None if pad is None else (~pad)[:, :, None].expand(actions.shape)
        out = self.head(
            context,
            actions,
            state=batch["proprio"],
            context_mask=context_mask,
            action_mask=mask,
            generator=batch.get("generator"),
        )
        if self.aux_head is None:
            return out.loss, out.metrics()
        if "state" not in batch:
            raise ValueError(
                f"aux_state_dims={self.cfg.aux_state_dims}: the training batch needs 'state' "
                "(the raw privileged state [B, S], the auxiliary loss's target)"
            )
        target = self._standardise_state(batch["state"], len(context))
        pred = self.aux_head(context, context_mask)
        aux = F.mse_loss(pred.float(), target)
        loss = out.loss + self.cfg.aux_weight * aux
        return loss, {
            **out.metrics(),
            "loss": float(loss.detach()),
            "aux_state_mse": float(aux.detach()),
        }

    def _state_affine(self, like: Tensor) -> tuple[Tensor, Tensor]:
        stats = self.cfg.stats["state"]
        dims = list(self.cfg.aux_state_dims)
        mean = torch.tensor(stats["mean"], dtype=torch.float32, device=like.device)[dims]
        std = torch.tensor(stats["std"], dtype=torch.float32, device=like.device)[dims]
        return mean, std.clamp_min(1e-6)

    def _standardise_state(self, state: Tensor, batch_size: int) -> Tensor:
        width = len(self.cfg.stats["state"]["mean"])
        check_shape("batch['state']", state, ("B", width), {"B": batch_size})
        mean, std = self._state_affine(state)
        return (state[:, list(self.cfg.aux_state_dims)].float() - mean) / std

    @torch.no_grad()
    def predict_state(self, batch: dict[str, Any]) -> Tensor:
        """``[B, K]`` the auxiliary probe's estimate of the privileged state dims
        ``cfg.aux_state_dims``, in the state's units (a policy trained with them only)."""
        if self.aux_head is None:
            raise ValueError("predict_state needs a policy trained with aux_state_dims")
        context, mask = self._context(batch)
        mean, std = self._state_affine(context)
        return self.aux_head(context, mask).float() * std + mean

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Any],
        *,
        noise: Tensor | None = None,
        prefix: Tensor | None = None,
        delay: int = 0,
        realtime: str = "auto",
    ) -> Tensor:
        """``[B, H, D]`` normalised action chunks; with ``prefix`` (normalised ``[B, P, D]``,
        the previous chunk's unexecuted actions) and ``delay`` a real-time chunk
        (:meth:`aml.AMLHead.predict_action`)."""
        context, mask = self._context(batch)
        return self.head.predict_action(
            context,
            state=batch["proprio"],
            context_mask=mask,
            noise=noise,
            generator=batch.get("generator"),
            prefix=prefix,
            delay=delay,
            realtime=realtime,
        )

    # ------------------------------------------------------------------ LeRobot batches

    @property
    def normalizer(self) -> Normalizer:
        """The action / proprio normaliser of the training data (``cfg.stats``), unclipped."""
        if not self.cfg.stats:
            raise ValueError("this policy has no normalisation statistics (PolicyConfig.stats)")
        if getattr(self, "_normalizer", None) is None:
            self._normalizer = Normalizer(self.cfg.stats, clip=False)
        return self._normalizer

    @property
    def tokenizer(self) -> InstructionTokenizer:
        """The instruction tokenizer the policy was trained with (``cfg.tokenizer``)."""
        if getattr(self, "_tokenizer", None) is None:
            tok = self.cfg.tokenizer
            tokenizer = InstructionTokenizer.from_config(tok) if tok else InstructionTokenizer()
            if tokenizer.vocab_size > self.cfg.vocab_size:
                raise ValueError(
                    f"the tokenizer has {tokenizer.vocab_size} ids but vocab_size is "
                    f"{self.cfg.vocab_size}: set PolicyConfig.tokenizer (and vocab_size) to the "
                    "vocabulary the policy is trained with"
                )
            self._tokenizer = tokenizer
        return self._tokenizer

    def from_lerobot(
        self, batch: dict[str, Any], *, cameras: dict[str, str] | None = None
    ) -> dict[str, Any]:
        """A LeRobot batch -> this policy's batch, on the policy's device.

        Args:
            batch: ``observation.images.<camera>`` uint8 or float (in [0, 1]) ``[B, 3, H, W]``
                for each view the policy reads (:attr:`required_views`); ``observation.state``
                ``[B, S]`` raw (``[B, 2, S]``, the previous step first, when
                ``cfg.proprio_history``; its first ``P`` entries are the proprio, ``P`` the
                statistics' width); ``task``: ``B`` instruction strings; for training also
                ``action`` ``[B, H, D]`` raw and optionally ``action_is_pad`` ``[B, H]``.
            cameras: ``{view: feature}`` where a camera is not ``observation.images.<view>``;
                default the mapping the policy was trained with (``cfg.cameras``).

        Raises:
            ValueError: naming a missing key, or a tensor of the wrong shape or dtype.
        """
        cameras = {**self.cfg.cameras, **(cameras or {})}
        device = next(self.parameters()).device
        state = batch.get(LEROBOT_STATE)
        if not isinstance(state, Tensor):
            raise ValueError(f"batch[{LEROBOT_STATE!r}] must be a tensor; keys: {sorted(batch)}")
        width = len(self.cfg.stats["proprio"]["q01"]) if self.cfg.stats else state.shape[-1]
        want = (2,) if self.cfg.proprio_history else ()
        if (
            state.ndim != 2 + len(want)
            or state.shape[1 : 1 + len(want)] != want
            or (state.shape[-1] < width)
        ):
            shape = "[B, 2, S]" if want else "[B, S]"
            raise ValueError(
                f"batch[{LEROBOT_STATE!r}] must be {shape} with S >= {width} (proprio_history="
                f"{self.cfg.proprio_history}); got {tuple(state.shape)}"
            )
        b = state.shape[0]
        proprio = state[..., :width].float()
        if want:  # [current, previous], as the data set stacks them
            proprio = torch.cat([proprio[:, 1], proprio[:, 0]], dim=-1)
        images = {}
        for view in self.required_views:
            key = cameras.get(view, f"observation.images.{view}")
            x = batch.get(key)
            if key not in batch:
                raise ValueError(
                    f"batch has no {key!r}, the camera of the view {view!r} (the policy's "
                    f"cameras: {cameras or 'observation.images.<view>'}); its keys: "
                    f"{sorted(batch)}"
                )
            if not isinstance(x, Tensor) or x.ndim != 4 or x.shape[:2] != (b, 3):
                got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
                raise ValueError(
                    f"batch[{key!r}] (view {view!r}) must be [{b}, 3, H, W]; got {got}"
                )
            if x.is_floating_point():  # LeRobot's images: float in [0, 1]
                x = (x * 255).round().clamp(0, 255).to(torch.uint8)
            elif x.dtype != torch.uint8:
                raise ValueError(f"batch[{key!r}] must be uint8 or float; got {x.dtype}")
            images[view] = resize_images(x.cpu(), self.cfg.image_size).to(device)
        texts = batch.get(LEROBOT_TASK)
        if isinstance(texts, str) or not isinstance(texts, (list, tuple)) or len(texts) != b:
            raise ValueError(
                f"batch[{LEROBOT_TASK!r}] must be a list of {b} instruction strings; got "
                f"{texts!r:.80}"
            )
        ids, mask = self.tokenizer.encode(list(texts), self.cfg.max_text_len)
        out: dict[str, Any] = {
            "images": images,
            "proprio": self.normalizer.normalize_proprio(proprio.cpu()).to(device),
            "instruction_ids": ids.to(device),
            "instruction_mask": mask.to(device),
            "instruction": list(texts),
        }
        if batch.get(LEROBOT_ACTION) is not None:  # LeRobot's processors leave action=None
            action = batch[LEROBOT_ACTION]
            if isinstance(action, Tensor) and action.ndim == 2:
                raise ValueError(
                    f"batch[{LEROBOT_ACTION!r}] is one action per sample {tuple(action.shape)}; "
                    f"training needs chunks [B, {self.cfg.horizon}, {self.cfg.action_dim}]: load "
                    "the data set with delta_timestamps={'action': [i / fps for i in "
                    f"range({self.cfg.horizon})]}}"
                )
            check_shape(
                LEROBOT_ACTION, action, ("B", self.cfg.horizon, self.cfg.action_dim), {"B": b}
            )
            out["actions"] = self.normalizer.normalize_action(action.float().cpu()).to(device)
            if "action_is_pad" in batch:
                out["action_is_pad"] = batch["action_is_pad"].to(device)
        if "generator" in batch:
            out["generator"] = batch["generator"]
        return out

    @property
    def needs_observation(self) -> bool:
        """True when the next :meth:`select_action` will predict a new chunk (so a caller may
        skip rendering otherwise)."""
        if self._executor is not None:
            return self._executor.needs_observation
        return not self._queue

    def configure_realtime(
        self, delay: int = 0, strategy: str | None = "naive", *, threaded: bool = False
    ) -> None:
        """Act with an inference that takes ``delay`` control steps (real-time chunking,
        :class:`examples.policies.realtime.ChunkExecutor`): ``strategy`` one of
        :data:`~examples.policies.realtime.STRATEGIES`, ``None`` back to the plain queue.
        ``"conditioned"`` needs ``cfg.realtime_max_delay >= delay``. Takes effect now (the
        queue is cleared)."""
        from examples.policies.realtime import ChunkExecutor

        if self._executor is not None:
            self._executor.close()
        self._executor = None
        self.reset()
        if strategy is None:
            return
        if strategy == "conditioned" and delay > self.cfg.realtime_max_delay:
            raise ValueError(
                f"strategy 'conditioned' with delay {delay} needs a policy trained with "
                f"realtime_max_delay >= {delay}; this one has {self.cfg.realtime_max_delay}"
            )

        def predict(batch: dict[str, Any], prefix: Tensor | None, d: int, mode: str) -> Tensor:
            return self.predict_action_chunk(batch, prefix=prefix, delay=d, realtime=mode)

        self._executor = ChunkExecutor(
            predict,
            horizon=self.cfg.horizon,
            execute=self.cfg.n_action_steps,
            delay=delay,
            strategy=strategy,
            threaded=threaded,
        )

    @property
    def chunk_switches(self) -> list[int]:
        """With :meth:`configure_realtime`: the steps of this episode at which a new chunk's
        first action ran (after the first chunk); empty otherwise."""
        return [] if self._executor is None else list(self._executor.switches)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any] | None) -> Tensor | None:
        """The next action ``[B, D]``: a new chunk is predicted when the queue is empty and
        its first ``n_action_steps`` actions are queued; ``batch`` is read only then. From a
        LeRobot batch (raw observation) the actions are in the environment's units, else
        normalised: the units follow the batch that predicted the chunk.

        After :meth:`configure_realtime` the schedule is the executor's: the next chunk is
        requested ``delay`` steps before the current one's ``n_action_steps`` have run out, and
        with the ``"sync"`` strategy ``None`` is returned while the robot waits."""
        if self._executor is not None:
            if self._executor.needs_observation:
                if batch is None:
                    raise ValueError(
                        "select_action needs an observation batch to predict a new chunk"
                    )
                self._raw = is_lerobot_batch(batch)
                batch = self.from_lerobot(batch) if self._raw else batch
            action = self._executor.step(batch)
            if action is not None and self._raw:
                action = self.normalizer.unnormalize_action(action)
            return action
        if not self._queue:
            if batch is None:
                raise ValueError("select_action needs an observation batch to predict a new chunk")
            raw = is_lerobot_batch(batch)
            chunk = self.predict_action_chunk(self.from_lerobot(batch) if raw else batch)
            if raw:
                chunk = self.normalizer.unnormalize_action(chunk)
            self._queue.extend(chunk[:, : self.cfg.n_action_steps].transpose(0, 1))
        return self._queue.popleft()

    def reset(self) -> None:
        """Clear the action queue (call at every episode start)."""
        self._queue.clear()
        if self._executor is not None:
            self._executor.reset()
