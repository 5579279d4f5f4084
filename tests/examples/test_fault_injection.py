"""Fault injection: a 2-process DDP training run SIGKILLed at random points, during steps and
during checkpoint saves, then resumed, ends bit-for-bit where an uninterrupted run ends.

Run as a script (under torchrun) this file is the worker: ``examples.train.trainer.main`` with a
fault armed by ``FAULT_KIND`` ("step": the process kills itself right after training step
``FAULT_AT``; "save": rank 0 kills itself half-way through writing the training-state file of the
checkpoint at step ``FAULT_AT``) on rank ``FAULT_RANK``.
"""

import json
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
STEPS, EVERY = 8, 2
TRAIN_ARGS = ["--steps", str(STEPS), "--batch-size", "4", "--checkpoint-every", str(EVERY)]
TRAIN_ARGS += ["--ema", "0.5", "--log-every", "3", "--resume"]  # rows span checkpoints
TRAIN_ARGS += ["--device", "cpu"]  # two processes, also on a machine with one GPU


def _arm_fault() -> None:
    import examples.train.checkpoint as checkpoint
    from examples.train.trainer import Trainer

    kind, at = os.environ.get("FAULT_KIND"), int(os.environ.get("FAULT_AT", "-1"))
    rank = int(os.environ.get("RANK", "0"))
    if kind is None or rank != int(os.environ["FAULT_RANK"]):
        return
    if kind == "step":
        inner = Trainer.train_step

        def train_step(self):
            info = inner(self)
            if self.step == at:
                os.kill(os.getpid(), signal.SIGKILL)
            return info

        Trainer.train_step = train_step
    elif kind == "save":
        inner_save = checkpoint.save_tensors

        def save_tensors(path, tensors, metadata=None):
            out = inner_save(path, tensors, metadata)
            if Path(path).name == "train_state.safetensors" and f"step-{at:07d}" in str(path):
                data = Path(out).read_bytes()
                Path(out).write_bytes(data[: len(data) // 2])  # a torn write, then the kill
                os.kill(os.getpid(), signal.SIGKILL)
            return out

        checkpoint.save_tensors = save_tensors


def _launch(run: Path, fault: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), **(fault or {})}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node"]
    cmd += ["2", str(Path(__file__)), "--run-dir", str(run), *TRAIN_ARGS]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env, cwd=ROOT)


def _final(run: Path) -> dict:
    from examples.train.checkpoint import latest_checkpoint
    from geometry.io.atomic import load_tensors

    ckpt = latest_checkpoint(run)
    state = json.loads((ckpt / "train_state.json").read_text())
    return {
        "checkpoint": ckpt.name,
        "weights": load_tensors(ckpt / "policy" / "model.safetensors"),
        "train_state": load_tensors(ckpt / "train_state.safetensors"),
        "exported": load_tensors(run / "policy" / "model.safetensors"),
        "history": state["history"],
        "metrics.csv": (run / "metrics.csv").read_text(),
        "metrics.jsonl": (run / "metrics.jsonl").read_text(),
    }


def _assert_same(a: dict, b: dict, schedule) -> None:
    import torch

    for key in ("checkpoint", "history", "metrics.csv", "metrics.jsonl"):
        assert a[key] == b[key], (key, schedule)
    for key in ("weights", "train_state", "exported"):
        assert a[key].keys() == b[key].keys(), (key, schedule)
        for name, t in a[key].items():
            assert torch.equal(t, b[key][name]), (key, name, schedule)


@pytest.mark.slow  # four 2-process launches; FAULT_ROUNDS=2 kills by default
def test_killed_and_resumed_ddp_run_matches_an_uninterrupted_one(tmp_path):
    from examples.train.checkpoint import latest_checkpoint

    from ._tiny import tiny_run

    faults = int(os.environ.get("FAULT_ROUNDS", "2"))  # more rounds: a longer, harder test
    rng = random.Random(int(os.environ.get("FAULT_SEED", "0")))
    reference = tiny_run(tmp_path / "reference")
    out = _launch(reference)
    assert out.returncode == 0, out.stderr[-3000:]

    run = tiny_run(tmp_path / "killed")
    schedule, done = [], 0
    for i in range(faults):
        # both kinds, at random places within the next two checkpoint intervals, so that every
        # round makes progress and resumes in the middle of a logged row
        kind = "save" if i % 2 else "step"
        if kind == "step":
            lo = min(done + EVERY + 1, STEPS - 1)
            at, rank = rng.randint(lo, max(lo, min(done + 2 * EVERY, STEPS - 1))), rng.randint(0, 1)
        else:
            first = done // EVERY + 1
            at, rank = EVERY * rng.randint(first, min(first + 1, STEPS // EVERY)), 0
        fault = {"FAULT_KIND": kind, "FAULT_AT": at, "FAULT_RANK": rank}
        schedule.append(fault)
        out = _launch(run, {k: str(v) for k, v in fault.items()})
        assert out.returncode != 0, ("the fault did not fire", schedule, out.stderr[-2000:])
        ckpt = latest_checkpoint(run)
        done = 0 if ckpt is None else int(ckpt.name.removeprefix("step-"))
        assert done < fault["FAULT_AT"] or kind == "step", schedule
    out = _launch(run)
    assert out.returncode == 0, out.stderr[-3000:]
    _assert_same(_final(reference), _final(run), schedule)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    _arm_fault()
    from examples.train.trainer import main

    main(sys.argv[1:])
