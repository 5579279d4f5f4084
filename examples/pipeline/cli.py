"""``python -m examples.pipeline [STAGE]``: the flags, and the stages run in order up to STAGE."""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import torch

from examples.datasets.lerobot import parse_cameras
from examples.devices import cpu_threads, default_device, device_arg
from examples.envs.metaworld.tasks import DEFAULT_TASKS, TASKS_MT10, expand_tasks
from examples.pipeline.prepare import (
    MAIN_JOB_PRETRAIN_STEPS,
    add_pretrain_arguments,
    check_prepared,
    check_pretrain_arguments,
    prepare,
    pretrain_budgets,
)
from examples.pipeline.stages import (
    collect_stage,
    evaluate_stage,
    export_stage,
    import_stage,
    report_stage,
    train_stage,
)
from examples.policies.multiview.backbones import (
    EXTERNAL_VIEW_SOURCES,
    GEOMETRY_BACKBONES,
    VIEW_SOURCES,
    check_backbone_options,
    resolve_weights,
)
from examples.policies.multiview.configuration import FUSERS, FUSION_VARIANTS, OBJECT_GOAL_DIMS
from examples.train.priors import is_release
from examples.train.trainer import TrainConfig
from geometry.io.atomic import read_json

__all__ = ["STAGES", "build_parser", "main"]

STAGES = ("collect", "prepare", "train", "export", "evaluate", "all")
TRAIN = TrainConfig()  # the training flags' defaults are its fields'


