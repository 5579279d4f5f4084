"""Scripted-expert demonstrations on LIBERO, in the Meta-World collection's format.

Glossary: ``T`` recorded steps, ``T'`` frames with images (``t % frame_stride == 0``),
``H = W`` the image side, ``S`` the simulator state's width.

One episode per (task, starting state), ``episodes/<task>_<seed:04d>.safetensors``. Episodes
start from fresh placements of the train split by default (``--states train``: placement seeds
``0 ..``; ``validation``: seeds from 50000; :mod:`examples.datasets.splits`), never from the
benchmark's 50 init states, which are the test split; ``--states init`` starts from those (init
state ``k``) to measure the expert, and a policy trained on such data is refused by the evaluation.

=============== ===================== ==================================================
``state``       float32 [T, 9]        robot state before step t (:func:`proprio`)
``sim_state``   float64 [T, S]        the simulator's flattened state before step t
``action``      float32 [T, 7]        expert action at step t (OSC_POSE deltas, gripper)
``success``     bool [T]              the environment's ``check_success()`` after step t
``frame_index`` int64 [T']            the steps t that have images
``rgb_<view>``  uint8 [T', 3, H, W]   main (agentview), wrist, left, right at state t
``depth_main``  float16 [T', H, W]    main view depth in metres
=============== ===================== ==================================================

The manifest holds what :class:`examples.datasets.chunks.ChunkDataset` reads (``rig``,
``tasks``, ``instructions`` from the BDDL files, ``proprio_dim``, ``views``, one entry per
episode), so the same data set class trains on both simulators. Episodes already on disk are
skipped: a killed collection continues where it stopped. Images come from the fast renderer
(:mod:`examples.envs.libero.render`); evaluate with the same one. ``--no-images`` records the
episodes without any (about a third faster, a few hundred kB an episode): a measurement of the
expert, which cannot train a policy. ``--expert FIELD=VALUE ...`` sets fields of
:class:`examples.envs.libero.expert.ExpertConfig`; the expert's settings are stored in the
manifest, and a collection resumes only with the same ones.

CLI (in the LIBERO environment, ``.venv-libero``)::

    python -m examples.envs.libero.collect --suite libero_object --episodes 50 \\
        --out outputs/libero/object --workers 2
    python -m examples.envs.libero.collect --suite libero_spatial --tasks 4 --no-images \\
        --states init --expert rim_opening=0.065 --out outputs/libero/spatial_rim --summary DIR
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from examples.datasets.chunks import MANIFEST_NAME
from examples.datasets.collection import (
    EPISODE_DIR,
    entry_from_file,
    episode_file_name,
    format_table,
    run_jobs,
    summarize,
    write_episode,
)
from examples.datasets.splits import LIBERO_PLACEMENT_OFFSETS
from examples.envs.libero.env import LiberoEnv, proprio, suite_tasks
from examples.envs.libero.expert import ExpertConfig, run_expert
from examples.envs.libero.render import LiberoCameras, LiberoRenderer
from geometry.io.atomic import read_json, write_json

__all__ = [
    "VIEWS",
    "collect",
    "expert_overrides",
    "expert_table",
    "main",
    "parse_expert",
    "record_episode",
    "write_summary",
]

FORMAT_VERSION = 1
VIEWS = ("main", "left", "right", "wrist")
_SETTINGS = ("suite", "rig", "frame_stride", "steps_after_success", "images", "expert", "states")
# what a manifest written before a setting existed was collected with
_SETTING_DEFAULTS: dict[str, Any] = {"images": True, "expert": {}, "states": "init"}
#: where episodes start: fresh placements of a split, or the benchmark's init states (test)
STATES = ("train", "validation", "init")


def parse_expert(items: Sequence[str]) -> ExpertConfig:
    """An :class:`ExpertConfig` from ``FIELD=VALUE`` strings (``none`` for ``None``, only for
    the fields that take it, such as ``rim_opening``; ``true`` or ``false`` for a flag).

    Raises:
        ValueError: for an unknown field, a repeated one, a value of the wrong type, ``none``
            for a field that needs a number, or a value :class:`ExpertConfig` refuses.
    """
    fields = {f.name: f for f in dataclasses.fields(ExpertConfig)}
    kwargs: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in fields or name in kwargs:
            raise ValueError(
                f"--expert takes distinct FIELD=VALUE with FIELD one of {sorted(fields)}; "
                f"got {item!r}"
            )
        annotation = str(fields[name].type)
        if annotation == "bool":
            if text.lower() not in ("true", "false"):
                raise ValueError(f"--expert {name} takes true or false; got {text!r}")
            kwargs[name] = text.lower() == "true"
            continue
        kind = int if annotation == "int" else float
        if text.lower() == "none":
            if "None" not in annotation:
                raise ValueError(f"--expert {name} needs a number ({annotation}); got {text!r}")
            kwargs[name] = None
            continue
        try:
            kwargs[name] = kind(text)
        except ValueError:
            raise ValueError(
                f"--expert {name} takes {'an int' if kind is int else 'a number'}; got {text!r}"
            ) from None
    return ExpertConfig(**kwargs)


def expert_overrides(cfg: ExpertConfig) -> dict[str, Any]:
    """The fields of ``cfg`` that differ from :class:`ExpertConfig`'s defaults."""
    default = ExpertConfig()
    return {
        f.name: getattr(cfg, f.name)
        for f in dataclasses.fields(cfg)
        if getattr(cfg, f.name) != getattr(default, f.name)
    }


