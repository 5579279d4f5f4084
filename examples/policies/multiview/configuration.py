"""The example policy's configuration: one dataclass, saved as the policy's ``config.json``.

:class:`PolicyConfig` holds every option of
:class:`examples.policies.multiview.modeling.MultiViewVLAPolicy`
(sizes, the geometry branch, the action head's prediction, the data's statistics and
vocabulary) and checks them on construction; :data:`TINY_POLICY` is the smallest policy that
exercises every part. The constants name the choices the options take.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from aml.flow import time_sampler_from_config
from examples.policies.multiview.backbones import (
    EXTERNAL_VIEW_SOURCES,
    check_backbone_options,
)
from examples.policies.multiview.semantic import SEMANTIC_ENCODERS, SEMANTIC_STEMS
from g3t import BASELINES

__all__ = [
    "FEATURE_NAMES",
    "FUSERS",
    "GEOMETRY_MODES",
    "IMAGE_VIEWS",
    "OBJECT_GOAL_DIMS",
    "SIDE_VIEWS",
    "TINY_POLICY",
    "PolicyConfig",
]


GEOMETRY_MODES = ("g3t", "tokens", "views", "none")


FUSERS = ("g3t", *BASELINES)  # PolicyConfig.fuser


IMAGE_VIEWS = ("main", "wrist")  # what the semantic encoder sees


#: Meta-World's object position obs[4:7] and goal position obs[36:39]: the targets of
#: PolicyConfig.aux_state_dims when the policy learns to locate them
OBJECT_GOAL_DIMS = (4, 5, 6, 36, 37, 38)


SIDE_VIEWS = ("left", "right")  # the rendered side views (view_source="rendered")


FEATURE_NAMES = ("vggt_tokens", "view_latents")  # the frozen features, cacheable per frame


# Options that were removed from PolicyConfig, with the one value the policy now builds. A config
# saved before then still loads when it holds that value.
_REMOVED = {"use_wrist": True, "num_views": 2}

#: PolicyConfig.fusion_variant: the paper's cross-attention, or a residual block (beyond it)
FUSION_VARIANTS = ("paper", "residual")


#: The smallest policy that exercises every part (tests, the GPU check): seconds on one core.
TINY_POLICY = dict(
    image_size=32,
    patch_size=16,
    semantic_dim=32,
    semantic_depth=1,
    semantic_heads=2,
    g3t_dim=32,
    g3t_heads=2,
    fusion_heads=2,
    head_hidden_dim=32,
    head_depth=2,
    head_heads=2,
    horizon=4,
    n_action_steps=2,
    vocab_size=20,
    max_text_len=6,
    geometry_encoder={"dim": 32, "depth": 1, "num_heads": 2},
    view_encoder={"width": 8},
    synthesizer={"width": 8, "dim": 16, "depth": 1},
    tasks=("drawer-open", "drawer-close"),
)


@dataclass
class PolicyConfig:
    """Validated configuration of :class:`MultiViewVLAPolicy` (JSON round-trippable).

    ``proprio_dim`` counts every stacked step: the robot state of one step times
    ``1 + proprio_history`` (``proprio_history``: the previous step's state is appended).
    ``time_sampler`` is the head's training-time distribution as an ``aml.flow`` sampler config
    (``{"name": "BetaTime", "alpha": 1.5, ...}``); None takes the head's default for
    ``prediction``, and the resolved one is what the policy's ``config`` records. ``seed``
    seeds the parameter initialisation (the global RNG is left as it was).

    ``aux_state_dims`` (an option beyond the paper, off by default): indices into the data's
    privileged simulator state (Meta-World's 39-d observation; :data:`OBJECT_GOAL_DIMS` are the
    object's and the goal's positions) that the policy learns to predict from its fused context
    during training, an auxiliary loss weighted by ``aux_weight`` and added to the action
    head's. The state is a training target only: the policy never reads it, and acting needs
    nothing beyond the paper's inputs. The targets are standardised with ``stats["state"]``.

    ``oracle_state_dims`` (an oracle outside the paper's setting, off by default): indices of
    the same privileged state appended to each step's proprioception, so that the policy *reads*
    them (:data:`OBJECT_GOAL_DIMS`: the object's and the goal's true positions). It measures
    what the policy reaches when it need not find the targets in the images, an upper bound
    for what a perception prior can give; never a reported default.
    """

    action_dim: int = 4
    proprio_dim: int = 4
    proprio_history: bool = False
    horizon: int = 16
    n_action_steps: int = 8
    image_size: int = 96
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
    # how the small encoder embeds its patches: "patch" (one linear projection of each patch,
    # the default) or "conv" (examples.policies.multiview.semantic.ConvStem: stride-2 3x3
    # convolutions, same grid)
    semantic_stem: str = "patch"
    # keep the semantic encoder's weights fixed in training (a pre-trained encoder loaded with
    # examples.train.priors, e.g. the pipeline's --semantic-from); False: fine-tune it
    freeze_semantic: bool = False
    # geometry branch
    geometry: str = "g3t"
    g3t_dim: int = 128
    g3t_heads: int = 4
    fusion_heads: int = 4
    # "paper": phi = W_O attn(phi_sem, phi_geo), so the action head reads spatial tokens only
    # and the instruction and the semantic tokens reach it only through the attention weights;
    # "residual" (beyond the paper): phi = phi_sem + W_O attn(LN(phi_sem), LN(phi_geo))
    fusion_variant: str = "paper"
    # what computes the geometry tokens: "depthvit" (the small DepthViT stand-in, configured by
    # geometry_encoder and pre-trained by the pipeline) or "vggt" (VGGT's aggregator from the
    # checkpoint at geometry_path, options in geometry_options; examples.policies.multiview.
    # backbones). Either is frozen; VGGT's weights stay outside the policy's checkpoint
    geometry_backbone: str = "depthvit"
    geometry_path: str = ""
    geometry_options: dict = field(default_factory=dict)
    geometry_encoder: dict = field(default_factory=dict)  # DepthViT config
    view_encoder: dict = field(default_factory=dict)  # ImageAutoencoder config
    # where the side-view latents come from: "rendered" (the simulator's side cameras encoded by
    # the frozen autoencoder: oracle views), "learned" (a frozen LatentViewSynthesizer that
    # predicts them from the main view, as the paper's frozen generator does), "edit" (the
    # paper's generator itself: a diffusers image-edit pipeline at view_path on the main view)
    # or "rendered_vae" (the rendered side views through the diffusers VAE at view_path: the
    # oracle in the edit pipeline's latent space); view_options configure the last two
    view_source: str = "learned"
    view_path: str = ""
    view_options: dict = field(default_factory=dict)
    synthesizer: dict = field(default_factory=dict)  # LatentViewSynthesizer config
    # what fuses the geometry tokens with the view latents (geometry="g3t"): "g3t" (the paper's
    # gated transformer) or one of the ablation fusers of g3t.BASELINES ("concat", ...)
    fuser: str = "g3t"
    # action head
    prediction: str = "action"
    time_sampler: dict | None = None
    num_inference_steps: int = 4  # Euler steps of an action chunk (the paper's 4)
    # beyond the paper: training-time real-time chunking (aml.AMLHead realtime_max_delay): each
    # training chunk's first d ~ U{0..realtime_max_delay} actions are given clean, so that the
    # policy can act with inference delays up to it (examples.policies.realtime); 0: off
    realtime_max_delay: int = 0
    # auxiliary privileged-state prediction (training only; () = off, the paper's objective)
    aux_state_dims: tuple = ()
    aux_weight: float = 0.25
    # oracle: privileged state read as proprioception (() = off, the paper's inputs)
    oracle_state_dims: tuple = ()
    head_hidden_dim: int = 128
    head_depth: int = 4
    head_heads: int = 4
    seed: int = 0
    # data: normalisation statistics and tokenizer, so a checkpoint is self-contained
    stats: dict = field(default_factory=dict)
    tokenizer: dict = field(default_factory=dict)
    rig: dict = field(default_factory=dict)  # the camera rig the policy was trained with
    # LeRobot batches: the feature of each view ({"main": "observation.images.front"}; a view
    # not named is observation.images.<view>), recorded from an imported data set
    cameras: dict = field(default_factory=dict)
    tasks: tuple = ()
    # the states its demonstrations started from, per task (examples.datasets.splits:
    # "layout:<seed>",
    # "placement:<seed>", "init:<index>"); evaluations count how many they score on
    trained_states: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.semantic_encoder not in SEMANTIC_ENCODERS:
            raise ValueError(
                f"semantic_encoder must be one of {SEMANTIC_ENCODERS}; "
                f"got {self.semantic_encoder!r}"
            )
        if self.semantic_encoder == "qwen_vl" and not self.semantic_path:
            raise ValueError("semantic_encoder='qwen_vl' needs semantic_path (a local folder)")
        if not isinstance(self.freeze_semantic, bool):
            raise TypeError(
                f"freeze_semantic must be a bool; got {type(self.freeze_semantic).__name__}"
            )
        if self.semantic_stem not in SEMANTIC_STEMS:
            raise ValueError(
                f"semantic_stem must be one of {SEMANTIC_STEMS}; got {self.semantic_stem!r}"
            )
        if self.semantic_stem == "conv" and self.patch_size & (self.patch_size - 1):
            raise ValueError(
                f"semantic_stem='conv' needs a power-of-2 patch_size; got {self.patch_size}"
            )
        if self.geometry not in GEOMETRY_MODES:
            raise ValueError(f"geometry must be one of {GEOMETRY_MODES}; got {self.geometry!r}")
        if self.fusion_variant not in FUSION_VARIANTS:
            raise ValueError(
                f"fusion_variant must be one of {FUSION_VARIANTS}; got {self.fusion_variant!r}"
            )
        if self.fuser not in FUSERS:
            raise ValueError(f"fuser must be one of {FUSERS}; got {self.fuser!r}")
        check_backbone_options(
            self.geometry_backbone,
            self.geometry_path,
            self.geometry_options,
            self.view_source,
            self.view_path,
            self.view_options,
        )
        self._check_unused_configs()
        if self.prediction not in ("action", "velocity", "noise"):
            raise ValueError(
                f"prediction must be action, velocity or noise; got {self.prediction!r}"
            )
        names = ("action_dim", "proprio_dim", "horizon", "n_action_steps", "image_size")
        for name in (*names, "num_inference_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be <= horizon ({self.horizon})"
            )
        if not 0 <= self.realtime_max_delay <= self.horizon - self.n_action_steps:
            raise ValueError(
                "realtime_max_delay must be in [0, horizon - n_action_steps = "
                f"{self.horizon - self.n_action_steps}] (the delayed chunk must still cover the "
                f"next n_action_steps); got {self.realtime_max_delay}"
            )
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size ({self.image_size}) must divide by patch_size ({self.patch_size})"
            )
        if self.image_size % 16:
            raise ValueError(
                f"image_size must be a multiple of 16 (latent packing); got {self.image_size}"
            )
        for name in ("geometry_encoder", "synthesizer"):
            size = getattr(self, name).get("image_size", self.image_size)
            if size != self.image_size:
                raise ValueError(
                    f"{name}['image_size'] ({size}) must equal image_size ({self.image_size}); "
                    "leave it out"
                )
        self._check_proprio()
        self._check_aux()
        if self.time_sampler is not None:
            if not isinstance(self.time_sampler, dict):
                raise TypeError(
                    "time_sampler must be None or a sampler config dict such as "
                    f"{{'name': 'BetaTime', 'alpha': 1.5}}; got {type(self.time_sampler).__name__}"
                )
            time_sampler_from_config(self.time_sampler)  # raises on an unknown sampler
        self.tasks = tuple(self.tasks)

    def _check_unused_configs(self) -> None:
        """A stand-in's config given where an external backbone replaces it would be lost."""
        unused = []
        if self.geometry_backbone == "vggt" and self.geometry_encoder:
            unused.append(("geometry_encoder", "geometry_backbone='vggt'"))
        if self.view_source in EXTERNAL_VIEW_SOURCES:
            for name in ("view_encoder", "synthesizer"):
                if getattr(self, name):
                    unused.append((name, f"view_source={self.view_source!r}"))
        if unused:
            name, why = unused[0]
            raise ValueError(
                f"{name} configures a module that {why} does not build; leave it empty "
                f"(got {getattr(self, name)})"
            )

    def _check_proprio(self) -> None:
        if not isinstance(self.proprio_history, bool):
            raise TypeError(
                f"proprio_history must be a bool; got {type(self.proprio_history).__name__}"
            )
        steps = 1 + self.proprio_history
        if self.proprio_dim % steps:
            raise ValueError(
                f"proprio_dim ({self.proprio_dim}) must be a multiple of the {steps} stacked "
                f"steps (proprio_history={self.proprio_history})"
            )
        if "proprio" in self.stats:  # the statistics give the width of one step
            width = len(self.stats["proprio"]["q01"])
            if self.proprio_dim != width * steps:
                raise ValueError(
                    f"proprio_dim ({self.proprio_dim}) must be {width} * (1 + "
                    f"{int(self.proprio_history)}) = {width * steps}: the statistics' proprio "
                    f"width per step times the stacked steps (proprio_history="
                    f"{self.proprio_history})"
                )

    def _state_dims(self, name: str) -> tuple:
        """The field ``name`` as a tuple of distinct non-negative ints (indices of the state)."""
        dims = tuple(getattr(self, name))
        setattr(self, name, dims)
        if not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in dims):
            raise ValueError(f"{name} must be non-negative ints; got {dims}")
        if len(set(dims)) != len(dims):
            raise ValueError(f"{name} must be distinct; got {dims}")
        return dims

    def _check_aux(self) -> None:
        dims = self._state_dims("aux_state_dims")
        if not self.aux_weight > 0:
            raise ValueError(f"aux_weight must be > 0; got {self.aux_weight}")
        if dims:
            if "state" not in self.stats:
                raise ValueError(
                    "aux_state_dims needs stats['state'] (the privileged state's statistics, "
                    "written by examples.datasets.chunks.compute_stats); these stats have "
                    f"{sorted(self.stats)}"
                )
            width = len(self.stats["state"]["mean"])
            if max(dims) >= width:
                raise ValueError(f"aux_state_dims must index the {width}-d state; got {dims}")
        self._state_dims("oracle_state_dims")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        """A config from its fields; a config saved before the removed options went (it holds
        them) is upgraded when it uses their one remaining value."""
        d = dict(d)
        removed = {k: d.pop(k) for k in _REMOVED if k in d}
        for name, value in removed.items():
            if value != _REMOVED[name]:
                raise ValueError(
                    f"{name}={value!r} is no longer supported: the policy is built with "
                    f"{name}={_REMOVED[name]!r} only"
                )
        if removed:
            # those configs predate proprio_history: the policy inferred it from proprio_dim
            d.setdefault("proprio_history", d.get("proprio_dim", 4) == 8)
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown PolicyConfig fields: {sorted(unknown)}")
        return cls(**d)

    @property
    def image_views(self) -> tuple[str, ...]:
        return IMAGE_VIEWS
