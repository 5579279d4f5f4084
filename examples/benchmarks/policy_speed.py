"""Policy speed: training throughput per path, the batch-1 action chunk by stage, step memory.

The policy is the main job's: the :class:`~examples.policies.multiview.configuration.PolicyConfig`
that ``examples.pipeline`` prepares by default (geometry ``"g3t"``, prediction ``"action"``,
``view_source="learned"`` (``--view-source rendered``: the oracle), horizon 16, the instruction
tokenizer's vocabulary, the MT10 tasks, the config's image size), with random weights; the data are
random tensors of the training set's shapes and dtypes (uint8 images, float16 cached frozen
features), so no simulator runs.

Training: ``examples.train.trainer.Trainer.train_step`` (batch drawing with augmentation, forward,
backward, gradient clipping, AdamW) at the pipeline's batch size, for each path in ``--paths``:
``float32`` (today's default), ``bf16`` (CPU autocast, the ``--bf16`` flag), ``bf16_math``
(autocast with the math attention kernel instead of the fused one), ``compile``
(``torch.compile`` of the policy) and ``compile_bf16``. The paths are timed round-robin (one
step of each, ``--repeats`` rounds after warm-up) so a change of the machine's load hits them
alike; the median step gives steps and samples per second, and the ratio to ``float32``. Each
path's numerics: the loss on one fixed batch (same noise and times) and the predicted chunk
(same noise) against float32, as a max absolute difference (compiled paths: the loss only).

Two processes (``--ddp``): gloo DDP over 2 ranks, 1 thread each, the pipeline's batch per
rank, spawned fresh; compared with one process on ``--threads`` threads (samples per second
count every rank's samples).

Batch-1 action chunk (the control loop's budget): the stages of
:meth:`~examples.policies.multiview.modeling.MultiViewVLAPolicy.predict_action_chunk` timed one
after another with no cached features (as in closed loop): semantic encoder, frozen DepthViT, the
view source (autoencoder of the rendered side views, or the synthesiser), G3T, fusion, then the AML
head: its context projection (``head_setup``) and each denoising step (``step_k``, timed by hooks on
the head's network). Median of ``--chunk-repeats`` rounds; ``total`` times the whole call.

Peak memory of a training step (``--memory``): ``torch.profiler`` allocator events, as in
:mod:`examples.benchmarks.g3t_speed` (the running sum of allocations and frees inside one step,
after a first step created the optimiser state): activations kept for backward, temporaries,
gradients and autocast weight copies; not the weights, the data or allocator caching.

``--profile`` writes ``profile_train.txt`` and ``profile_chunk.txt`` (``torch.profiler``,
sorted by self CPU time) beside the results.

Run: ``python -m examples.benchmarks.policy_speed [--quick] [--out DIR] [--threads T]``.
"""

from __future__ import annotations

import contextlib
import copy
import os
import statistics
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import torch.multiprocessing as mp

from examples.benchmarks.g3t_speed import peak_step_memory
from examples.datasets.tokenizer import InstructionTokenizer
from examples.envs.metaworld.tasks import DEFAULT_TASKS, TASKS_MT10
from examples.harness import finish, parser, start
from examples.policies.multiview.configuration import (
    IMAGE_VIEWS,
    SIDE_VIEWS,
    TINY_POLICY,
    PolicyConfig,
)
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.tables import markdown_table
from examples.train.features import TrainingSet, instruction_table
from examples.train.trainer import TrainConfig, Trainer

PATHS = ("float32", "bf16", "bf16_math", "compile", "compile_bf16")
STAGES = ("semantic", "geometry_encoder", "view_source", "g3t", "fusion", "head_setup")
# the tiny policy of --quick (seconds on one core)
QUICK = {
    **{
        k: v
        for k, v in TINY_POLICY.items()
        if k
        not in ("patch_size", "horizon", "n_action_steps", "vocab_size", "max_text_len", "tasks")
    },
    "head_depth": 1,
}