def record_episode(
    env: LiberoEnv,
    renderer: LiberoRenderer | None,
    init_index: int | None,
    *,
    placement_seed: int | None = None,
    frame_stride: int = 1,
    steps_after_success: int = 10,
    cfg: ExpertConfig | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Roll the expert out from ``init_index`` (or the fresh placement ``placement_seed``),
    recording the module table's arrays (images only with a ``renderer``); ``(arrays, info)``
    with ``info`` from :func:`run_expert` plus ``render_seconds``."""
    states, sims, actions, frame_index = [], [], [], []
    frames: dict[str, list[np.ndarray]] = {f"rgb_{v}": [] for v in VIEWS}
    frames["depth_main"] = []
    clock = {"render": 0.0}

    def on_step(t: int, obs: dict[str, np.ndarray], action: np.ndarray) -> None:
        states.append(proprio(obs))
        sims.append(np.asarray(env.sim.get_state().flatten(), dtype=np.float64))
        actions.append(np.asarray(action, dtype=np.float32))
        if renderer is not None and t % frame_stride == 0:
            t0 = time.perf_counter()
            views = renderer.render((*VIEWS, "depth"))
            clock["render"] += time.perf_counter() - t0
            for v in VIEWS:
                frames[f"rgb_{v}"].append(views[v].transpose(2, 0, 1))
            frames["depth_main"].append(views["depth"].astype(np.float16))
            frame_index.append(t)

    info = run_expert(
        env,
        init_index,
        placement_seed=placement_seed,
        steps_after_success=steps_after_success,
        cfg=cfg,
        on_step=on_step,
    )
    arrays = {
        "state": np.stack(states),
        "sim_state": np.stack(sims),
        "action": np.stack(actions),
        "success": np.asarray(info.pop("successes"), dtype=bool),
    }
    if renderer is not None:
        arrays["frame_index"] = np.asarray(frame_index, dtype=np.int64)
        arrays.update({k: np.ascontiguousarray(np.stack(v)) for k, v in frames.items()})
    return arrays, {**info, "render_seconds": clock["render"]}


# One env and renderer per worker process, kept while consecutive jobs share the task.
_WORKER: dict[str, Any] = {}


def _worker(
    suite: str, task: int, rig: LiberoCameras, images: bool = True
) -> tuple[LiberoEnv, LiberoRenderer | None]:
    if _WORKER.get("key") != (suite, task, rig, images):
        _close_worker()
        env = LiberoEnv(suite, task)
        renderer = LiberoRenderer(env, rig) if images else None
        _WORKER.update(key=(suite, task, rig, images), env=env, renderer=renderer)
    return _WORKER["env"], _WORKER["renderer"]


def _close_worker() -> None:
    if "env" in _WORKER:
        if _WORKER["renderer"] is not None:
            _WORKER["renderer"].close()
        _WORKER["env"].close()
    _WORKER.clear()


def _collect_job(job: dict[str, Any]) -> dict[str, Any]:
    t0 = time.perf_counter()
    rig = LiberoCameras.from_dict(job["rig"])
    env, renderer = _worker(job["suite"], job["task_index"], rig, job["images"])
    arrays, info = record_episode(
        env,
        renderer,
        job["init_index"],
        placement_seed=job["placement_seed"],
        frame_stride=job["frame_stride"],
        steps_after_success=job["steps_after_success"],
        cfg=ExpertConfig(**job["expert"]),
    )
    entry = {
        "task": job["task"],
        "task_index": job["task_index"],
        "init_index": job["init_index"],
        "placement_seed": job["placement_seed"],
        "layout_seed": job["seed"],
        "length": info["length"],
        "num_frames": len(arrays.get("frame_index", ())),
        "success": info["success"],
        "first_success": info["first_success"],
        "phases": info["phases"],
        "file": job["file"],
        "render_seconds": round(info["render_seconds"], 4),
        "seconds": round(time.perf_counter() - t0, 4),
    }
    write_episode(Path(job["out_dir"]) / job["file"], arrays, entry, FORMAT_VERSION)
    return entry


def collect(
    suite: str,
    episodes_per_task: int,
    out_dir: str | Path,
    *,
    tasks: Sequence[int] | None = None,
    rig: LiberoCameras = LiberoCameras(),  # noqa: B008  (frozen dataclass: immutable default)
    frame_stride: int = 2,
    workers: int = 1,
    progress: bool = True,
    steps_after_success: int = 10,
    images: bool = True,
    expert: ExpertConfig | None = None,
    states: str = "train",
) -> dict[str, Any]:
    """Collect the expert's episodes ``k = 0 .. episodes_per_task - 1`` of each task (indices
    into the suite; default all) into ``out_dir``; resumable. ``states``: where episode ``k``
    starts, the fresh placement ``offset + k`` of the ``"train"`` or ``"validation"`` split
    (:data:`examples.datasets.splits.LIBERO_PLACEMENT_OFFSETS`), or the benchmark's init state ``k``
    (``"init"``: the test split, for measuring the expert, never for training). ``images=False``
    records no images (the expert's success and actions only; the manifest lists no views, so
    training refuses it); ``expert`` configures the expert (default :class:`ExpertConfig`).

    Returns:
        The manifest (``suite``, ``rig``, ``frame_stride``, ``tasks``, ``instructions``,
        ``proprio_dim``, ``views``, ``episodes``). Failed expert episodes are kept and marked
        ``success: False`` (training uses the successful ones).
    """
    listing = suite_tasks(suite)
    tasks = list(range(len(listing))) if tasks is None else [int(t) for t in tasks]
    bad = [t for t in tasks if not 0 <= t < len(listing)]
    if bad or len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must be distinct indices in [0, {len(listing)}); got {tasks}")
    if states not in STATES:
        raise ValueError(f"states must be one of {STATES}; got {states!r}")
    most = 50 if states == "init" else 50_000
    if not 1 <= episodes_per_task <= most:
        raise ValueError(
            f"episodes_per_task must be in [1, {most}] with states={states!r}; "
            f"got {episodes_per_task}"
        )
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1; got {frame_stride}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    out = Path(out_dir)
    (out / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
    settings = {
        "suite": suite,
        "rig": rig.to_dict(),
        "frame_stride": frame_stride,
        "steps_after_success": steps_after_success,
        "images": bool(images),
        "expert": expert_overrides(expert or ExpertConfig()),
        "states": states,
    }
    path = out / MANIFEST_NAME
    names = [listing[t].name for t in tasks]
    if path.exists():
        manifest = read_json(path)
        for key in _SETTINGS:
            stored = manifest.get(key, _SETTING_DEFAULTS.get(key))
            if stored != settings[key]:
                raise ValueError(
                    f"{path} was collected with {key}={stored!r}, not "
                    f"{settings[key]!r}; resume with the same settings or use a new out_dir"
                )
        if manifest["tasks"] != [t.name for t in listing]:
            raise ValueError(f"{path} lists other tasks than {suite}")
    else:
        manifest = {
            "format_version": FORMAT_VERSION,
            **settings,
            # every task of the suite, so that task_index means the suite's index
            "tasks": [t.name for t in listing],
            "instructions": {t.name: [t.instruction] for t in listing},
            "proprio_dim": 9,
            "views": list(VIEWS) if images else [],
            "depth": bool(images),
            "episodes": [],
        }
    done = {e["file"]: e for e in manifest["episodes"] if (out / e["file"]).exists()}
    jobs = []
    for t, name in zip(tasks, names, strict=True):
        for k in range(episodes_per_task):
            seed = k if states == "init" else LIBERO_PLACEMENT_OFFSETS[states] + k
            file = episode_file_name(name, seed)
            if file not in done and (out / file).exists():
                entry = entry_from_file(out / file)
                if entry is not None:
                    done[file] = entry
            if file not in done:
                job = {"task": name, "task_index": t, "seed": seed, "file": file}
                job["init_index"] = seed if states == "init" else None
                job["placement_seed"] = None if states == "init" else seed
                jobs.append({**job, **settings, "out_dir": str(out)})

    run_jobs(
        jobs,
        _collect_job,
        manifest=manifest,
        path=path,
        done=done,
        order=lambda e: (e["task_index"], e["layout_seed"]),
        where=lambda e: (
            f"{'init' if e.get('init_index') is not None else 'placement'} {e['layout_seed']}"
        ),
        close=_close_worker,
        workers=workers,
        progress=progress,
    )
    return manifest


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(
        prog="python -m examples.envs.libero.collect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", type=int, nargs="+", default=None, help="task indices (all)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per task")
    p.add_argument(
        "--states",
        default="train",
        choices=STATES,
        help="where episodes start: fresh placements of the train or validation split "
        "(examples.datasets.splits), or the benchmark's init states (init: the test split, to "
        "measure "
        "the expert; a policy trained on them is refused by the evaluation)",
    )
    p.add_argument("--out", required=True, help="collection folder")
    p.add_argument("--frame-stride", type=int, default=2)
    p.add_argument("--image-size", type=int, default=LiberoCameras.image_size)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--no-images",
        action="store_true",
        help="record no images: measures the expert, cannot train a policy",
    )
    p.add_argument(
        "--expert",
        nargs="+",
        default=(),
        metavar="FIELD=VALUE",
        help="ExpertConfig fields, e.g. rim_opening=0.065 integral_gain=1.0",
    )
    p.add_argument(
        "--summary",
        default=None,
        help="also write the expert's table (expert.json, table.md) into this folder",
    )
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    manifest = collect(
        args.suite,
        args.episodes,
        args.out,
        tasks=args.tasks,
        rig=LiberoCameras(image_size=args.image_size),
        frame_stride=args.frame_stride,
        workers=args.workers,
        progress=not args.quiet,
        images=not args.no_images,
        expert=parse_expert(args.expert),
        states=args.states,
    )
    print(format_table(summarize(manifest)))
    print(f"wall time of this run: {time.perf_counter() - t0:.1f} s ({args.workers} workers)")
    if args.summary is not None:
        write_summary(manifest, Path(args.summary))
    return manifest


def expert_table(manifest: dict[str, Any]) -> dict[str, Any]:
    """The expert's success per task over the collected init states, with a Wilson 95%
    interval for the mean, the mean episode length and the collection time."""
    from examples.studies.stats import wilson_interval

    rows = []
    for i, task in enumerate(manifest["tasks"]):
        eps = [e for e in manifest["episodes"] if e["task"] == task]
        if eps:
            rows.append(
                {
                    "task_index": i,
                    "instruction": manifest["instructions"][task][0],
                    "episodes": len(eps),
                    "successes": sum(e["success"] for e in eps),
                    "mean_length": float(np.mean([e["length"] for e in eps])),
                    "seconds": float(sum(e["seconds"] for e in eps)),
                    "render_ms_per_frame": 1e3
                    * sum(e["render_seconds"] for e in eps)
                    / max(sum(e["num_frames"] for e in eps), 1),
                }
            )
    k, n = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
    return {
        "suite": manifest["suite"],
        "rig": manifest["rig"],
        "images": manifest.get("images", True),
        "expert": manifest.get("expert", {}),
        "rows": rows,
        "successes": k,
        "episodes": n,
        "ci95": list(wilson_interval(k, n)) if n else None,
        "seconds": float(sum(r["seconds"] for r in rows)),
    }


def write_summary(manifest: dict[str, Any], out: Path) -> dict[str, Any]:
    """``expert.json`` and ``table.md`` of :func:`expert_table` under ``out``."""
    doc = expert_table(manifest)
    lines = [
        "| task | instruction | init states | expert success | mean length | collection s |",
        "|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        lines.append(
            f"| {r['task_index']} | {r['instruction']} | {r['episodes']} | "
            f"{r['successes']}/{r['episodes']} | {r['mean_length']:.0f} | {r['seconds']:.0f} |"
        )
    if doc["episodes"]:
        lo, hi = doc["ci95"]
        lines.append(
            f"| all | | {doc['episodes']} | **{doc['successes']}/{doc['episodes']}** "
            f"[{100 * lo:.1f}, {100 * hi:.1f}]% | | {doc['seconds']:.0f} |"
        )
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "expert.json", doc)
    (out / "table.md").write_text("\n".join(lines) + "\n")
    return doc


if __name__ == "__main__":
    main()
