"""Training checkpoints: write, verify, find the newest intact one, read.

A checkpoint ``RUN/checkpoints/step-XXXXXXX/`` holds the policy (``policy/model.safetensors`` +
``policy/config.json``), the training state (``train_state.safetensors``: optimizer moments and
EMA weights; ``train_state.json``: step, schedule, config, metric history, training seconds) and a
``manifest.json`` with the SHA-256 of each of those files and a digest of itself. The folder is
written under a temporary name and renamed, so a checkpoint is either whole or absent; a file
damaged later is caught by the manifest, and :func:`latest_checkpoint` then falls back to the
newest intact checkpoint.
"""

from __future__ import annotations

import os
import re
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from geometry.io.atomic import load_tensors, read_json, save_tensors, sha256_file, write_json
from geometry.io.digest import fingerprint_digest

__all__ = [
    "CHECKPOINT_FILES",
    "CheckpointData",
    "checkpoint_dirs",
    "latest_checkpoint",
    "optimizer_from_tensors",
    "optimizer_tensors",
    "prune_checkpoints",
    "read_checkpoint",
    "verify_checkpoint",
    "write_checkpoint",
]

MANIFEST = "manifest.json"
_NAME = re.compile(r"step-\d{7,}")
POLICY_DIR = "policy"
STATE_TENSORS = "train_state.safetensors"
STATE_JSON = "train_state.json"
# the files every checkpoint has (the manifest lists every file the folder holds)
CHECKPOINT_FILES = (
    f"{POLICY_DIR}/model.safetensors",
    f"{POLICY_DIR}/config.json",
    STATE_TENSORS,
    STATE_JSON,
    MANIFEST,
)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def checkpoint_step(path: Path) -> int:
    """The step in a checkpoint folder's name ``step-XXXXXXX``."""
    return int(path.name.removeprefix("step-"))


def checkpoint_dirs(root: Path) -> list[Path]:
    """The checkpoint folders under ``root``, oldest first."""
    if not root.is_dir():
        return []
    found = [p for p in root.glob("step-*") if p.is_dir() and _NAME.fullmatch(p.name)]
    return sorted(found, key=checkpoint_step)


def write_checkpoint(
    root: Path,
    step: int,
    *,
    policy: nn.Module,
    tensors: dict[str, torch.Tensor],
    state: dict[str, Any],
) -> Path:
    """Write ``root/step-XXXXXXX`` (policy, training-state tensors and JSON, manifest).

    Args:
        root: the run's ``checkpoints`` folder.
        step: the training step the checkpoint holds.
        policy: a module with ``save_pretrained``.
        tensors: flat training-state tensors (optimizer moments, EMA weights).
        state: the JSON-able rest of the training state.
    """
    name = f"step-{step:07d}"
    tmp, final = root / f".{name}.tmp", root / name
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        policy.save_pretrained(tmp / POLICY_DIR)
        save_tensors(tmp / STATE_TENSORS, tensors)
        write_json(tmp / STATE_JSON, state)
        files = {
            p.relative_to(tmp).as_posix(): sha256_file(p)
            for p in sorted(tmp.rglob("*"))
            if p.is_file()
        }
        content = {"step": step, "files": files}
        write_json(tmp / MANIFEST, {**content, "sha256": fingerprint_digest(content)})
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # a full disk leaves no partial copy behind
        raise
    return final


def verify_checkpoint(ckpt: str | os.PathLike) -> Path:
    """Check every file of ``ckpt`` against its manifest.

    Raises:
        ValueError: naming the file that is missing, unreadable or does not match its hash.
    """
    ckpt = Path(ckpt)
    manifest = ckpt / MANIFEST
    try:
        meta = read_json(manifest)
        content = {"step": meta["step"], "files": meta["files"]}
        intact = meta["sha256"] == fingerprint_digest(content)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"checkpoint file {manifest} is missing or unreadable: {e}") from e
    if not intact or not set(CHECKPOINT_FILES[:-1]) <= set(meta["files"]):
        raise ValueError(f"checkpoint file {manifest} is corrupt (its digest does not match)")
    if meta["step"] != checkpoint_step(ckpt):
        raise ValueError(f"{manifest} is for step {meta['step']}, not the folder's {ckpt.name}")
    for name, digest in meta["files"].items():
        path = ckpt / name
        if not path.is_file():
            raise ValueError(f"checkpoint file {path} is missing")
        if sha256_file(path) != digest:
            raise ValueError(
                f"checkpoint file {path} is corrupt: its SHA-256 does not match {manifest}"
            )
    return ckpt


def latest_checkpoint(
    run: str | os.PathLike, *, log: Callable[[str], None] = _stderr
) -> Path | None:
    """The newest intact checkpoint of ``run`` (None if there is none).

    Damaged checkpoints are skipped, newest first, each with a ``log`` line saying why.
    """
    for ckpt in reversed(checkpoint_dirs(Path(run) / "checkpoints")):
        try:
            return verify_checkpoint(ckpt)
        except ValueError as e:
            log(f"[checkpoint] skipping {ckpt.name}, falling back to an older one: {e}")
    return None


@dataclass
class CheckpointData:
    """What a checkpoint holds, read after its files were verified."""

    path: Path
    state: dict[str, Any]  # train_state.json
    tensors: dict[str, torch.Tensor]  # train_state.safetensors: "opt/<i>/<key>", "ema/<name>"

    @property
    def policy_dir(self) -> Path:
        """The policy's ``save_pretrained`` folder."""
        return self.path / POLICY_DIR

    @property
    def ema(self) -> dict[str, torch.Tensor]:
        """EMA weights by parameter name (empty when EMA was off)."""
        return {k.removeprefix("ema/"): v for k, v in self.tensors.items() if k.startswith("ema/")}


def read_checkpoint(ckpt: str | os.PathLike) -> CheckpointData:
    """Verify ``ckpt`` (:func:`verify_checkpoint`), then read it."""
    ckpt = verify_checkpoint(ckpt)
    return CheckpointData(
        path=ckpt,
        state=read_json(ckpt / STATE_JSON),
        tensors=load_tensors(ckpt / STATE_TENSORS),
    )


def prune_checkpoints(root: Path, *, step: int, keep: int) -> None:
    """Keep the ``keep`` newest checkpoints up to ``step``; later ones belong to an abandoned
    (interrupted or damaged) branch that the resumed run is rewriting."""
    done = checkpoint_dirs(root)
    stale = [p for p in done if checkpoint_step(p) > step]
    current = [p for p in done if checkpoint_step(p) <= step]
    for old in [*stale, *current[:-keep]]:
        shutil.rmtree(old, ignore_errors=True)


def optimizer_tensors(state: dict[str, Any]) -> dict[str, torch.Tensor]:
    """An optimizer's ``state_dict()`` moments as flat tensors ``"opt/<i>/<key>"`` (the
    ``param_groups`` are JSON and stored beside them)."""
    return {f"opt/{i}/{k}": v for i, st in state["state"].items() for k, v in st.items()}


def optimizer_from_tensors(tensors: dict[str, torch.Tensor]) -> dict[int, dict[str, torch.Tensor]]:
    """The ``"state"`` of an optimizer's ``state_dict`` from :func:`optimizer_tensors`' keys
    (other keys are ignored)."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        kind, *rest = key.split("/", 2)
        if kind == "opt":
            state.setdefault(int(rest[0]), {})[rest[1]] = v
    return state