def _log(msg: str) -> None:
    print(msg, flush=True)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m examples.pipeline",
        description="Collect, pre-train, train, export and evaluate (the main job).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add = ap.add_argument
    add("stage", nargs="?", default="all", choices=STAGES, help="the last stage to run")
    add(
        "--tasks",
        nargs="+",
        default=list(DEFAULT_TASKS),
        help="Meta-World tasks, or the groups mt10 and other40 (the 40 tasks outside MT10: a "
        "pre-training corpus for --frozen-from)",
    )
    add("--episodes", type=int, default=20, help="demonstrations per task")
    add("--data", type=Path, default=Path("outputs/metaworld/data"), help="demonstrations folder")
    add("--run", type=Path, default=Path("outputs/metaworld/run"), help="run folder")
    add("--steps", type=int, default=TRAIN.steps, help="training steps")
    add("--minutes", type=float, default=None, help="a training time budget instead of --steps")
    add("--eval-episodes", type=int, default=20, help="evaluation layouts per task")
    add("--frame-stride", type=int, default=2, help="keep every k-th demonstration frame")
    add("--image-size", type=int, default=128, help="rendered image size")
    add("--workers", type=int, default=2, help="collection processes")
    add(
        "--geometry",
        default="g3t",
        choices=("g3t", "tokens", "views", "none"),
        help="geometry branch of the policy",
    )
    add(
        "--prediction",
        default="action",
        choices=("action", "velocity", "noise"),
        help="what the action head predicts",
    )
    add(
        "--view-source",
        default="learned",
        choices=VIEW_SOURCES,
        help="side-view latents from the learned synthesiser (the paper's setting: main view "
        "only), from rendered side cameras (an oracle), from a diffusers image-edit pipeline "
        "at --view-path on the main view (edit: the paper's generator) or from the rendered "
        "side views through the diffusers VAE at --view-path (rendered_vae: the oracle in its "
        "latent space)",
    )
    add(
        "--view-path",
        default="",
        metavar="PATH",
        help="the weights of --view-source edit / rendered_vae: a local diffusers folder or a "
        "repo id in the hub cache",
    )
    add(
        "--view-options",
        type=_json_object,
        default={},
        metavar="JSON",
        help='PolicyConfig.view_options, e.g. \'{"size": 256, "dtype": "bfloat16", '
        '"device": "cuda"}\'',
    )
    add(
        "--geometry-backbone",
        default="depthvit",
        choices=GEOMETRY_BACKBONES,
        help="what computes the geometry tokens: the small DepthViT stand-in (pre-trained or "
        "released here) or VGGT's aggregator from --geometry-path (frozen)",
    )
    add(
        "--geometry-path",
        default="",
        metavar="PATH",
        help="the VGGT checkpoint of --geometry-backbone vggt: a local folder or file, or a "
        "repo id in the hub cache (facebook/VGGT-1B)",
    )
    add(
        "--geometry-options",
        type=_json_object,
        default={},
        metavar="JSON",
        help="PolicyConfig.geometry_options, e.g. '{\"image_size\": 224}'",
    )
    add("--fuser", default="g3t", choices=FUSERS, help="G3T or an ablation fuser (g3t.BASELINES)")
    add(
        "--fusion-variant",
        default="paper",
        choices=FUSION_VARIANTS,
        help="the semantic-spatial fusion (PolicyConfig.fusion_variant): the paper's "
        "cross-attention, whose output holds spatial tokens only, or beyond the paper a residual "
        "block that passes the semantic tokens (and so the instruction) through",
    )
    add(
        "--aux-state",
        action="store_true",
        help="beyond the paper: also learn to predict the object's and the goal's positions "
        "from the fused context (an auxiliary training loss, PolicyConfig.aux_state_dims; "
        "acting reads the same inputs)",
    )
    add(
        "--oracle-state",
        action="store_true",
        help="an oracle outside the paper's setting: the policy also reads the object's and the "
        "goal's true positions as proprioception (PolicyConfig.oracle_state_dims), the upper "
        "bound for what locating them in the images can give",
    )
    add(
        "--semantic-stem",
        default=None,
        choices=("patch", "conv"),
        help="beyond the paper: how the semantic encoder embeds its image patches, one linear "
        "projection each or a convolutional stem (PolicyConfig.semantic_stem); default patch, "
        "or the stem of the --semantic-from release",
    )
    add(
        "--semantic-from",
        type=Path,
        default=None,
        metavar="DIR",
        help="start the semantic encoder from this release (examples.train.semantic_prior, "
        "e.g. releases/metaworld-other40-semantic: pre-trained to locate objects and goals on "
        "the 40 Meta-World tasks outside MT10; checked against its SHA-256) instead of from "
        "scratch",
    )
    add(
        "--freeze-semantic",
        action="store_true",
        help="keep the --semantic-from encoder fixed in training (PolicyConfig.freeze_semantic) "
        "instead of fine-tuning it",
    )
    add(
        "--realtime-max-delay",
        type=int,
        default=0,
        metavar="D",
        help="beyond the paper: train the action head for real-time chunking with inference "
        "delays up to D steps (each chunk's first d ~ U{0..D} actions given clean; "
        "PolicyConfig.realtime_max_delay, examples.policies.realtime); 0: off",
    )
    add(
        "--seed",
        type=int,
        default=TRAIN.seed,
        help="seed of the policy's initialisation and training",
    )
    add_pretrain_arguments(ap, default_steps=MAIN_JOB_PRETRAIN_STEPS)
    add(
        "--lerobot",
        type=Path,
        default=None,
        help="train from this LeRobotDataset v3 folder instead of collecting: it is imported "
        "into --data (examples.datasets.lerobot); its frozen priors come from --frozen-from",
    )
    add(
        "--collected",
        action="store_true",
        help="--data already holds a finished collection (e.g. python -m "
        "examples.envs.libero.collect): train on it as it is, collect nothing",
    )
    add(
        "--camera",
        action="append",
        default=[],
        metavar="VIEW=FEATURE",
        help="with --lerobot: the feature of the view main or wrist, e.g. "
        "main=observation.images.front (repeat; default the folder's own or "
        "observation.images.main / .wrist)",
    )
    add(
        "--frozen-from",
        type=_frozen_from,
        default=None,
        metavar="DIR",
        help="released priors (examples.train.priors: a folder with priors.json, checked "
        "against its SHA-256, e.g. releases/metaworld-other40, which the main job script "
        "passes) or a prepared run, whose frozen priors (depth encoder, autoencoder, "
        "synthesiser) this run takes instead of pre-training its own; none: pre-train them here",
    )
    add("--batch-size", type=int, default=TRAIN.batch_size, help="batch size per training process")
    add(
        "--nproc",
        type=int,
        default=None,
        help="training processes (DDP under torchrun, one thread each; 1 trains in-process); "
        "None: one per GPU on cuda, min(2, CPU cores) on cpu",
    )
    add(
        "--device",
        type=device_arg,
        default=default_device(),
        help="cpu, cuda or cuda:N for training and evaluation (prepare runs on CPU)",
    )
    add("--ema", type=float, default=TRAIN.ema_decay, help="EMA decay of the weights (0: off)")
    add("--bf16", action="store_true", help="bfloat16 autocast in training")
    add(
        "--image-brightness",
        type=float,
        default=TRAIN.image_brightness,
        help="photometric augmentation in training: each sample's images scaled by a factor "
        "from [1 - x, 1 + x] (0: off; the frozen features stay those of the unaugmented images)",
    )
    add(
        "--brightness-levels",
        type=float,
        nargs="+",
        default=None,
        metavar="FACTOR",
        help="photometric augmentation that reaches the frozen priors: prepare caches the "
        "frozen features of the images scaled by each factor as well, and training lights "
        "each sample at one of 1 and these factors, images and features alike "
        "(e.g. 0.5 0.75 1.25 1.5; excludes --image-brightness)",
    )
    return ap


