"""A tiny policy and synthetic training tensors (no simulator) for the policy/training tests."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import torch

from examples.policies.multiview.configuration import TINY_POLICY, PolicyConfig
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.train.features import TrainingSet
from geometry.io.atomic import write_json

TINY = TINY_POLICY


def tiny_policy(**kw) -> MultiViewVLAPolicy:
    """A tiny policy; its initialisation depends on ``seed`` (default 0) alone."""
    return MultiViewVLAPolicy(**asdict(PolicyConfig(**{**TINY, **kw})))


def tiny_batch(
    policy: MultiViewVLAPolicy, b: int = 3, seed: int = 0, size: int | None = None
) -> dict:
    """A seeded batch for ``policy``; images at ``size`` (default the policy's image size)."""
    cfg = policy.cfg
    g = torch.Generator().manual_seed(seed)
    s = size or cfg.image_size
    img = lambda: torch.randint(0, 256, (b, 3, s, s), generator=g, dtype=torch.uint8)
    ids = torch.randint(2, cfg.vocab_size, (b, cfg.max_text_len), generator=g)
    mask = torch.ones(b, cfg.max_text_len, dtype=torch.bool)
    mask[:, -2:] = False
    pad = torch.zeros(b, cfg.horizon, dtype=torch.bool)
    pad[0, -1] = True
    return {
        "images": {k: img() for k in ("main", "wrist", "left", "right")},
        "instruction_ids": ids,
        "instruction_mask": mask,
        "proprio": torch.rand(b, cfg.proprio_dim, generator=g) * 2 - 1,
        "actions": torch.rand(b, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1,
        "action_is_pad": pad,
    }


def tiny_training_set(policy: MultiViewVLAPolicy, frames: int = 24) -> TrainingSet:
    batch = tiny_batch(policy, frames, seed=1)
    feats = policy.geometry_features(batch["images"])
    cfg = policy.cfg
    n_tasks = len(cfg.tasks)
    # learnable targets: each chunk ramps toward a function of the proprioception
    ramp = torch.linspace(0.25, 1.0, cfg.horizon)[None, :, None]
    actions = (ramp * batch["proprio"][:, None, : cfg.action_dim]).clamp(-1, 1)
    return TrainingSet(
        images={k: batch["images"][k] for k in cfg.image_views},
        proprio=batch["proprio"],
        actions=actions,
        action_is_pad=batch["action_is_pad"],
        task_index=torch.arange(frames) % n_tasks,
        instruction_ids=batch["instruction_ids"][: n_tasks * 2].reshape(n_tasks, 2, -1),
        instruction_mask=batch["instruction_mask"][: n_tasks * 2].reshape(n_tasks, 2, -1),
        vggt_tokens=feats.get("vggt_tokens").half(),
        view_latents=feats.get("view_latents").half(),
    )


def dataset_items(stored: dict, task_index: int) -> list[dict]:
    """A batch as the items of a ``ChunkDataset`` (two frames an episode)."""
    return [
        {
            "images": {k: v[i] for k, v in stored["images"].items()},
            "proprio": stored["proprio"][i],
            "actions": stored["actions"][i],
            "action_is_pad": stored["action_is_pad"][i],
            "task_index": task_index,
            "episode": i // 2,
            "frame": i % 2,
        }
        for i in range(len(stored["proprio"]))
    ]


def tiny_run(run: Path) -> Path:
    """A prepared run folder, as ``examples.pipeline.prepare`` writes it."""
    from examples.train.run_inputs import save_training_set

    policy = tiny_policy()
    save_training_set(run / "training_set.safetensors", tiny_training_set(policy))
    policy.save_pretrained(run / "init_policy")
    write_json(run / "prepared.json", {"frames": 24})
    return run
