"""Training: exact resume after a kill, checkpoints, schedule, and a 2-process DDP run."""

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from examples.pipeline import load_run_inputs
from examples.schedule import cosine_with_warmup
from examples.train import TrainConfig, Trainer, latest_checkpoint

from ._tiny import tiny_run

ROOT = Path(__file__).resolve().parents[2]


def _trainer(run, **kw):
    policy, data = load_run_inputs(run)
    cfg = TrainConfig(steps=6, batch_size=4, warmup_steps=2, checkpoint_every=3, log_every=2, **kw)
    return Trainer(policy, data, cfg, run)


@pytest.mark.parametrize("ema", [0.0, 0.9])
def test_resume_continues_exactly(tmp_path, ema):
    run_a = tiny_run(tmp_path / "a")
    a = _trainer(run_a, ema_decay=ema)
    a.fit(progress=False)

    run_b = tiny_run(tmp_path / "b")
    b = _trainer(run_b, ema_decay=ema)
    b.fit(stop_after=3, progress=False)  # "killed" after step 3 (a checkpoint was written)
    assert latest_checkpoint(run_b).name == "step-0000003"
    c = _trainer(run_b, ema_decay=ema)  # a fresh process
    c.load(latest_checkpoint(run_b))
    assert c.step == 3
    c.fit(progress=False)

    sa, sc = a.policy.state_dict(), c.policy.state_dict()
    assert sa.keys() == sc.keys()
    for k in sa:
        assert torch.equal(sa[k], sc[k]), k
    for k in a.ema:
        assert torch.equal(a.ema[k], c.ema[k]), k
    assert [r["loss"] for r in a.history] == [r["loss"] for r in c.history]
    assert (run_b / "metrics.csv").exists() and (run_b / "loss.png").exists()
    # only the newest checkpoints are kept
    assert len(list((run_b / "checkpoints").glob("step-*"))) <= 2


def test_training_reduces_the_loss(tmp_path):
    run = tiny_run(tmp_path)
    policy, data = load_run_inputs(run)
    cfg = TrainConfig(
        steps=200,
        batch_size=8,
        lr=2e-3,
        semantic_lr=2e-3,
        warmup_steps=5,
        checkpoint_every=1000,
        log_every=20,
        image_shift=0,
    )
    t = Trainer(policy, data, cfg, run)
    t.fit(progress=False)
    first, last = t.history[0]["action_mse"], t.history[-1]["action_mse"]
    assert last < 0.6 * first, [r["action_mse"] for r in t.history]


def test_cosine_schedule_shape():
    m = [cosine_with_warmup(s, warmup=10, total=110) for s in range(110)]
    assert m[0] == pytest.approx(0.1) and m[9] == pytest.approx(1.0)
    assert m[10] == pytest.approx(1.0) and m[60] == pytest.approx(0.5, abs=1e-6)
    assert all(x >= y for x, y in itertools.pairwise(m[10:]))


def test_bad_train_config():
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)


def test_two_process_ddp_run(tmp_path):
    run = tiny_run(tmp_path)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29517",
        "-m",
        "examples.train",
        "--run-dir",
        str(run),
        "--steps",
        "4",
        "--batch-size",
        "4",
        "--checkpoint-every",
        "2",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 4
    assert latest_checkpoint(run).name == "step-0000004"