def default_nproc(device: str) -> int:
    """Training processes when ``--nproc`` is not given: every GPU for ``cuda``, one for
    ``cuda:N``, ``min(2, CPU cores)`` on CPU."""
    if device == "cuda":
        return max(1, torch.cuda.device_count())
    if device.startswith("cuda:"):
        return 1
    return min(2, os.cpu_count() or 1)


def _simulated(data: Path) -> bool:
    """Whether the collection's tasks are Meta-World's (so the policy can run in closed loop)."""
    manifest = read_json(data / "manifest.json")
    return "instructions" not in manifest and all(t in TASKS_MT10 for t in manifest["tasks"])


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse bad flags before any stage runs (a ``ValueError`` naming the flag)."""
    for flag in ("episodes", "eval_episodes", "frame_stride", "workers", "image_size"):
        value = getattr(args, flag)
        if value < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1; got {value}")
    if args.nproc is not None and args.nproc < 1:
        raise ValueError(f"--nproc must be >= 1; got {args.nproc}")
    if args.minutes is not None and not (math.isfinite(args.minutes) and args.minutes > 0):
        raise ValueError(f"--minutes must be a positive number of minutes; got {args.minutes}")
    # the training stage's own checks (--steps, --batch-size, --ema, --image-brightness), now
    TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        ema_decay=args.ema,
        image_brightness=args.image_brightness,
        prior_brightness=bool(args.brightness_levels),
        seed=args.seed,
    )
    check_pretrain_arguments(args)
    backbones = ("geometry_backbone", "geometry_path", "geometry_options")
    backbones += ("view_source", "view_path", "view_options")
    check_backbone_options(*(getattr(args, name) for name in backbones))
    try:  # the external weights exist (a local path, or a repo id in the hub cache)
        if args.geometry_backbone == "vggt":
            resolve_weights("--geometry-path", args.geometry_path, filenames=["*"])
        if args.view_source in EXTERNAL_VIEW_SOURCES:
            resolve_weights("--view-path", args.view_path, filenames=["*"])
    except FileNotFoundError as err:
        raise ValueError(str(err)) from None


def resolve_semantic_stem(args: argparse.Namespace) -> str:
    """``--semantic-stem``: as given, else the ``--semantic-from`` release's, else ``patch``;
    a ``ValueError`` when the flags disagree or the release holds no semantic encoder."""
    if args.freeze_semantic and args.semantic_from is None:
        raise ValueError("--freeze-semantic needs --semantic-from (an encoder to keep fixed)")
    if args.semantic_from is None:
        return args.semantic_stem or "patch"
    if not is_release(args.semantic_from):
        raise ValueError(f"--semantic-from {args.semantic_from}: no priors.json (a release folder)")
    modules = read_json(args.semantic_from / "priors.json")["modules"]
    if "semantic" not in modules:
        raise ValueError(
            f"--semantic-from {args.semantic_from} holds {sorted(modules)}, no semantic encoder"
        )
    stem = modules["semantic"]["config"].get("stem", "patch")
    if args.semantic_stem not in (None, stem):
        raise ValueError(
            f"--semantic-stem {args.semantic_stem} differs from the --semantic-from release's "
            f"stem {stem!r}"
        )
    return stem


def _json_object(text: str) -> dict[str, Any]:
    """A JSON object argument (``--view-options``, ``--geometry-options``)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not JSON: {err}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object; got {text!r}")
    return value


