"""Scripted-expert demonstrations on Meta-World, one safetensors file per episode plus a manifest.

Glossary: ``T`` recorded steps, ``T'`` frames with images (``t % frame_stride == 0``),
``H = W`` the image side.

An episode file ``episodes/<task>_<layout_seed:04d>.safetensors`` holds:

=============== ===================== ==================================================
``state``       float32 [T, 39]       observation before step t (privileged; analysis)
``action``      float32 [T, 4]        expert action at step t, clipped to [-1, 1]
``success``     bool [T]              ``info["success"]`` after step t
``frame_index`` int64 [T']            the steps t that have images
``rgb_<view>``  uint8 [T', 3, H, W]   view in main, left, right, wrist, rendered at state t
``depth_main``  float16 [T', H, W]    main view depth in metres (background about 113-117)
=============== ===================== ==================================================

An episode stops ``steps_after_success`` steps after the first success, or at ``max_steps``.
Files are written atomically, then ``manifest.json`` is rewritten (atomically) with the rig,
the tasks and one entry per finished episode, so a killed collection continues where it stopped:
an episode whose file exists is not collected again.

CLI::

    python -m examples.envs.metaworld.collect --tasks drawer-open window-open --episodes 20 \\
        --out data/mw --frame-stride 2 --workers 2
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from examples.datasets.chunks import MANIFEST_NAME
from examples.datasets.collection import (
    EPISODE_DIR,
    FORMAT_VERSION,
    entry_from_file,
    episode_file_name,
    format_table,
    run_jobs,
    summarize,
    write_episode,
)
from examples.envs.metaworld.env import MetaWorldCameras, MetaWorldEnv, expert_for
from examples.envs.metaworld.tasks import (
    TASKS_MT10,
    VIEWS,
    check_task,
    expand_tasks,
    task_instructions_of,
)
from geometry.io.atomic import read_json

__all__ = ["collect", "main", "run_episode"]

# Manifest keys that must agree between a resumed collection and the one on disk.
_SETTINGS = ("rig", "frame_stride", "max_steps", "steps_after_success")


def run_episode(
    env: MetaWorldEnv,
    layout_seed: int,
    *,
    frame_stride: int = 1,
    max_steps: int = 500,
    steps_after_success: int = 10,
    render: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Roll out the task's scripted expert in layout ``layout_seed``.

    Returns:
        ``(arrays, info)``: the episode's arrays as in the module table (numpy), and
        ``{"length", "success", "first_success", "render_seconds"}``.
    """
    expert = expert_for(env.task)
    obs = env.reset(layout_seed)
    states, actions, successes = [], [], []
    frames: dict[str, list[np.ndarray]] = {f"rgb_{v}": [] for v in VIEWS}
    frames["depth_main"] = []
    frame_index: list[int] = []
    render_seconds = 0.0
    first_success: int | None = None
    with warnings.catch_warnings():
        # The experts warn on every step whose raw action exceeds [-1, 1]; we clip on purpose.
        warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
        for t in range(min(max_steps, env.max_steps)):
            if render and t % frame_stride == 0:
                t0 = time.perf_counter()
                views = env.render_views()
                render_seconds += time.perf_counter() - t0
                for v in VIEWS:
                    frames[f"rgb_{v}"].append(views[v].transpose(2, 0, 1))
                frames["depth_main"].append(views["depth"].astype(np.float16))
                frame_index.append(t)
            action = np.clip(expert.get_action(obs), -1.0, 1.0).astype(np.float32)
            states.append(obs)
            actions.append(action)
            step = env.step(action)
            obs = step.obs
            successes.append(step.success)
            if step.success and first_success is None:
                first_success = t
            if first_success is not None and t >= first_success + steps_after_success:
                break
            if step.done:
                break
    arrays = {
        "state": np.stack(states).astype(np.float32),
        "action": np.stack(actions).astype(np.float32),
        "success": np.asarray(successes, dtype=bool),
    }
    if render:
        arrays["frame_index"] = np.asarray(frame_index, dtype=np.int64)
        arrays.update({k: np.ascontiguousarray(np.stack(v)) for k, v in frames.items()})
    info = {
        "length": len(states),
        "success": first_success is not None,
        "first_success": first_success,
        "render_seconds": render_seconds,
    }
    return arrays, info


