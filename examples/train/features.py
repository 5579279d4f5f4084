"""In-memory training tensors with the frozen features cached, as the paper pre-computes them.

:func:`build_training_set` reads a collected data set once (``ChunkDataset``), resizes the
images to the policy's size, encodes the frozen geometry tokens and view latents with the
policy's own feature path
(:meth:`examples.policies.multiview.modeling.MultiViewVLAPolicy.encode_feature`) into
:class:`geometry.io.LatentCache` folders (keyed by ``"<episode>:<frame>"`` and fingerprinted by
the encoder weights, so a stale cache is detected), and returns a :class:`TrainingSet` whose
batches are plain tensor indexing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from examples.datasets.chunks import ChunkDataset, task_instructions
from examples.datasets.tokenizer import InstructionTokenizer
from examples.envs.metaworld.tasks import INSTRUCTIONS, TASKS_MT10
from examples.policies.multiview.configuration import FEATURE_NAMES
from examples.policies.multiview.modeling import MultiViewVLAPolicy, resize_images
from geometry.io.cache import LatentCache
from geometry.io.digest import fingerprint_digest, module_digest

__all__ = [
    "TrainingSet",
    "build_training_set",
    "check_brightness_levels",
    "random_brightness",
    "random_shift",
    "resize_images",
    "scale_brightness",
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


def scale_brightness(images: Tensor, factor: Tensor | float) -> Tensor:
    """``images [B, 3, S, S]`` uint8 scaled by ``factor`` (a number, or one per sample ``[B]``),
    rounded and clipped to uint8: the photometric change both augmentations apply."""
    factor = torch.as_tensor(factor, dtype=torch.float32)
    if factor.ndim == 1:
        if factor.shape[0] != images.shape[0]:
            raise ValueError(
                f"factor: expected one per image ({images.shape[0]}); got {factor.shape[0]}"
            )
        factor = factor[:, None, None, None]
    elif factor.ndim != 0:
        raise ValueError(f"factor: expected a number or shape [B]; got {tuple(factor.shape)}")
    return (images.float() * factor).round_().clamp_(0, 255).to(torch.uint8)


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
    return {k: scale_brightness(v, factor) for k, v in images.items()}


def check_brightness_levels(levels: Sequence[float]) -> tuple[float, ...]:
    """``levels`` as a tuple of distinct positive factors other than 1 (the unscaled images,
    always cached); raises ``ValueError`` naming the offending value."""
    out = tuple(float(f) for f in levels)
    for f in out:
        if not f > 0 or f == 1.0:
            raise ValueError(f"brightness_levels: expected positive factors other than 1; got {f}")
    if len(set(out)) != len(out):
        raise ValueError(f"brightness_levels: expected distinct factors; got {list(out)}")
    return out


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
    state: Tensor | None = None  # [F, S] float32 raw privileged state (auxiliary targets only)
    # factors besides 1 at which the frozen features were also computed, from the images
    # scaled by scale_brightness; lit_features: feature name -> [L, F, ...] float16
    brightness_levels: tuple[float, ...] = ()
    lit_features: dict[str, Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.brightness_levels = check_brightness_levels(self.brightness_levels)
        n = len(self.brightness_levels)
        for name in FEATURE_NAMES:
            base, lit = getattr(self, name), self.lit_features.get(name)
            if (base is None or n == 0) != (lit is None):
                raise ValueError(
                    f"lit_features[{name!r}]: expected one tensor per brightness level for each "
                    f"cached feature ({n} levels, feature cached: {base is not None}); got "
                    f"{None if lit is None else tuple(lit.shape)}"
                )
            if lit is not None and tuple(lit.shape) != (n, *base.shape):
                raise ValueError(
                    f"lit_features[{name!r}]: expected shape {(n, *base.shape)}; got "
                    f"{tuple(lit.shape)}"
                )

        if self.state is not None and (self.state.ndim != 2 or len(self.state) != len(self)):
            raise ValueError(
                f"state: expected [{len(self)}, S] (one row per frame); got "
                f"{tuple(self.state.shape)}"
            )

    def __len__(self) -> int:
        return self.proprio.shape[0]

    def batch(
        self,
        idx: Tensor,
        generator: torch.Generator,
        *,
        shift: int = 0,
        brightness: float = 0.0,
        relight: bool = False,
    ) -> dict[str, Tensor]:
        """A training batch for frame indices ``idx [B]``: augmented images (a random shift of
        up to ``shift`` pixels, then :func:`random_brightness` with ``brightness``), a random
        instruction phrasing per sample, and the cached frozen features (computed from the
        unaugmented images); and the raw privileged ``state`` when the set has it (the target of
        an auxiliary loss, never a policy input).

        ``relight``: each sample draws one of the cached factors ``(1, *brightness_levels)``
        uniformly; its images are scaled by it and its frozen features are the ones computed
        from images scaled by it, so the change of light reaches the frozen priors' inputs
        too. It excludes ``brightness``."""
        if relight and brightness > 0:
            raise ValueError("relight and brightness exclude each other; pass one")
        if relight and not self.brightness_levels:
            raise ValueError(
                "relight: this training set caches no brightness levels (prepare it with "
                "brightness_levels)"
            )
        phr = torch.randint(0, self.instruction_ids.shape[1], (len(idx),), generator=generator)
        task = self.task_index[idx]
        images = {k: random_shift(v[idx], shift, generator) for k, v in self.images.items()}
        level = None
        if relight:
            factors = torch.tensor((1.0, *self.brightness_levels))
            level = torch.randint(0, len(factors), (len(idx),), generator=generator)
            images = {k: scale_brightness(v, factors[level]) for k, v in images.items()}
        out: dict = {
            "images": random_brightness(images, brightness, generator),
            "proprio": self.proprio[idx],
            "actions": self.actions[idx],
            "action_is_pad": self.action_is_pad[idx],
            "instruction_ids": self.instruction_ids[task, phr],
            "instruction_mask": self.instruction_mask[task, phr],
        }
        if self.state is not None:
            out["state"] = self.state[idx]
        if self.instruction_text is not None:
            out["instruction"] = [
                self.instruction_text[t][p] for t, p in zip(task.tolist(), phr.tolist())
            ]
        for name in FEATURE_NAMES:
            base = getattr(self, name)
            if base is None:
                continue
            feat = base[idx]
            if level is not None:
                lit = level > 0
                feat[lit] = self.lit_features[name][level[lit] - 1, idx[lit]]
            out[name] = feat.float()
        return out


def source_digest(encoder: object) -> str:
    """What a feature cache keys its encoder by: the SHA-256 of the weights of a module, or of
    the ``fingerprint()`` of a backbone that has one (a diffusers pipeline: its origin, prompts,
    steps, size and seed; a VAE: its config and weights)."""
    fingerprint = getattr(encoder, "fingerprint", None)
    return fingerprint_digest(fingerprint()) if callable(fingerprint) else module_digest(encoder)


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
    brightness_levels: Sequence[float] = (),
    log=print,
) -> TrainingSet:
    """Materialise ``dataset`` (a :class:`ChunkDataset` or a list of its items) for ``policy``.

    ``brightness_levels``: factors besides 1 at which every frozen feature is computed as well,
    from the images scaled by :func:`scale_brightness` (cached as ``<name>@x<factor>``), for
    :meth:`TrainingSet.batch`'s ``relight``."""
    levels = check_brightness_levels(brightness_levels)
    cfg = policy.cfg
    size = cfg.image_size
    items = [dataset[i] for i in range(len(dataset))]
    log(f"  {len(items)} frames")
    views = cfg.image_views
    imgs = {v: resize_images(torch.stack([it["images"][v] for it in items]), size) for v in views}
    ids = [f"{it['episode']}:{it['frame']}" for it in items]
    index = {k: i for i, k in enumerate(ids)}

    feats: dict[str, Tensor | None] = dict.fromkeys(FEATURE_NAMES)
    lit: dict[str, list[Tensor]] = {}
    for name in policy.feature_names:
        encoder, inputs = policy.feature_source(name)
        for factor in (1.0, *levels):

            def compute(
                batch_ids: list[str], name: str = name, inputs: tuple = inputs, f: float = factor
            ) -> Tensor:
                sel = [items[index[k]] for k in batch_ids]
                images = {
                    v: resize_images(torch.stack([it["images"][v] for it in sel]), size)
                    for v in inputs
                }
                if f != 1.0:
                    images = {v: scale_brightness(x, f) for v, x in images.items()}
                return policy.encode_feature(name, images)  # the policy's own feature path

            source = {"encoder": type(encoder).__name__, "digest": source_digest(encoder)}
            source["size"] = size
            folder = name
            if factor != 1.0:
                source["brightness"] = factor
                folder = f"{name}@x{factor:g}"
            cache = LatentCache(
                Path(cache_dir) / folder, source=source, dtype=torch.float16, reset=True
            )
            n = cache.fill(ids, compute, batch_size=batch_size)
            values = cache.get_many(ids)
            if factor == 1.0:
                feats[name] = values
            else:
                lit.setdefault(name, []).append(values)
            log(f"  {folder} {tuple(values.shape)}: {n} computed, cached in {cache.directory}")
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
        state=(
            torch.stack([it["state"] for it in items]).float()
            if items and all("state" in it for it in items)
            else None
        ),
        vggt_tokens=feats["vggt_tokens"],
        view_latents=feats["view_latents"],
        brightness_levels=levels,
        lit_features={k: torch.stack(v) for k, v in lit.items()},
    )
