"""In-memory training tensors with the frozen features cached, as the paper pre-computes them.

:func:`build_training_set` reads a collected data set once (``ChunkDataset``), resizes the
images to the policy's size, encodes the frozen geometry tokens and view latents with the
policy's own feature path (:meth:`examples.policy.MultiViewVLAPolicy.encode_feature`) into
:class:`geometry.io.LatentCache` folders (keyed by ``"<episode>:<frame>"`` and fingerprinted by
the encoder weights, so a stale cache is detected), and returns a :class:`TrainingSet` whose
batches are plain tensor indexing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from examples.metaworld.dataset import ChunkDataset, InstructionTokenizer, task_instructions
from examples.metaworld.env import INSTRUCTIONS, TASKS_MT10
from examples.policy import FEATURE_NAMES, MultiViewVLAPolicy, resize_images
from geometry.io.cache import LatentCache
from geometry.io.digest import module_digest

__all__ = [
    "TrainingSet",
    "build_training_set",
    "random_brightness",
    "random_shift",
    "resize_images",
]


def random_shift(images: Tensor, pad: int, generator: torch.Generator) -> Tensor:
    """DrQ-style augmentation: replicate-pad by ``pad`` and crop back at a random offset per
    sample. ``images [B, 3, S, S]`` uint8.

    Replicate padding then cropping is a clamped shift of the rows and columns, so it runs as
    two ``gather`` calls on the uint8 images (no padded float copy)."""
    if pad <= 0:
        return images
    b, c, s, _ = images.shape
    ox = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    oy = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    grid = torch.arange(s)
    rows = (oy[:, None] + grid[None] - pad).clamp_(0, s - 1)  # [B, S] source rows
    cols = (ox[:, None] + grid[None] - pad).clamp_(0, s - 1)  # [B, S] source columns
    out = images.gather(2, rows[:, None, :, None].expand(b, c, s, s))
    return out.gather(3, cols[:, None, None, :].expand(b, c, s, s))


def random_brightness(
    images: dict[str, Tensor], spread: float, generator: torch.Generator
) -> dict[str, Tensor]:
    """Photometric augmentation: every image of sample ``b`` scaled by one factor drawn
    uniformly from ``[1 - spread, 1 + spread]`` (a change of light reaches every camera
    alike), rounded and clipped to uint8. ``images``: view -> ``[B, 3, S, S]`` uint8.
    ``spread = 0`` returns the images unchanged and draws nothing."""
    if spread <= 0:
        return images
    if not spread < 1:
        raise ValueError(f"spread must lie in [0, 1); got {spread}")
    b = next(iter(images.values())).shape[0]
    factor = 1 + spread * (2 * torch.rand(b, generator=generator) - 1)  # [B]
    scale = factor[:, None, None, None]
    return {
        k: (v.float() * scale).round_().clamp_(0, 255).to(torch.uint8) for k, v in images.items()
    }


@dataclass
class TrainingSet:
    """Every observation frame of a data set as tensors (``F`` frames)."""

    images: dict[str, Tensor]  # view -> uint8 [F, 3, S, S] (views the semantic encoder sees)
    proprio: Tensor  # [F, Cq] normalised
    actions: Tensor  # [F, H, D] normalised
    action_is_pad: Tensor  # [F, H]
    task_index: Tensor  # [F]
    instruction_ids: Tensor  # [num_tasks, phrasings, T], rows indexed by task_index
    instruction_mask: Tensor  # [num_tasks, phrasings, T]
    vggt_tokens: Tensor | None  # [F, N, Cv] float16
    view_latents: Tensor | None  # [F, V, M, Cz] float16
    instruction_text: list[list[str]] | None = None  # [num_tasks][phrasings], for a VLM

    def __len__(self) -> int:
        return self.proprio.shape[0]

    def batch(
        self, idx: Tensor, generator: torch.Generator, *, shift: int = 0, brightness: float = 0.0
    ) -> dict[str, Tensor]:
        """A training batch for frame indices ``idx [B]``: augmented images (a random shift of
        up to ``shift`` pixels, then :func:`random_brightness` with ``brightness``), a random
        instruction phrasing per sample, and the cached frozen features (computed from the
        unaugmented images)."""
        phr = torch.randint(0, self.instruction_ids.shape[1], (len(idx),), generator=generator)
        task = self.task_index[idx]
        images = {k: random_shift(v[idx], shift, generator) for k, v in self.images.items()}
        out: dict = {
            "images": random_brightness(images, brightness, generator),
            "proprio": self.proprio[idx],
            "actions": self.actions[idx],
            "action_is_pad": self.action_is_pad[idx],
            "instruction_ids": self.instruction_ids[task, phr],
            "instruction_mask": self.instruction_mask[task, phr],
        }
        if self.instruction_text is not None:
            out["instruction"] = [
                self.instruction_text[t][p] for t, p in zip(task.tolist(), phr.tolist())
            ]
        if self.vggt_tokens is not None:
            out["vggt_tokens"] = self.vggt_tokens[idx].float()
        if self.view_latents is not None:
            out["view_latents"] = self.view_latents[idx].float()
        return out


def instruction_texts(
    tasks: tuple[str, ...] = TASKS_MT10, instructions: Mapping[str, Sequence[str]] = INSTRUCTIONS
) -> list[list[str]]:
    """Every phrasing of every task, ``[num_tasks][phrasings]`` (short lists padded with the
    first phrasing); ``instructions`` maps a task to its phrasings (default Meta-World's)."""
    n = max(len(instructions[t]) for t in tasks)
    return [
        list(instructions[t]) + [instructions[t][0]] * (n - len(instructions[t])) for t in tasks
    ]


def instruction_table(
    tasks: tuple[str, ...],
    tokenizer: InstructionTokenizer,
    max_len: int,
    instructions: Mapping[str, Sequence[str]] = INSTRUCTIONS,
) -> tuple[Tensor, Tensor]:
    """``[num_tasks, phrasings, T]`` ids and masks of every phrasing of every task."""
    ids, masks = [], []
    for phr in instruction_texts(tasks, instructions):
        i, m = tokenizer.encode(phr, max_len)
        ids.append(i)
        masks.append(m)
    return torch.stack(ids), torch.stack(masks)


@torch.no_grad()
def build_training_set(
    dataset: ChunkDataset | Sequence[dict],
    policy: MultiViewVLAPolicy,
    tokenizer: InstructionTokenizer,
    *,
    cache_dir: str | Path,
    batch_size: int = 128,
    log=print,
) -> TrainingSet:
    """Materialise ``dataset`` (a :class:`ChunkDataset` or a list of its items) for ``policy``."""
    cfg = policy.cfg
    size = cfg.image_size
    items = [dataset[i] for i in range(len(dataset))]
    log(f"  {len(items)} frames")
    views = cfg.image_views
    imgs = {v: resize_images(torch.stack([it["images"][v] for it in items]), size) for v in views}
    ids = [f"{it['episode']}:{it['frame']}" for it in items]
    index = {k: i for i, k in enumerate(ids)}

    feats: dict[str, Tensor | None] = dict.fromkeys(FEATURE_NAMES)
    for name in policy.feature_names:
        encoder, inputs = policy.feature_source(name)

        def compute(batch_ids: list[str], name: str = name, inputs: tuple = inputs) -> Tensor:
            sel = [items[index[k]] for k in batch_ids]
            images = {
                v: resize_images(torch.stack([it["images"][v] for it in sel]), size) for v in inputs
            }
            return policy.encode_feature(name, images)  # the policy's own feature path

        source = {"encoder": type(encoder).__name__, "digest": module_digest(encoder), "size": size}
        cache = LatentCache(Path(cache_dir) / name, source=source, dtype=torch.float16, reset=True)
        n = cache.fill(ids, compute, batch_size=batch_size)
        feats[name] = cache.get_many(ids)
        log(f"  {name} {tuple(feats[name].shape)}: {n} computed, cached in {cache.directory}")
        cache.close()
    # rows indexed by the data set's task_index: into TASKS_MT10, or the tasks of a collection
    # with its own instructions (an imported one)
    tasks, instructions = (
        task_instructions(dataset.manifest)
        if isinstance(dataset, ChunkDataset)
        else (TASKS_MT10, INSTRUCTIONS)
    )
    t_ids, t_mask = instruction_table(tasks, tokenizer, cfg.max_text_len, instructions)
    return TrainingSet(
        images=imgs,
        proprio=torch.stack([it["proprio"] for it in items]).float(),
        actions=torch.stack([it["actions"] for it in items]).float(),
        action_is_pad=torch.stack([it["action_is_pad"] for it in items]),
        task_index=torch.tensor([it["task_index"] for it in items]),
        instruction_ids=t_ids,
        instruction_mask=t_mask,
        instruction_text=instruction_texts(tasks, instructions),
        vggt_tokens=feats["vggt_tokens"],
        view_latents=feats["view_latents"],
    )
