"""``AMLG3TConfig``: the LeRobot configuration of the aml-g3t example policy."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.optim.optimizers import AdamWConfig

# the example policy's own options that this configuration sets by name; any other field of
# PolicyConfig goes through policy_options
OPTIONS = (
    "horizon",
    "n_action_steps",
    "image_size",
    "geometry",
    "view_source",
    "fuser",
    "prediction",
    "num_inference_steps",
    "realtime_max_delay",
)


@PreTrainedConfig.register_subclass("aml_g3t")
@dataclass
class AMLG3TConfig(PreTrainedConfig):
    """The example policy's options as LeRobot flags (``--policy.horizon=16``, ...).

    ``priors``: a folder of released frozen priors (``releases/metaworld-other40`` of the
    aml-g3t repository: the depth encoder, view autoencoder and synthesiser), loaded when the
    policy is first built; ``geometry="none"`` trains without the geometry branch and needs
    none. ``cameras`` maps the policy's two image views to the data set's features
    (``{"main": "observation.images.front", "wrist": "observation.images.wrist"}``); by default
    ``main`` is the first camera and ``wrist`` the second, or the first again when the data
    set has one camera. ``policy_options`` holds any other field of
    :class:`examples.policies.multiview.configuration.PolicyConfig`.

    The data set's statistics, vocabulary and task strings are filled in when the policy is
    first built (``stats``, ``tokenizer``, ``tasks``) and saved with the checkpoint, so a loaded
    policy needs no data set. The policy normalises its own inputs and outputs with them
    (q01/q99 to [-1, 1], min/max where a data set has no quantiles), so LeRobot's
    normalisation steps are not used (``normalization_mapping`` is identity).
    """

    horizon: int = 16
    n_action_steps: int = 8
    image_size: int = 96
    geometry: str = "g3t"
    view_source: str = "learned"
    fuser: str = "g3t"
    prediction: str = "action"
    num_inference_steps: int = 4
    realtime_max_delay: int = 0
    priors: str = ""
    cameras: dict[str, str] = field(default_factory=dict)
    policy_options: dict[str, Any] = field(default_factory=dict)
    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 1.0
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )
    # filled from the data set at the first build and saved with the checkpoint
    stats: dict[str, Any] = field(default_factory=dict)
    tokenizer: dict[str, Any] = field(default_factory=dict)
    tasks: list[str] = field(default_factory=list)
    priors_sha256: str = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(
                f"n_action_steps must be in [1, horizon={self.horizon}]; got {self.n_action_steps}"
            )
        clash = sorted(set(self.policy_options) & {*OPTIONS, "stats", "tokenizer", "cameras"})
        if clash:
            raise ValueError(f"policy_options {clash} are fields of AMLG3TConfig; set them there")

    @property
    def observation_delta_indices(self) -> None:
        return None  # one observation a step

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon))  # a chunk of horizon actions from the current step

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError(
                "aml_g3t needs at least one camera (observation.images.*) among the input "
                f"features; got {sorted(self.input_features or {})}"
            )
        if self.robot_state_feature is None:
            raise ValueError(
                "aml_g3t needs observation.state among the input features; got "
                f"{sorted(self.input_features or {})}"
            )
        action = (self.output_features or {}).get("action")
        if action is None or action.type is not FeatureType.ACTION or len(action.shape) != 1:
            raise ValueError(f"aml_g3t needs a 1-d action feature; got {self.output_features}")
