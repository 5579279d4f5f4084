"""AMLHead presets: parameter counts and the cost of one action-chunk prediction.

For each preset, prints the parameter count and times ``predict_action`` (4 Euler steps) with
the context keys/values computed once per call (the head's default) against a loop that
re-projects the context at every step, in float32 and bf16 autocast. Context: ``L`` tokens of
``Cc`` channels (paper: a 2048-d VLM, 256 VGGT + 256 latent tokens fused into ``L`` semantic
tokens; here ``L = 256``).

Run: ``python -m examples.benchmarks.aml_head [--quick] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from aml import PRESETS, AMLHead
from aml.sampling import euler_sample
from geometry.io.atomic import write_json


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def bench(preset: str, *, batch: int, context_len: int, context_dim: int, repeats: int) -> dict:
    torch.manual_seed(0)
    head = AMLHead.from_preset(
        preset, action_dim=7, horizon=16, context_dim=context_dim, state_dim=8
    ).eval()
    with torch.no_grad():  # AdaLN-Zero starts at an exact zero output; move off it
        for p in head.parameters():
            p.add_(0.02 * torch.randn_like(p))
    ctx = torch.randn(batch, context_len, context_dim)
    state = torch.randn(batch, 8)
    noise = torch.randn(batch, 16, 7)
    row = {"preset": preset, "parameters": head.num_parameters(), **PRESETS[preset]}

    def cached():
        return head.predict_action(ctx, state=state, noise=noise)

    @torch.no_grad()
    def uncached():
        fn = lambda x, t: head.model(x, t, context=ctx, state=state)
        return euler_sample(fn, noise, head.num_inference_steps)

    reference = cached()
    for dtype in ("float32", "bfloat16"):
        enabled = dtype == "bfloat16"
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
            row[f"cached_ms_{dtype}"] = 1e3 * _time(cached, repeats)
            row[f"uncached_ms_{dtype}"] = 1e3 * _time(uncached, repeats)
            actions = cached()
    # the bf16 chunk against the float32 one, same noise
    row["bf16_max_abs_diff"] = (actions - reference).abs().max().item()
    return row


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--context-len", type=int, default=256)
    ap.add_argument("--context-dim", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path("outputs/benchmarks/aml_head"))
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.presets, args.context_len, args.context_dim, args.repeats = ["small"], 16, 64, 1
    rows = [
        bench(
            p,
            batch=args.batch,
            context_len=args.context_len,
            context_dim=args.context_dim,
            repeats=args.repeats,
        )
        for p in args.presets
    ]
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
    table = "\n".join(lines) + "\n"
    print(
        f"predict_action, 4 Euler steps, B={args.batch}, context {args.context_len} x "
        f"{args.context_dim}, {torch.get_num_threads()} threads (median of {args.repeats})"
    )
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(
        args.out / "results.json", {"config": {**vars(args), "out": str(args.out)}, "rows": rows}
    )
    (args.out / "table.md").write_text(table)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3))
        keys = [
            "cached_ms_float32",
            "uncached_ms_float32",
            "cached_ms_bfloat16",
            "uncached_ms_bfloat16",
        ]
        for i, r in enumerate(rows):
            ax.bar(
                [i * 5 + k for k in range(4)], [r[k] for k in keys], color=["C0", "C1", "C2", "C3"]
            )
        ax.set_xticks([i * 5 + 1.5 for i in range(len(rows))], [r["preset"] for r in rows])
        ax.set_ylabel("ms per predict_action")
        ax.legend(
            [plt.Rectangle((0, 0), 1, 1, color=f"C{k}") for k in range(4)],
            ["fp32 cached", "fp32 uncached", "bf16 cached", "bf16 uncached"],
            fontsize=7,
        )
        fig.tight_layout()
        fig.savefig(args.out / "aml_head.png", dpi=80)
        plt.close(fig)
    except ImportError:
        print("matplotlib not installed: no plot")
    return rows


if __name__ == "__main__":
    main()
