"""AMLHead presets: parameter counts and the cost of one action-chunk prediction.

For each preset, prints the parameter count and times ``predict_action`` (4 Euler steps) with
the context keys/values computed once per call (the head's default) against a loop that
re-projects the context at every step, in float32 and bf16 autocast. Context: ``L`` tokens of
``Cc`` channels (paper: a 2048-d VLM, 256 VGGT + 256 latent tokens fused into ``L`` semantic
tokens; here ``L = 256``).

A second table sizes the ``"groot"`` preset as public GR00T-style heads run it (context
64 x 512, 7-D actions, chunk 16, 8-D state, 4 steps): ``predict_action`` at each
``--sizing-batch`` and the training step (forward + backward) at the largest, in float32, bf16
autocast and bf16 weights (``head.to(torch.bfloat16)``), with the matmul FLOPs counted by
``torch.utils.flop_counter``, the achieved GFLOP/s as a share of the machine's matmul rate
(measured in the same run, same threads), and the 4-step loop against four bare DiT forward
passes on a precomputed context.

Run: ``python -m examples.benchmarks.aml_head [--quick] [--out DIR] [--device cpu]``.
"""

from __future__ import annotations

import copy
import statistics
import time
from pathlib import Path

import torch

from aml import PRESETS, AMLHead
from aml.sampling import euler_sample, time_grid
from examples.harness import finish, matmul_gflops, parser, start, synchronize
from examples.tables import markdown_table

DTYPES = ("float32", "bfloat16")
#: float32; bf16 autocast over float32 weights; bf16 weights (``head.to(torch.bfloat16)``)
MODES = ("float32", "bf16_autocast", "bf16_weights")
#: the float32 head after ``head.model.compile()`` (``--compile``)
COMPILED = "float32_compiled"


def _time(fn, repeats: int, device: str, *, best: bool = False) -> float:
    """Median (``best``: fastest) wall-clock seconds of ``fn`` over ``repeats`` runs after one
    warm-up; the fastest is the run least disturbed by other work on a shared machine."""
    fn()
    ts = []
    for _ in range(repeats):
        synchronize(device)
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        ts.append(time.perf_counter() - t0)
    return min(ts) if best else statistics.median(ts)


def bench(
    preset: str,
    *,
    batch_size: int,
    context_len: int,
    context_dim: int,
    repeats: int,
    device: str = "cpu",
) -> dict:
    """One preset's row: parameters, cached / uncached ms per dtype, the bf16 deviation."""
    torch.manual_seed(0)
    head = AMLHead.from_preset(
        preset, action_dim=7, horizon=16, context_dim=context_dim, state_dim=8
    ).eval()
    with torch.no_grad():  # AdaLN-Zero starts at an exact zero output; move off it
        for p in head.parameters():
            p.add_(0.02 * torch.randn_like(p))
    head.to(device)
    ctx = torch.randn(batch_size, context_len, context_dim).to(device)
    state = torch.randn(batch_size, 8).to(device)
    noise = torch.randn(batch_size, 16, 7).to(device)
    row = {"preset": preset, "parameters": head.num_parameters(), **PRESETS[preset]}

    def cached():
        return head.predict_action(ctx, state=state, noise=noise)

    @torch.no_grad()
    def uncached():
        fn = lambda x, t: head.model(x, t, context=ctx, state=state)
        return euler_sample(fn, noise, head.num_inference_steps)

    reference = cached()
    for dtype in DTYPES:
        enabled = dtype == "bfloat16"
        with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=enabled):
            row[f"cached_ms_{dtype}"] = 1e3 * _time(cached, repeats, device)
            row[f"uncached_ms_{dtype}"] = 1e3 * _time(uncached, repeats, device)
            actions = cached()
    # the bf16 chunk against the float32 one, same noise
    row["bf16_max_abs_diff"] = (actions - reference).abs().max().item()
    return row


