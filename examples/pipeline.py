"""The main job: collect demonstrations, pre-train the frozen encoders, train, evaluate.

``python -m examples.pipeline`` (the README's first command) runs, on 2 CPU cores and with no
downloads:

1. scripted-expert demonstrations on the default tasks (``examples.metaworld.collect``);
2. normalisation statistics (q01/q99) and the instruction tokenizer;
3. the frozen encoders: the monocular depth ViT (VGGT stand-in) on main-view depth, and the
   image autoencoder (VAE stand-in) on main and side views;
4. the frozen features cached per frame (:class:`geometry.io.LatentCache`);
5. policy training for ``--steps`` (2000 by default, data-parallel over both cores: about 20
   minutes; or a ``--minutes`` budget; ``examples.train``);
6. closed-loop evaluation on layouts never seen in training (``examples.evaluate``), with
   the per-task table, JSON and GIFs in ``RUN/eval``, and ``RUN/report.json``.

Every stage skips work already done in ``--data`` / ``--run`` (collection resumes, a trained
run resumes with ``--resume``), so a killed main job can be restarted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from examples.encoders import train_autoencoder, train_depth_encoder
from examples.features import TrainingSet, build_training_set, instruction_texts, resize_images
from examples.metaworld.collect import collect
from examples.metaworld.dataset import ChunkDataset, InstructionTokenizer, compute_stats
from examples.metaworld.env import DEFAULT_TASKS, MetaWorldCameras
from examples.policy import MultiViewVLAPolicy, PolicyConfig
from geometry.io.atomic import load_tensors, read_json, save_tensors, write_json

__all__ = ["load_run_inputs", "main", "prepare"]

_SET_KEYS = (
    "proprio",
    "actions",
    "action_is_pad",
    "task_index",
    "instruction_ids",
    "instruction_mask",
    "vggt_tokens",
    "view_latents",
)


def save_training_set(path: Path, ts: TrainingSet) -> None:
    tensors = {f"images.{k}": v for k, v in ts.images.items()}
    tensors.update({k: getattr(ts, k) for k in _SET_KEYS if getattr(ts, k) is not None})
    save_tensors(path, tensors)


def load_training_set(path: Path) -> TrainingSet:
    t = load_tensors(path)
    images = {k.split(".", 1)[1]: v for k, v in t.items() if k.startswith("images.")}
    # rows follow task_index, i.e. TASKS_MT10
    return TrainingSet(
        images=images, instruction_text=instruction_texts(), **{k: t.get(k) for k in _SET_KEYS}
    )


def _log(msg: str) -> None:
    print(msg, flush=True)


def prepare(
    data: Path,
    run: Path,
    *,
    overrides: dict[str, Any] | None = None,
    horizon: int = 16,
    encoder_seconds: float = 90.0,
    autoencoder_seconds: float = 60.0,
    synthesizer_seconds: float = 120.0,
    log=_log,
) -> Path:
    """Stages 2-4: writes ``RUN/init_policy`` and ``RUN/training_set.safetensors``."""
    run.mkdir(parents=True, exist_ok=True)
    if (run / "prepared.json").exists():
        log(f"[prepare] {run} already prepared")
        return run
    manifest = read_json(data / "manifest.json")
    tasks = tuple(manifest["tasks"])
    # behaviour cloning learns from the expert's successful demonstrations only
    good = [i for i, e in enumerate(manifest["episodes"]) if e["success"]]
    log(f"[prepare] {len(good)} of {len(manifest['episodes'])} demos succeeded; training on those")
    stats = compute_stats(data, episodes=good)
    tokenizer = InstructionTokenizer()
    cfg = PolicyConfig(
        horizon=horizon,
        tasks=tasks,
        stats=stats,
        tokenizer=tokenizer.to_config(),
        vocab_size=tokenizer.vocab_size,
        rig=manifest["rig"],
        **(overrides or {}),
    )
    policy = MultiViewVLAPolicy(**asdict(cfg))
    size = cfg.image_size
    ds = ChunkDataset(
        data,
        horizon=horizon,
        include_depth=True,
        stats=stats,
        proprio_history=cfg.proprio_dim == 8,
        episodes=good,
        clip=False,  # q01/q99 clipping would cut real end-effector positions
    )
    # pre-training images: every frame's main view (+ depth) and side views
    items = [ds[i] for i in range(len(ds))]
    main = resize_images(torch.stack([it["images"]["main"] for it in items]), size)
    t0 = time.perf_counter()
    if policy.geometry_encoder is not None:
        depth = torch.stack([it["depth"] for it in items]).float()
        depth = F.interpolate(depth, size=(size, size), mode="nearest")
        log(f"[prepare] depth encoder (VGGT stand-in): {len(main)} frames, {encoder_seconds:.0f} s")
        info = train_depth_encoder(
            policy.geometry_encoder, main, depth, seconds=encoder_seconds, log=log
        )
        log(f"[prepare]   {info}")
    if policy.view_encoder is not None:
        side = [
            resize_images(torch.stack([it["images"][v] for it in items]), size)
            for v in ("left", "right")
        ]
        imgs = torch.cat([main, *side])
        log(
            f"[prepare] autoencoder (VAE stand-in): {len(imgs)} images, {autoencoder_seconds:.0f} s"
        )
        info = train_autoencoder(policy.view_encoder, imgs, seconds=autoencoder_seconds, log=log)
        log(f"[prepare]   {info}")
    if policy.synthesizer is not None:
        from examples.synthesizer import (
            encode_side_views,
            evaluate_synthesizer,
            train_synthesizer,
        )

        targets = encode_side_views(policy.view_encoder, side)
        log(f"[prepare] view synthesiser (main -> side latents): {synthesizer_seconds:.0f} s")
        info = train_synthesizer(
            policy.synthesizer, main, targets, seconds=synthesizer_seconds, log=log
        )
        ev = evaluate_synthesizer(
            policy.synthesizer, main, targets, autoencoder=policy.view_encoder
        )
        log(
            f"[prepare]   {info}; training-frame MSE {ev['mse']:.4f} "
            f"(mean latent {ev['mse_mean_baseline']:.4f}, copy main {ev['mse_copy_baseline']:.4f})"
        )
    for enc in policy.frozen_modules():
        enc.requires_grad_(False)
    log("[prepare] caching frozen features")
    ts = build_training_set(ds, policy, tokenizer, cache_dir=run / "cache", log=log)
    save_training_set(run / "training_set.safetensors", ts)
    policy.save_pretrained(run / "init_policy")
    write_json(
        run / "prepared.json",
        {
            "frames": len(ts),
            "seconds": time.perf_counter() - t0,
            "config": asdict(cfg) | {"stats": "...", "tokenizer": "..."},
        },
    )
    return run


def load_run_inputs(run: Path, *, rank: int = 0) -> tuple[MultiViewVLAPolicy, TrainingSet]:
    """The initial policy (pre-trained frozen encoders) and the training tensors of a run."""
    if not (run / "prepared.json").exists():
        raise FileNotFoundError(
            f"{run} is not prepared: run `python -m examples.pipeline prepare` first"
        )
    torch.manual_seed(0)
    policy = MultiViewVLAPolicy.from_pretrained(run / "init_policy")
    return policy, load_training_set(run / "training_set.safetensors")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from examples import evaluate as ev
    from examples import train as tr
    from examples.metaworld.dataset import Normalizer

    ap = argparse.ArgumentParser(
        description="Collect, pre-train, train and evaluate (the main job)."
    )
    ap.add_argument("stage", nargs="?", default="all", choices=("all", "collect", "prepare"))
    ap.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    ap.add_argument("--episodes", type=int, default=20, help="demonstrations per task")
    ap.add_argument("--data", type=Path, default=Path("outputs/metaworld/data"))
    ap.add_argument("--run", type=Path, default=Path("outputs/metaworld/run"))
    ap.add_argument(
        "--steps",
        type=int,
        default=2000,
        help="training steps (2000 with 2 DDP processes: about 20 minutes on 2 idle cores)",
    )
    ap.add_argument("--minutes", type=float, default=None, help="a time budget instead of --steps")
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--frame-stride", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=128, help="rendered image size")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--geometry", default="g3t", choices=("g3t", "tokens", "views", "none"))
    ap.add_argument("--prediction", default="action", choices=("action", "velocity"))
    ap.add_argument(
        "--view-source",
        default="rendered",
        choices=("rendered", "learned"),
        help="side-view latents from rendered cameras (oracle) or a learned synthesiser",
    )
    ap.add_argument("--synthesizer-seconds", type=float, default=120.0)
    ap.add_argument("--encoder-seconds", type=float, default=90.0)
    ap.add_argument("--autoencoder-seconds", type=float, default=60.0)
    ap.add_argument("--batch-size", type=int, default=32, help="per training process")
    ap.add_argument(
        "--nproc",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="training processes (DDP under torchrun, one thread each); 1 trains in-process",
    )
    ap.add_argument("--ema", type=float, default=0.0)
    ap.add_argument("--bf16", action="store_true")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    _log(f"[collect] {len(args.tasks)} tasks x {args.episodes} demos -> {args.data}")
    manifest = collect(
        tuple(args.tasks),
        args.episodes,
        args.data,
        rig=MetaWorldCameras(image_size=args.image_size),
        frame_stride=args.frame_stride,
        workers=args.workers,
    )
    timings["collect"] = time.perf_counter() - t0
    if args.stage == "collect":
        return manifest

    t0 = time.perf_counter()
    prepare(
        args.data,
        args.run,
        overrides={
            "geometry": args.geometry,
            "prediction": args.prediction,
            "view_source": args.view_source,
        },
        encoder_seconds=args.encoder_seconds,
        autoencoder_seconds=args.autoencoder_seconds,
        synthesizer_seconds=args.synthesizer_seconds,
    )
    timings["prepare"] = time.perf_counter() - t0
    if args.stage == "prepare":
        return {"run": str(args.run)}

    t0 = time.perf_counter()
    train_args = [
        "--run-dir",
        str(args.run),
        "--batch-size",
        str(args.batch_size),
        "--ema",
        str(args.ema),
        "--resume",
    ]
    if args.minutes is not None:
        train_args += ["--minutes", str(args.minutes)]
    else:
        train_args += ["--steps", str(args.steps)]
    if args.bf16:
        train_args.append("--bf16")
    if args.nproc > 1:
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            str(args.nproc),
            "--master_port",
            str(29500 + os.getpid() % 1000),
            "-m",
            "examples.train",
            *train_args,
        ]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        _log(f"[train] {args.nproc} DDP processes: {' '.join(cmd[2:])}")
        subprocess.run(cmd, check=True, env=env)
    else:
        tr.main(train_args)
    timings["train"] = time.perf_counter() - t0

    # export the final policy (EMA weights when EMA was on)
    policy, data = load_run_inputs(args.run)
    trainer = tr.Trainer(
        policy,
        data,
        tr.TrainConfig(**read_json(tr.latest_checkpoint(args.run) / "train_state.json")["config"]),
        args.run,
    )
    trainer.load(tr.latest_checkpoint(args.run))
    trainer.apply_ema()
    policy.save_pretrained(args.run / "policy")

    t0 = time.perf_counter()
    cfg = policy.cfg
    report = ev.evaluate(
        policy.eval(),
        cfg.tasks,
        episodes=args.eval_episodes,
        rig=MetaWorldCameras.from_dict(cfg.rig),
        normalizer=Normalizer(cfg.stats, clip=False),
        tokenizer=InstructionTokenizer.from_config(cfg.tokenizer),
        out=args.run / "eval",
    )
    timings["evaluate"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    summary = {
        "mean_success_rate": report["mean_success_rate"],
        "per_task": {t: r["success_rate"] for t, r in report["tasks"].items()},
        "train_steps": trainer.step,
        "timings_seconds": timings,
        "geometry": args.geometry,
        "prediction": args.prediction,
    }
    write_json(args.run / "report.json", summary)
    _log(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
