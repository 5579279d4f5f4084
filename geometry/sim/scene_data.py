"""Scene data sets: rendered samples in safetensors shards plus a ``manifest.json``.

Each sample holds the main and side views' RGB and depth, the cameras and the seed; the manifest
records counts, shard checksums and the generating config, all written atomically.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from geometry.io.atomic import load_tensors, read_json, save_tensors, sha256_file, write_json
from geometry.sim.cameras import camera_rig
from geometry.sim.scenes import make_tabletop_scene, render

MANIFEST = "manifest.json"
FORMAT = "geometry.scenes/1"


def render_sample(
    seed: int,
    *,
    size: int = 64,
    num_views: int = 2,
    angle_deg: float = 30.0,
    distance: tuple[float, float] = (1.2, 1.8),
    elevation_deg: tuple[float, float] = (30.0, 55.0),
    azimuth_deg: tuple[float, float] = (-130.0, -50.0),
    fov_deg: float = 60.0,
    scene_kwargs: dict[str, Any] | None = None,
) -> dict[str, Tensor]:
    """One sample: a seeded scene seen by a rig with a seeded main camera.

    The main camera's distance, elevation and azimuth are drawn from the given ranges (from a
    generator seeded by ``seed``, after the scene's), and it looks at a point jittered by up
    to 10 cm around the table's centre.

    Args:
        seed: the sample's seed.
        size: image side, 64 to 224 pixels.
        num_views: side views ``V``.
        angle_deg: the rig angle.
        distance: range of the main camera's distance (metres).
        elevation_deg: range of its elevation.
        azimuth_deg: range of its azimuth.
        fov_deg: horizontal field of view.
        scene_kwargs: passed to :func:`make_tabletop_scene`.

    Returns:
        ``rgb [1+V, 3, H, W]`` uint8, ``depth [1+V, H, W]`` float32 (0 = invalid),
        ``K [1+V, 3, 3]`` and ``cam_to_world [1+V, 4, 4]`` float32, ``seed`` int64 scalar;
        view 0 is the main view.
    """
    if not 64 <= size <= 224:
        raise ValueError(f"size must be in [64, 224] pixels; got {size}")
    scene = make_tabletop_scene(seed, **(scene_kwargs or {}))
    rng = np.random.default_rng([seed, 1])
    center = np.array([*rng.uniform(-0.1, 0.1, size=2), 0.0])
    rig = camera_rig(
        center,
        distance=float(rng.uniform(*distance)),
        elevation_deg=float(rng.uniform(*elevation_deg)),
        azimuth_deg=float(rng.uniform(*azimuth_deg)),
        angle_deg=angle_deg,
        num_views=num_views,
        fov_deg=fov_deg,
        size=size,
    )
    views = [render(scene, cam) for cam in rig.cameras]
    rgb = np.stack([np.round(v.rgb * 255).astype(np.uint8) for v in views])
    return {
        "rgb": torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous(),
        "depth": torch.from_numpy(np.stack([v.depth for v in views])),
        "K": torch.tensor(np.stack([c.K for c in rig.cameras]), dtype=torch.float32),
        "cam_to_world": torch.tensor(
            np.stack([c.cam_to_world for c in rig.cameras]), dtype=torch.float32
        ),
        "seed": torch.tensor(seed, dtype=torch.int64),
    }


def write_scene_dataset(
    directory: str | os.PathLike,
    seeds: Sequence[int],
    *,
    shard_size: int = 256,
    **sample_kwargs: Any,
) -> dict[str, Any]:
    """Render one sample per seed and write them as safetensors shards plus a manifest.

    Args:
        directory: the output folder (created).
        seeds: one scene seed per sample (use disjoint seeds for held-out splits).
        shard_size: samples per shard.
        **sample_kwargs: passed to :func:`render_sample` (and recorded in the manifest).

    Returns:
        The manifest: ``format``, ``num_samples``, ``config``, ``tensors`` (shape without the
        sample axis and dtype per key) and ``shards`` (``file``, ``num_samples``, ``sha256``).
    """
    directory = Path(directory)
    seeds = [int(s) for s in seeds]
    shards: list[dict[str, Any]] = []
    tensors: dict[str, Any] = {}
    for start in range(0, len(seeds), shard_size):
        samples = [render_sample(s, **sample_kwargs) for s in seeds[start : start + shard_size]]
        batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
        tensors = {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in batch.items()}
        name = f"shard-{len(shards):05d}.safetensors"
        path = save_tensors(directory / name, batch)
        shards.append({"file": name, "num_samples": len(samples), "sha256": sha256_file(path)})
    manifest = {
        "format": FORMAT,
        "num_samples": len(seeds),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in sample_kwargs.items()},
        "tensors": tensors,
        "shards": shards,
    }
    write_json(directory / MANIFEST, manifest)
    return manifest


def read_scene_dataset(directory: str | os.PathLike, *, verify: bool = True) -> dict[str, Tensor]:
    """Read every shard of a data set written by :func:`write_scene_dataset`.

    Args:
        directory: the data set's folder.
        verify: check each shard's SHA-256 against the manifest.

    Returns:
        The tensors of all samples, concatenated along a leading ``n`` axis.

    Raises:
        ValueError: on a foreign manifest, a checksum mismatch or a wrong sample count.
    """
    directory = Path(directory)
    manifest = read_json(directory / MANIFEST)
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{directory} is not a {FORMAT} data set: {manifest.get('format')!r}")
    parts: dict[str, list[Tensor]] = {}
    for shard in manifest["shards"]:
        path = directory / shard["file"]
        if verify and sha256_file(path) != shard["sha256"]:
            raise ValueError(f"{path} does not match its checksum in {MANIFEST}")
        for k, v in load_tensors(path).items():
            parts.setdefault(k, []).append(v)
    out = {k: torch.cat(v) for k, v in parts.items()}
    n = len(next(iter(out.values()))) if out else 0
    if n != manifest["num_samples"]:
        raise ValueError(
            f"{directory} holds {n} samples; its manifest says {manifest['num_samples']}"
        )
    return out
