"""Train the multi-view VLA policy.

``python -m examples.train --run-dir RUN [--steps N | --minutes M] [--resume | --overwrite]
[--device D]``;
under ``torchrun --nproc_per_node K`` it runs data-parallel (DDP; the backend and each rank's
device come from ``--device``, :mod:`examples.devices`: gloo on CPU, nccl on ``cuda:LOCAL_RANK``).

* AdamW with separate learning rates for the semantic encoder and the action expert, cosine
  schedule with linear warm-up, optional bf16 autocast and EMA of the weights.
* Batches are drawn by a CPU generator seeded with ``(seed, step, rank)``, and so are the
  head's noise and times (drawn on CPU, then moved to the device): a run resumed from a
  checkpoint continues exactly as if never stopped, and the draws do not depend on the device.
* Checkpoints (:mod:`examples.train.checkpoint`): ``RUN/checkpoints/step-XXXXXXX/`` holds the
  policy and the training state (optimizer, EMA, schedule, metric history, training time) with
  a manifest of checksums; ``--resume`` continues from the newest intact one.
* Metrics are appended to ``RUN/metrics.csv`` and ``RUN/metrics.jsonl`` as they are logged,
  ``RUN/loss.png`` is redrawn at each checkpoint; ``RUN/train_summary.json`` at the end.
  With ``--tensorboard`` the same scalars also go to ``RUN/tensorboard/`` (rank 0; needs the
  ``tensorboard`` package).
* A finished run exports its policy (EMA weights when EMA was on) to ``RUN/policy``
  (:func:`examples.train.export.export_policy`).
* One trainer at a time holds the run folder (:class:`examples.train.run_lock.RunLock`). A folder
  that holds an earlier run's checkpoints is refused without ``--resume`` (continue it) or
  ``--overwrite`` (delete its checkpoints and metrics, then start over); a resume refuses flags
  and a policy configuration that differ from the run's, naming them.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from safetensors.torch import load_model
from torch import nn

from examples.devices import (
    autocast,
    ddp_backend,
    default_device,
    device_arg,
    rank_device,
    to_device,
)
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.train.checkpoint import (
    POLICY_DIR,
    STATE_JSON,
    checkpoint_dirs,
    latest_checkpoint,
    optimizer_from_tensors,
    optimizer_tensors,
    prune_checkpoints,
    read_checkpoint,
    write_checkpoint,
)
from examples.train.export import export_policy
from examples.train.run_inputs import load_run_inputs
from examples.train.run_lock import RunInUseError, RunLock
from examples.train.schedule import cosine_with_warmup
from geometry.io.atomic import atomic_write, read_json, write_json
from geometry.io.config import encode_config

__all__ = [
    "TrainConfig",
    "Trainer",
    "adamw_implementation",
    "build_parser",
    "latest_checkpoint",
    "main",
    "setup_device",
]


@dataclass
class TrainConfig:
    """Optimisation settings (saved with every checkpoint)."""

    steps: int = 2000
    batch_size: int = 32
    lr: float = 3e-4
    semantic_lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    grad_clip: float = 1.0
    ema_decay: float = 0.0  # 0 disables EMA
    bf16: bool = False
    image_shift: int = 4
    image_brightness: float = 0.0  # random_brightness spread (0: off)
    # each sample lit at one of the training set's cached brightness levels, images and frozen
    # features alike (TrainingSet.batch's relight); excludes image_brightness
    prior_brightness: bool = False
    seed: int = 0
    log_every: int = 25
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "checkpoint_every", "keep_checkpoints"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1; got {value!r}")
        for name in ("warmup_steps", "image_shift"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0; got {value!r}")
        for name, low in (("lr", 0.0), ("semantic_lr", 0.0), ("grad_clip", 0.0)):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > low):
                raise ValueError(f"{name} must be a finite number > {low}; got {value}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0; got {self.weight_decay}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must lie in [0, 1); got {self.ema_decay}")
        if not 0.0 <= self.image_brightness < 1.0:
            raise ValueError(f"image_brightness must lie in [0, 1); got {self.image_brightness}")
        if self.prior_brightness and self.image_brightness > 0:
            raise ValueError(
                "prior_brightness and image_brightness exclude each other; got "
                f"image_brightness={self.image_brightness} with prior_brightness=True"
            )


def adamw_implementation(device: torch.device | str) -> dict[str, bool | None]:
    """AdamW's implementation flags for parameters on ``device``: ``fused`` (one kernel for the
    whole update) on CPU and CUDA, torch's own choice elsewhere.

    On CPU torch's default is a Python loop over the tensors; fused is 4-5x faster on the
    policy's 191 tensors and agrees with the loop to float32 rounding
    (``python -m examples.benchmarks.optimizer_step``).
    """
    fused = torch.device(device).type in ("cpu", "cuda")
    return {"fused": True, "foreach": False} if fused else {"fused": None, "foreach": None}


def _dist() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _log(msg: str) -> None:
    print(msg, flush=True)


def _columns(row: dict[str, float]) -> list[str]:
    """The metrics columns: the step, then the logged values by name."""
    return ["step", *sorted(k for k in row if k != "step")]


def _quiet(msg: str) -> None:
    pass


class Trainer:
    """One training run of ``policy`` on a :class:`examples.train.features.TrainingSet`.

    The policy is moved to ``device``; the training set stays where it is (CPU) and each
    batch is drawn there and moved.
    """

    def __init__(
        self,
        policy: MultiViewVLAPolicy,
        data,
        cfg: TrainConfig,
        run: str | os.PathLike,
        *,
        device: torch.device | str = "cpu",
        tensorboard: bool = False,
    ):
        self.device = torch.device(device)
        if self.device.type == "cuda" and self.device.index is None:  # DDP needs the index
            self.device = torch.device("cuda", torch.cuda.current_device())
        self.policy, self.data, self.cfg, self.run = policy.to(self.device), data, cfg, Path(run)
        self.rank, self.world = _dist()
        self.model: nn.Module = policy
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = nn.parallel.DistributedDataParallel(policy, device_ids=ids)
        groups = policy.param_groups(lr=cfg.lr, semantic_lr=cfg.semantic_lr)
        for g in groups:
            g["weight_decay"] = cfg.weight_decay
            g["initial_lr"] = g["lr"]
        self.opt = torch.optim.AdamW(groups, **adamw_implementation(self.device))
        self.step = 0
        self.ema: dict[str, torch.Tensor] = {}
        if cfg.ema_decay > 0:
            self.ema = {n: p.detach().clone() for n, p in self._trainable()}
        self.history: list[dict[str, float]] = []
        self.running: dict[str, float] = {}  # sums since the last logged row (checkpointed)
        self.running_count = 0
        # wall time spent in fit() over every call that led to the current step (checkpointed,
        # so a resumed run reports its whole training time); None: resumed from a checkpoint
        # written before this was recorded, so the total is unknown
        self.seconds: float | None = 0.0
        self.tensorboard = tensorboard
        self._writer = None  # SummaryWriter over RUN/tensorboard, open during fit (rank 0)

    def _trainable(self):
        return [(n, p) for n, p in self.policy.named_parameters() if p.requires_grad]

    # ------------------------------------------------------------------ checkpoints

    def save(self) -> Path | None:
        """Write the checkpoint of the current step (rank 0) and redraw the loss plot."""
        if self.rank != 0:
            return None
        sd = self.opt.state_dict()
        tensors = optimizer_tensors(sd)
        tensors.update({f"ema/{n}": t for n, t in self.ema.items()})
        state = {
            "step": self.step,
            "param_groups": sd["param_groups"],
            "config": asdict(self.cfg),
            "history": self.history,
            "running": self.running,
            "running_count": self.running_count,
            "seconds": self.seconds,
        }
        root = self.run / "checkpoints"
        final = write_checkpoint(root, self.step, policy=self.policy, tensors=tensors, state=state)
        prune_checkpoints(root, step=self.step, keep=self.cfg.keep_checkpoints)
        write_loss_plot(self.run / "loss.png", self.history)
        return final

    def load(self, ckpt: str | os.PathLike) -> None:
        """Restore weights, optimizer, EMA, step, metric history and training time from ``ckpt``.

        Raises:
            ValueError: naming the checkpoint file that is missing or fails its checksum, or
                EMA weights that do not match this run's.
        """
        data = read_checkpoint(ckpt)
        weights = str(data.policy_dir / "model.safetensors")
        load_model(self.policy, weights, strict=True, device=str(self.device))
        opt_state = optimizer_from_tensors(data.tensors)
        if data.ema.keys() != self.ema.keys():
            raise ValueError(
                f"{data.path} holds EMA weights for {len(data.ema)} parameters, this run "
                f"(ema_decay={self.cfg.ema_decay}) has {len(self.ema)}; resume with its settings"
            )
        self.ema = {n: t.to(self.device) for n, t in data.ema.items()}
        state = data.state
        # the implementation is this run's device's, whatever the checkpoint's run used
        impl = adamw_implementation(self.device)
        groups = [{**g, **impl} for g in state["param_groups"]]
        self.opt.load_state_dict({"state": opt_state, "param_groups": groups})
        self.step = state["step"]
        self.history = state["history"]
        self.running, self.running_count = state["running"], state["running_count"]
        self.seconds = state.get("seconds")
        self.sync_metric_files()

    # ------------------------------------------------------------------ metrics

    def sync_metric_files(self) -> None:
        """Rewrite ``metrics.csv``/``metrics.jsonl`` from the history (rank 0): rows a killed
        run logged after its last checkpoint are dropped, the resumed run appends them again."""
        if self.rank != 0:
            return
        text = io.StringIO()
        if self.history:
            w = csv.DictWriter(text, fieldnames=_columns(self.history[0]))
            w.writeheader()
            w.writerows(self.history)
        lines = "".join(json.dumps(row, sort_keys=True) + "\n" for row in self.history)
        for name, content in (("metrics.csv", text.getvalue()), ("metrics.jsonl", lines)):
            atomic_write(self.run / name, lambda tmp, c=content: Path(tmp).write_text(c))

    def append_metrics(self, row: dict[str, float]) -> None:
        """Append one logged row to ``metrics.csv`` and ``metrics.jsonl`` (rank 0)."""
        if self.rank != 0:
            return
        path = self.run / "metrics.csv"
        new = not path.exists() or path.stat().st_size == 0
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=_columns(row))
            if new:
                w.writeheader()
            w.writerow(row)
        with open(self.run / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row, sort_keys=True) + "\n")
        if self._writer is not None:
            for k, v in row.items():
                if k != "step":
                    self._writer.add_scalar(k, v, global_step=int(row["step"]))
            self._writer.flush()

    def _open_tensorboard(self) -> None:
        """Open ``RUN/tensorboard/`` (rank 0); events past the current step (logged by a killed
        run after its last checkpoint) are purged, as the metric files drop those rows."""
        if not self.tensorboard or self.rank != 0 or self._writer is not None:
            return
        summary_writer = tensorboard_writer_class()
        purge = self.step + 1 if self.step > 0 else None
        self._writer = summary_writer(log_dir=str(self.run / "tensorboard"), purge_step=purge)

    def _close_tensorboard(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    # ------------------------------------------------------------------ loop

    def _generator(self, step: int) -> torch.Generator:
        return torch.Generator().manual_seed((self.cfg.seed * 1_000_003 + step) * 131 + self.rank)

    def draw_batch(self, step: int) -> dict[str, Any]:
        """The batch of ``step`` on the trainer's device, with its CPU ``generator`` (for the
        head's noise and times). The draws happen on CPU, where the training set lives."""
        g = self._generator(step)
        with torch.device("cpu"):
            idx = torch.randint(0, len(self.data), (self.cfg.batch_size,), generator=g)
            batch = self.data.batch(
                idx,
                g,
                shift=self.cfg.image_shift,
                brightness=self.cfg.image_brightness,
                relight=self.cfg.prior_brightness,
            )
        batch = to_device(batch, self.device)
        batch["generator"] = g
        return batch

    def train_step(self) -> dict[str, float]:
        cfg = self.cfg
        mult = cosine_with_warmup(self.step, warmup=cfg.warmup_steps, total=cfg.steps)
        for g in self.opt.param_groups:
            g["lr"] = g["initial_lr"] * mult
        batch = self.draw_batch(self.step)
        self.model.train()
        with autocast(self.device, enabled=cfg.bf16):
            loss, info = self.model(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip)
        self.opt.step()
        if self.ema:
            with torch.no_grad():
                for n, p in self._trainable():
                    self.ema[n].lerp_(p.detach(), 1.0 - cfg.ema_decay)
        self.step += 1
        return {**info, "grad_norm": float(gnorm), "lr": self.opt.param_groups[1]["lr"]}

    def fit(self, *, stop_after: int | None = None, progress: bool = True) -> dict[str, Any]:
        """Train until ``cfg.steps`` (or ``stop_after`` more steps, to simulate a kill)."""
        cfg = self.cfg
        end = cfg.steps if stop_after is None else min(cfg.steps, self.step + stop_after)
        self.run.mkdir(parents=True, exist_ok=True)
        self.sync_metric_files()
        self._open_tensorboard()
        t0 = time.perf_counter()
        before = self.seconds
        bar = None
        if progress and self.rank == 0:
            try:
                from tqdm import tqdm

                bar = tqdm(
                    total=cfg.steps,
                    initial=self.step,
                    desc="train",
                    mininterval=5,
                    file=sys.stdout,
                    dynamic_ncols=False,
                    ncols=100,
                )
            except ImportError:
                bar = None
        while self.step < end:
            info = self.train_step()
            for k, v in info.items():
                self.running[k] = self.running.get(k, 0.0) + v
            self.running_count += 1
            if bar is not None:
                bar.update(1)
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                n = self.running_count
                row = {"step": self.step, **{k: v / n for k, v in self.running.items()}}
                self.running, self.running_count = {}, 0
                self.history.append(row)
                self.append_metrics(row)
                if bar is not None:
                    bar.set_postfix(loss=f"{row['loss']:.4f}")
            if self.step % cfg.checkpoint_every == 0 or self.step == end:
                if before is not None:  # the last step always lands here, before the summary
                    self.seconds = before + time.perf_counter() - t0
                self.save()
                if self.world > 1:
                    ids = [self.device.index] if self.device.type == "cuda" else None
                    dist.barrier(device_ids=ids)
        if bar is not None:
            bar.close()
        self._close_tensorboard()
        if self.rank == 0:
            self.write_summary()
        return {"steps": self.step, "seconds": time.perf_counter() - t0}

    def write_summary(self) -> None:
        """``train_summary.json``: steps, config, the last logged row, world size, training seconds
        (summed over resumed calls; null when a checkpoint before it did not record them)."""
        write_json(
            self.run / "train_summary.json",
            {
                "steps": self.step,
                "config": asdict(self.cfg),
                "final": self.history[-1] if self.history else {},
                "world_size": self.world,
                "device": str(self.device),
                "seconds": self.seconds,
            },
        )