def _flops(fn) -> int:
    """Matmul FLOPs of one call of ``fn`` (``torch.utils.flop_counter``)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def _rate(flops: int, ms: float, peak: float) -> dict:
    gflops = flops / ms / 1e6
    return {"ms": ms, "gflops": gflops, "pct_of_matmul": 100.0 * gflops / peak}


def sizing(
    preset: str,
    *,
    batch_sizes: list[int],
    context_len: int,
    context_dim: int,
    repeats: int,
    device: str = "cpu",
    compile: bool = False,
) -> dict:
    """``predict_action`` per batch size and mode, the training step at the largest batch.

    ``compile`` adds the float32 head with its DiT compiled (``head.model.compile()``); its
    first call per batch size, compilation included, is reported as ``first_call_s``.
    """
    torch.manual_seed(0)
    base = AMLHead.from_preset(
        preset, action_dim=7, horizon=16, context_dim=context_dim, state_dim=8
    )
    with torch.no_grad():  # AdaLN-Zero starts at an exact zero output; move off it
        for p in base.parameters():
            p.add_(0.02 * torch.randn_like(p))
    base.to(device)
    kind = torch.device(device).type
    peak = {
        name: matmul_gflops(size=1024, dtype=getattr(torch, name), device=device) for name in DTYPES
    }
    doc = {"preset": preset, "parameters": base.num_parameters(), **PRESETS[preset]}
    doc |= {"context_len": context_len, "context_dim": context_dim, "matmul_gflops": peak}
    doc["repeats"] = repeats
    bf16 = copy.deepcopy(base).to(torch.bfloat16)
    heads = {"float32": base, "bf16_autocast": base, "bf16_weights": bf16}
    if compile:
        heads[COMPILED] = copy.deepcopy(base)
        heads[COMPILED].model.compile()
    cases = []
    for b in batch_sizes:
        g = torch.Generator().manual_seed(b)
        ctx = torch.randn(b, context_len, context_dim, generator=g).to(device)
        state = torch.randn(b, 8, generator=g).to(device)
        noise = torch.randn(b, 16, 7, generator=g).to(device)
        reference, reference_flops = None, 0
        for mode, head in heads.items():
            cast = torch.bfloat16 if mode == "bf16_weights" else torch.float32
            c, q = ctx.to(cast), state.to(cast)
            autocast = torch.autocast(kind, dtype=torch.bfloat16, enabled=mode == "bf16_autocast")
            peak_mode = peak["bfloat16" if mode.startswith("bf16") else "float32"]

            def predict(head=head, c=c, q=q, noise=noise):
                return head.predict_action(c, state=q, noise=noise)

            with autocast, torch.no_grad():
                cache = head.model.encode_context(c)
                t = torch.full((b,), 0.5, device=device)
                x = noise.to(cast)

                def bare(head=head, x=x, t=t, cache=cache, q=q):
                    return head.model(x, t, cache=cache, state=q)

                first = time.perf_counter()
                predict()
                first = time.perf_counter() - first
                # the compiled head runs the float32 maths: count them once, uncompiled
                flops = reference_flops if mode == COMPILED else _flops(predict)
                predict_ms = 1e3 * _time(predict, repeats, device, best=True)
                bare_ms = 1e3 * _time(bare, repeats, device, best=True)
                actions = predict()
            if reference is None:
                reference, reference_flops = actions, flops  # float32, the first mode
            case = {"batch_size": b, "mode": mode, "flops": flops, "first_call_s": first}
            case |= _rate(flops, predict_ms, peak_mode)
            case["bare_forward_ms"] = bare_ms
            case["loop_over_4_bare"] = predict_ms / (len(time_grid(4)) - 1) / bare_ms
            case["max_abs_diff_vs_float32"] = (actions - reference).abs().max().item()
            cases.append(case)
    doc["predict"] = cases
    b = max(batch_sizes)
    g = torch.Generator().manual_seed(0)
    ctx = torch.randn(b, context_len, context_dim, generator=g).to(device)
    state = torch.randn(b, 8, generator=g).to(device)
    actions = (torch.rand(b, 16, 7, generator=g) * 2 - 1).to(device)
    train = []
    for mode in MODES:
        head = (bf16 if mode == "bf16_weights" else base).train()
        cast = torch.bfloat16 if mode == "bf16_weights" else torch.float32
        c, q = ctx.to(cast), state.to(cast)
        peak_mode = peak["bfloat16" if mode.startswith("bf16") else "float32"]

        def step(head=head, c=c, q=q, mode=mode):
            head.zero_grad(set_to_none=True)
            with torch.autocast(kind, dtype=torch.bfloat16, enabled=mode == "bf16_autocast"):
                loss = head(c, actions, state=q, generator=torch.Generator().manual_seed(0)).loss
            loss.backward()
            return loss

        flops = _flops(step)
        ms = 1e3 * _time(step, repeats, device, best=True)
        train.append({"batch_size": b, "mode": mode, "flops": flops, **_rate(flops, ms, peak_mode)})
        head.eval()
    doc["train"] = train
    return doc


def format_sizing(doc: dict) -> str:
    lines = [
        f"\n{doc['preset']} preset: {doc['parameters'] / 1e6:.1f} M parameters, context "
        f"{doc['context_len']} x {doc['context_dim']}; machine matmul "
        f"{doc['matmul_gflops']['float32']:.0f} GFLOP/s fp32, "
        f"{doc['matmul_gflops']['bfloat16']:.0f} GFLOP/s bf16 (1024^3, best of 3); "
        f"times: best of {doc['repeats']}\n",
        "| call | batch | mode | ms | GFLOP | GFLOP/s | % of matmul | loop / 4 bare forwards "
        "| max abs diff vs fp32 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["predict"]:
        lines.append(
            f"| predict_action | {r['batch_size']} | {r['mode']} | {r['ms']:.1f} | "
            f"{r['flops'] / 1e9:.2f} | {r['gflops']:.0f} | {r['pct_of_matmul']:.0f}% | "
            f"{r['loop_over_4_bare']:.2f} | {r['max_abs_diff_vs_float32']:.1e} |"
        )
    for r in doc["train"]:
        lines.append(
            f"| train step | {r['batch_size']} | {r['mode']} | {r['ms']:.1f} | "
            f"{r['flops'] / 1e9:.2f} | {r['gflops']:.0f} | {r['pct_of_matmul']:.0f}% | | |"
        )
    first = [f"B={r['batch_size']} {r['first_call_s']:.0f} s" for r in doc["predict"]]
    first = [f for f, r in zip(first, doc["predict"]) if r["mode"] == COMPILED]
    if first:
        lines.append(f"\n{COMPILED}: first call, compilation included: {', '.join(first)}")
    return "\n".join(lines) + "\n"


def format_table(rows: list[dict]) -> str:
    header = ["preset", "parameters", "fp32 cached ms", "fp32 uncached ms", "bf16 cached ms"]
    cells = [
        [
            r["preset"], f"{r['parameters'] / 1e6:.1f} M", f"{r['cached_ms_float32']:.1f}",
            f"{r['uncached_ms_float32']:.1f}", f"{r['cached_ms_bfloat16']:.1f}",
            f"{r['uncached_ms_bfloat16']:.1f}",
        ]
        for r in rows
    ]  # fmt: skip
    return markdown_table([*header, "bf16 uncached ms"], cells) + "\n"


def plot(doc: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    rows = doc["results"]["rows"]
    fig, ax = plt.subplots(figsize=(6, 3))
    keys = [f"{mode}_ms_{dtype}" for dtype in DTYPES for mode in ("cached", "uncached")]
    for i, r in enumerate(rows):
        ax.bar([i * 5 + k for k in range(4)], [r[k] for k in keys], color=["C0", "C1", "C2", "C3"])
    ax.set_xticks([i * 5 + 1.5 for i in range(len(rows))], [r["preset"] for r in rows])
    ax.set_ylabel("ms per predict_action")
    ax.legend(
        [plt.Rectangle((0, 0), 1, 1, color=f"C{k}") for k in range(4)],
        ["fp32 cached", "fp32 uncached", "bf16 cached", "bf16 uncached"],
        fontsize=7,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; returns the document written to ``<out>/results.json``."""
    ap = parser("aml_head", __doc__.split("\n")[0], batch_size=1, device=True)
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--context-len", type=int, default=256)
    ap.add_argument("--context-dim", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizing-preset", default="groot")
    ap.add_argument("--sizing-batch", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--sizing-context", type=int, nargs=2, default=[64, 512], metavar=("L", "C"))
    ap.add_argument("--compile", action="store_true", help="also time head.model.compile()")
    args = ap.parse_args(argv)
    if args.quick:
        args.presets, args.context_len, args.context_dim, args.repeats = ["small"], 16, 64, 1
        args.sizing_preset, args.sizing_batch, args.sizing_context = "small", [1, 4], [16, 64]
    t0 = start(args)
    rows = [
        bench(
            p,
            batch_size=args.batch_size,
            context_len=args.context_len,
            context_dim=args.context_dim,
            repeats=args.repeats,
            device=args.device,
        )
        for p in args.presets
    ]
    sized = sizing(
        args.sizing_preset,
        batch_sizes=args.sizing_batch,
        context_len=args.sizing_context[0],
        context_dim=args.sizing_context[1],
        repeats=args.repeats,
        device=args.device,
        compile=args.compile,
    )
    print(
        f"predict_action, 4 Euler steps, B={args.batch_size}, context {args.context_len} x "
        f"{args.context_dim}, {args.device}, {torch.get_num_threads()} threads "
        f"(median of {args.repeats})"
    )
    table = format_table(rows) + format_sizing(sized)
    results = {"rows": rows, "sizing": sized}
    return finish("aml_head", args, argv, results, table=table, started=t0, plot=plot)


if __name__ == "__main__":
    main()
