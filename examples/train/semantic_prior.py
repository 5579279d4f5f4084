"""``python -m examples.train.semantic_prior``: pre-train the policy's semantic encoder on a corpus
of other tasks, score it on frames the corpus never held, and release it.

The paper's semantic branch is a VLM pre-trained on the web; it arrives knowing where things
are. The policy's small :class:`examples.policies.multiview.semantic.SemanticEncoder` takes that
place here, and this command gives it what a policy trained from scratch lacks (the
``first_look`` and ``target_readout`` studies: a policy's first action is the same in every
layout, because its encoder never learns where a small target is): it is trained, with a
:class:`examples.policies.multiview.modeling.StateProbe` on its tokens, to locate the scene's
object and goal (``obs[4:7]``, ``obs[36:39]``, standardised) from the main and wrist images and
the instruction, on frames of *other* tasks (the releases: the 40 Meta-World tasks outside
MT10), with the policy's shift augmentation. The corpus is every kept frame of a collection
(``--data``: expert motion, few layouts), ``--layout-frames N`` rendered layouts of each task
(:func:`render_layouts`: a reset, a few random arm steps and a render, no expert; many layouts
are cheap, and with many the encoder cannot score by remembering each task's mean), or both.
The encoder keeps the policy's width, depth and convolutional stem
(``PolicyConfig.semantic_stem="conv"``, the stem that can locate a target of a few pixels), so
that a policy loads it as it is.

Held-out figures (after a float16 round trip: what a user loads) are mean errors in
centimetres against the blind guess (the best constant), on

* ``heldout_first``: the first frame of ``--heldout-layouts`` validation layouts of each task of
  ``--heldout-tasks`` (MT10 by default: tasks the corpus never held, layouts no split trains
  on), rendered with the corpus's camera rig;
* ``corpus_first``: the corpus episodes' own first frames and its rendered layout frames (how well
  it fits what it saw);
* ``corpus_tasks_new_layouts``: first frames of ``--corpus-layouts`` validation layouts of each
  corpus task (seen tasks, unseen layouts: whether it learnt to locate or memorised layouts).

Each is given pooled (``mean``: the blind guess is the mean over all tasks) and per task
(``per_task_mean_of``: each task's blind guess is that task's own mean, the fairer bar, since
the instruction names the task).

With ``--release DIR`` the encoder is written as a release (:mod:`examples.train.priors`,
module ``semantic``: float16 safetensors, ``priors.json`` with its config and SHA-256, a model
card with the corpus, steps, held-out figures and the command that rebuilds it). The pipeline
loads it with ``--semantic-from DIR``.

Run: ``python -m examples.train.semantic_prior --layout-frames 500 --tasks other40 --run
outputs/semantic/layouts40 --steps 3000 --release outputs/semantic/layouts40_release``
(or ``--data outputs/corpus40_e10`` for a collection's frames);
``--steps`` binds, so two runs with the same data, seed and thread count give the same weights,
and a killed run resumes from ``RUN/state``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from examples.datasets.chunks import load_manifest, task_instructions
from examples.datasets.splits import METAWORLD_OFFSETS, layout_split
from examples.datasets.tokenizer import InstructionTokenizer
from examples.harness import environment
from examples.policies.multiview.configuration import IMAGE_VIEWS, OBJECT_GOAL_DIMS, PolicyConfig
from examples.policies.multiview.modeling import StateProbe, resize_images, small_semantic_encoder
from examples.policies.multiview.semantic import SemanticEncoder
from examples.train.pretrain import localisation_errors, predict_targets, train_semantic_encoder
from examples.train.priors import release_priors
from geometry.io.atomic import save_tensors, write_json

__all__ = [
    "build_corpus",
    "build_encoder",
    "build_parser",
    "collect_command",
    "corpus_card",
    "layout_frames",
    "load_corpus",
    "main",
    "render_layouts",
]

DIMS = OBJECT_GOAL_DIMS


def build_encoder(vocab_size: int, *, stem: str = "conv") -> tuple[SemanticEncoder, StateProbe]:
    """The policy's semantic encoder at its default size (main + wrist images, the given
    stem) and a probe of the object and goal positions."""
    cfg = PolicyConfig(semantic_stem=stem, vocab_size=vocab_size)
    encoder = small_semantic_encoder(cfg)
    return encoder, StateProbe(cfg.semantic_dim, len(DIMS), num_heads=cfg.head_heads)


def load_corpus(data: Path, image_size: int, tokenizer: InstructionTokenizer) -> dict[str, Any]:
    """Every kept frame of every episode of the collection ``data``: ``images [F, 2, 3, S, S]``
    (main, wrist; uint8 at ``image_size``), the instruction ``ids`` / ``mask [F, T]`` (the
    task's phrasings in turn), ``targets [F, 6]`` (object and goal xyz, metres), ``first [F]``
    (an episode's first frame)."""
    from safetensors.torch import load_file

    manifest = load_manifest(data)
    _, instructions = task_instructions(manifest)
    max_len = PolicyConfig().max_text_len
    images, targets, texts, first = [], [], [], []
    for entry in manifest["episodes"]:
        ep = load_file(str(Path(data) / entry["file"]))
        rows = ep["frame_index"]
        views = [resize_images(ep[f"rgb_{v}"], image_size) for v in IMAGE_VIEWS]
        images.append(torch.stack(views, dim=1))
        targets.append(ep["state"][rows][:, list(DIMS)].double())
        phrasings = instructions[entry["task"]]
        texts += [phrasings[(len(texts) + i) % len(phrasings)] for i in range(len(rows))]
        first += [True] + [False] * (len(rows) - 1)
    if not images:
        raise ValueError(f"--data {data}: the collection holds no episodes")
    ids, mask = tokenizer.encode(texts, max_len)
    return {
        "images": torch.cat(images),
        "targets": torch.cat(targets),
        "ids": ids,
        "mask": mask,
        "first": torch.tensor(first),
        "tasks": list(manifest["tasks"]),
        "episodes": len(manifest["episodes"]),
        "rig": manifest["rig"],
        "frame_stride": manifest.get("frame_stride"),
        "layout_seeds": sorted({int(e["layout_seed"]) for e in manifest["episodes"]}),
    }


def build_corpus(
    args: argparse.Namespace, image_size: int, tokenizer: InstructionTokenizer
) -> dict[str, Any]:
    """The pre-training corpus of the command's arguments: every kept frame of the collection
    ``--data`` (if given) and ``--layout-frames`` rendered train-split layouts of each task of
    ``--tasks`` (cached under ``RUN/layout_frames``), in the keys of :func:`load_corpus` plus
    ``layout_frames`` (how many rendered frames) and ``layout_tasks``."""
    from examples.envs.metaworld.env import MetaWorldCameras
    from examples.envs.metaworld.tasks import TASK_GROUPS, expand_tasks

    if args.data is not None:
        corpus = load_corpus(args.data, image_size, tokenizer)
    else:
        t = PolicyConfig().max_text_len
        corpus = {
            "images": torch.zeros(
                0, len(IMAGE_VIEWS), 3, image_size, image_size, dtype=torch.uint8
            ),
            "targets": torch.zeros(0, len(DIMS), dtype=torch.float64),
            "ids": torch.zeros(0, t, dtype=torch.int64),
            "mask": torch.zeros(0, t, dtype=torch.bool),
            "first": torch.zeros(0, dtype=torch.bool),
            "tasks": [],
            "episodes": 0,
            "rig": MetaWorldCameras().to_dict(),
            "frame_stride": None,
            "layout_seeds": [],
        }
    layout_tasks = list(
        expand_tasks(args.tasks) if args.tasks else corpus["tasks"] or TASK_GROUPS["other40"]
    )
    corpus["layout_frames"], corpus["layout_tasks"] = 0, layout_tasks if args.layout_frames else []
    if args.layout_frames:
        frames = layout_frames(
            layout_tasks,
            corpus["rig"],
            args.layout_frames,
            image_size,
            tokenizer,
            offset=METAWORLD_OFFSETS["train"],
            arm_steps=args.arm_steps,
            seed=args.seed,
            phrasings="cycle",
            workers=args.workers,
            cache=args.run / "layout_frames",
        )
        for key in ("images", "targets", "ids", "mask"):
            corpus[key] = torch.cat([corpus[key], frames[key].to(corpus[key].dtype)])
        # a layout's one frame is its first (what ``corpus_first`` scores)
        corpus["first"] = torch.cat(
            [corpus["first"], torch.ones(len(frames["steps"]), dtype=torch.bool)]
        )
        corpus["tasks"] += [t for t in layout_tasks if t not in corpus["tasks"]]
        corpus["layout_frames"] = len(frames["images"])
    return corpus


def render_layouts(
    task: str,
    rig: dict[str, Any],
    layouts: int,
    image_size: int,
    *,
    offset: int,
    arm_steps: int = 0,
    seed: int = 0,
) -> dict[str, Tensor]:
    """The main and wrist images ``[N, 2, 3, S, S]`` (uint8 at ``image_size``) and the object and
    goal positions ``[N, 6]`` (metres) of ``layouts`` layouts of ``task`` from layout seed
    ``offset``: a reset, then (``arm_steps > 0``) a random number of random arm steps in
    ``[0, arm_steps]`` (a smoothed random walk of the hand and the gripper, seeded by ``seed``
    and the layout seed; the object may move if the hand meets it, and the targets are read
    after), then a render. ``steps [N]`` records each frame's number of arm steps."""
    from examples.envs.metaworld.env import MetaWorldCameras, make_env

    images, targets, steps = [], [], []
    with make_env(task, rig=MetaWorldCameras.from_dict(rig)) as env:
        for k in range(layouts):
            obs = env.reset(offset + k)
            rng = np.random.default_rng([seed, offset + k])
            n = int(rng.integers(0, arm_steps + 1)) if arm_steps else 0
            action = np.zeros(4)
            for _ in range(n):
                action = np.clip(0.7 * action + rng.normal(0.0, 0.6, 4), -1.0, 1.0)
                obs = env.step(action).obs
            views = env.render_views(IMAGE_VIEWS)
            frame = [
                torch.from_numpy(np.ascontiguousarray(views[v])).permute(2, 0, 1)
                for v in IMAGE_VIEWS
            ]
            images.append(resize_images(torch.stack(frame), image_size))
            targets.append(torch.as_tensor(obs[list(DIMS)], dtype=torch.float64))
            steps.append(n)
    return {
        "images": torch.stack(images),
        "targets": torch.stack(targets),
        "steps": torch.tensor(steps),
    }


def _render_cached(args: tuple) -> dict[str, Tensor]:
    """:func:`render_layouts` of one task, read from ``cache`` when it holds the same request
    (written atomically after rendering, so a killed run renders only what it lacked)."""
    cache, task, rig, layouts, image_size, offset, arm_steps, seed = args
    request = json.dumps(
        {
            "task": task,
            "rig": rig,
            "layouts": layouts,
            "image_size": image_size,
            "offset": offset,
            "arm_steps": arm_steps,
            "seed": seed,
        },
        sort_keys=True,
    )
    path = None if cache is None else Path(cache) / f"{task}.safetensors"
    if path is not None and path.is_file():
        from safetensors import safe_open

        with safe_open(str(path), "pt") as f:
            if (f.metadata() or {}).get("request") == request:
                return {k: f.get_tensor(k) for k in f.keys()}
    out = render_layouts(
        task, rig, layouts, image_size, offset=offset, arm_steps=arm_steps, seed=seed
    )
    if path is not None:
        save_tensors(path, out, metadata={"request": request})
    return out


def layout_frames(
    tasks: list[str],
    rig: dict[str, Any],
    layouts: int,
    image_size: int,
    tokenizer: InstructionTokenizer,
    *,
    offset: int = METAWORLD_OFFSETS["validation"],
    arm_steps: int = 0,
    seed: int = 0,
    phrasings: str = "first",
    workers: int = 1,
    cache: Path | None = None,
) -> dict[str, Any]:
    """:func:`render_layouts` of each of ``tasks`` (the validation split's layouts by default),
    with each frame's instruction (``phrasings="first"``: the task's first phrasing; ``"cycle"``:
    its phrasings in turn) and task index; ``workers`` processes render tasks in parallel, and
    ``cache`` (a folder) keeps each task's frames."""
    from examples.envs.metaworld.tasks import task_instructions_of

    jobs = [(cache, task, rig, layouts, image_size, offset, arm_steps, seed) for task in tasks]
    if workers > 1 and len(tasks) > 1:
        from examples.workers import spawn_executor

        with spawn_executor(min(workers, len(tasks))) as pool:
            parts = list(pool.map(_render_cached, jobs))
    else:
        parts = [_render_cached(job) for job in jobs]
    texts, task_idx = [], []
    for t, task in enumerate(tasks):
        said = task_instructions_of(task)
        texts += [said[k % len(said)] if phrasings == "cycle" else said[0] for k in range(layouts)]
        task_idx += [t] * layouts
    ids, mask = tokenizer.encode(texts, PolicyConfig().max_text_len)
    return {
        "images": torch.cat([p["images"] for p in parts]),
        "targets": torch.cat([p["targets"] for p in parts]),
        "steps": torch.cat([p["steps"] for p in parts]),
        "ids": ids,
        "mask": mask,
        "task": torch.tensor(task_idx),
    }


def _round_trip(module: nn.Module) -> nn.Module:
    """``module`` with its floating weights rounded to float16 and back (what a release loads)."""
    with torch.no_grad():
        for t in module.state_dict().values():
            if t.is_floating_point():
                t.copy_(t.half().float())
    return module


def collect_command(data: Path, corpus: dict[str, Any]) -> str:
    """The command that collects a corpus like ``data`` (its tasks, episodes a task from layout
    seed 0, frame stride and image size), for the model card."""
    from examples.envs.metaworld.tasks import TASK_GROUPS

    tasks = corpus["tasks"]
    group = [g for g, members in TASK_GROUPS.items() if list(members) == list(tasks)]
    episodes = corpus["episodes"] // max(len(tasks), 1)
    return shlex.join(
        [
            *("python -m examples.pipeline collect --tasks".split()),
            *(group[:1] or tasks),
            *("--episodes", str(episodes), "--frame-stride", str(corpus["frame_stride"])),
            *("--image-size", str(corpus["rig"]["image_size"]), "--data", str(data)),
        ]
    )


def corpus_card(args: argparse.Namespace, corpus: dict[str, Any], image_size: int) -> str:
    """The model card's description of the corpus."""
    parts = []
    if args.data is not None:
        seeds = corpus["layout_seeds"]
        parts.append(
            f"{args.data}: {corpus['episodes']} scripted-expert episodes on layout seeds "
            f"{seeds[0]}-{seeds[-1]} (one frame in {corpus['frame_stride']} steps)"
        )
    if corpus["layout_frames"]:
        parts.append(
            f"{args.layout_frames} rendered layouts of each of {len(corpus['layout_tasks'])} "
            f"tasks (train-split seeds {METAWORLD_OFFSETS['train']}-"
            f"{METAWORLD_OFFSETS['train'] + args.layout_frames - 1}; a reset, 0-{args.arm_steps} "
            "random arm steps, a render)"
        )
    return (
        f"{'; '.join(parts)}: {len(corpus['images'])} frames of {len(corpus['tasks'])} tasks, "
        f"main and wrist cameras rendered at {corpus['rig']['image_size']} px and read at "
        f"{image_size}; targets obs[4:7] and obs[36:39]. No frame of a held-out task"
        + (", and no validation or test layout." if _corpus_split(args, corpus) == "train" else ".")
    )


def _corpus_split(args: argparse.Namespace, corpus: dict[str, Any]) -> str:
    """``"train"`` when every layout the corpus holds is a train-split seed (rendered layouts
    always are; a collection's are when its seeds lie below the validation split's), else
    ``"mixed"``: a release whose corpus holds the tasks it is for must be ``"train"``."""
    seeds = list(corpus["layout_seeds"]) + (
        [METAWORLD_OFFSETS["train"] + args.layout_frames - 1] if corpus["layout_frames"] else []
    )
    return "train" if all(layout_split(s) == "train" for s in seeds) else "mixed"


def _corpus_tasks_phrase(tasks: list[str], split: str = "train") -> str:
    """How a model card names the corpus tasks: whether MT10's own tasks are among them, and
    (``split``, :func:`_corpus_split`) whether on train-split layouts only."""
    from examples.envs.metaworld.tasks import TASKS_MT10

    inside = [t for t in tasks if t in TASKS_MT10]
    tasks_ = f"{len(tasks)} Meta-World task{'' if len(tasks) == 1 else 's'}"
    if not inside:
        return f"{tasks_} outside MT10"
    if split != "train":
        return f"{tasks_}, {len(inside)} of them MT10's (some layouts outside the train split)"
    return (
        f"{tasks_}, {len(inside)} of them MT10's (train-split layouts "
        "only: no validation or test layout)"
    )


def _per_task(est: Tensor, frames: dict[str, Any], tasks: list[str]) -> dict[str, dict]:
    """Localisation errors of each task's frames (its blind guess: that task's own mean)."""
    pick = frames["task"]
    return {
        task: localisation_errors(est[pick == t], frames["targets"][pick == t])
        for t, task in enumerate(tasks)
    }


def _mean_of(per_task: dict[str, dict]) -> dict[str, float]:
    keys = ("object", "goal", "object_blind", "goal_blind")
    return {k: float(np.mean([e[k] for e in per_task.values()])) for k in keys}


def _estimate(encoder, probe, frames, mean: Tensor, std: Tensor) -> Tensor:
    out = predict_targets(encoder, probe, frames["images"], frames["ids"], frames["mask"])
    return out.double() * std + mean


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m examples.train.semantic_prior",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add = ap.add_argument
    add(
        "--data",
        type=Path,
        default=None,
        help="a collection folder whose every kept frame joins the corpus (expert motion)",
    )
    add(
        "--tasks",
        nargs="+",
        default=None,
        help="tasks of the --layout-frames (default: the collection's, else other40)",
    )
    add(
        "--layout-frames",
        type=int,
        default=0,
        help="also render this many train-split layouts of each task (a reset, random arm "
        "steps, a render): many layouts a task, so that the encoder cannot learn the task's "
        "mean instead of the target",
    )
    add("--arm-steps", type=int, default=30, help="at most this many random arm steps a layout")
    add("--workers", type=int, default=2, help="processes that render the layout frames")
    add("--run", type=Path, required=True, help="run folder: state, results.json (required)")
    add("--steps", type=int, default=3000, help="training steps")
    add("--batch-size", type=int, default=32, help="frames per step")
    add("--lr", type=float, default=3e-4, help="peak learning rate (AdamW, cosine)")
    add("--seed", type=int, default=0, help="initialisation and batch-order seed")
    add("--stem", default="conv", choices=("patch", "conv"), help="the encoder's patch embedding")
    add("--threads", type=int, default=2, help="torch threads")
    add(
        "--heldout-tasks",
        nargs="+",
        default=None,
        help="tasks of the held-out first frames (default MT10); none may be in the corpus",
    )
    add("--heldout-layouts", type=int, default=10, help="validation layouts per held-out task")
    add(
        "--corpus-layouts",
        type=int,
        default=5,
        help="also score first frames of this many validation layouts of each corpus task "
        "(seen tasks, unseen layouts; 0: skip)",
    )
    add("--release", type=Path, default=None, help="write the encoder as a release here")
    add("--name", default="metaworld-other40-semantic", help="the release's name")
    return ap


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from examples.envs.metaworld.tasks import TASKS_MT10

    ap = build_parser()
    args = ap.parse_args(argv)
    for flag in ("steps", "batch_size", "heldout_layouts", "threads", "workers"):
        if getattr(args, flag) < 1:
            ap.error(f"--{flag.replace('_', '-')} must be >= 1; got {getattr(args, flag)}")
    for flag in ("corpus_layouts", "layout_frames", "arm_steps"):
        if getattr(args, flag) < 0:
            ap.error(f"--{flag.replace('_', '-')} must be >= 0; got {getattr(args, flag)}")
    if args.data is None and not args.layout_frames:
        ap.error("give a corpus: --data (a collection folder), --layout-frames N, or both")
    if args.data is not None and not (args.data / "manifest.json").is_file():
        ap.error(f"--data {args.data}: no manifest.json (a collection folder)")
    held_tasks = list(args.heldout_tasks or TASKS_MT10)
    torch.set_num_threads(args.threads)
    tok = InstructionTokenizer()
    t0 = time.perf_counter()
    image_size = PolicyConfig().image_size
    corpus = build_corpus(args, image_size, tok)
    overlap = sorted(set(held_tasks) & set(corpus["tasks"]))
    if overlap:
        ap.error(f"--heldout-tasks {overlap} are in the corpus; held-out frames must be unseen")
    print(
        f"[semantic] corpus: {len(corpus['images'])} frames ({corpus['episodes']} episodes, "
        f"{corpus['layout_frames']} layout frames), {len(corpus['tasks'])} tasks "
        f"({time.perf_counter() - t0:.0f} s)",
        flush=True,
    )
    mean = corpus["targets"].mean(0)
    std = corpus["targets"].std(0).clamp_min(1e-6)
    targets = ((corpus["targets"] - mean) / std).float()
    torch.manual_seed(args.seed)
    encoder, probe = build_encoder(tok.vocab_size, stem=args.stem)
    info = train_semantic_encoder(
        encoder,
        probe,
        corpus["images"],
        corpus["ids"],
        corpus["mask"],
        targets,
        max_steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        resume=args.run / "state",
        log=lambda m: print(f"[semantic] {m}", flush=True),
    )
    print(f"[semantic] trained: {info}", flush=True)
    _round_trip(encoder), _round_trip(probe)
    held = layout_frames(
        held_tasks, corpus["rig"], args.heldout_layouts, image_size, tok, workers=args.workers
    )
    est = _estimate(encoder, probe, held, mean, std)
    per_task = _per_task(est, held, held_tasks)
    new_layouts = None
    if args.corpus_layouts:
        frames = layout_frames(
            corpus["tasks"],
            corpus["rig"],
            args.corpus_layouts,
            image_size,
            tok,
            workers=args.workers,
        )
        found = _estimate(encoder, probe, frames, mean, std)
        new_layouts = {
            "layouts_per_task": args.corpus_layouts,
            "layout_seeds": f"{METAWORLD_OFFSETS['validation']}+ (validation split)",
            "mean": localisation_errors(found, frames["targets"]),
            "per_task_mean_of": _mean_of(_per_task(found, frames, corpus["tasks"])),
        }
    first = corpus["first"]
    corpus_first = {k: v[first] for k, v in corpus.items() if k in ("images", "ids", "mask")}
    fit = localisation_errors(
        _estimate(encoder, probe, corpus_first, mean, std), corpus["targets"][first]
    )
    results = {
        "command": ["python", "-m", "examples.train.semantic_prior", *(argv or sys.argv[1:])],
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "environment": environment(),
        "corpus": {
            "data": None if args.data is None else str(args.data),
            "frames": len(corpus["images"]),
            "episodes": corpus["episodes"],
            "layout_frames": corpus["layout_frames"],
            "layout_tasks": corpus["layout_tasks"],
            "tasks": corpus["tasks"],
            "frame_stride": corpus["frame_stride"],
        },
        "training": info,
        "encoder_config": encoder.config,
        "target_mean": mean.tolist(),
        "target_std": std.tolist(),
        "heldout_first": {
            "tasks": held_tasks,
            "layouts_per_task": args.heldout_layouts,
            "layout_seeds": f"{METAWORLD_OFFSETS['validation']}+ (validation split)",
            "mean": localisation_errors(est, held["targets"]),
            "per_task_mean_of": _mean_of(per_task),
            "per_task": per_task,
        },
        "corpus_first": fit,
        "corpus_tasks_new_layouts": new_layouts,
        "seconds": time.perf_counter() - t0,
    }
    args.run.mkdir(parents=True, exist_ok=True)
    write_json(args.run / "results.json", results)
    h = results["heldout_first"]["mean"]
    print(
        f"[semantic] held-out first frames ({len(held_tasks)} tasks x {args.heldout_layouts}): "
        f"object {h['object']:.1f} cm (blind {h['object_blind']:.1f}), goal {h['goal']:.1f} cm "
        f"(blind {h['goal_blind']:.1f})",
        flush=True,
    )
    if new_layouts is not None:
        n = new_layouts["per_task_mean_of"]
        print(
            f"[semantic] corpus tasks, new layouts ({args.corpus_layouts} a task), per task: "
            f"object {n['object']:.1f} cm (blind {n['object_blind']:.1f}), goal "
            f"{n['goal']:.1f} cm (blind {n['goal_blind']:.1f})",
            flush=True,
        )
    if args.release is not None:
        pt = results["heldout_first"]["per_task_mean_of"]
        holder = nn.Module()
        holder.semantic = encoder
        card = {
            "name": f"{args.name}: a semantic image encoder for MT10 policies",
            "summary": (
                "The example policy's semantic encoder (the VLM's place: main + wrist images and "
                "the instruction -> tokens), pre-trained to locate the scene's object and goal "
                f"on {_corpus_tasks_phrase(corpus['tasks'], _corpus_split(args, corpus))}. "
                "The pipeline loads "
                "it with --semantic-from (the policy's semantic_stem must be "
                f"{args.stem!r}); the probe used in pre-training is not released."
            ),
            "corpus": corpus_card(args, corpus, image_size),
            "for_tasks": list(TASKS_MT10),
            "heldout_tasks": held_tasks,
            "corpus_tasks": corpus["tasks"],
            "corpus_split": _corpus_split(args, corpus),
            "steps": {"semantic": info["steps"]},
            "heldout": {
                "frames": (
                    f"first frames of {args.heldout_layouts} validation layouts (seeds "
                    f"{METAWORLD_OFFSETS['validation']}+) of each of {len(held_tasks)} tasks "
                    "never in the corpus, on the float16 weights"
                ),
                "object error (cm)": f"{h['object']:.2f} (blind {h['object_blind']:.2f})",
                "goal error (cm)": f"{h['goal']:.2f} (blind {h['goal_blind']:.2f})",
                "per task (cm, mean over tasks)": (
                    f"object {pt['object']:.2f}, goal {pt['goal']:.2f} (each task's blind "
                    f"{pt['object_blind']:.2f}, {pt['goal_blind']:.2f})"
                ),
                "corpus first frames (cm)": (
                    f"object {fit['object']:.2f}, goal {fit['goal']:.2f} (blind "
                    f"{fit['object_blind']:.2f}, {fit['goal_blind']:.2f})"
                ),
                **(
                    {}
                    if new_layouts is None
                    else {
                        "corpus tasks, new layouts, per task (cm)": (
                            f"object {n['object']:.2f}, goal {n['goal']:.2f} (each task's blind "
                            f"{n['object_blind']:.2f}, {n['goal_blind']:.2f}; "
                            f"{args.corpus_layouts} validation layouts a task)"
                        )
                    }
                ),
            },
            "command": " && ".join(
                ([] if args.data is None else [collect_command(args.data, corpus)])
                + [shlex.join(results["command"])]
            ),
            "training": {k: v for k, v in info.items() if k != "seconds"},
        }
        release_priors(holder, args.release, card=card, names=("semantic",))
        print(f"[semantic] released {args.release}", flush=True)
    return results


if __name__ == "__main__":
    main()
