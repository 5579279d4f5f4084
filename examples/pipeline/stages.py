"""The pipeline's stages after prepare: train, export, evaluate, report (and collect before it).

Each is a function of explicit inputs returning what the next one needs, and each skips work
already done: collection resumes per episode, training resumes from its newest intact
checkpoint and is skipped once finished, an export is skipped while it matches the newest
checkpoint, an evaluation while it was made of the same weights with the same protocol.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from examples.envs.metaworld.collect import collect
from examples.envs.metaworld.env import MetaWorldCameras
from examples.eval.metaworld import evaluate_trained
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.train import trainer as tr
from examples.train.checkpoint import STATE_JSON, latest_checkpoint
from examples.train.export import export_policy, is_current_export
from examples.train.trainer import TrainConfig
from geometry.io.atomic import read_json, write_json
from geometry.io.digest import module_digest

__all__ = [
    "collect_stage",
    "evaluate_stage",
    "export_stage",
    "report_stage",
    "train_stage",
    "training_finished",
]

#: the training configuration a run was trained with, as the trainer's ``--config`` reads it
TRAIN_CONFIG = "train_config.json"

Log = Callable[[str], None]


def collect_stage(
    data: Path,
    *,
    tasks: tuple[str, ...],
    episodes: int,
    image_size: int,
    frame_stride: int,
    workers: int,
    log: Log,
) -> dict[str, Any]:
    """Scripted-expert demonstrations into ``data``; returns the manifest."""
    log(f"[collect] {len(tasks)} tasks x {episodes} demos -> {data}")
    return collect(
        tasks,
        episodes,
        data,
        rig=MetaWorldCameras(image_size=image_size),
        frame_stride=frame_stride,
        workers=workers,
    )


def import_stage(
    lerobot: Path,
    data: Path,
    *,
    cameras: dict[str, str] | None,
    log: Log,
) -> dict[str, Any]:
    """The LeRobot v3 folder ``lerobot`` imported into the collection ``data`` (kept when
    ``data`` already holds an import of the same folder with the same cameras); its manifest."""
    from examples.datasets.lerobot import import_lerobot

    manifest_path = Path(data) / "manifest.json"
    if manifest_path.exists():
        manifest = read_json(manifest_path)
        source = manifest.get("source", {})
        if source.get("lerobot") == str(lerobot) and (
            cameras is None or source.get("cameras") == cameras
        ):
            log(f"[import] {data} already holds {lerobot}")
            return manifest
        raise ValueError(
            f"--data {data} already holds another collection ({source or 'collected'}); "
            "pick an empty --data for the import"
        )
    log(f"[import] {lerobot} -> {data}")
    return import_lerobot(lerobot, data, cameras=cameras)


def training_finished(ckpt: Path | None) -> bool:
    """Whether ``ckpt`` (a checkpoint folder, or None) is the last one of its training."""
    if ckpt is None:
        return False
    state = read_json(ckpt / STATE_JSON)
    return state["step"] >= state["config"]["steps"]


def train_stage(
    run: Path,
    config: TrainConfig,
    *,
    minutes: float | None = None,
    nproc: int = 1,
    device: str = "cpu",
    log: Log,
) -> Path:
    """Train (or resume) the policy of a prepared ``run`` with ``config`` on ``device``;
    returns the final checkpoint. ``minutes``: fit the steps to this time budget instead of
    ``config.steps``.

    The configuration reaches the trainer as one file, ``RUN/train_config.json`` (its
    ``--config``), in this process (``nproc == 1``) or under ``torch.distributed.run``
    (``nproc > 1``: DDP, one thread per process; on CUDA one GPU per process,
    ``cuda:LOCAL_RANK``).
    """
    ckpt = latest_checkpoint(run, log=log)
    if training_finished(ckpt):
        log(f"[train] {ckpt} is the finished run; skipping")
        return ckpt
    config_file = run / TRAIN_CONFIG
    write_json(config_file, asdict(config))
    args = ["--run-dir", str(run), "--config", str(config_file), "--resume", "--device", device]
    args += ["--minutes", str(minutes)] if minutes is not None else []
    if nproc > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
        cmd += ["--nproc_per_node", str(nproc), "-m", "examples.train", *args]
        log(f"[train] {nproc} DDP processes: {' '.join(cmd[2:])}")
        subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    else:
        tr.main(args)
    ckpt = latest_checkpoint(run, log=log)
    if not training_finished(ckpt):
        raise RuntimeError(f"training of {run} ended without a final checkpoint")
    return ckpt


def export_stage(run: Path, *, log: Log) -> Path:
    """``RUN/policy`` from the newest intact checkpoint (EMA weights when EMA was on)."""
    out = run / "policy"
    ckpt = latest_checkpoint(run, log=log)
    if ckpt is not None and is_current_export(ckpt, out):
        log(f"[export] {out} is the export of {ckpt.name}; skipping")
        return out
    log(f"[export] {ckpt} -> {out}")
    return export_policy(ckpt if ckpt is not None else run, out, log=log)


def evaluate_stage(
    policy_dir: Path,
    *,
    episodes: int,
    out: Path,
    device: str = "cpu",
    workers: int = 1,
    max_steps: int = 500,
    num_inference_steps: int | None = None,
    log: Log,
) -> dict[str, Any]:
    """Closed-loop evaluation of the exported policy on its tasks, on ``device`` with
    ``workers`` processes (``num_inference_steps``: the sampler's Euler steps instead of the
    saved ones); the report (``out``)."""
    steps = {} if num_inference_steps is None else {"num_inference_steps": num_inference_steps}
    policy = MultiViewVLAPolicy.from_pretrained(policy_dir, **steps).eval().to(device)
    cfg = policy.cfg
    done = out / "eval.json"
    if done.exists():
        old = read_json(done)
        same = old.get("policy_digest") == module_digest(policy)
        keys = (old.get("episodes_per_task"), sorted(old.get("tasks", {})), old.get("max_steps"))
        # reports written before the steps were recorded used the default, 4
        protocol = (*keys, old.get("num_inference_steps", 4))
        if same and protocol == (episodes, sorted(cfg.tasks), max_steps, cfg.num_inference_steps):
            log(f"[evaluate] {done} evaluated these weights already; skipping")
            return old
    log(f"[evaluate] {len(cfg.tasks)} tasks x {episodes} unseen layouts")
    return evaluate_trained(
        policy,
        episodes=episodes,
        out=out,
        videos=True,  # mp4s beside the GIFs
        workers=workers,
        max_steps=max_steps,
        log=log,
    )


def report_stage(
    run: Path, *, evaluation: dict[str, Any], checkpoint: Path, extra: dict[str, Any]
) -> dict[str, Any]:
    """``RUN/report.json``: success rates, the evaluated split and how many of its layouts a
    demonstration started from, training steps, the frozen priors' budgets and fingerprint
    (from ``RUN/prepared.json``) and ``extra`` (timings, options)."""
    prepared = read_json(run / "prepared.json")
    summary = {
        "mean_success_rate": evaluation["mean_success_rate"],
        "per_task": {t: r["success_rate"] for t, r in evaluation["tasks"].items()},
        "episodes_per_task": evaluation["episodes_per_task"],
        "split": evaluation.get("split"),
        "trained_states_evaluated": evaluation.get("trained_states_evaluated"),
        "train_steps": read_json(checkpoint / STATE_JSON)["step"],
        "priors_budgets": prepared.get("pretraining", {}).get("budgets"),
        "priors_fingerprint": prepared.get("priors_fingerprint"),
        **extra,
    }
    write_json(run / "report.json", summary)
    return summary
