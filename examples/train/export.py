"""Export a trained policy: the newest verified checkpoint, with its EMA weights when EMA was on.

``export_policy(RUN, RUN / "policy")`` is what ``python -m examples.train`` does at its end and
the pipeline's export stage does; the result is a plain ``save_pretrained`` folder that
``MultiViewVLAPolicy.from_pretrained`` and ``examples.eval.metaworld`` read, plus ``export.json``
naming the checkpoint it came from.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.train.checkpoint import MANIFEST, latest_checkpoint, read_checkpoint
from geometry.io.atomic import read_json, sha256_file, write_json

__all__ = ["export_policy", "is_current_export"]

EXPORT_RECORD = "export.json"


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _resolve(source: Path, log: Callable[[str], None]) -> Path:
    if (source / MANIFEST).exists():
        return source
    ckpt = latest_checkpoint(source, log=log)
    if ckpt is None:
        raise FileNotFoundError(f"{source} holds no intact training checkpoint to export")
    return ckpt


def export_policy(
    source: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    log: Callable[[str], None] = _stderr,
) -> Path:
    """Write the trained policy of ``source`` to ``out_dir`` (``save_pretrained``).

    Args:
        source: a run folder (its newest intact checkpoint is used) or one checkpoint folder.
        out_dir: the export folder.
        log: where the fallback past a damaged checkpoint is reported.

    Returns:
        ``out_dir``.

    Raises:
        ValueError: a damaged checkpoint (named), or EMA weights that do not fit the policy.
        FileNotFoundError: no intact checkpoint.
    """
    ckpt = read_checkpoint(_resolve(Path(source), log))
    policy = MultiViewVLAPolicy.from_pretrained(ckpt.policy_dir)
    ema = ckpt.ema
    if ckpt.state["config"]["ema_decay"] > 0 and not ema:
        raise ValueError(f"{ckpt.path} was trained with EMA but holds no EMA weights")
    params = dict(policy.named_parameters())
    with torch.no_grad():
        for name, value in ema.items():
            if name not in params or params[name].shape != value.shape:
                got = tuple(params[name].shape) if name in params else "no such parameter"
                raise ValueError(
                    f"EMA weight {name!r} {tuple(value.shape)} does not fit the policy: {got}"
                )
            params[name].copy_(value)
    out_dir = Path(out_dir)
    policy.save_pretrained(out_dir)
    write_json(out_dir / EXPORT_RECORD, _record(ckpt.path, out_dir, ema=bool(ema)))
    return out_dir


def _record(ckpt: Path, out_dir: Path, *, ema: bool) -> dict[str, Any]:
    files = {p.name: sha256_file(p) for p in sorted(out_dir.iterdir()) if p.is_file()}
    files.pop(EXPORT_RECORD, None)
    manifest = read_json(ckpt / MANIFEST)["sha256"]
    return {"checkpoint": ckpt.name, "manifest": manifest, "ema": ema, "files": files}


def is_current_export(ckpt: str | os.PathLike, out_dir: str | os.PathLike) -> bool:
    """Whether ``out_dir`` holds an intact export of exactly the checkpoint ``ckpt``."""
    ckpt, out_dir = Path(ckpt), Path(out_dir)
    try:
        record = read_json(out_dir / EXPORT_RECORD)
        return record == _record(ckpt, out_dir, ema=record["ema"])
    except (OSError, ValueError, KeyError, TypeError):
        return False
