"""AdamW's step on the main job's policy: torch's three implementations, timed and compared.

The training loop (:class:`examples.train.trainer.Trainer`) steps AdamW over the policy's trainable
parameters (191 tensors, 2.9 M values at the main job's size) once per training step. torch
has three implementations of that step: a Python loop over the tensors (its default on CPU),
``foreach`` (one multi-tensor call per operation) and ``fused`` (one kernel for the whole
update). This benchmark times each on the same parameters, gradients and hyper-parameters
(the Trainer's: two groups, weight decay 1e-4) and checks that they agree: after ``--steps``
steps every implementation's parameters are compared with the loop's.

Each implementation is timed ``--repeats`` times, round-robin, so that a change in the
machine's load hits all of them alike; the table gives the median and the ratio to the loop.

Run: ``python -m examples.benchmarks.optimizer_step [--threads 1] [--steps 20] [--repeats 5]``
(about a minute; ``--threads 1`` is what each of the main job's two DDP processes has).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

import torch

from examples.benchmarks.policy_speed import policy_config, random_policy
from examples.harness import finish, parser, start
from examples.tables import markdown_table
from examples.train.trainer import adamw_implementation

__all__ = ["IMPLEMENTATIONS", "main", "run"]

#: name -> the AdamW keyword arguments that select it
IMPLEMENTATIONS: dict[str, dict[str, bool]] = {
    "for-loop": {"foreach": False, "fused": False},
    "foreach": {"foreach": True, "fused": False},
    "fused": {"foreach": False, "fused": True},
}


def _groups(policy: torch.nn.Module) -> list[dict[str, Any]]:
    groups = policy.param_groups(lr=3e-4, semantic_lr=3e-4)
    for g in groups:
        g["weight_decay"] = 1e-4
    return groups


def run(*, quick: bool, steps: int, repeats: int, seed: int = 0) -> dict[str, Any]:
    """Per implementation: the median seconds of a step, its ratio to the loop's, and the
    largest parameter difference from the loop's after ``steps`` steps."""
    for flag, value in (("steps", steps), ("repeats", repeats)):
        if value < 1:
            raise ValueError(f"{flag} must be >= 1; got {value}")
    policy = random_policy(policy_config(quick=quick), seed=seed)
    base = _groups(policy)
    params = [p for grp in base for p in grp["params"]]
    g = torch.Generator().manual_seed(seed)
    grads = [torch.randn(p.shape, generator=g) * 1e-2 for p in params]

    def fresh(kwargs: dict[str, bool]) -> tuple[torch.optim.Optimizer, list[torch.Tensor]]:
        copies = [p.detach().clone().requires_grad_(True) for p in params]
        for c, grad in zip(copies, grads, strict=True):
            c.grad = grad.clone()
        groups, i = [], 0  # the groups of base, over the copies (params lists base in order)
        for grp in base:
            n = len(grp["params"])
            groups.append({**grp, "params": copies[i : i + n]})
            i += n
        return torch.optim.AdamW(groups, **kwargs), copies

    finals: dict[str, list[torch.Tensor]] = {}
    times: dict[str, list[float]] = {name: [] for name in IMPLEMENTATIONS}
    for _ in range(repeats):
        for name, kwargs in IMPLEMENTATIONS.items():
            opt, copies = fresh(kwargs)
            opt.step()  # warm-up: allocates the moments
            t0 = time.perf_counter()
            for _ in range(steps):
                opt.step()
            times[name].append((time.perf_counter() - t0) / steps)
            finals[name] = [c.detach() for c in copies]
    loop = statistics.median(times["for-loop"])
    rows = []
    for name in IMPLEMENTATIONS:
        diff = max(
            float((a - b).abs().max())
            for a, b in zip(finals[name], finals["for-loop"], strict=True)
        )
        median = statistics.median(times[name])
        rows.append(
            {
                "implementation": name,
                "step_ms": median * 1e3,
                "step_ms_runs": [t * 1e3 for t in times[name]],
                "speedup": loop / median,
                "max_param_diff": diff,
            }
        )
    return {
        "tensors": len(params),
        "parameters": sum(p.numel() for p in params),
        "steps": steps,
        "repeats": repeats,
        "trainer_uses": adamw_implementation("cpu"),
        "rows": rows,
    }


def format_table(results: dict[str, Any]) -> str:
    header = [
        f"AdamW step ({results['tensors']} tensors, {results['parameters'] / 1e6:.2f} M values)",
        f"ms (median of {results['repeats']})",
        "speed-up",
        f"max param diff after {results['steps'] + 1} steps",
    ]
    rows = [
        [
            r["implementation"],
            f"{r['step_ms']:.2f}",
            f"{r['speedup']:.2f}x",
            f"{r['max_param_diff']:.1e}",
        ]
        for r in results["rows"]
    ]
    return markdown_table(header, rows) + "\n"


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    rows = doc["results"]["rows"]
    fig, ax = plt.subplots(figsize=(5, 2.4))
    ax.barh([r["implementation"] for r in rows], [r["step_ms"] for r in rows], color="C0")
    ax.invert_yaxis()
    ax.set_xlabel(f"AdamW step, ms ({doc['environment']['threads']} thread(s))")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the document written to ``<out>/results.json``."""
    ap = parser("optimizer_step", __doc__.split("\n")[0], threads=1)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per repeat")
    ap.add_argument("--repeats", type=int, default=5, help="round-robin repeats")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.repeats = 2, 1
    t0 = start(args)
    results = run(quick=args.quick, steps=args.steps, repeats=args.repeats)
    table = format_table(results)
    return finish("optimizer_step", args, argv, results, table=table, started=t0, plot=plot)


if __name__ == "__main__":
    main()
