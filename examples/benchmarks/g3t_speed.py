"""G3T speed: forward and forward+backward time, peak memory and achieved matmul rate.

Shapes are the paper's token counts: N = 256 VGGT patch tokens (224 px, patch 14, 2048-d),
V = 2 views of M = 256 packed latent tokens (64-d), model width C in {512, 1024}, batch
B in {1, 8}, float32 and bfloat16 autocast, the default (paper) G3T with 8 heads.

Matmul rate: a square ``--matmul-size`` matmul, best of 3, in float32 and bfloat16, sampled
before every configuration and at the end of the same run; the best sample is the machine's
rate (all samples go to the JSON, so the contention during the run is visible), and
``fraction_of_nearby_matmul`` divides by the better of the two samples taken just before and
after the configuration instead, which follows slow changes of the machine's load. The achieved
fractions use an analytic FLOP count: matmuls only (elementwise work, norms and softmax are not
counted); backward is twice the forward except the input projections, whose inputs need no
gradient. The count equals ``torch.utils.flop_counter`` on the reference attention path (tested).

Timing: ``forward`` is inference (``torch.no_grad``), ``forward_backward`` one training step
without the optimiser (forward, a mean-square loss, ``backward``). After two warm-up runs, at
least ``--repeats`` runs and ``--min-time`` seconds per mode; median and best are reported and
the fraction uses the best run, like the matmul rate.

Peak memory: after the timing, every step runs once more in one ``torch.profiler`` session with
``profile_memory=True``; a step's peak is the maximum of the running sum of the CPU allocator's
allocation (+) and free (-) events inside its ``record_function`` range. It counts the tensors
the step allocates (activations kept for backward, temporaries, gradients, autocast weight
copies), not the parameters and inputs that exist before it, and not allocator caching. On a
GPU (``--device cuda``) the same quantity is the CUDA allocator's peak minus its level before
the step.

The op breakdown profiles one forward of the largest configuration with ``torch.profiler``.

Run: ``python -m examples.benchmarks.g3t_speed [--quick] [--out DIR] [--threads T]
[--device cpu]``.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile, record_function

from examples.harness import finish, matmul_gflops, parser, start, synchronize
from examples.tables import markdown_table
from g3t import G3T

DTYPES = ("float32", "bfloat16")
MODES = ("forward", "forward_backward")


def g3t_flops(
    *,
    batch: int,
    num_vggt: int,
    num_latent: int,
    num_views: int,
    vggt_dim: int,
    latent_dim: int,
    dim: int,
    gate_hidden: int | None = None,
) -> dict[str, dict[str, float]]:
    """Analytic matmul FLOPs of the default G3T (no norms, FFN or embeddings), per part.

    A ``[a, k] @ [k, b]`` product counts ``2 a k b``. An attention stage over ``T`` tokens costs
    ``8 B T C^2`` (Q, K, V, output projections) plus ``4 B T^2 C`` (scores and weighted sum).

    Returns:
        ``{"forward": {part: flops}, "backward": {part: flops}}``.
    """
    b, n, m, v, c = batch, num_vggt, num_latent, num_views, dim
    h = dim if gate_hidden is None else gate_hidden
    t1, t2 = n + v * m, n + m
    k = 1 if v == 2 else v
    fwd = {
        "input_projections": 2 * b * n * vggt_dim * c + 2 * b * v * m * latent_dim * c,
        "alignment_linear": 8 * b * t1 * c * c,
        "alignment_attention": 4 * b * t1 * t1 * c,
        "gate_mlp": 2 * b * m * (v * c) * h + 2 * b * m * h * k,
        "gate_mix": 2 * b * m * v * c,
        "refinement_linear": 8 * b * t2 * c * c,
        "refinement_attention": 4 * b * t2 * t2 * c,
    }
    # backward: grads w.r.t. inputs and weights (2x), but the input projections only need
    # their weight grads (1x): VGGT tokens and latents are data.
    bwd = {part: (1 if part == "input_projections" else 2) * f for part, f in fwd.items()}
    return {"forward": fwd, "backward": bwd}


def _timed(fn: Callable[[], object], device: str) -> float:
    synchronize(device)
    t0 = time.perf_counter()
    fn()
    synchronize(device)
    return time.perf_counter() - t0


def time_step(
    step: Callable[[], object], *, repeats: int, min_time: float, device: str = "cpu"
) -> list[float]:
    """Wall-clock seconds of ``step``: at least ``repeats`` runs and ``min_time`` s (max 50)."""
    times: list[float] = []
    while len(times) < repeats or (sum(times) < min_time and len(times) < 50):
        times.append(_timed(step, device))
    return times


def peak_step_memory(steps: dict[str, Callable[[], object]], device: str = "cpu") -> dict[str, int]:
    """Peak bytes the allocator holds for each step's own tensors (see the module doc).

    On CPU one profiler session runs every step once inside its own ``record_function`` range;
    the allocation (+) and free (-) events inside a range are summed in time order.
    """
    if torch.device(device).type == "cuda":
        peaks = {}
        for name, step in steps.items():
            synchronize(device)
            torch.cuda.reset_peak_memory_stats(device)
            base = torch.cuda.memory_allocated(device)
            step()
            synchronize(device)
            peaks[name] = torch.cuda.max_memory_allocated(device) - base
        return peaks
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        for name, step in steps.items():
            with record_function(f"step:{name}"):
                step()  # returns inside the range, so the step frees what it allocates there
    events = prof.profiler.kineto_results.events()
    spans = {
        e.name()[len("step:") :]: (e.start_ns(), e.end_ns())
        for e in events
        if e.name().startswith("step:")
    }
    memory = sorted((e.start_ns(), e.nbytes()) for e in events if e.name() == "[memory]")
    peaks = {}
    for name, (begin, end) in spans.items():
        live = peak = 0
        for t, nbytes in memory:
            if begin <= t <= end:
                live += nbytes
                peak = max(peak, live)
        peaks[name] = peak
    return peaks


def op_breakdown(step: Callable[[], object], top: int = 8, device: str = "cpu") -> list[dict]:
    """The ``top`` ops by self time (CPU, or the GPU's on CUDA) of one ``step``, with shares."""
    cuda = torch.device(device).type == "cuda"
    activities = [ProfilerActivity.CPU, *([ProfilerActivity.CUDA] if cuda else [])]
    with profile(activities=activities) as prof:
        step()
        synchronize(device)
    attr = "self_device_time_total" if cuda else "self_cpu_time_total"
    rows = sorted(prof.key_averages(), key=lambda e: getattr(e, attr), reverse=True)
    total = sum(getattr(e, attr) for e in rows)
    return [
        {
            "op": e.key,
            "calls": e.count,
            "self_ms": getattr(e, attr) / 1e3,
            "share": getattr(e, attr) / total,
        }
        for e in rows[:top]
    ]


def _steps(model: G3T, vggt: torch.Tensor, views: torch.Tensor, dtype: str):
    autocast = dict(device_type=vggt.device.type, dtype=torch.bfloat16, enabled=dtype == "bfloat16")

    @torch.no_grad()
    def forward():
        with torch.autocast(**autocast):
            return model(vggt, views).tokens

    def forward_backward():
        with torch.autocast(**autocast):
            tokens = model(vggt, views).tokens
        tokens.float().square().mean().backward()
        model.zero_grad(set_to_none=True)  # the step frees what it allocated

    return {"forward": forward, "forward_backward": forward_backward}


def setup(
    *, dim: int, batch: int, shapes: dict, device: str = "cpu"
) -> tuple[G3T, torch.Tensor, torch.Tensor]:
    """The default G3T at width ``dim`` and random inputs of batch ``batch``."""
    torch.manual_seed(0)
    model = G3T(shapes["vggt_dim"], shapes["latent_dim"], dim, num_heads=shapes["num_heads"])
    vggt = torch.randn(batch, shapes["N"], shapes["vggt_dim"])
    views = torch.randn(batch, shapes["V"], shapes["M"], shapes["latent_dim"])
    return model.to(device), vggt.to(device), views.to(device)


def bench(
    *,
    dim: int,
    batch: int,
    dtype: str,
    shapes: dict,
    repeats: int,
    min_time: float,
    device: str = "cpu",
) -> tuple[list[dict], dict[str, Callable[[], object]]]:
    """Time both modes of one configuration; returns the rows and the steps (for memory)."""
    model, vggt, views = setup(dim=dim, batch=batch, shapes=shapes, device=device)
    flops = g3t_flops(
        batch=batch,
        num_vggt=shapes["N"],
        num_latent=shapes["M"],
        num_views=shapes["V"],
        vggt_dim=shapes["vggt_dim"],
        latent_dim=shapes["latent_dim"],
        dim=dim,
    )
    fwd = sum(flops["forward"].values())
    counts = {"forward": fwd, "forward_backward": fwd + sum(flops["backward"].values())}
    rows, steps = [], _steps(model, vggt, views, dtype)
    for mode, step in steps.items():
        step()  # warm-up (oneDNN primitive creation, allocator)
        step()
        times = time_step(step, repeats=repeats, min_time=min_time, device=device)
        best, median = min(times), statistics.median(times)
        rows.append(
            {
                "dim": dim,
                "batch": batch,
                "dtype": dtype,
                "mode": mode,
                "gflop": counts[mode] / 1e9,
                "time_ms_median": 1e3 * median,
                "time_ms_best": 1e3 * best,
                "gflops_best": counts[mode] / best / 1e9,
                "repeats": len(times),
                "parameters": sum(p.numel() for p in model.parameters()),
            }
        )
    return rows, steps


def _key(row: dict) -> str:
    return f"{row['dim']}/{row['batch']}/{row['dtype']}/{row['mode']}"


def format_table(result: dict) -> str:
    header = ["C", "B", "dtype", "mode", "GFLOP", "median ms", "best ms", "GFLOP/s (best)"]
    header += ["of matmul rate", "of nearby matmul", "peak MB"]
    rows = [
        [
            r["dim"], r["batch"], r["dtype"], r["mode"], f"{r['gflop']:.1f}",
            f"{r['time_ms_median']:.1f}", f"{r['time_ms_best']:.1f}", f"{r['gflops_best']:.0f}",
            f"{100 * r['fraction_of_matmul']:.0f}%", f"{100 * r['fraction_of_nearby_matmul']:.0f}%",
            f"{r['peak_memory_mb']:.1f}",
        ]
        for r in result["rows"]
    ]  # fmt: skip
    return markdown_table(header, rows)


def plot(doc: dict, path: Path) -> None:
    from matplotlib.figure import Figure

    result = doc["results"]
    rows = result["rows"]
    configs = sorted({(r["dim"], r["batch"]) for r in rows})
    labels = [f"C={c}\nB={b}" for c, b in configs]
    series = [(d, m) for d in DTYPES for m in MODES]
    fig = Figure(figsize=(11, 4), layout="constrained")
    ax_t, ax_f = fig.subplots(1, 2)
    width = 0.8 / len(series)
    for i, (dtype, mode) in enumerate(series):
        pick = {
            (r["dim"], r["batch"]): r for r in rows if r["dtype"] == dtype and r["mode"] == mode
        }
        xs = [j + (i - (len(series) - 1) / 2) * width for j in range(len(configs))]
        name = f"{dtype} {mode.replace('_', '+')}"
        ax_t.bar(xs, [pick[c]["time_ms_median"] for c in configs], width, label=name)
        ax_f.bar(xs, [100 * pick[c]["fraction_of_matmul"] for c in configs], width, label=name)
    for ax in (ax_t, ax_f):
        ax.set_xticks(range(len(configs)), labels)
    ax_t.set_yscale("log")
    ax_t.set_ylabel("median time (ms)")
    ax_f.set_ylabel("% of measured matmul rate (best run)")
    ax_f.axhline(50, color="gray", lw=0.8, ls="--")
    handles, names = ax_f.get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=len(series), fontsize=8)
    mm = result["matmul"]
    env = doc["environment"]
    fig.suptitle(
        f"G3T on {env['device']} ({env['threads']} thread(s)); matmul "
        f"{mm['float32_gflops']:.0f} GFLOP/s fp32, {mm['bfloat16_gflops']:.0f} GFLOP/s bf16"
    )
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; returns the document written to ``<out>/results.json``."""
    ap = parser("g3t_speed", __doc__.split("\n")[0], batch_size=[1, 8], device=True)
    ap.add_argument("--dims", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--repeats", type=int, default=5, help="minimum timed runs per mode")
    ap.add_argument("--min-time", type=float, default=2.0, help="minimum seconds timed per mode")
    ap.add_argument("--matmul-size", type=int, default=2048)
    args = ap.parse_args(argv)
    shapes = dict(N=256, V=2, M=256, vggt_dim=2048, latent_dim=64, num_heads=8)
    if args.quick:
        shapes = dict(N=16, V=2, M=16, vggt_dim=64, latent_dim=16, num_heads=4)
        args.dims, args.batch_size, args.repeats, args.matmul_size = [32], [1, 2], 1, 256
        args.min_time = 0.0
    t0 = start(args)
    device = args.device

    samples: dict[str, list[float]] = {name: [] for name in DTYPES}

    def sample_matmul() -> None:  # before every configuration and at the end
        for name in DTYPES:
            rate = matmul_gflops(size=args.matmul_size, dtype=getattr(torch, name), device=device)
            samples[name].append(rate)

    result = {
        "note": "wall-clock times; other processes share the machine, so they are noisy",
        "load_average": {"start": list(os.getloadavg())},
        "shapes": shapes,
        "matmul": {"size": args.matmul_size},
        "memory_method": (
            "torch.profiler profile_memory: peak of the running sum of CPU allocator events "
            "during one step (tensors the step allocates; parameters and inputs excluded)"
            if torch.device(device).type == "cpu"
            else "torch.cuda.max_memory_allocated during one step minus the level before it"
        ),
        "rows": [],
    }
    steps = {}
    for dim in args.dims:
        for batch in args.batch_size:
            for dtype in DTYPES:
                sample_matmul()
                rows, config_steps = bench(
                    dim=dim,
                    batch=batch,
                    dtype=dtype,
                    shapes=shapes,
                    repeats=args.repeats,
                    min_time=args.min_time,
                    device=device,
                )
                for row in rows:  # the matmul samples just before and after this config
                    row["_sample"] = len(samples["float32"]) - 1
                result["rows"] += rows
                steps.update({_key(r): config_steps[r["mode"]] for r in rows})
    sample_matmul()
    result["load_average"]["end"] = list(os.getloadavg())
    # the machine's rate: the best matmul seen in the run (the samples show the contention)
    rates = {name: max(samples[name]) for name in DTYPES}
    result["matmul"].update(
        {f"{name}_gflops": rates[name] for name in DTYPES}, samples_gflops=samples
    )
    for row in result["rows"]:
        i, rate = row.pop("_sample"), row["gflops_best"]
        nearby = max(samples[row["dtype"]][i : i + 2])
        row["fraction_of_matmul"] = rate / rates[row["dtype"]]
        row["fraction_of_nearby_matmul"] = rate / nearby
    peaks = peak_step_memory(steps, device)
    for row in result["rows"]:
        row["peak_memory_mb"] = peaks[_key(row)] / 2**20
    largest = f"{max(args.dims)}/{max(args.batch_size)}"
    result["profile"] = {
        "dim": max(args.dims),
        "batch": max(args.batch_size),
        "mode": "forward",
        **{
            dtype: op_breakdown(steps[f"{largest}/{dtype}/forward"], device=device)
            for dtype in DTYPES
        },
    }
    print(
        f"matmul {args.matmul_size}^3: {rates['float32']:.0f} GFLOP/s fp32, "
        f"{rates['bfloat16']:.0f} GFLOP/s bf16 ({device}, {torch.get_num_threads()} thread(s))"
    )
    prof = result["profile"]
    for dtype in DTYPES:
        ops = ", ".join(f"{r['op']} {100 * r['share']:.0f}%" for r in prof[dtype][:5])
        print(f"forward C={prof['dim']} B={prof['batch']} {dtype}: {ops}")
    table = format_table(result) + "\n"
    return finish(
        "g3t_speed",
        args,
        argv,
        result,
        table=table,
        started=t0,
        plot=plot,
        matmul_size=args.matmul_size,
    )


if __name__ == "__main__":
    main()