def policy_config(*, quick: bool = False, view_source: str = "learned") -> dict[str, Any]:
    """The main job's default policy config (``examples.pipeline.prepare``), tiny when
    ``quick``; stats, rig and tokenizer state are left out (they do not change the network)."""
    tok = InstructionTokenizer()
    cfg = PolicyConfig(
        horizon=16,
        tasks=tuple(DEFAULT_TASKS),
        tokenizer=tok.to_config(),
        vocab_size=tok.vocab_size,
        geometry="g3t",
        prediction="action",
        view_source=view_source,
        **(QUICK if quick else {}),
    )
    return asdict(cfg)


def random_policy(cfg: dict[str, Any], *, seed: int = 0, scale: float = 0.02):
    """The policy of ``cfg`` with every weight moved off its initialisation by
    ``scale * N(0, 1)``: zero-initialised AdaLN gates would otherwise make the head's output,
    and so every numerical comparison, exactly zero."""
    policy = MultiViewVLAPolicy(**cfg)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))
    return policy


def synthetic_training_set(
    policy: MultiViewVLAPolicy, *, frames: int, seed: int = 0
) -> TrainingSet:
    """Random tensors shaped and typed as the prepared training set of ``policy``."""
    cfg = policy.cfg
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    ids, mask = instruction_table(TASKS_MT10, InstructionTokenizer(), cfg.max_text_len)
    shapes = policy._feature_shapes

    def feature(name: str) -> torch.Tensor | None:
        if name not in policy.feature_names:
            return None
        return torch.randn(frames, *shapes[name][1:], generator=g).half()

    return TrainingSet(
        images={
            v: torch.randint(0, 256, (frames, 3, s, s), dtype=torch.uint8, generator=g)
            for v in IMAGE_VIEWS
        },
        proprio=torch.randn(frames, cfg.proprio_dim, generator=g),
        actions=torch.randn(frames, cfg.horizon, cfg.action_dim, generator=g),
        action_is_pad=torch.zeros(frames, cfg.horizon, dtype=torch.bool),
        task_index=torch.randint(0, len(TASKS_MT10), (frames,), generator=g),
        instruction_ids=ids,
        instruction_mask=mask,
        vggt_tokens=feature("vggt_tokens"),
        view_latents=feature("view_latents"),
    )


def observation(policy: MultiViewVLAPolicy, *, batch: int, seed: int = 0) -> dict[str, Any]:
    """A control-loop observation: uint8 images of every view, ids, proprio (no features)."""
    cfg = policy.cfg
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    views = (*IMAGE_VIEWS, *SIDE_VIEWS)
    ids, mask = instruction_table(TASKS_MT10, InstructionTokenizer(), cfg.max_text_len)
    return {
        "images": {
            v: torch.randint(0, 256, (batch, 3, s, s), dtype=torch.uint8, generator=g)
            for v in views
        },
        "instruction_ids": ids[:batch, 0],
        "instruction_mask": mask[:batch, 0],
        "proprio": torch.randn(batch, cfg.proprio_dim, generator=g),
    }


def _sdpa(path: str):
    if path == "bf16_math":
        from torch.nn.attention import SDPBackend, sdpa_kernel

        return sdpa_kernel(SDPBackend.MATH)
    return contextlib.nullcontext()


def _autocast(path: str):
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled="bf16" in path)


def make_trainer(
    policy: MultiViewVLAPolicy, data: TrainingSet, *, path: str, batch_size: int, run: Path
) -> Trainer:
    """A :class:`Trainer` of its own copy of ``policy`` for ``path`` (bf16 through its flag)."""
    own = copy.deepcopy(policy)
    trainer = Trainer(own, data, TrainConfig(batch_size=batch_size, bf16="bf16" in path), run)
    if path.startswith("compile"):
        trainer.model = torch.compile(own)
    return trainer


def _step(trainer: Trainer, path: str) -> float:
    t0 = time.perf_counter()
    with _sdpa(path):
        trainer.train_step()
    return time.perf_counter() - t0


