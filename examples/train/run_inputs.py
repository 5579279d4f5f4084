"""The inputs of a training run, as the pipeline's prepare stage leaves them in ``RUN``.

``RUN/init_policy`` (the policy with its pre-trained frozen encoders), ``RUN/training_set``
``.safetensors`` (every frame's tensors and cached features) and ``RUN/prepared.json`` (written
last: the run is prepared). Training and the pipeline both read them from here.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.train.features import TrainingSet, instruction_texts
from geometry.io.atomic import load_tensors, save_tensors

__all__ = ["load_run_inputs", "load_training_set", "save_training_set"]

_SET_KEYS = (
    "proprio",
    "actions",
    "action_is_pad",
    "task_index",
    "instruction_ids",
    "instruction_mask",
    "vggt_tokens",
    "view_latents",
    "state",
)


def save_training_set(path: str | os.PathLike, ts: TrainingSet) -> None:
    """Write a :class:`TrainingSet` as one safetensors file."""
    tensors = {f"images.{k}": v for k, v in ts.images.items()}
    tensors.update({k: getattr(ts, k) for k in _SET_KEYS if getattr(ts, k) is not None})
    if ts.brightness_levels:
        tensors["brightness_levels"] = torch.tensor(ts.brightness_levels, dtype=torch.float64)
        tensors.update({f"lit.{k}": v for k, v in ts.lit_features.items()})
    save_tensors(path, tensors)


def load_training_set(path: str | os.PathLike) -> TrainingSet:
    """Read what :func:`save_training_set` wrote."""
    t = load_tensors(path)
    images = {k.split(".", 1)[1]: v for k, v in t.items() if k.startswith("images.")}
    lit = {k.split(".", 1)[1]: v for k, v in t.items() if k.startswith("lit.")}
    levels = t.get("brightness_levels")
    # rows follow task_index, i.e. TASKS_MT10
    return TrainingSet(
        images=images,
        instruction_text=instruction_texts(),
        brightness_levels=() if levels is None else tuple(levels.tolist()),
        lit_features=lit,
        **{k: t.get(k) for k in _SET_KEYS},
    )


def load_run_inputs(run: str | os.PathLike) -> tuple[MultiViewVLAPolicy, TrainingSet]:
    """The initial policy (pre-trained frozen encoders) and the training tensors of ``run``,
    a folder written by the pipeline's prepare stage."""
    run = Path(run)
    if not (run / "prepared.json").exists():
        raise FileNotFoundError(
            f"{run} is not prepared: run `python -m examples.pipeline prepare` first"
        )
    # the policy's construction leaves the global RNG as it was (its seed is in its config)
    policy = MultiViewVLAPolicy.from_pretrained(run / "init_policy")
    return policy, load_training_set(run / "training_set.safetensors")
