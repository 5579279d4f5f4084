"""A collection on disk, whatever the simulator: one safetensors file per episode and a manifest.

Shared by the Meta-World and LIBERO collectors (and the LeRobot import):

* :func:`write_episode` writes an episode's arrays atomically with its manifest entry in the
  file's metadata, and :func:`entry_from_file` recovers that entry, so an episode written just
  before a crash is not collected again;
* :func:`run_jobs` runs the episodes here or in spawned workers and rewrites ``manifest.json``
  atomically after each, so a killed collection loses no finished episode;
* :func:`summarize` and :func:`format_table` give its per-task table.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open

from examples.workers import spawn_pool
from geometry.io.atomic import save_tensors, write_json

__all__ = [
    "EPISODE_DIR",
    "FORMAT_VERSION",
    "entry_from_file",
    "episode_file_name",
    "format_table",
    "run_jobs",
    "summarize",
    "write_episode",
]


EPISODE_DIR = "episodes"


FORMAT_VERSION = 1


def episode_file_name(task: str, layout_seed: int) -> str:
    """Path of an episode inside the collection folder, e.g. ``episodes/drawer-open_0003``."""
    return f"{EPISODE_DIR}/{task}_{layout_seed:04d}.safetensors"


def write_episode(
    path: Path, arrays: dict[str, np.ndarray], entry: dict[str, Any], version: int = FORMAT_VERSION
) -> None:
    """Write an episode's arrays atomically, its manifest entry in the file's metadata: an
    episode written just before a crash (never listed in the manifest) is recovered from it
    instead of being collected again."""
    metadata = {"format_version": str(version), "entry": json.dumps(entry, sort_keys=True)}
    save_tensors(path, {k: torch.from_numpy(v) for k, v in arrays.items()}, metadata=metadata)


def entry_from_file(path: Path) -> dict[str, Any] | None:
    """The manifest entry stored in episode file ``path`` (:func:`write_episode`), or None
    when the file is unreadable or foreign."""
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        return json.loads(meta["entry"])
    except Exception:  # unreadable or foreign file: collect it again
        return None


def run_jobs(
    jobs: list[dict[str, Any]],
    work: Callable[[dict[str, Any]], dict[str, Any]],
    *,
    manifest: dict[str, Any],
    path: Path,
    done: dict[str, dict[str, Any]],
    order: Callable[[dict[str, Any]], Any],
    where: Callable[[dict[str, Any]], str],
    close: Callable[[], None],
    workers: int,
    progress: bool,
) -> None:
    """Run ``work(job)`` for every job, here (then ``close()``) or in ``workers`` spawned
    processes; each finished entry joins ``done`` and the manifest at ``path`` is rewritten
    (episodes sorted by ``order``) at once, so a killed collection loses no finished episode.
    """

    def save() -> None:
        manifest["episodes"] = sorted(done.values(), key=order)
        write_json(path, manifest)

    def record(i: int, entry: dict[str, Any]) -> None:
        done[entry["file"]] = entry
        save()
        if progress:
            print(
                f"[{i + 1}/{len(jobs)}] {entry['task']} {where(entry)}: "
                f"success={entry['success']} length={entry['length']} {entry['seconds']:.1f}s",
                file=sys.stderr,
                flush=True,
            )

    save()
    if progress and done:
        print(
            f"collect: {len(done)} episodes already in {path.parent}, {len(jobs)} to go",
            file=sys.stderr,
        )
    if workers == 1 or len(jobs) <= 1:
        try:
            for i, job in enumerate(jobs):
                record(i, work(job))
        finally:
            close()
        return
    with spawn_pool(min(workers, len(jobs))) as pool:
        for i, entry in enumerate(pool.imap_unordered(work, jobs, chunksize=1)):
            record(i, entry)


def summarize(manifest: dict[str, Any]) -> list[dict[str, Any]]:
    """Per-task rows: episodes, success rate, mean length, collection seconds, render ms/frame."""
    rows = []
    for task in manifest["tasks"]:
        eps = [e for e in manifest["episodes"] if e["task"] == task]
        if not eps:
            continue
        frames = sum(e["num_frames"] for e in eps)
        rows.append(
            {
                "task": task,
                "episodes": len(eps),
                "success_rate": float(np.mean([e["success"] for e in eps])),
                "mean_length": float(np.mean([e["length"] for e in eps])),
                "seconds": float(sum(e["seconds"] for e in eps)),
                # a collection without images rendered nothing
                "render_ms_per_frame": 1e3 * sum(e["render_seconds"] for e in eps) / max(frames, 1),
            }
        )
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    head = (
        f"{'task':<22} {'episodes':>8} {'success':>8} {'length':>8} {'seconds':>8} {'render':>10}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['task']:<22} {r['episodes']:>8d} {r['success_rate']:>8.0%} "
            f"{r['mean_length']:>8.1f} {r['seconds']:>8.1f} "
            f"{r['render_ms_per_frame']:>7.1f} ms"
        )
    if len(rows) > 1:
        n = sum(r["episodes"] for r in rows)
        succ = sum(r["success_rate"] * r["episodes"] for r in rows) / n
        length = sum(r["mean_length"] * r["episodes"] for r in rows) / n
        secs = sum(r["seconds"] for r in rows)
        lines.append("-" * len(head))
        lines.append(f"{'all':<22} {n:>8d} {succ:>8.0%} {length:>8.1f} {secs:>8.1f}")
    return "\n".join(lines)
