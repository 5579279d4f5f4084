"""``AMLG3TPolicy``: the aml-g3t example policy behind LeRobot's policy interface.

It wraps :class:`examples.policies.multiview.modeling.MultiViewVLAPolicy`, which takes LeRobot
batches as they come (``observation.images.*`` float in [0, 1], ``observation.state`` and
``action`` in the data set's units, ``task`` strings) and normalises them with the statistics
it was built with; ``select_action`` and ``predict_action_chunk`` return actions in the data
set's units.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from .configuration_aml_g3t import OPTIONS, AMLG3TConfig

try:
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.policies.multiview.configuration import IMAGE_VIEWS, PolicyConfig
    from examples.policies.multiview.modeling import MultiViewVLAPolicy
    from examples.train.priors import load_priors
except ImportError as err:  # pragma: no cover - the message is the point
    raise ImportError(
        "lerobot_policy_aml_g3t wraps the example policy of the aml-g3t repository "
        "(examples.policies.multiview): run from a clone of it or put its root on PYTHONPATH "
        f"({err})"
    ) from err

STATS = ("q01", "q99", "mean", "std", "min", "max")


def _entry(stats: dict[str, Any], key: str) -> dict[str, list[float]]:
    """One feature's statistics as lists; q01/q99 from min/max where the data set has no
    quantiles."""
    if key not in stats:
        raise ValueError(f"the data set's statistics have no {key!r}; they have {sorted(stats)}")
    feature = stats[key]
    values = {k: np.asarray(v, dtype=np.float64).reshape(-1).tolist() for k, v in feature.items()}
    values.setdefault("q01", values.get("min"))
    values.setdefault("q99", values.get("max"))
    missing = [k for k in STATS if values.get(k) is None]
    if missing:
        raise ValueError(f"the data set's statistics of {key!r} lack {missing}")
    return {k: values[k] for k in STATS}


def _task_strings(dataset_meta: Any) -> list[str]:
    tasks = getattr(dataset_meta, "tasks", None)
    if tasks is None:
        return []
    if hasattr(tasks, "index") and not isinstance(tasks, dict):  # a DataFrame indexed by task
        return [str(t) for t in tasks.index]
    return [str(t) for t in (tasks.values() if isinstance(tasks, dict) else tasks)]


def fill_from_data_set(
    config: AMLG3TConfig, dataset_stats: dict[str, Any], dataset_meta: Any = None
) -> None:
    """Record the data set's statistics, vocabulary and tasks in ``config`` (a new policy)."""
    config.stats = {
        "action": _entry(dataset_stats, "action"),
        "proprio": _entry(dataset_stats, "observation.state"),
    }
    config.tasks = _task_strings(dataset_meta) or list(config.tasks)
    tokenizer = InstructionTokenizer.for_texts(config.tasks)
    config.tokenizer = tokenizer.to_config()


def cameras(config: AMLG3TConfig) -> dict[str, str]:
    """The data set's feature of each of the policy's image views (see ``AMLG3TConfig``)."""
    keys = list(config.image_features)
    given = dict(config.cameras)
    unknown = sorted(set(given) - set(IMAGE_VIEWS))
    if unknown:
        raise ValueError(f"cameras names views {unknown}; the policy's views are {IMAGE_VIEWS}")
    for view, key in given.items():
        if key not in keys:
            raise ValueError(f"cameras[{view!r}] = {key!r} is not a camera of the data set {keys}")
    default = {"main": keys[0], "wrist": keys[1] if len(keys) > 1 else keys[0]}
    return {**default, **given}


def policy_config(config: AMLG3TConfig) -> dict[str, Any]:
    """The example policy's :class:`PolicyConfig` fields for ``config``."""
    state = config.robot_state_feature.shape[0]
    action = config.output_features["action"].shape[0]
    tokenizer = InstructionTokenizer.from_config(config.tokenizer)
    longest = max((len(InstructionTokenizer.words(t)) for t in config.tasks), default=0)
    fields = {
        **config.policy_options,
        **{name: getattr(config, name) for name in OPTIONS},
        "action_dim": action,
        "proprio_dim": state,
        "stats": config.stats,
        "tokenizer": config.tokenizer,
        "vocab_size": tokenizer.vocab_size,
        "max_text_len": max(config.policy_options.get("max_text_len", 16), longest),
        "cameras": cameras(config),
        "tasks": tuple(config.tasks),
    }
    return asdict(PolicyConfig(**fields))


class AMLG3TPolicy(PreTrainedPolicy):
    """G3T + AMLHead (the aml-g3t example policy) as a LeRobot policy.

    Args:
        config: the policy's configuration; a new one is completed from ``dataset_stats`` and
            ``dataset_meta`` (LeRobot's ``make_policy`` passes both).
        dataset_stats: the data set's statistics (``LeRobotDatasetMetadata.stats``).
        dataset_meta: its metadata (the task strings build the instruction vocabulary).
    """

    config_class = AMLG3TConfig
    name = "aml_g3t"

    def __init__(
        self,
        config: AMLG3TConfig,
        dataset_stats: dict[str, Any] | None = None,
        dataset_meta: Any = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(config)
        config.validate_features()
        self.config = config
        if not config.stats:
            if dataset_stats is None:
                raise ValueError(
                    "a new aml_g3t policy needs the data set's statistics (dataset_stats; "
                    "make_policy passes them with ds_meta), or a config saved with them"
                )
            fill_from_data_set(config, dataset_stats, dataset_meta)
        self.model = MultiViewVLAPolicy(**policy_config(config))
        if config.priors and not config.priors_sha256:
            config.priors_sha256 = load_priors(self.model, Path(config.priors))["sha256"]
        elif self.model.frozen_modules() and not config.priors_sha256:
            raise ValueError(
                f"geometry={config.geometry!r} needs frozen priors: --policy.priors=FOLDER (a "
                "release such as the aml-g3t repository's releases/metaworld-other40), or "
                "--policy.geometry=none"
            )

    def get_optim_params(self) -> list[dict[str, Any]]:
        return self.model.param_groups(lr=self.config.optimizer_lr)

    def reset(self) -> None:
        self.model.reset()

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        return self.model(batch)

    def predict_action_chunk(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        chunk = self.model.predict_action_chunk(self.model.from_lerobot(batch))
        return self.model.normalizer.unnormalize_action(chunk)

    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        return self.model.select_action(batch)