def tensorboard_writer_class():
    """``torch.utils.tensorboard.SummaryWriter``, imported only when ``--tensorboard`` asks.

    Raises:
        ImportError: the ``tensorboard`` package is not installed.
    """
    try:
        import tensorboard  # noqa: F401  torch's writer needs it
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:
        raise ImportError(
            "--tensorboard needs the tensorboard package: pip install tensorboard "
            "(or the project's sim extra)"
        ) from err
    return SummaryWriter


def write_loss_plot(path: Path, history: list[dict[str, float]]) -> None:
    """The training loss against the step, if matplotlib is installed."""
    if not history:
        return
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot([r["step"] for r in history], [r["loss"] for r in history])
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=80))
    plt.close(fig)


def calibrate_steps(trainer: Trainer, minutes: float, probe: int = 8) -> int:
    """Steps that fit in ``minutes``, from the time of a few probe steps (then rolled back)."""
    snapshot = {k: v.clone() for k, v in trainer.policy.state_dict().items()}
    opt_state = trainer.opt.state_dict()
    opt_state = {
        "state": {k: {n: t.clone() for n, t in s.items()} for k, s in opt_state["state"].items()},
        "param_groups": json.loads(json.dumps(opt_state["param_groups"])),
    }
    trainer.train_step()  # warm-up
    t0 = time.perf_counter()
    for _ in range(probe):
        trainer.train_step()
    per_step = (time.perf_counter() - t0) / probe
    trainer.policy.load_state_dict(snapshot)
    trainer.opt.load_state_dict(opt_state)
    trainer.step = 0
    if trainer.ema:
        trainer.ema = {n: p.detach().clone() for n, p in trainer._trainable()}
    steps = max(1, int(minutes * 60 / per_step))
    if trainer.world > 1:  # every rank must agree
        t = torch.tensor([steps], device=trainer.device)
        dist.all_reduce(t, op=dist.ReduceOp.MIN)
        steps = int(t)
    return steps