# One env per worker process, kept while consecutive jobs share the task.
_WORKER_ENV: MetaWorldEnv | None = None


def _worker_env(task: str, rig: MetaWorldCameras) -> MetaWorldEnv:
    global _WORKER_ENV
    if _WORKER_ENV is not None and (_WORKER_ENV.task != task or _WORKER_ENV.rig != rig):
        _WORKER_ENV.close()
        _WORKER_ENV = None
    if _WORKER_ENV is None:
        _WORKER_ENV = MetaWorldEnv(task, rig=rig)
    return _WORKER_ENV


def _close_worker_env() -> None:
    global _WORKER_ENV
    if _WORKER_ENV is not None:
        _WORKER_ENV.close()
        _WORKER_ENV = None


def _collect_job(job: dict[str, Any]) -> dict[str, Any]:
    """Collect one episode and write its file; returns its manifest entry (runs in workers)."""
    t0 = time.perf_counter()
    rig = MetaWorldCameras.from_dict(job["rig"])
    env = _worker_env(job["task"], rig)
    arrays, info = run_episode(
        env,
        job["layout_seed"],
        frame_stride=job["frame_stride"],
        max_steps=job["max_steps"],
        steps_after_success=job["steps_after_success"],
    )
    entry = {
        "task": job["task"],
        "task_index": job["task_index"],
        "layout_seed": job["layout_seed"],
        "length": info["length"],
        "num_frames": len(arrays["frame_index"]),
        "success": info["success"],
        "first_success": info["first_success"],
        "file": job["file"],
        "render_seconds": round(info["render_seconds"], 4),
        "seconds": round(time.perf_counter() - t0, 4),
    }
    write_episode(Path(job["out_dir"]) / job["file"], arrays, entry)
    return entry


def _settings(rig: MetaWorldCameras, frame_stride: int, max_steps: int, steps_after: int) -> dict:
    return {
        "rig": rig.to_dict(),
        "frame_stride": frame_stride,
        "max_steps": max_steps,
        "steps_after_success": steps_after,
    }