def _frozen_from(text: str) -> Path | None:
    """``--frozen-from``: a folder, or ``none`` (pre-train the priors in this run)."""
    return None if text == "none" else Path(text)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the stages up to ``stage``; returns the last stage's result."""
    parser = build_parser()
    args = parser.parse_args(argv)
    overrides = {"geometry": args.geometry, "prediction": args.prediction}
    overrides |= {"view_source": args.view_source, "fuser": args.fuser, "seed": args.seed}
    overrides["fusion_variant"] = args.fusion_variant
    overrides["freeze_semantic"] = args.freeze_semantic
    for name in ("view_path", "view_options", "geometry_backbone", "geometry_path"):
        overrides[name] = getattr(args, name)
    overrides["geometry_options"] = args.geometry_options
    overrides["realtime_max_delay"] = args.realtime_max_delay
    # always passed, so that a run prepared with the option is not reused without it
    overrides["aux_state_dims"] = list(OBJECT_GOAL_DIMS) if args.aux_state else []
    overrides["oracle_state_dims"] = list(OBJECT_GOAL_DIMS) if args.oracle_state else []
    budgets = pretrain_budgets(args)
    budgets["frozen_from"] = args.frozen_from
    budgets["semantic_from"] = args.semantic_from
    budgets["brightness_levels"] = tuple(args.brightness_levels or ())
    try:
        overrides["semantic_stem"] = resolve_semantic_stem(args)
        check_arguments(args)
        if STAGES.index(args.stage) >= STAGES.index("prepare"):
            check_prepared(args.run, overrides=overrides, **budgets)
    except ValueError as err:
        parser.error(str(err))  # one line, exit status 2, before any work
    nproc = default_nproc(args.device) if args.nproc is None else args.nproc
    last = STAGES.index(args.stage)
    timings: dict[str, float] = {}

    def timed(name: str, fn, *a, **kw):
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        timings[name] = time.perf_counter() - t0
        return out

    if args.collected:
        if args.lerobot is not None:
            raise ValueError("--collected and --lerobot both name the training data; pass one")
        if not (args.data / "manifest.json").exists():
            raise FileNotFoundError(f"--collected: no manifest.json in --data {args.data}")
        result = read_json(args.data / "manifest.json")
    elif args.lerobot is not None:
        cameras = parse_cameras(args.camera)
        result = timed("import", import_stage, args.lerobot, args.data, cameras=cameras, log=_log)
    else:
        result = timed(
            "collect",
            collect_stage,
            args.data,
            tasks=expand_tasks(args.tasks),
            episodes=args.episodes,
            image_size=args.image_size,
            frame_stride=args.frame_stride,
            workers=args.workers,
            log=_log,
        )
    if last >= STAGES.index("prepare"):
        with cpu_threads():  # one process: every core, whatever OMP_NUM_THREADS says
            result = timed("prepare", prepare, args.data, args.run, overrides=overrides, **budgets)
    if last >= STAGES.index("train"):
        config = TrainConfig(
            steps=args.steps,
            batch_size=args.batch_size,
            ema_decay=args.ema,
            bf16=args.bf16,
            image_brightness=args.image_brightness,
            prior_brightness=bool(args.brightness_levels),
            seed=args.seed,
        )
        train = dict(minutes=args.minutes, nproc=nproc, device=args.device)
        ckpt = result = timed("train", train_stage, args.run, config, **train, log=_log)
    if last >= STAGES.index("export"):
        policy_dir = result = timed("export", export_stage, args.run, log=_log)
    if last >= STAGES.index("evaluate") and not _simulated(args.data):
        _log(
            f"[evaluate] skipped: {args.data} holds no Meta-World tasks to run in the simulator"
            " (LIBERO: python -m examples.eval.libero in .venv-libero)"
        )
    elif last >= STAGES.index("evaluate"):
        episodes, out = args.eval_episodes, args.run / "eval"
        evaluation = timed(
            "evaluate",
            evaluate_stage,
            policy_dir,
            episodes=episodes,
            out=out,
            device=args.device,
            workers=nproc if args.device == "cpu" else 1,
            log=_log,
        )
        extra = {"timings_seconds": timings, **overrides}
        result = report_stage(args.run, evaluation=evaluation, checkpoint=ckpt, extra=extra)
        _log(json.dumps(result, indent=2))
    return result
