"""AMLHead presets: parameter counts and the cost of one action-chunk prediction.

For each preset, prints the parameter count and times ``predict_action`` (4 Euler steps) with
the context keys/values computed once per call (the head's default) against a loop that
re-projects the context at every step, in float32 and bf16 autocast. Context: ``L`` tokens of
``Cc`` channels (paper: a 2048-d VLM, 256 VGGT + 256 latent tokens fused into ``L`` semantic
tokens; here ``L = 256``).

Run: ``python -m examples.benchmarks.aml_head [--quick] [--out DIR] [--device cpu]``.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import torch

from aml import PRESETS, AMLHead
from aml.sampling import euler_sample
from examples.benchmarks.common import finish, parser, start, synchronize

DTYPES = ("float32", "bfloat16")


def _time(fn, repeats: int, device: str) -> float:
    """Median wall-clock seconds of ``fn`` over ``repeats`` runs after one warm-up."""
    fn()
    ts = []
    for _ in range(repeats):
        synchronize(device)
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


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


def format_table(rows: list[dict]) -> str:
    lines = [
        "| preset | parameters | fp32 cached ms | fp32 uncached ms | bf16 cached ms "
        "| bf16 uncached ms |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['preset']} | {r['parameters'] / 1e6:.1f} M | {r['cached_ms_float32']:.1f} | "
            f"{r['uncached_ms_float32']:.1f} | {r['cached_ms_bfloat16']:.1f} | "
            f"{r['uncached_ms_bfloat16']:.1f} |"
        )
    return "\n".join(lines) + "\n"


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
    args = ap.parse_args(argv)
    if args.quick:
        args.presets, args.context_len, args.context_dim, args.repeats = ["small"], 16, 64, 1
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
    print(
        f"predict_action, 4 Euler steps, B={args.batch_size}, context {args.context_len} x "
        f"{args.context_dim}, {args.device}, {torch.get_num_threads()} threads "
        f"(median of {args.repeats})"
    )
    return finish(
        "aml_head", args, argv, {"rows": rows}, table=format_table(rows), started=t0, plot=plot
    )


if __name__ == "__main__":
    main()