def collect(
    tasks: Sequence[str],
    episodes_per_task: int,
    out_dir: str | Path,
    *,
    rig: MetaWorldCameras = MetaWorldCameras(),  # noqa: B008  (frozen dataclass: immutable default)
    frame_stride: int = 1,
    layout_seed_offset: int = 0,
    max_steps: int = 500,
    workers: int = 1,
    progress: bool = True,
    steps_after_success: int = 10,
) -> dict[str, Any]:
    """Collect ``episodes_per_task`` expert episodes per task into ``out_dir``; resumable.

    Episode k of a task uses layout seed ``layout_seed_offset + k``. Episodes already on disk
    (listed in the manifest, or written just before a crash) are skipped. The settings (rig,
    frame_stride, max_steps, steps_after_success) must match those of an existing manifest.

    Args:
        tasks: MT10 task names.
        episodes_per_task: episodes per task (>= 1).
        out_dir: the collection folder (created).
        rig: cameras and image size.
        frame_stride: images are recorded at steps ``t % frame_stride == 0``.
        layout_seed_offset: first layout seed (use disjoint ranges for train and evaluation).
        max_steps: step limit per episode (<= 500).
        workers: processes (spawn); each has its own env and renderer.
        progress: print one line per finished episode to stderr.
        steps_after_success: steps recorded after the first success.

    Returns:
        The manifest: ``{"format_version", "rig", "frame_stride", "max_steps",
        "steps_after_success", "tasks", "views", "episodes": [{"task", "task_index",
        "layout_seed", "length", "num_frames", "success", "first_success", "file",
        "seconds", "render_seconds"}, ...]}``. In a collection of MT10 tasks ``task_index``
        indexes ``TASKS_MT10``, so it means the same task in every such collection; a
        collection with any other task (a pre-training corpus, ``TASKS_OTHER``) holds
        ``instructions`` per task and ``task_index`` indexes its own ``tasks``, as an import's.
    """
    tasks = [check_task(t) for t in tasks]
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must not repeat; got {tasks}")
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1; got {episodes_per_task}")
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1; got {frame_stride}")
    if not 1 <= max_steps <= MetaWorldEnv.max_steps:
        raise ValueError(f"max_steps must be in [1, {MetaWorldEnv.max_steps}]; got {max_steps}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    if layout_seed_offset < 0:
        raise ValueError(f"layout_seed_offset must be >= 0; got {layout_seed_offset}")

    out = Path(out_dir)
    (out / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
    settings = _settings(rig, frame_stride, max_steps, steps_after_success)
    manifest_path = out / MANIFEST_NAME
    if manifest_path.exists():
        manifest = read_json(manifest_path)
        for key in _SETTINGS:
            if manifest.get(key) != settings[key]:
                raise ValueError(
                    f"{manifest_path} was collected with {key}={manifest.get(key)!r}, not "
                    f"{settings[key]!r}; resume with the same settings or use a new out_dir"
                )
        other = [t for t in tasks if t not in TASKS_MT10]
        if other and "instructions" not in manifest:
            raise ValueError(
                f"{manifest_path} is a collection of MT10 tasks (task_index into TASKS_MT10); "
                f"tasks {other[:3]} outside MT10 need a collection of their own"
            )
        manifest["tasks"] += [t for t in tasks if t not in manifest["tasks"]]
    else:
        manifest = {"format_version": FORMAT_VERSION, **settings, "tasks": list(tasks)}
        manifest["views"] = list(VIEWS)
        manifest["episodes"] = []
        if any(t not in TASKS_MT10 for t in tasks):
            manifest["instructions"] = {}
    if "instructions" in manifest:  # a collection's own tasks: task_index into them
        for t in manifest["tasks"]:
            manifest["instructions"].setdefault(t, list(task_instructions_of(t)))
        index = {t: i for i, t in enumerate(manifest["tasks"])}
    else:
        index = {t: TASKS_MT10.index(t) for t in manifest["tasks"]}
    done = {e["file"]: e for e in manifest["episodes"] if (out / e["file"]).exists()}

    jobs = []
    for task in tasks:
        for k in range(episodes_per_task):
            seed = layout_seed_offset + k
            file = episode_file_name(task, seed)
            if file not in done and (out / file).exists():
                entry = entry_from_file(out / file)
                if entry is not None:
                    done[file] = entry
            if file not in done:
                job = {"task": task, "layout_seed": seed, "file": file, "out_dir": str(out)}
                jobs.append({**job, "task_index": index[task], **settings})

    order = {t: i for i, t in enumerate(manifest["tasks"])}
    run_jobs(
        jobs,
        _collect_job,
        manifest=manifest,
        path=manifest_path,
        done=done,
        order=lambda e: (order.get(e["task"], len(order)), e["layout_seed"]),
        where=lambda e: f"layout {e['layout_seed']}",
        close=_close_worker_env,
        workers=workers,
        progress=progress,
    )
    return manifest


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    from examples.envs.metaworld.tasks import DEFAULT_TASKS

    p = argparse.ArgumentParser(
        prog="python -m examples.envs.metaworld.collect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--tasks",
        nargs="+",
        default=list(DEFAULT_TASKS),
        help="Meta-World task names, or the groups mt10 and other40 (the 40 tasks outside MT10)",
    )
    p.add_argument("--episodes", type=int, required=True, help="episodes per task")
    p.add_argument("--out", required=True, help="collection folder")
    p.add_argument("--frame-stride", type=int, default=1)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--image-size", type=int, default=MetaWorldCameras.image_size)
    p.add_argument("--layout-seed-offset", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--quiet", action="store_true", help="no per-episode lines")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    manifest = collect(
        expand_tasks(args.tasks),
        args.episodes,
        args.out,
        rig=MetaWorldCameras(image_size=args.image_size),
        frame_stride=args.frame_stride,
        layout_seed_offset=args.layout_seed_offset,
        max_steps=args.max_steps,
        workers=args.workers,
        progress=not args.quiet,
    )
    print(format_table(summarize(manifest)))
    print(f"wall time of this run: {time.perf_counter() - t0:.1f} s ({args.workers} workers)")
    return manifest


if __name__ == "__main__":
    main()
