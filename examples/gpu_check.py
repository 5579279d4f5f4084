"""The prepared check of the CUDA paths, for a machine with a GPU (a few minutes).

``python -m examples.gpu_check [--out DIR]`` (``scripts/gpu_check.sh`` runs it under a timeout):

1. parity: ``AMLHead`` (``predict_action`` and the loss) and ``G3T`` (tokens) on the device, in
   float32 and under bf16 autocast, against the CPU float32 result (relative errors
   ``max|x - ref| / max|ref|`` within :data:`TOLERANCES`);
2. training: a few steps of a tiny example policy on the device against the same steps on CPU
   (the draws are on CPU, so the losses agree up to arithmetic); an nccl process group of world
   size 1; with two or more GPUs, ``torchrun`` with one process per GPU;
3. the quick speed benchmarks on the device.

It writes ``DIR/gpu_check.json`` and exits 0 when every check passes, 1 when one fails, 2 on a
machine without a CUDA device. Every check also runs with ``device="cpu"`` (the tests do).
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from aml import AMLHead
from examples.devices import autocast, ddp_backend, to_device
from examples.policies.multiview.configuration import TINY_POLICY, PolicyConfig
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.train.features import TrainingSet, instruction_texts
from g3t import G3T
from geometry.io.atomic import write_json

__all__ = [
    "TOLERANCES",
    "benchmark_check",
    "g3t_parity",
    "head_parity",
    "main",
    "nccl_check",
    "relative_error",
    "run_checks",
    "torchrun_check",
    "train_check",
]

ROOT = Path(__file__).resolve().parents[1]
#: largest relative error against CPU float32: per compute mode, and of the training losses
TOLERANCES = {"float32": 1e-4, "bf16_autocast": 5e-2, "train_loss": 1e-3}
BENCHMARKS = ("aml_head", "policy_speed")  # run when the module exists


def relative_error(x: torch.Tensor, ref: torch.Tensor) -> float:
    """``max|x - ref| / max|ref|`` (in float32 on CPU); shapes must agree."""
    if x.shape != ref.shape:
        raise ValueError(
            f"x must have the reference's shape {tuple(ref.shape)}; got {tuple(x.shape)}"
        )
    x, ref = x.detach().float().cpu(), ref.detach().float().cpu()
    return float((x - ref).abs().max() / ref.abs().max().clamp_min(1e-12))


def _entry(error: float, tolerance: float) -> dict[str, Any]:
    return {"rel_error": error, "tolerance": tolerance, "ok": error <= tolerance}


def _jitter(module: torch.nn.Module, generator: torch.Generator, scale: float = 0.05) -> None:
    """Perturb every parameter (zero-initialised output layers would make parity trivial)."""
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=generator) * scale)


def _parity(
    module: torch.nn.Module, run, inputs: dict[str, torch.Tensor], device: torch.device
) -> dict[str, Any]:
    """``run(module, **inputs) -> {name: tensor}`` on ``device`` (float32, bf16 autocast)
    against CPU float32."""
    with torch.no_grad():
        ref = run(module, **inputs)
        moved = copy.deepcopy(module).to(device)
        on = to_device(inputs, device)
        out: dict[str, Any] = {}
        for mode in ("float32", "bf16_autocast"):
            with autocast(device, enabled=mode != "float32"):
                got = run(moved, **on)
            for name, value in got.items():
                out[f"{name}/{mode}"] = _entry(relative_error(value, ref[name]), TOLERANCES[mode])
    return out


def head_parity(*, device: torch.device | str, seed: int = 0) -> dict[str, Any]:
    """``AMLHead.predict_action`` ``[B, H, D]`` and the loss on ``device`` against CPU."""
    g = torch.Generator().manual_seed(seed)
    head = AMLHead(
        action_dim=7, horizon=8, context_dim=32, state_dim=8, hidden_dim=64, depth=2, num_heads=4
    ).eval()
    _jitter(head, g)
    b = 3
    inputs = {
        "context": torch.randn(b, 5, 32, generator=g),
        "state": torch.randn(b, 8, generator=g),
        "actions": torch.rand(b, 8, 7, generator=g) * 2 - 1,
        "noise": torch.randn(b, 8, 7, generator=g),
        "t": torch.rand(b, generator=g) * 0.9,
    }

    def run(m, *, context, state, actions, noise, t):
        loss = m(context, actions, state=state, noise=noise, t=t).loss
        pred = m.predict_action(context, state=state, noise=noise)
        return {"loss": loss.reshape(1), "predict_action": pred}

    return _parity(head, run, inputs, torch.device(device))


def g3t_parity(*, device: torch.device | str, seed: int = 0) -> dict[str, Any]:
    """``G3T`` tokens ``[B, N+M, C]`` on ``device`` against CPU."""
    g = torch.Generator().manual_seed(seed)
    model = G3T(32, 16, 64, num_heads=4).eval()
    _jitter(model, g)
    inputs = {
        "vggt_tokens": torch.randn(2, 9, 32, generator=g),
        "view_latents": torch.randn(2, 2, 4, 16, generator=g),
    }

    def run(m, *, vggt_tokens, view_latents):
        return {"tokens": m(vggt_tokens, view_latents).tokens}

    return _parity(model, run, inputs, torch.device(device))


def tiny_run(run: Path, *, frames: int = 24, seed: int = 0) -> Path:
    """A prepared run folder (``init_policy``, ``training_set``) of a tiny random policy."""
    from examples.train.run_inputs import save_training_set

    policy = MultiViewVLAPolicy(**asdict(PolicyConfig(**TINY_POLICY)))
    cfg = policy.cfg
    g = torch.Generator().manual_seed(seed)
    images = {
        k: torch.randint(0, 256, (frames, 3, 32, 32), generator=g, dtype=torch.uint8)
        for k in ("main", "wrist", "left", "right")
    }
    n_tasks = len(cfg.tasks)
    with torch.no_grad():
        feats = policy.geometry_features(images)
    proprio = torch.rand(frames, cfg.proprio_dim, generator=g) * 2 - 1
    ramp = torch.linspace(0.25, 1.0, cfg.horizon)[None, :, None]
    ts = TrainingSet(
        images={k: images[k] for k in cfg.image_views},
        proprio=proprio,
        actions=(ramp * proprio[:, None, : cfg.action_dim]).clamp(-1, 1),
        action_is_pad=torch.zeros(frames, cfg.horizon, dtype=torch.bool),
        task_index=torch.arange(frames) % n_tasks,
        instruction_ids=torch.randint(
            2, cfg.vocab_size, (n_tasks, 2, cfg.max_text_len), generator=g
        ),
        instruction_mask=torch.ones(n_tasks, 2, cfg.max_text_len, dtype=torch.bool),
        vggt_tokens=feats["vggt_tokens"].half(),
        view_latents=feats["view_latents"].half(),
        instruction_text=instruction_texts(),
    )
    run.mkdir(parents=True, exist_ok=True)
    save_training_set(run / "training_set.safetensors", ts)
    policy.save_pretrained(run / "init_policy")
    write_json(run / "prepared.json", {"frames": frames})
    return run


def train_check(*, device: torch.device | str, root: Path, steps: int = 3) -> dict[str, Any]:
    """``steps`` training steps of the tiny policy on ``device`` and on CPU; their losses."""
    from examples.train.run_inputs import load_run_inputs
    from examples.train.trainer import TrainConfig, Trainer

    losses = {}
    for name, where in (("cpu", "cpu"), ("device", device)):
        run = tiny_run(root / f"train-{name}")
        policy, data = load_run_inputs(run)
        cfg = TrainConfig(steps=steps, batch_size=4, warmup_steps=1, log_every=1)
        trainer = Trainer(policy, data, cfg, run, device=where)
        trainer.fit(progress=False)
        losses[name] = torch.tensor([row["loss"] for row in trainer.history])
    error = relative_error(losses["device"], losses["cpu"])
    finite = bool(torch.isfinite(losses["device"]).all())
    entry = _entry(error, TOLERANCES["train_loss"])
    return {**entry, "ok": entry["ok"] and finite, "losses": losses["device"].tolist()}


def nccl_check(*, device: torch.device | str, root: Path) -> dict[str, Any]:
    """A process group of world size 1 with the device's backend (nccl on CUDA) and one
    all-reduce on the device."""
    device = torch.device(device)
    backend = ddp_backend(device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    store = root / "process-group-store"
    dist.init_process_group(backend, init_method=f"file://{store}", rank=0, world_size=1)
    try:
        x = torch.arange(4.0, device=device)
        dist.all_reduce(x)
        ok = bool(torch.equal(x.cpu(), torch.arange(4.0)))
    finally:
        dist.destroy_process_group()
    return {"backend": backend, "ok": ok}


def torchrun_check(*, nproc: int, root: Path, device: str = "cuda") -> dict[str, Any]:
    """``examples.train`` under ``torchrun --nproc_per_node nproc`` (skipped below 2)."""
    if nproc < 2:
        return {"skipped": f"{nproc} GPU: torchrun needs two or more", "ok": True}
    from examples.train.checkpoint import latest_checkpoint
    from geometry.io.atomic import read_json

    run = tiny_run(root / "torchrun")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    cmd += ["--nproc_per_node", str(nproc), "-m", "examples.train", "--run-dir", str(run)]
    cmd += ["--steps", "4", "--batch-size", "4", "--checkpoint-every", "2", "--device", device]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    result: dict[str, Any] = {"returncode": out.returncode, "nproc": nproc}
    if out.returncode != 0:
        return {**result, "ok": False, "output_tail": (out.stdout + out.stderr)[-3000:]}
    summary = read_json(run / "train_summary.json")
    ckpt = latest_checkpoint(run)
    ok = summary["world_size"] == nproc and ckpt is not None and ckpt.name == "step-0000004"
    return {**result, "ok": ok, "summary": summary}


def benchmark_check(*, device: str, out: Path, modules: tuple[str, ...] = BENCHMARKS) -> dict:
    """``python -m examples.benchmarks.NAME --quick --device DEVICE`` for each module that
    exists; return codes, seconds and output tails."""
    results: dict[str, Any] = {}
    for name in modules:
        module = f"examples.benchmarks.{name}"
        if importlib.util.find_spec(module) is None:
            results[name] = {"skipped": f"{module} does not exist", "ok": True}
            continue
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        usage = subprocess.run(
            [sys.executable, "-m", module, "--help"], capture_output=True, text=True, env=env
        )
        if "--device" not in usage.stdout:
            results[name] = {"skipped": f"{module} has no --device flag", "ok": True}
            continue
        cmd = [sys.executable, "-m", module, "--quick", "--device", device]
        cmd += ["--out", str(out / "benchmarks" / name)]
        t0 = time.perf_counter()
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=200, env=env, cwd=ROOT)
            rc, tail = p.returncode, (p.stdout + p.stderr)[-3000:]
        except subprocess.TimeoutExpired:
            rc, tail = None, "timed out after 200 s"
        seconds = time.perf_counter() - t0
        results[name] = {"returncode": rc, "seconds": seconds, "ok": rc == 0, "output_tail": tail}
    return results


def _all_ok(report: Any) -> bool:
    if isinstance(report, dict):
        if "ok" in report and not report["ok"]:
            return False
        return all(_all_ok(v) for v in report.values())
    return True


def _core_checks(*, device: str, nproc: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        return {
            "head_parity": head_parity(device=device),
            "g3t_parity": g3t_parity(device=device),
            "train": train_check(device=device, root=root),
            "process_group": nccl_check(device=device, root=root),
            "torchrun": torchrun_check(nproc=nproc, root=root, device=torch.device(device).type),
        }


def run_checks(*, device: str, out: Path, nproc: int, benchmarks: bool = True) -> dict[str, Any]:
    """Every check on ``device``; the report (also written to ``out/gpu_check.json``)."""
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"device": device, "torch": torch.__version__}
    if torch.device(device).type == "cuda":
        report["gpu"] = torch.cuda.get_device_name(torch.device(device))
    # float32 means float32: no TF32 in the parity and training checks (restored after)
    tf32 = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        report |= _core_checks(device=device, nproc=nproc)
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = tf32
    if benchmarks:
        report["benchmarks"] = benchmark_check(device=device, out=out)
    report["ok"] = _all_ok(report)
    write_json(out / "gpu_check.json", report)
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m examples.gpu_check",
        description="Check the CUDA paths: parity, training, nccl, torchrun, quick benchmarks.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--out", type=Path, default=Path("outputs/gpu_check"), help="report folder")
    ap.add_argument("--no-benchmarks", action="store_true", help="skip the quick benchmarks")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("no CUDA device: examples.gpu_check needs a GPU", file=sys.stderr)
        return 2
    report = run_checks(
        device="cuda:0",
        out=args.out,
        nproc=torch.cuda.device_count(),
        benchmarks=not args.no_benchmarks,
    )
    print(f"{'ok' if report['ok'] else 'FAILED'}: {args.out / 'gpu_check.json'}")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