def numerics(
    policy: MultiViewVLAPolicy, data: TrainingSet, *, paths: list[str], batch_size: int
) -> dict[str, dict[str, float]]:
    """Per path, ``|loss - loss_fp32|`` on one fixed batch and the chunk's max abs difference
    (same noise) against float32; compiled paths report the loss only."""
    g = torch.Generator().manual_seed(123)
    idx = torch.randint(0, len(data), (batch_size,), generator=g)
    batch = data.batch(idx, torch.Generator().manual_seed(1), shift=0)
    obs = observation(policy, batch=1)
    noise = torch.randn(1, policy.cfg.horizon, policy.cfg.action_dim, generator=g)
    policy.train()

    def loss_of(model) -> float:
        with torch.no_grad():
            return float(model({**batch, "generator": torch.Generator().manual_seed(7)})[0])

    ref_loss = loss_of(policy)
    policy.eval()
    ref_chunk = policy.predict_action_chunk(obs, noise=noise)
    out: dict[str, dict[str, float]] = {}
    for path in paths:
        row: dict[str, float] = {}
        model = torch.compile(copy.deepcopy(policy)) if path.startswith("compile") else policy
        policy.train()
        model.train()
        with _sdpa(path), _autocast(path):
            row["loss"] = loss_of(model)
            row["loss_abs_diff"] = abs(row["loss"] - ref_loss)
            if not path.startswith("compile"):
                policy.eval()
                chunk = policy.predict_action_chunk(obs, noise=noise)
                row["chunk_max_abs_diff"] = (chunk.float() - ref_chunk).abs().max().item()
        out[path] = row
    policy.eval()
    return out


def train_speed(
    policy: MultiViewVLAPolicy,
    data: TrainingSet,
    *,
    paths: list[str],
    batch_size: int,
    repeats: int,
    warmup: int,
) -> dict[str, dict[str, float]]:
    """Median step time of each path, timed round-robin; steps/s, samples/s, ratio to fp32."""
    with tempfile.TemporaryDirectory() as tmp:
        trainers = {
            p: make_trainer(policy, data, path=p, batch_size=batch_size, run=Path(tmp))
            for p in paths
        }
        first: dict[str, float] = {}
        for p, tr in trainers.items():
            first[p] = _step(tr, p)  # compiles the compiled paths
            for _ in range(warmup - 1):
                _step(tr, p)
        times: dict[str, list[float]] = {p: [] for p in paths}
        for _ in range(repeats):
            for p, tr in trainers.items():
                times[p].append(_step(tr, p))
    rows = {}
    for p in paths:
        med = statistics.median(times[p])
        rows[p] = {
            "step_s": med,
            "best_step_s": min(times[p]),
            "first_step_s": first[p],
            "steps_per_s": 1 / med,
            "samples_per_s": batch_size / med,
        }
    base = rows.get("float32")
    for r in rows.values():
        r["speedup"] = base["step_s"] / r["step_s"] if base else float("nan")
    return rows


