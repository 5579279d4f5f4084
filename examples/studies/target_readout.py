"""Target readout: can the policy's image encoder locate the small targets when trained to?

:mod:`examples.studies.first_look` shows that a trained policy's fused context does not
carry the positions of the puck, the peg and the goal sphere at the first frame, even on the
demonstrations' own layouts. This asks whether the image encoder can carry them at all at a
given resolution: the policy's own semantic encoder
(:class:`examples.policies.multiview.semantic.SemanticEncoder`,
a ViT trained from scratch, the policy's default width and depth) over the main image and the
instruction, with a :class:`examples.policies.multiview.modeling.StateProbe` on its tokens, trained
*only* to regress the object and goal positions (``obs[4:7]``, ``obs[36:39]``, standardised) on
every frame of the collection's demonstrations of ``--tasks``, with the policy's image shift
augmentation, AdamW and learning rate. One unit per (``--image-size``, ``--patch-size``,
``--stem``): ``patch`` is the policy's default linear patch embedding, ``conv``
:class:`examples.policies.multiview.semantic.ConvStem` (``PolicyConfig.semantic_stem``).

Reported per task, in centimetres (mean Euclidean error), against the blind guess (the best
constant, the mean of the truth over the same layouts):

* ``fit``: every training frame (how well it fits what it was trained on);
* ``train first``: the first frame of each training layout (before the hand moves, the hand
  says nothing about the target);
* ``unseen first``: the first frame of ``--layouts`` unseen layouts (seeds from 100000, the
  evaluation's), rendered with the collection's camera rig.

Run: ``python -m examples.studies.target_readout --data outputs/ablation_priors/data``
(a few minutes per unit on 2 cores); ``--quick`` for CI (a two-episode collection it makes).
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from examples.harness import finish, parser, start, unit
from examples.policies.multiview.configuration import OBJECT_GOAL_DIMS, PolicyConfig
from examples.policies.multiview.modeling import StateProbe, resize_images
from examples.policies.multiview.semantic import SemanticEncoder
from examples.tables import markdown_table
from examples.train.features import random_shift
from examples.train.pretrain import localisation_errors
from geometry.io.atomic import read_json

# the policy's modules are imported before any simulator renders: importing torch's
# compiler stack (through timm / torchvision) after an EGL context exists can crash

__all__ = ["build_parser", "load_frames", "main", "train_readout"]

GOAL_TASKS = ("reach", "push", "pick-place", "peg-insert-side")
DIMS = OBJECT_GOAL_DIMS  # obs[4:7] object xyz, obs[36:39] goal xyz
UNSEEN_OFFSET = 100_000


def build_parser() -> argparse.ArgumentParser:
    ap = parser("target_readout", __doc__, seeds=1, batch_size=32, threads=2)
    ap.add_argument("--data", type=Path, default=Path("outputs/ablation_priors/data"))
    ap.add_argument("--tasks", nargs="+", default=list(GOAL_TASKS))
    ap.add_argument(
        "--image-size", type=int, nargs="+", default=[96], help="encoder input sides to try"
    )
    ap.add_argument("--patch-size", type=int, nargs="+", default=[16, 8], help="ViT patches")
    ap.add_argument(
        "--stem",
        nargs="+",
        default=["patch"],
        choices=["patch", "conv"],
        help="patch embeddings to try (PolicyConfig.semantic_stem)",
    )
    ap.add_argument("--steps", type=int, default=2000, help="training steps per unit")
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="tabulate every unit stored under --out/units; compute nothing",
    )
    ap.add_argument("--layouts", type=int, default=20, help="unseen layouts per task")
    return ap


def load_frames(data: Path, tasks: list[str]) -> dict[str, Any]:
    """Every kept frame of the collection's episodes of ``tasks``: main images ``[F, 3, S, S]``
    uint8, targets ``[F, 6]`` (object and goal xyz), task index, episode index, first-frame
    flag."""
    from safetensors.torch import load_file

    from examples.datasets.chunks import load_manifest

    manifest = load_manifest(data)
    images, targets, task_idx, episode, first = [], [], [], [], []
    for e, entry in enumerate(manifest["episodes"]):
        if entry["task"] not in tasks or not entry.get("success", True):
            continue
        ep = load_file(str(Path(data) / entry["file"]))
        rows = ep["frame_index"]
        images.append(ep["rgb_main"])
        targets.append(ep["state"][rows][:, list(DIMS)].double())
        task_idx += [tasks.index(entry["task"])] * len(rows)
        episode += [e] * len(rows)
        first += [True] + [False] * (len(rows) - 1)
    if not images:
        raise ValueError(f"--data {data}: no successful episodes of the tasks {tasks}")
    return {
        "images": torch.cat(images),
        "targets": torch.cat(targets),
        "task": torch.tensor(task_idx),
        "episode": torch.tensor(episode),
        "first": torch.tensor(first),
        "rig": manifest["rig"],
    }


def unseen_first_frames(tasks: list[str], rig: dict[str, Any], layouts: int) -> dict[str, Any]:
    """The main image and the targets at the reset of ``layouts`` unseen layouts per task."""
    from examples.envs.metaworld.env import MetaWorldCameras, make_env

    images, targets, task_idx = [], [], []
    for t, task in enumerate(tasks):
        with make_env(task, rig=MetaWorldCameras.from_dict(rig)) as env:
            for k in range(layouts):
                obs = env.reset(UNSEEN_OFFSET + k)
                img = env.render_views(("main",))["main"]
                images.append(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1))
                targets.append(torch.as_tensor(obs[list(DIMS)], dtype=torch.float64))
                task_idx.append(t)
    return {
        "images": torch.stack(images),
        "targets": torch.stack(targets),
        "task": torch.tensor(task_idx),
    }


class Readout(torch.nn.Module):
    """SemanticEncoder (main image + instruction) -> StateProbe -> 6 standardised targets."""

    def __init__(
        self,
        *,
        image_size: int,
        patch_size: int,
        vocab_size: int,
        max_text_len: int,
        stem: str = "patch",
    ):
        super().__init__()
        cfg = PolicyConfig()
        self.encoder = SemanticEncoder(
            image_size=image_size,
            patch_size=patch_size,
            dim=cfg.semantic_dim,
            depth=cfg.semantic_depth,
            num_heads=cfg.semantic_heads,
            num_images=1,
            vocab_size=vocab_size,
            max_text_len=max_text_len,
            stem=stem,
        )
        self.probe = StateProbe(cfg.semantic_dim, len(DIMS), num_heads=cfg.head_heads)

    def forward(self, images, ids, mask):
        tokens, valid = self.encoder(images[:, None], ids, mask)
        return self.probe(tokens, valid)


def train_readout(
    frames: dict[str, Any],
    unseen: dict[str, Any],
    tasks: list[str],
    *,
    image_size: int,
    patch_size: int,
    steps: int,
    batch_size: int,
    seed: int,
    stem: str = "patch",
) -> dict[str, Any]:
    """Train one readout and report its errors (see the module docstring)."""
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.envs.metaworld.tasks import INSTRUCTIONS

    torch.manual_seed(seed)
    tok = InstructionTokenizer()
    max_len = PolicyConfig().max_text_len
    ids, mask = tok.encode([INSTRUCTIONS[t][0] for t in tasks], max_len)
    images = resize_images(frames["images"], image_size)
    unseen_images = resize_images(unseen["images"], image_size)
    mean, std = frames["targets"].mean(0), frames["targets"].std(0).clamp_min(1e-6)
    target = ((frames["targets"] - mean) / std).float()
    model = Readout(
        image_size=image_size,
        patch_size=patch_size,
        vocab_size=tok.vocab_size,
        max_text_len=max_len,
        stem=stem,
    )
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=1e-4)
    g = torch.Generator().manual_seed(seed)
    shift = round(4 * image_size / 96)  # the policy's 4 px at 96
    model.train()
    t0, losses = time.perf_counter(), []
    for step in range(steps):
        idx = torch.randint(0, len(images), (batch_size,), generator=g)
        x = random_shift(images[idx], shift, g)
        t = frames["task"][idx]
        lr = 3e-4 * 0.5 * (1 + np.cos(np.pi * step / steps))  # cosine, as the policy's
        for group in opt.param_groups:
            group["lr"] = lr
        loss = torch.nn.functional.mse_loss(model(x, ids[t], mask[t]), target[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if (step + 1) % 250 == 0:
            print(
                f"[target_readout] {image_size} px, patch {patch_size} ({stem}): "
                f"step {step + 1}/{steps}, loss {np.mean(losses[-250:]):.4f}, "
                f"{time.perf_counter() - t0:.0f} s",
                flush=True,
            )
    seconds = time.perf_counter() - t0
    model.eval()

    @torch.no_grad()
    def predict(imgs, task):
        out = [
            model(imgs[i : i + 256], ids[task[i : i + 256]], mask[task[i : i + 256]])
            for i in range(0, len(imgs), 256)
        ]
        return torch.cat(out).double() * std + mean

    fit = predict(images, frames["task"])
    new = predict(unseen_images, unseen["task"])
    per_task = {}
    for i, task in enumerate(tasks):
        rows, first = frames["task"] == i, (frames["task"] == i) & frames["first"]
        u = unseen["task"] == i
        per_task[task] = {
            "fit": localisation_errors(fit[rows], frames["targets"][rows]),
            "train_first": localisation_errors(fit[first], frames["targets"][first]),
            "unseen_first": localisation_errors(new[u], unseen["targets"][u]),
            "train_layouts": int(first.sum()),
            "unseen_layouts": int(u.sum()),
        }
    return {
        "per_task": per_task,
        "tokens_per_image": (image_size // patch_size) ** 2,
        "train_seconds": seconds,
        "final_loss": float(np.mean(losses[-50:])),
    }


def format_table(results: dict[str, Any]) -> str:
    header = ["image", "patch", "stem", "tokens", "task", "fit: object / goal"]
    header += ["train first: object / goal", "unseen first: object / goal"]
    header += ["blind (unseen): object / goal"]
    rows = []
    for r in results["units"].values():
        for task, p in r["result"]["per_task"].items():
            f, tf, uf = p["fit"], p["train_first"], p["unseen_first"]
            rows.append([
                r["image_size"], r["patch_size"], r.get("stem", "patch"),
                r["result"]["tokens_per_image"], task, f"{f['object']:.1f} / {f['goal']:.1f}",
                f"{tf['object']:.1f} / {tf['goal']:.1f}", f"{uf['object']:.1f} / {uf['goal']:.1f}",
                f"{uf['object_blind']:.1f} / {uf['goal_blind']:.1f}",
            ])  # fmt: skip
    lines = [markdown_table(header, rows)]
    lines += [
        "",
        "Mean Euclidean error in cm of the object (obs[4:7]) and goal (obs[36:39]) estimates.",
        "Fit: every training frame; train first: the first frame of each training layout;",
        "unseen first: the first frame of unseen layouts; blind: the best constant guess there.",
    ]
    return "\n".join(lines) + "\n"


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    units = list(doc["results"]["units"].values())
    tasks = list(units[0]["result"]["per_task"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    width = 0.8 / (len(units) + 1)
    x = np.arange(len(tasks))
    for ax, what in zip(axes, ("object", "goal"), strict=True):
        first = units[0]["result"]["per_task"]
        blind = [first[t]["unseen_first"][f"{what}_blind"] for t in tasks]
        ax.bar(x, blind, width, color="0.7", label="blind guess")
        for i, u in enumerate(units, start=1):
            vals = [u["result"]["per_task"][t]["unseen_first"][what] for t in tasks]
            label = f"{u['image_size']} px, patch {u['patch_size']}, {u.get('stem', 'patch')}"
            ax.bar(x + i * width, vals, width, label=label)
        ax.set_xticks(x + width * len(units) / 2, tasks, fontsize=8)
        ax.set_title(f"{what} error, unseen first frame (cm)", fontsize=9)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _quick_collection(out: Path) -> Path:
    from examples.envs.metaworld.collect import collect
    from examples.envs.metaworld.env import MetaWorldCameras

    data = out / "data"
    rig = MetaWorldCameras(image_size=64)
    collect(("reach",), 2, data, rig=rig, frame_stride=4, max_steps=150, progress=False)
    return data


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    started = start(args)
    if args.report_only:
        return finish_report(args, argv, stored_units(Path(args.out)), started)
    if args.quick:
        args.tasks, args.layouts, args.steps, args.batch_size = ["reach"], 2, 3, 4
        args.image_size, args.patch_size = [32], [16]
        args.data = _quick_collection(Path(args.out))
    for flag in ("steps", "layouts"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag} must be >= 1; got {getattr(args, flag)}")
    for s in args.image_size:
        for p in args.patch_size:
            if s % p or s % 16:
                raise ValueError(
                    f"--image-size {s} must be a multiple of 16 and divide by --patch-size {p}"
                )
    if "conv" in args.stem:
        for p in args.patch_size:
            if p & (p - 1):
                raise ValueError(f"--stem conv needs power-of-2 --patch-size; got {p}")
    if not (Path(args.data) / "manifest.json").exists():
        raise FileNotFoundError(f"--data: no manifest.json in {args.data} (collect first)")
    frames = load_frames(Path(args.data), list(args.tasks))
    unseen = None
    units = {}
    for s, p, stem in itertools.product(args.image_size, args.patch_size, args.stem):
        for seed in range(args.seeds):
            config = {
                "data": str(args.data),
                "frames": len(frames["images"]),
                "tasks": list(args.tasks),
                "image_size": s,
                "patch_size": p,
                "steps": args.steps,
                "batch_size": args.batch_size,
                "layouts": args.layouts,
                "seed": seed,
                # the linear stem's units predate the option: their configs stay as stored
                **({} if stem == "patch" else {"stem": stem}),
            }

            def compute(s=s, p=p, seed=seed, stem=stem):
                nonlocal unseen
                if unseen is None:
                    unseen = unseen_first_frames(list(args.tasks), frames["rig"], args.layouts)
                return train_readout(
                    frames,
                    unseen,
                    list(args.tasks),
                    image_size=s,
                    patch_size=p,
                    steps=args.steps,
                    batch_size=args.batch_size,
                    seed=seed,
                    stem=stem,
                )

            key = f"s{s}_p{p}_seed{seed}" if stem == "patch" else f"s{s}_p{p}_{stem}_seed{seed}"
            result = unit(args.out, key, config, compute)
            units[key] = {
                "image_size": s,
                "patch_size": p,
                "stem": stem,
                "seed": seed,
                "result": result,
            }
    return finish_report(args, argv, units, started)


def stored_units(out: Path) -> dict[str, Any]:
    """Every unit under ``out/units``, keyed and described as :func:`main` makes them."""
    units = {}
    for path in (out / "units").glob("*.json"):
        stored = read_json(path)
        c, result = stored["config"], stored["result"]
        # the tasks in the order they were asked for (the stored JSON sorts its keys)
        result["per_task"] = {t: result["per_task"][t] for t in c["tasks"]}
        units[path.stem] = {
            "image_size": c["image_size"],
            "patch_size": c["patch_size"],
            "stem": c.get("stem", "patch"),
            "seed": c["seed"],
            "result": result,
        }
    if not units:
        raise FileNotFoundError(f"--report-only: no units under {out / 'units'}")
    order = lambda k: (
        units[k]["image_size"],
        -units[k]["patch_size"],
        units[k]["stem"] != "patch",
        units[k]["seed"],
    )
    return {k: units[k] for k in sorted(units, key=order)}


def finish_report(args, argv, units: dict[str, Any], started: float) -> dict[str, Any]:
    results = {"units": units}
    table = format_table(results)
    return finish("target_readout", args, argv, results, table=table, started=started, plot=plot)


if __name__ == "__main__":
    main()
