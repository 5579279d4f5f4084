"""The multi-view VLA policy, composed from the library's four packages.

Glossary: B batch, I images for the semantic encoder (main, optional wrist), T instruction
tokens, L = T + I*P semantic tokens, P patches per image, N geometry tokens, V views, M latent
tokens per view, H horizon, D action dim.

Data flow, as in the paper::

    images + instruction --SemanticEncoder--> phi_sem [B, L, Cs]
    main image --frozen DepthViT (VGGT stand-in)--> phi_vggt [B, N, Cv]
    side views --frozen autoencoder (VAE stand-in)--> z [B, V, M, Cz]
    (phi_vggt, z) --G3T--> phi_geo [B, N+M, C]
    CrossAttentionFusion(phi_sem, phi_geo) --> phi [B, L, Cs]
    AMLHead(phi, proprio) --> action chunk [B, H, D]

Ablation switches (``PolicyConfig.geometry``): ``"g3t"`` (full), ``"tokens"`` (geometry tokens
only, no views), ``"views"`` (view latents only), ``"none"`` (semantic tokens only); and
``prediction="velocity"`` for the GR00T-style head instead of AML.

The policy API follows LeRobot: ``forward(batch) -> (loss, info)``,
``predict_action_chunk(batch) -> [B, H, D]``, ``select_action(batch)`` from a queue of
``n_action_steps``, ``reset()``; ``save_pretrained`` / ``from_pretrained`` (safetensors + JSON).

A batch is a dict: ``images`` (view name -> uint8 ``[B, 3, S, S]``), ``instruction_ids`` /
``instruction_mask`` ``[B, T]``, ``proprio`` ``[B, Cq]`` (normalised), and for training
``actions`` ``[B, H, D]`` (normalised) with ``action_is_pad`` ``[B, H]``. Precomputed frozen
features may be passed as ``vggt_tokens`` ``[B, N, Cv]`` and ``view_latents`` ``[B, V, M, Cz]``
(the cache path); otherwise the policy computes them from ``images``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import torch
from timm.layers import PatchEmbed
from timm.models.vision_transformer import Block
from torch import Tensor, nn

from aml import AMLHead
from examples.encoders import DepthViT, ImageAutoencoder, to_float_image
from fusion import CrossAttentionFusion
from g3t import G3T
from geometry.io.checkpoint import PretrainedMixin
from geometry.layers.shapes import check_shape

__all__ = ["GEOMETRY_MODES", "MultiViewVLAPolicy", "PolicyConfig", "SemanticEncoder"]

GEOMETRY_MODES = ("g3t", "tokens", "views", "none")


@dataclass
class PolicyConfig:
    """Validated configuration of :class:`MultiViewVLAPolicy` (JSON round-trippable)."""

    action_dim: int = 4
    proprio_dim: int = 4
    horizon: int = 16
    n_action_steps: int = 8
    image_size: int = 96
    use_wrist: bool = True
    vocab_size: int = 64
    max_text_len: int = 16
    # semantic encoder: "small" (a ViT over the images plus instruction tokens, trained here) or
    # "qwen_vl" (a Qwen2.5-VL / Qwen3-VL checkpoint folder at semantic_path, extra `hf`; its
    # hidden size replaces semantic_dim and the batch carries the instruction as text)
    semantic_encoder: str = "small"
    semantic_path: str = ""
    semantic_dim: int = 128
    semantic_depth: int = 4
    semantic_heads: int = 4
    patch_size: int = 16
    # geometry branch
    geometry: str = "g3t"
    num_views: int = 2
    g3t_dim: int = 128
    g3t_heads: int = 4
    fusion_heads: int = 4
    fusion_variant: str = "paper"
    geometry_encoder: dict = field(default_factory=dict)  # DepthViT config
    view_encoder: dict = field(default_factory=dict)  # ImageAutoencoder config
    # where the side-view latents come from: "rendered" (the simulator's side cameras encoded by
    # the frozen autoencoder: oracle views) or "learned" (a frozen LatentViewSynthesizer that
    # predicts them from the main view, as the paper's frozen generator does)
    view_source: str = "rendered"
    synthesizer: dict = field(default_factory=dict)  # LatentViewSynthesizer config
    # action head
    prediction: str = "action"
    head_hidden_dim: int = 128
    head_depth: int = 4
    head_heads: int = 4
    num_inference_steps: int = 4
    # data: normalisation statistics and tokenizer, so a checkpoint is self-contained
    stats: dict = field(default_factory=dict)
    tokenizer: dict = field(default_factory=dict)
    rig: dict = field(default_factory=dict)  # the camera rig the policy was trained with
    tasks: tuple = ()

    def __post_init__(self) -> None:
        if self.semantic_encoder not in ("small", "qwen_vl"):
            raise ValueError(
                f"semantic_encoder must be 'small' or 'qwen_vl'; got {self.semantic_encoder!r}"
            )
        if self.semantic_encoder == "qwen_vl" and not self.semantic_path:
            raise ValueError("semantic_encoder='qwen_vl' needs semantic_path (a local folder)")
        if self.geometry not in GEOMETRY_MODES:
            raise ValueError(f"geometry must be one of {GEOMETRY_MODES}; got {self.geometry!r}")
        if self.view_source not in ("rendered", "learned"):
            raise ValueError(
                f"view_source must be 'rendered' or 'learned'; got {self.view_source!r}"
            )
        if self.prediction not in ("action", "velocity", "noise"):
            raise ValueError(
                f"prediction must be action, velocity or noise; got {self.prediction!r}"
            )
        for name in ("action_dim", "proprio_dim", "horizon", "n_action_steps", "image_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be <= horizon ({self.horizon})"
            )
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size ({self.image_size}) must divide by patch_size ({self.patch_size})"
            )
        if self.image_size % 16:
            raise ValueError(
                f"image_size must be a multiple of 16 (latent packing); got {self.image_size}"
            )
        self.tasks = tuple(self.tasks)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown PolicyConfig fields: {sorted(unknown)}")
        return cls(**d)

    @property
    def image_views(self) -> tuple[str, ...]:
        return ("main", "wrist") if self.use_wrist else ("main",)


class SemanticEncoder(nn.Module):
    """A small VLM stand-in: ViT patches of each image plus instruction tokens, jointly
    encoded by transformer blocks; returns the last layer's tokens.

    ``images [B, I, 3, S, S]`` uint8, ``ids [B, T]``, ``mask [B, T]`` ->
    ``(tokens [B, T + I*P, C], mask [B, T + I*P])``.
    """

    def __init__(
        self,
        *,
        image_size: int,
        patch_size: int,
        dim: int,
        depth: int,
        num_heads: int,
        num_images: int,
        vocab_size: int,
        max_text_len: int,
    ) -> None:
        super().__init__()
        self.num_images, self.max_text_len, self.dim = num_images, max_text_len, dim
        self.image_size = image_size
        self.patch_embed = PatchEmbed(image_size, patch_size, 3, dim)
        p = self.patch_embed.num_patches
        self.image_pos = nn.Parameter(torch.randn(1, 1, p, dim) * 0.02)
        self.camera_embed = nn.Parameter(torch.randn(1, num_images, 1, dim) * 0.02)
        self.text_embed = nn.Embedding(vocab_size, dim)
        self.text_pos = nn.Parameter(torch.randn(1, max_text_len, dim) * 0.02)
        self.blocks = nn.ModuleList(Block(dim, num_heads, qkv_bias=True) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)

    def forward(self, images: Tensor, ids: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        s = self.image_size
        dims = check_shape("images", images, ("B", self.num_images, 3, s, s))
        check_shape("instruction_ids", ids, ("B", "T"), dims)
        check_shape("instruction_mask", mask, ("B", "T"), dims)
        if dims["T"] > self.max_text_len:
            raise ValueError(
                f"instruction_ids has {dims['T']} tokens > max_text_len {self.max_text_len}"
            )
        b = dims["B"]
        x = self.patch_embed(to_float_image(images.flatten(0, 1)))
        x = x.unflatten(0, (b, self.num_images)) + self.image_pos + self.camera_embed
        text = self.text_embed(ids) + self.text_pos[:, : ids.shape[1]]
        tokens = torch.cat([text, x.flatten(1, 2)], dim=1)
        valid = torch.cat([mask, mask.new_ones(b, x.shape[1] * x.shape[2])], dim=1)
        attn_mask = valid[:, None, None, :]
        for blk in self.blocks:
            tokens = blk(tokens, attn_mask=attn_mask)
        return self.norm(tokens), valid


class MultiViewVLAPolicy(PretrainedMixin, nn.Module):
    """Images + instruction + proprioception -> action chunks (see the module docstring).

    Args:
        **config: the fields of :class:`PolicyConfig`.
    """

    def __init__(self, **config: Any) -> None:
        super().__init__()
        cfg = PolicyConfig.from_dict(config)
        if cfg.semantic_encoder == "qwen_vl":
            from examples.semantic_hf import build_semantic_encoder

            self.semantic = build_semantic_encoder(
                "qwen_vl", path=cfg.semantic_path, num_images=len(cfg.image_views)
            )
            cfg.semantic_dim = self.semantic.out_dim
        else:
            self.semantic = SemanticEncoder(
                image_size=cfg.image_size,
                patch_size=cfg.patch_size,
                dim=cfg.semantic_dim,
                depth=cfg.semantic_depth,
                num_heads=cfg.semantic_heads,
                num_images=len(cfg.image_views),
                vocab_size=cfg.vocab_size,
                max_text_len=cfg.max_text_len,
            )
        self.cfg = cfg
        self.config = asdict(cfg)
        needs_tokens = cfg.geometry in ("g3t", "tokens")
        needs_views = cfg.geometry in ("g3t", "views")
        geo_cfg = {"image_size": cfg.image_size, **cfg.geometry_encoder}
        self.geometry_encoder = DepthViT(**geo_cfg) if needs_tokens else None
        self.view_encoder = ImageAutoencoder(**cfg.view_encoder) if needs_views else None
        self.synthesizer = None
        if needs_views and cfg.view_source == "learned":
            from examples.synthesizer import LatentViewSynthesizer

            syn = {"image_size": cfg.image_size, "num_views": cfg.num_views, **cfg.synthesizer}
            self.synthesizer = LatentViewSynthesizer(**syn)
        vggt_dim = self.geometry_encoder.dim if self.geometry_encoder else 0
        latent_dim = 4 * self.view_encoder.latent_channels if self.view_encoder else 0
        for enc in self.frozen_modules():
            enc.requires_grad_(False)
        self.g3t = (
            G3T(vggt_dim, latent_dim, cfg.g3t_dim, num_heads=cfg.g3t_heads, num_views=cfg.num_views)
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
            num_inference_steps=cfg.num_inference_steps,
        )
        self._queue: deque[Tensor] = deque()

    # ------------------------------------------------------------------ parameters

    def frozen_modules(self) -> list[nn.Module]:
        """The frozen, pre-trained parts (geometry encoder, view autoencoder, synthesiser)."""
        mods = (self.geometry_encoder, self.view_encoder, self.synthesizer)
        return [m for m in mods if m is not None]

    def train(self, mode: bool = True) -> MultiViewVLAPolicy:
        super().train(mode)
        for enc in self.frozen_modules():  # frozen: always in eval mode
            enc.eval()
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

    @torch.no_grad()
    def geometry_features(self, images: dict[str, Tensor]) -> dict[str, Tensor]:
        """Frozen features: ``vggt_tokens`` from the main view, ``view_latents`` from the
        side views ``left``/``right`` (``view_source="rendered"``) or synthesised from the main
        view (``"learned"``); what a cache stores."""
        out: dict[str, Tensor] = {}
        if self.geometry_encoder is not None:
            out["vggt_tokens"] = self.geometry_encoder.tokens(images["main"])
        if self.synthesizer is not None:
            out["view_latents"] = self.synthesizer(images["main"])
        elif self.view_encoder is not None:
            names = (
                ("left", "right")
                if self.cfg.num_views == 2
                else tuple(f"view{i}" for i in range(self.cfg.num_views))
            )
            missing = [n for n in names if n not in images]
            if missing:
                raise ValueError(f"images needs the side views {names}; missing {missing}")
            out["view_latents"] = torch.stack(
                [self.view_encoder.encode_tokens(images[n]) for n in names], dim=1
            )
        return out

    def _context(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        images = batch["images"]
        for name in self.cfg.image_views:
            if name not in images:
                raise ValueError(f"batch['images'] needs view {name!r}; has {sorted(images)}")
        stacked = torch.stack([images[n] for n in self.cfg.image_views], dim=1)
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
        feats = {k: batch[k] for k in ("vggt_tokens", "view_latents") if k in batch}
        if len(feats) < {"g3t": 2, "tokens": 1, "views": 1}[self.cfg.geometry]:
            feats = self.geometry_features(images)
        if self.cfg.geometry == "g3t":
            phi_geo = self.g3t(feats["vggt_tokens"], feats["view_latents"]).tokens
        elif self.cfg.geometry == "tokens":
            phi_geo = self.token_proj(feats["vggt_tokens"])
        else:
            phi_geo = self.view_proj(feats["view_latents"].flatten(1, 2))
        phi = self.fusion(phi_sem, phi_geo, semantic_mask=sem_mask)
        return phi, sem_mask

    # ------------------------------------------------------------------ LeRobot API

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """Training loss; ``batch`` as in the module docstring."""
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
        return out.loss, out.metrics()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], *, noise: Tensor | None = None) -> Tensor:
        """``[B, H, D]`` normalised action chunks."""
        context, mask = self._context(batch)
        return self.head.predict_action(
            context,
            state=batch["proprio"],
            context_mask=mask,
            noise=noise,
            generator=batch.get("generator"),
        )

    @property
    def needs_observation(self) -> bool:
        """True when the next :meth:`select_action` will predict a new chunk (so a caller may
        skip rendering otherwise)."""
        return not self._queue

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any] | None) -> Tensor:
        """The next action ``[B, D]``: a new chunk is predicted when the queue is empty and
        its first ``n_action_steps`` actions are queued; ``batch`` is read only then."""
        if not self._queue:
            if batch is None:
                raise ValueError("select_action needs an observation batch to predict a new chunk")
            chunk = self.predict_action_chunk(batch)
            self._queue.extend(chunk[:, : self.cfg.n_action_steps].transpose(0, 1))
        return self._queue.popleft()

    def reset(self) -> None:
        """Clear the action queue (call at every episode start)."""
        self._queue.clear()