def _ddp_worker(rank: int, world: int, init: str, cfg: dict, args: dict, out: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        policy = random_policy(cfg)
        data = synthetic_training_set(policy, frames=args["frames"])
        with tempfile.TemporaryDirectory() as tmp:
            trainer = Trainer(
                policy, data, TrainConfig(batch_size=args["batch_size"], bf16=args["bf16"]), tmp
            )
            for _ in range(args["warmup"]):
                trainer.train_step()
            times = []
            for _ in range(args["repeats"]):
                dist.barrier()
                t0 = time.perf_counter()
                trainer.train_step()
                times.append(time.perf_counter() - t0)
        t = torch.tensor([statistics.median(times)])
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        if rank == 0:
            Path(out).write_text(repr(float(t)))
    finally:
        dist.destroy_process_group()


def ddp_speed(
    cfg: dict, *, world: int, batch_size: int, repeats: int, warmup: int, frames: int, bf16: bool
) -> dict[str, float]:
    """Median step (the slowest rank's) of ``world`` gloo DDP processes, 1 thread each."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "step")
        init = f"file://{os.path.join(tmp, 'rendezvous')}"
        args = dict(batch_size=batch_size, repeats=repeats, warmup=warmup, frames=frames)
        args["bf16"] = bf16
        mp.spawn(_ddp_worker, args=(world, init, cfg, args, out), nprocs=world, join=True)
        step = float(Path(out).read_text())
    return {
        "world": world,
        "threads_per_process": 1,
        "step_s": step,
        "steps_per_s": 1 / step,
        "samples_per_s": world * batch_size / step,
    }


def step_memory(
    policy: MultiViewVLAPolicy, data: TrainingSet, *, paths: list[str], batch_size: int
) -> dict[str, dict[str, float]]:
    """Peak MiB the CPU allocator holds for one training step's own tensors, per path."""
    with tempfile.TemporaryDirectory() as tmp:
        trainers = {
            p: make_trainer(policy, data, path=p, batch_size=batch_size, run=Path(tmp))
            for p in paths
        }
        for p, tr in trainers.items():
            _step(tr, p)  # the optimiser state exists before the measured step
        steps = {p: (lambda tr=tr, p=p: _step(tr, p)) for p, tr in trainers.items()}
        peaks = peak_step_memory(steps)
    return {p: {"step_peak_mib": peaks[p] / 2**20} for p in paths}


class _StepClock:
    """Forward hooks on the head's network: the wall time of each call (a denoising step)."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.times: list[float] = []
        self._t0 = 0.0
        self._handles = [
            module.register_forward_pre_hook(self._pre),
            module.register_forward_hook(self._post),
        ]

    def _pre(self, *_: Any) -> None:
        self._t0 = time.perf_counter()

    def _post(self, *_: Any) -> None:
        self.times.append(time.perf_counter() - self._t0)

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


@torch.no_grad()
def chunk_stages(
    policy: MultiViewVLAPolicy, obs: dict[str, Any], *, noise: torch.Tensor
) -> tuple[dict[str, float], torch.Tensor]:
    """One chunk from ``noise [B, H, D]``, stage by stage in the order of
    ``predict_action_chunk``: the seconds of each stage and the chunk ``[B, H, D]``."""
    t: dict[str, float] = {}
    images = obs["images"]

    def timed(name: str, fn, *a, **kw):
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        t[name] = time.perf_counter() - t0
        return out

    stacked = torch.stack([images[n] for n in IMAGE_VIEWS], dim=1)
    phi_sem, mask = timed(
        "semantic", policy.semantic, stacked, obs["instruction_ids"], obs["instruction_mask"]
    )
    tokens = timed("geometry_encoder", policy.encode_feature, "vggt_tokens", images)
    latents = timed("view_source", policy.encode_feature, "view_latents", images)
    phi_geo = timed("g3t", policy.g3t, tokens, latents).tokens
    phi = timed("fusion", policy.fusion, phi_sem, phi_geo, semantic_mask=mask)
    clock = _StepClock(policy.head.model)
    try:
        chunk = timed(
            "head",
            policy.head.predict_action,
            phi,
            state=obs["proprio"],
            context_mask=mask,
            noise=noise,
        )
    finally:
        clock.remove()
    for k, dt in enumerate(clock.times):
        t[f"step_{k}"] = dt
    t["head_setup"] = t.pop("head") - sum(clock.times)
    t0 = time.perf_counter()
    policy.predict_action_chunk(obs, noise=noise)
    t["total"] = time.perf_counter() - t0
    return t, chunk


def chunk_speed(
    policy: MultiViewVLAPolicy, *, dtypes: list[str], repeats: int
) -> dict[str, dict[str, float]]:
    """Median milliseconds of each stage of a batch-1 chunk, per dtype (interleaved)."""
    obs = observation(policy, batch=1)
    cfg = policy.cfg
    noise = torch.randn(1, cfg.horizon, cfg.action_dim, generator=torch.Generator().manual_seed(0))
    policy.eval()
    runs: dict[str, list[dict[str, float]]] = {d: [] for d in dtypes}
    for r in range(repeats + 1):
        for d in dtypes:
            with _autocast("bf16" if d == "bf16" else "float32"):
                stages, _ = chunk_stages(policy, obs, noise=noise)
            if r:  # the first round warms up
                runs[d].append(stages)
    return {
        d: {k: 1e3 * statistics.median(s[k] for s in runs[d]) for k in runs[d][0]} for d in dtypes
    }


def profile_tables(
    policy: MultiViewVLAPolicy, data: TrainingSet, *, batch_size: int, out: Path
) -> None:
    """``torch.profiler`` tables (self CPU time) of 3 training steps and 3 batch-1 chunks."""
    from torch.profiler import profile

    with tempfile.TemporaryDirectory() as tmp:
        trainer = make_trainer(policy, data, path="float32", batch_size=batch_size, run=tmp)
        trainer.train_step()
        with profile() as prof:
            for _ in range(3):
                trainer.train_step()
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25)
    (out / "profile_train.txt").write_text(table + "\n")
    obs = observation(policy, batch=1)
    policy.eval()
    policy.predict_action_chunk(obs)
    with profile() as prof:
        for _ in range(3):
            policy.predict_action_chunk(obs)
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25)
    (out / "profile_chunk.txt").write_text(table + "\n")


def format_table(results: dict[str, Any]) -> str:
    cfg = results["setup"]
    header = [f"training path (batch {cfg['batch_size']}, {cfg['threads']} threads)", "step ms"]
    header += ["steps/s", "samples/s", "speed-up", "loss diff", "chunk max diff"]
    rows = []
    for p, r in results["train"].items():
        n = results["numerics"].get(p, {})
        chunk = n.get("chunk_max_abs_diff")
        rows.append([
            p, f"{1e3 * r['step_s']:.0f}", f"{r['steps_per_s']:.2f}", f"{r['samples_per_s']:.1f}",
            f"{r['speedup']:.2f}x", f"{n.get('loss_abs_diff', 0):.2e}",
            "-" if chunk is None else f"{chunk:.2e}",
        ])  # fmt: skip
    for key, d in results.get("ddp", {}).items():
        rows.append([
            f"{key}, {d['world']} DDP procs x 1 thread", f"{1e3 * d['step_s']:.0f}",
            f"{d['steps_per_s']:.2f}", f"{d['samples_per_s']:.1f}",
            f"{d['ratio_to_one_process']:.2f}x its 1-proc path, timed next to it", "-", "-",
        ])  # fmt: skip
    chunk = results["chunk"]
    dtypes = list(chunk)
    stages = [[s, *(f"{chunk[d][s]:.2f}" for d in dtypes)] for s in chunk[dtypes[0]]]
    lines = [markdown_table(header, rows), ""]
    lines.append(markdown_table(["batch-1 chunk stage, ms", *dtypes], stages))
    if results.get("memory"):
        memory = [[p, f"{m['step_peak_mib']:.1f}"] for p, m in results["memory"].items()]
        lines += ["", markdown_table(["training path", "step peak MiB (allocator)"], memory)]
    return "\n".join(lines) + "\n"


def plot(doc: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    res = doc["results"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    names = list(res["train"]) + [f"{k} 2-proc DDP" for k in res.get("ddp", {})]
    rates = [r["samples_per_s"] for r in res["train"].values()]
    rates += [d["samples_per_s"] for d in res.get("ddp", {}).values()]
    a.bar(range(len(names)), rates, color=[f"C{i}" for i in range(len(names))])
    a.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=7)
    a.set_ylabel("training samples / s")
    chunk = res["chunk"]
    bottom = [0.0] * len(chunk)
    for i, stage in enumerate(k for k in next(iter(chunk.values())) if k != "total"):
        vals = [chunk[d][stage] for d in chunk]
        b.bar(list(chunk), vals, bottom=bottom, label=stage, color=f"C{i % 10}")
        bottom = [x + v for x, v in zip(bottom, vals)]
    b.set_ylabel("batch-1 chunk ms")
    b.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1, 1))
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _say(msg: str) -> None:
    print(f"[policy_speed] {msg}", file=sys.stderr, flush=True)


def build_parser():
    """The flags: the shared ones (batch size: the pipeline's per process) and the paths."""
    ap = parser("policy_speed", __doc__.split("\n")[0], batch_size=32, threads=2)
    ap.add_argument(
        "--paths",
        nargs="+",
        default=["float32", "bf16", "bf16_math"],
        choices=PATHS,
        help="training paths (the compiled ones take minutes to compile)",
    )
    ap.add_argument("--repeats", type=int, default=8, help="timed training steps per path")
    ap.add_argument("--warmup", type=int, default=2, help="untimed training steps per path")
    ap.add_argument("--chunk-repeats", type=int, default=20, help="timed batch-1 chunks")
    ap.add_argument("--frames", type=int, default=512, help="frames of the synthetic data")
    ap.add_argument("--ddp", action="store_true", help="also 2 gloo DDP processes")
    ap.add_argument("--memory", action="store_true", help="also step memory (fresh process)")
    ap.add_argument("--profile", action="store_true", help="also torch.profiler tables")
    ap.add_argument("--view-source", default="learned", choices=("learned", "rendered"))
    return ap


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; returns the document written to ``<out>/results.json``."""
    args = build_parser().parse_args(argv)
    if args.quick:
        args.paths = [p for p in args.paths if not p.startswith("compile")]
        args.batch_size, args.repeats, args.warmup = min(args.batch_size, 4), 2, 1
        args.chunk_repeats, args.frames = 2, 16
    t0 = start(args)
    cfg = policy_config(quick=args.quick, view_source=args.view_source)
    policy = random_policy(cfg)
    data = synthetic_training_set(policy, frames=args.frames)
    setup = {
        "batch_size": args.batch_size,
        "threads": torch.get_num_threads(),
        "repeats": args.repeats,
        "image_size": policy.cfg.image_size,
        "trainable_parameters": sum(p.numel() for p in policy.parameters() if p.requires_grad),
        "parameters": sum(p.numel() for p in policy.parameters()),
    }
    results: dict[str, Any] = {"setup": setup}
    _say(f"training paths {args.paths}, batch {args.batch_size}")
    results["train"] = train_speed(
        policy,
        data,
        paths=args.paths,
        batch_size=args.batch_size,
        repeats=args.repeats,
        warmup=args.warmup,
    )
    results["numerics"] = numerics(policy, data, paths=args.paths, batch_size=args.batch_size)
    _say("batch-1 chunk stages")
    results["chunk"] = chunk_speed(policy, dtypes=["float32", "bf16"], repeats=args.chunk_repeats)
    if args.ddp:
        common = dict(batch_size=args.batch_size, repeats=args.repeats, warmup=args.warmup)
        results["ddp"] = {}
        for p in (p for p in args.paths if p in ("float32", "bf16")):
            _say(f"{p}: 2 DDP processes")
            row = ddp_speed(cfg, world=2, frames=args.frames, bf16=p == "bf16", **common)
            # the one-process path again right after, so the ratio sees the same machine load
            near = train_speed(policy, data, paths=[p], **common)[p]
            row["one_process_samples_per_s"] = near["samples_per_s"]
            row["ratio_to_one_process"] = row["samples_per_s"] / near["samples_per_s"]
            results["ddp"][p] = row
    if args.memory:
        paths = [p for p in args.paths if not p.startswith("compile")]
        results["memory"] = step_memory(policy, data, paths=paths, batch_size=args.batch_size)
    if args.profile:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        profile_tables(policy, data, batch_size=args.batch_size, out=Path(args.out))
    return finish(
        "policy_speed",
        args,
        argv,
        results,
        table=format_table(results),
        started=t0,
        plot=plot,
    )


if __name__ == "__main__":
    main()
