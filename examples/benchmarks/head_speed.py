"""``AMLHead`` against a GR00T-style reference head of the same size, in one run.

The reference is :class:`~examples.benchmarks.reference_head.ReferenceHead` (future tokens,
the context re-projected in every block at every step, cross-attention in every block,
velocity prediction) at GR00T-style action-head sizes: 8 blocks, 8 heads, 512 wide, context
64 x 512, 7-D actions, chunk 16, an 8-D state, 4 Euler steps. ``AMLHead`` gets the same depth
and heads and the width (a multiple of the heads) whose parameter count is closest to the
reference's. Both run in float32 with the same inputs.

Measured, each the fastest of ``--repeats`` runs with the heads taking turns (so a burst of
other work on the machine hits both): ``predict_action`` at each ``--batch-size`` and the
training step (forward, backward) at the largest; the matmul FLOPs of each call
(``torch.utils.flop_counter``); ``AMLHead``'s batch-1 chunk split into the context (its
keys/values), the time modulations, each denoising step and the rest (overhead); and the
sampling loop against four bare network passes on the same context; and the rate of one
linear layer of ``AMLHead``'s MLP shape, its weights cold, at the token counts of one sample
(1, 17 for ``AMLHead``, 49 for the reference, 64 for the context). With ``--compile``, both
networks are also compiled (inductor with ``freezing``: weights as constants, for inference)
and ``predict_action`` at batch 1 is timed again.

The environment records the CPU model, its vector/matrix features and the measured fp32 and
bf16 matmul rates: the ratios hold for that kind of CPU only.

Run: ``python -m examples.benchmarks.head_speed [--quick] [--out DIR] [--threads 2]
[--compile]``.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import torch

from aml import AMLHead
from aml.sampling import time_grid
from examples.benchmarks.aml_head import _flops
from examples.benchmarks.reference_head import ReferenceHead
from examples.harness import finish, parser, start
from examples.tables import markdown_table

#: the GR00T-style setting (the reference head's sizes; the shared problem sizes)
REFERENCE = {"hidden_dim": 512, "depth": 8, "num_heads": 8, "num_future_tokens": 32}
PROBLEM = {"action_dim": 7, "horizon": 16, "state_dim": 8, "context_len": 64, "context_dim": 512}
QUICK_REFERENCE = {"hidden_dim": 64, "depth": 2, "num_heads": 2, "num_future_tokens": 4}
QUICK_PROBLEM = {"action_dim": 3, "horizon": 4, "state_dim": 2, "context_len": 8, "context_dim": 32}
#: the issue's bar: each measured call at least this many times faster than the reference
TARGET_SPEEDUP = 3.0
#: the sampling loop's bound against four bare network passes
TARGET_LOOP = 1.2


def equal_width(parameters: int, *, depth: int, num_heads: int, **problem) -> int:
    """The ``AMLHead`` width (a multiple of ``num_heads``) with the parameter count closest to
    ``parameters`` (heads built on the meta device: no memory, no time)."""
    best, best_gap = num_heads, None
    for width in range(num_heads, 8192 + 1, num_heads):
        with torch.device("meta"):
            n = _aml(width, depth=depth, num_heads=num_heads, **problem).num_parameters()
        gap = abs(n - parameters)
        if best_gap is not None and gap > best_gap:
            break  # the count grows with the width: past the closest
        best, best_gap = width, gap
    return best


def _aml(width: int, *, depth: int, num_heads: int, **problem) -> AMLHead:
    return AMLHead(
        problem["action_dim"], problem["horizon"], problem["context_dim"],
        state_dim=problem["state_dim"], hidden_dim=width, depth=depth, num_heads=num_heads,
    )  # fmt: skip


def build_heads(reference: dict, problem: dict, seed: int = 0) -> dict[str, torch.nn.Module]:
    """The reference and ``AMLHead`` at equal parameters, moved off their zero-initialised
    start (AdaLN-Zero's exact-zero outputs would make some kernels trivially fast)."""
    torch.manual_seed(seed)
    ref = ReferenceHead(
        problem["action_dim"], problem["horizon"], problem["context_dim"],
        state_dim=problem["state_dim"], **reference,
    )  # fmt: skip
    depth, heads = reference["depth"], reference["num_heads"]
    width = equal_width(ref.num_parameters(), depth=depth, num_heads=heads, **problem)
    aml = _aml(width, depth=depth, num_heads=heads, **problem)
    with torch.no_grad():
        for p in [*ref.parameters(), *aml.parameters()]:
            p.add_(0.02 * torch.randn_like(p))
    return {"reference": ref.eval(), "aml": aml.eval()}


def take_turns(fns: dict, repeats: int) -> dict[str, float]:
    """Fastest ms of each of ``fns`` over ``repeats`` rounds, the functions taking turns
    (each round starts with the next one), after one warm-up call each."""
    for fn in fns.values():
        fn()
    names = list(fns)
    best = dict.fromkeys(names, float("inf"))
    for r in range(repeats):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            t0 = time.perf_counter()
            fns[name]()
            best[name] = min(best[name], 1e3 * (time.perf_counter() - t0))
    return best


def _inputs(problem: dict, b: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    h, d = problem["horizon"], problem["action_dim"]
    return {
        "context": torch.randn(b, problem["context_len"], problem["context_dim"], generator=g),
        "state": torch.randn(b, problem["state_dim"], generator=g),
        "noise": torch.randn(b, h, d, generator=g),
        "actions": torch.rand(b, h, d, generator=g) * 2 - 1,
    }


def _predictors(heads: dict, x: dict) -> dict:
    def predict(head):
        return head.predict_action(x["context"], state=x["state"], noise=x["noise"])

    return {name: (lambda head=head: predict(head)) for name, head in heads.items()}


def _row(call: str, b: int, ms: dict, flops: dict) -> dict:
    return {
        "call": call, "batch_size": b, "reference_ms": ms["reference"], "aml_ms": ms["aml"],
        "speedup": ms["reference"] / ms["aml"], "reference_flops": flops["reference"],
        "aml_flops": flops["aml"],
    }  # fmt: skip


def predict_rows(heads: dict, problem: dict, batch_sizes: list[int], repeats: int) -> list[dict]:
    rows = []
    for b in batch_sizes:
        fns = _predictors(heads, _inputs(problem, b, seed=b))
        for fn in fns.values():
            fn()  # what a call costs once the per-grid work is done (AMLHead's modulations)
        flops = {name: _flops(fn) for name, fn in fns.items()}
        rows.append(_row("predict_action", b, take_turns(fns, repeats), flops))
    return rows


def train_row(heads: dict, problem: dict, b: int, repeats: int) -> dict:
    x = _inputs(problem, b, seed=0)

    def step(head) -> None:
        head.zero_grad(set_to_none=True)
        out = head(x["context"], x["actions"], state=x["state"], generator=torch.Generator())
        (out if isinstance(out, torch.Tensor) else out.loss).backward()

    fns = {name: (lambda head=head: step(head)) for name, head in heads.items()}
    for head in heads.values():
        head.train()
    try:
        flops = {name: _flops(fn) for name, fn in fns.items()}
        return _row("train_step", b, take_turns(fns, repeats), flops)
    finally:
        for head in heads.values():
            head.eval()


@torch.no_grad()
def split(heads: dict, problem: dict, repeats: int) -> dict:
    """``AMLHead``'s batch-1 chunk in stages, and both samplers against bare network passes."""
    aml, ref = heads["aml"], heads["reference"]
    x = _inputs(problem, 1, seed=1)
    ctx, state, noise = x["context"], x["state"], x["noise"]
    steps = aml.num_inference_steps
    times = time_grid(steps)[:-1]
    model = aml.model
    cache = model.encode_context(ctx)
    every = aml.step_modulations(steps, "cpu")
    fns = {
        "predict": lambda: aml.predict_action(ctx, state=state, noise=noise),
        "context": lambda: model.encode_context(ctx),
        # as predict_action gets them (computed once per grid), and computed afresh
        "modulation": lambda: aml.step_modulations(steps, "cpu"),
        "modulation_uncached": lambda: model.modulate(times),
        "bare_forward": lambda: model(noise, times[:1], cache=cache, state=state),
        "reference_predict": lambda: ref.predict_action(ctx, state=state, noise=noise),
        "reference_forward": lambda: ref.velocity(noise, times[:1], ctx, state),
    }
    for k in range(steps):
        mod = every.select(k, k + 1)
        fns[f"step_{k}"] = lambda t=times[k : k + 1], mod=mod: model(
            noise, t, cache=cache, state=state, modulation=mod
        )
    ms = take_turns(fns, repeats)
    step_ms = [ms[f"step_{k}"] for k in range(steps)]
    staged = ms["context"] + ms["modulation"] + sum(step_ms)
    return {
        "predict_ms": ms["predict"], "context_ms": ms["context"],
        "modulation_ms": ms["modulation"], "modulation_uncached_ms": ms["modulation_uncached"],
        "step_ms": step_ms,
        "overhead_ms": ms["predict"] - staged, "bare_forward_ms": ms["bare_forward"],
        "loop_over_bare": ms["predict"] / (steps * ms["bare_forward"]),
        "reference_predict_ms": ms["reference_predict"],
        "reference_forward_ms": ms["reference_forward"],
        "reference_loop_over_bare": ms["reference_predict"] / (steps * ms["reference_forward"]),
    }  # fmt: skip


@torch.no_grad()
def compiled_row(heads: dict, problem: dict, repeats: int) -> dict:
    """Both networks compiled (inductor, ``freezing``), ``predict_action`` at batch 1; each
    chunk checked against the eager one."""
    x = _inputs(problem, 1, seed=1)
    eager = {name: fn() for name, fn in _predictors(heads, x).items()}
    compiled = {name: copy.deepcopy(head) for name, head in heads.items()}
    options = {"freezing": True}
    compiled["aml"].model.compile(options=options)
    ref = compiled["reference"]
    ref.velocity = torch.compile(ref.velocity, options=options)
    fns = _predictors(compiled, x)
    first, diff = {}, {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        out = fn()
        first[name] = time.perf_counter() - t0
        diff[name] = (out - eager[name]).abs().max().item()
    row = _row("predict_action_compiled", 1, take_turns(fns, repeats), dict.fromkeys(fns))
    return row | {"first_call_s": first, "max_abs_diff_vs_eager": diff}


def gemm_rates(width: int, rows: list[int], repeats: int, *, weights: int = 32) -> list[dict]:
    """The float32 rate of one linear layer of ``AMLHead``'s MLP shape (``width -> 4 width``)
    at each row count, its weights cold: ``weights`` distinct matrices in turn (more bytes than
    a CPU cache holds at the benchmark's width), as a network's layers meet them. The row
    counts are the tokens of one sample: 17 for ``AMLHead``, 49 for the reference, 64 for the
    context."""
    g = torch.Generator().manual_seed(0)
    mats = [torch.randn(4 * width, width, generator=g) for _ in range(weights)]
    bias = torch.zeros(4 * width)
    out = []
    for m in rows:
        x = torch.randn(m, width, generator=g)

        def run(x=x) -> None:
            for w in mats:
                torch.nn.functional.linear(x, w, bias)

        ms = take_turns({"gemm": run}, repeats)["gemm"] / weights
        flops = 2 * m * width * 4 * width
        out.append({"rows": m, "ms": ms, "gflops": flops / ms / 1e6})
    return out


def goal(rows: list[dict], staged: dict) -> dict:
    eager = {f"{r['call']}_b{r['batch_size']}": r["speedup"] for r in rows}
    return {
        "target_speedup": TARGET_SPEEDUP, "speedups": eager,
        "speedups_met": {k: v >= TARGET_SPEEDUP for k, v in eager.items()},
        "target_loop_over_bare": TARGET_LOOP, "loop_over_bare": staged["loop_over_bare"],
        "loop_met": staged["loop_over_bare"] <= TARGET_LOOP,
        "met": all(v >= TARGET_SPEEDUP for v in eager.values())
        and staged["loop_over_bare"] <= TARGET_LOOP,
    }  # fmt: skip


def format_table(results: dict) -> str:
    heads = results["heads"]
    lines = []
    cells = []
    for r in results["rows"]:
        gf = (
            [f"{r['reference_flops'] / 1e9:.2f}", f"{r['aml_flops'] / 1e9:.2f}"]
            if r["aml_flops"] is not None
            else ["", ""]
        )
        cells.append([
            r["call"], str(r["batch_size"]), f"{r['reference_ms']:.1f}", f"{r['aml_ms']:.1f}",
            f"{r['speedup']:.2f}x", *gf,
        ])  # fmt: skip
    header = ["call", "batch", "reference ms", "AMLHead ms", "speed-up", "ref GFLOP"]
    lines.append(markdown_table([*header, "AML GFLOP"], cells))
    ref, aml = heads["reference"], heads["aml"]
    lines.append(
        f"\nreference {ref['parameters'] / 1e6:.2f} M parameters ({ref['config']}), AMLHead "
        f"{aml['parameters'] / 1e6:.2f} M (width {aml['config']['hidden_dim']}); float32"
    )
    for r in results["rows"]:
        if "first_call_s" in r:
            first, diff = r["first_call_s"], r["max_abs_diff_vs_eager"]
            lines.append(
                f"\ncompiled: first call (compilation) reference {first['reference']:.0f} s, "
                f"AMLHead {first['aml']:.0f} s; largest difference from eager reference "
                f"{diff['reference']:.1e}, AMLHead {diff['aml']:.1e}"
            )
    s = results["split"]
    stages = [
        ["context (keys/values)", s["context_ms"]],
        ["time modulations (once per grid, then reused)", s["modulation_ms"]],
        *[[f"denoising step {k + 1}", v] for k, v in enumerate(s["step_ms"])],
        ["overhead", s["overhead_ms"]], ["whole chunk", s["predict_ms"]],
    ]  # fmt: skip
    lines.append(
        f"\nAMLHead, one chunk at batch 1 (its time modulations computed afresh: "
        f"{s['modulation_uncached_ms']:.1f} ms):\n"
    )
    lines.append(
        markdown_table(
            ["stage", "ms", "share"],
            [[n, f"{v:.1f}", f"{100 * v / s['predict_ms']:.0f}%"] for n, v in stages],
        )
    )
    lines.append(f"\none linear layer {width_line(results)} with cold weights, float32:\n")
    lines.append(
        markdown_table(
            ["rows (tokens)", "ms", "GFLOP/s"],
            [[str(r["rows"]), f"{r['ms']:.2f}", f"{r['gflops']:.1f}"] for r in results["gemm"]],
        )
    )
    g = results["goal"]
    lines.append(
        f"\nsampling loop / {len(s['step_ms'])} bare passes: AMLHead {s['loop_over_bare']:.2f} "
        f"(target <= {TARGET_LOOP}), reference {s['reference_loop_over_bare']:.2f}; "
        f"goal (each speed-up >= {TARGET_SPEEDUP}x and the loop bound): "
        f"{'met' if g['met'] else 'not met'}"
    )
    return "\n".join(lines) + "\n"


def width_line(results: dict) -> str:
    c = results["heads"]["aml"]["config"]["hidden_dim"]
    return f"{c} -> {4 * c}"


def plot(doc: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    rows = doc["results"]["rows"]
    fig, ax = plt.subplots(figsize=(6, 3))
    labels = [f"{r['call'].replace('_', ' ')}\nB={r['batch_size']}" for r in rows]
    ax.bar(range(len(rows)), [r["speedup"] for r in rows], color="C0")
    ax.axhline(TARGET_SPEEDUP, color="C3", ls="--", lw=1, label=f"target {TARGET_SPEEDUP:g}x")
    ax.set_xticks(range(len(rows)), labels, fontsize=7)
    ax.set_ylabel("reference ms / AMLHead ms")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; returns the document written to ``<out>/results.json``."""
    ap = parser("head_speed", __doc__.split("\n")[0], batch_size=[1, 32], threads=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--compile", action="store_true", help="also time both heads compiled")
    args = ap.parse_args(argv)
    reference, problem = (QUICK_REFERENCE, QUICK_PROBLEM) if args.quick else (REFERENCE, PROBLEM)
    if args.quick:
        args.batch_size, args.repeats = [1, 4], 1
    t0 = start(args)
    heads = build_heads(reference, problem)
    rows = predict_rows(heads, problem, args.batch_size, args.repeats)
    rows.append(train_row(heads, problem, max(args.batch_size), args.repeats))
    staged = split(heads, problem, args.repeats)
    results = {
        "problem": problem,
        "heads": {
            "reference": {"parameters": heads["reference"].num_parameters(), "config": reference},
            "aml": {
                "parameters": heads["aml"].num_parameters(),
                "config": {k: heads["aml"].config[k] for k in ("hidden_dim", "depth", "num_heads")},
            },
        },
        "rows": rows,
        "split": staged,
        "goal": goal(rows, staged),
    }
    width = heads["aml"].config["hidden_dim"]
    tokens = [1, problem["horizon"] + 1, problem["horizon"] + 1 + reference["num_future_tokens"]]
    results["gemm"] = gemm_rates(width, [*tokens, problem["context_len"]], args.repeats)
    if args.compile:
        results["rows"].append(compiled_row(heads, problem, args.repeats))
    return finish("head_speed", args, argv, results, table=format_table(results), started=t0,
                  plot=plot)  # fmt: skip


if __name__ == "__main__":
    main()