def setup_device(name: str, *, env: dict[str, str] | None = None) -> torch.device:
    """This process's device for ``--device name`` (``cuda:LOCAL_RANK`` under torchrun on
    CUDA, made the current device) and, under torchrun, the process group of its backend."""
    env = dict(os.environ) if env is None else env
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    device = rank_device(name, env=env, device_count=count)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if int(env.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group(ddp_backend(device))
    return device


def build_parser() -> argparse.ArgumentParser:
    """The trainer's flags; each default is :class:`TrainConfig`'s (one source of defaults)."""
    d = TrainConfig()
    ap = argparse.ArgumentParser(
        prog="python -m examples.train",
        description="Train the multi-view VLA policy (DDP under torchrun).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument(
        "--run-dir",
        type=Path,
        required=True,
        help="run folder (from examples.pipeline prepare; required)",
    )
    ap.add_argument("--steps", type=int, default=d.steps, help="training steps of a new run")
    ap.add_argument(
        "--minutes", type=float, default=None, help="set --steps to fit this time budget"
    )
    ap.add_argument("--batch-size", type=int, default=d.batch_size, help="batch size per process")
    ap.add_argument("--lr", type=float, default=d.lr, help="learning rate of the action expert")
    ap.add_argument(
        "--semantic-lr",
        type=float,
        default=d.semantic_lr,
        help="learning rate of the semantic encoder",
    )
    ap.add_argument(
        "--ema", type=float, default=d.ema_decay, help="EMA decay of the weights (0: off)"
    )
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    ap.add_argument(
        "--image-brightness",
        type=float,
        default=d.image_brightness,
        help="photometric augmentation: each sample's images scaled by a factor drawn from "
        "[1 - x, 1 + x] (0: off)",
    )
    ap.add_argument(
        "--prior-brightness",
        action="store_true",
        help="photometric augmentation that reaches the frozen priors: each sample lit at one "
        "of the brightness levels the run was prepared with (prepare's brightness_levels), "
        "its images and its cached frozen features alike",
    )
    ap.add_argument(
        "--device",
        type=device_arg,
        default=default_device(),
        help="cpu, cuda or cuda:N (under torchrun on CUDA each rank uses cuda:LOCAL_RANK)",
    )
    ap.add_argument("--seed", type=int, default=d.seed, help="seed of batches, noise and times")
    ap.add_argument(
        "--log-every", type=int, default=d.log_every, help="steps per logged metrics row"
    )
    ap.add_argument(
        "--checkpoint-every", type=int, default=d.checkpoint_every, help="steps per checkpoint"
    )
    ap.add_argument(
        "--config",
        type=Path,
        default=None,
        help="a JSON file of TrainConfig fields (how examples.pipeline hands its settings over): "
        "the new run's configuration, each field counted as a given flag; a flag given as well "
        "must agree with it",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="continue from the newest intact checkpoint (with its saved settings; a flag "
        "given with another value than the run's is refused)",
    )
    ap.add_argument(
        "--overwrite",
        action="store_true",
        help="delete the checkpoints and metrics of an earlier run in RUN_DIR, then start over",
    )
    ap.add_argument(
        "--stop-after", type=int, default=None, help="stop after this many steps (testing)"
    )
    ap.add_argument(
        "--export",
        type=Path,
        default=None,
        help="where a finished run's policy is exported (None: RUN_DIR/policy)",
    )
    ap.add_argument(
        "--tensorboard",
        action="store_true",
        help="also write the logged scalars to RUN_DIR/tensorboard (needs tensorboard)",
    )
    return ap


#: ``--flag`` destinations and the :class:`TrainConfig` fields they set.
_FLAG_FIELDS = {
    "steps": "steps",
    "batch_size": "batch_size",
    "lr": "lr",
    "semantic_lr": "semantic_lr",
    "ema": "ema_decay",
    "bf16": "bf16",
    "image_brightness": "image_brightness",
    "prior_brightness": "prior_brightness",
    "seed": "seed",
    "log_every": "log_every",
    "checkpoint_every": "checkpoint_every",
}
#: What a run writes besides its checkpoints; ``--overwrite`` deletes them with the checkpoints.
RUN_OUTPUTS = ("metrics.csv", "metrics.jsonl", "train_summary.json", "loss.png", "tensorboard")


def _given_flags(argv: list[str] | None) -> set[str]:
    """The destinations of the flags that ``argv`` names itself (not left at their defaults)."""
    ap = build_parser()
    for action in ap._actions:
        action.default = argparse.SUPPRESS
    return set(vars(ap.parse_args(argv)))


def read_config_file(path: Path) -> dict[str, Any]:
    """The :class:`TrainConfig` fields in ``--config`` file ``path`` (``ValueError`` naming an
    unknown field)."""
    values = read_json(path)
    if not isinstance(values, dict):
        raise ValueError(f"--config {path} must hold a JSON object of TrainConfig fields")
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(
            f"--config {path}: unknown TrainConfig fields {unknown}; known {sorted(known)}"
        )
    return values


def _file_values(args: argparse.Namespace) -> dict[str, Any]:
    """The fields of ``args``' ``--config`` file ({} without one), read once and kept on
    ``args``."""
    if not hasattr(args, "config_values"):
        args.config_values = read_config_file(args.config) if args.config is not None else {}
    return args.config_values


def new_config(args: argparse.Namespace, given: set[str] = frozenset()) -> TrainConfig:
    """The :class:`TrainConfig` of a new run from the CLI's flags and its ``--config`` file
    (validated: ``ValueError``); ``given`` names the flags the command line gave itself, which
    must agree with the file."""
    if args.minutes is not None and not (math.isfinite(args.minutes) and args.minutes > 0):
        raise ValueError(f"--minutes must be a positive number of minutes; got {args.minutes}")
    values = {name: getattr(args, dest) for dest, name in _FLAG_FIELDS.items()}
    if from_file := _file_values(args):
        for dest, name in _FLAG_FIELDS.items():
            if dest in given and name in from_file and from_file[name] != values[name]:
                raise ValueError(
                    f"--{dest.replace('_', '-')} {values[name]} disagrees with --config "
                    f"{args.config} ({name}={from_file[name]!r}); give one"
                )
        values |= from_file
    return TrainConfig(**values)


def given_flags(argv: list[str] | None, args: argparse.Namespace) -> set[str]:
    """The flag destinations that ``argv`` gives, itself or through its ``--config`` file."""
    given = _given_flags(argv)
    if from_file := set(_file_values(args)):
        given |= {dest for dest, name in _FLAG_FIELDS.items() if name in from_file}
        given |= {f"config:{name}" for name in from_file if name not in _FLAG_FIELDS.values()}
    return given


def resume_conflicts(
    args: argparse.Namespace, given: set[str], saved: TrainConfig, policy: nn.Module, ckpt: Path
) -> list[str]:
    """Why ``ckpt`` cannot be resumed as asked: each flag given with another value than the
    run's, and each policy configuration field that differs from the checkpoint's policy."""
    problems = []
    for dest, name in _FLAG_FIELDS.items():
        if dest not in given or (dest == "steps" and args.minutes is not None):
            continue
        new, old = getattr(args, dest), getattr(saved, name)
        if new != old:
            problems.append(f"--{dest.replace('_', '-')} {new} (the run's is {old})")
    from_file = _file_values(args)
    for name in sorted(g.removeprefix("config:") for g in given if g.startswith("config:")):
        if from_file[name] != getattr(saved, name):
            problems.append(
                f"--config {name}={from_file[name]!r} (the run's is {getattr(saved, name)!r})"
            )
    saved_policy = {
        k: v for k, v in read_json(ckpt / POLICY_DIR / "config.json").items() if k[0] != "_"
    }
    current = json.loads(json.dumps(encode_config(policy.config)))
    changed = sorted(k for k in {*saved_policy, *current} if saved_policy.get(k) != current.get(k))
    if changed:
        problems.append(
            f"the policy configuration fields {changed} of {ckpt.parent.parent}/init_policy "
            f"differ from those {ckpt.name} was trained with"
        )
    return problems


def _overwrite(run: Path, log) -> None:
    """Delete an earlier run's checkpoints and metrics in ``run``."""
    shutil.rmtree(run / "checkpoints", ignore_errors=True)
    for name in RUN_OUTPUTS:
        path = run / name
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
    log(f"--overwrite: deleted the earlier run's checkpoints and metrics in {run}")


def _check_new_run(run: Path, overwrite: bool, log) -> None:
    earlier = checkpoint_dirs(run / "checkpoints")
    if not earlier:
        return
    if not overwrite:
        raise ValueError(
            f"--run-dir {run} holds {len(earlier)} checkpoint(s) of an earlier run (newest "
            f"{earlier[-1].name}); pass --resume to continue it or --overwrite to start over"
        )
    _overwrite(run, log)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        given = _given_flags(argv)
        for dest, name in _FLAG_FIELDS.items():  # the file's values stand for the flags it sets
            if name in _file_values(args) and dest not in given:
                setattr(args, dest, args.config_values[name])
        if args.resume and args.overwrite:
            raise ValueError("--resume continues the run and --overwrite deletes it; pass one")
        cfg = new_config(args, given)  # validated before any work, on resume as well
    except ValueError as err:
        ap.error(str(err))
    if args.tensorboard:
        tensorboard_writer_class()  # fail before any work when tensorboard is missing
    device = setup_device(args.device)
    rank, world = _dist()
    log = _log if rank == 0 else _quiet
    lock = RunLock(args.run_dir) if rank == 0 else contextlib.nullcontext()
    try:
        with lock:
            return _train(args, argv, ap, cfg, device, rank, log)
    except RunInUseError as err:
        ap.error(str(err))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def _train(args, argv, ap, cfg: TrainConfig, device, rank: int, log) -> dict[str, Any]:
    policy, data = load_run_inputs(args.run_dir)
    ckpt = latest_checkpoint(args.run_dir, log=log) if args.resume else None
    try:
        if ckpt is not None:
            saved = TrainConfig(**read_json(ckpt / STATE_JSON)["config"])
            problems = resume_conflicts(args, given_flags(argv, args), saved, policy, ckpt)
            if problems:
                raise ValueError(
                    f"cannot resume {ckpt} as asked: " + "; ".join(problems) + ". Resume with "
                    "the run's settings, or start another --run-dir"
                )
            cfg = saved
        elif rank == 0:
            _check_new_run(args.run_dir, args.overwrite, log)
    except ValueError as err:
        ap.error(str(err))
    trainer = Trainer(policy, data, cfg, args.run_dir, device=device, tensorboard=args.tensorboard)
    if ckpt is not None:
        trainer.load(ckpt)
        log(f"resumed from {ckpt} at step {trainer.step}/{cfg.steps}")
    elif args.minutes is not None:
        cfg.steps = calibrate_steps(trainer, args.minutes)
        cfg.warmup_steps = min(cfg.warmup_steps, cfg.steps // 10)
        log(f"{args.minutes} min budget -> {cfg.steps} steps")
    result = trainer.fit(stop_after=args.stop_after)
    if rank == 0 and trainer.step == cfg.steps:
        out = export_policy(args.run_dir, args.export or args.run_dir / "policy", log=log)
        result["export"] = str(out)
    if rank == 0:
        print(json.dumps({"run": str(args.run_dir), **result}))
    return result


if __name__ == "__main__":
    main()
