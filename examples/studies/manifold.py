"""Manifold study: does a-prediction stay accurate as the ambient dimension grows?

Low-dimensional data (a 2-D spiral of smooth trajectories' end points, see :func:`sample_latent`)
is embedded in ``D`` ambient dimensions by a fixed random column-orthonormal map ``P [D, 2]``:
``x = P z``. For each ``D`` in {2, 16, 64, 512} one MLP per prediction type (action, velocity,
noise) is trained with the same network, optimiser, time distribution and velocity-space loss
(``aml.flow.flow_matching_loss``), then sampled with 4 Euler steps (``aml.sampling.euler_sample``).

Reported per (D, prediction), as means over seeds:

* ``off_manifold``: mean ``||(I - P P^T) x||`` of the samples (0 = on the data's plane);
* ``to_data``: mean distance from a sample to its nearest data point (precision-like);
* ``coverage``: mean distance from a data point to its nearest sample (recall-like).

The claim under test (the paper, after JiT) is that a-prediction stays accurate as D grows
while velocity- and noise-prediction degrade, because a network of fixed width must then
carry a D-dimensional noise component through its output.

Run: ``python -m examples.studies.manifold`` (about 5 minutes on 2 CPU cores);
``--quick`` for a smoke run; ``--out DIR`` for the tables (Markdown), JSON and plot. Each
(D, prediction, seed) run is stored under ``<out>/units/`` as it finishes: a killed run resumes.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch
from torch import Tensor, nn

from aml.flow import PREDICTIONS, LogitNormalTime, flow_matching_loss
from aml.sampling import euler_sample
from examples.harness import finish, parser, start, unit

DIMS = (2, 16, 64, 512)


def sample_latent(n: int, generator: torch.Generator) -> Tensor:
    """``[n, 2]`` points on a noisy two-arm spiral, scaled to about unit variance."""
    s = torch.rand(n, generator=generator) * 3 * math.pi + 0.5
    arm = (torch.rand(n, generator=generator) < 0.5).float() * math.pi
    r = s / (3 * math.pi)
    z = torch.stack([r * torch.cos(s + arm), r * torch.sin(s + arm)], dim=-1)
    z = z + 0.015 * torch.randn(n, 2, generator=generator)
    return z / 0.45


def embedding(dim: int, seed: int) -> Tensor:
    """Fixed random column-orthonormal ``P [dim, 2]``."""
    g = torch.Generator().manual_seed(1000 + seed)
    q, _ = torch.linalg.qr(torch.randn(dim, 2, generator=g))
    return q


class ToyDenoiser(nn.Module):
    """``(x_t [B, D], t [B]) -> [B, D]``: an MLP of fixed width on ``[x_t, sin/cos(t)]``."""

    def __init__(self, dim: int, *, width: int = 256, depth: int = 4, freqs: int = 16) -> None:
        super().__init__()
        self.register_buffer("freqs", torch.exp(torch.linspace(0.0, math.log(200.0), freqs)))
        layers: list[nn.Module] = [nn.Linear(dim + 2 * freqs, width), nn.SiLU()]
        for _ in range(depth - 1):
            layers += [nn.Linear(width, width), nn.SiLU()]
        layers.append(nn.Linear(width, dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor, t: Tensor) -> Tensor:
        a = t[:, None] * self.freqs[None]
        return self.net(torch.cat([x, torch.cos(a), torch.sin(a)], dim=-1))


def nearest_distance(a: Tensor, b: Tensor, chunk: int = 1024) -> Tensor:
    """For each row of ``a``, the distance to the nearest row of ``b``."""
    out = [torch.cdist(a[i : i + chunk], b).min(dim=1).values for i in range(0, len(a), chunk)]
    return torch.cat(out)


def run_one(
    dim: int,
    prediction: str,
    seed: int,
    *,
    steps: int,
    batch_size: int,
    num_eval: int,
    lr: float,
    eval_steps: tuple[int, ...] = (4,),
    device: str = "cpu",
) -> dict[str, float]:
    """Train one denoiser and sample it; randomness is drawn on the CPU for every device."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    p = embedding(dim, seed)
    model = ToyDenoiser(dim).to(device)
    pd = p.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    sampler = LogitNormalTime()
    t0 = time.perf_counter()
    for _ in range(steps):
        a = sample_latent(batch_size, g) @ p.T
        noise = torch.randn(a.shape, generator=g)
        t = sampler(batch_size, generator=g)
        a, noise, t = a.to(device), noise.to(device), t.to(device)
        x_t = t[:, None] * a + (1 - t[:, None]) * noise
        loss = flow_matching_loss(model(x_t, t), a, noise, t, prediction=prediction)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    train_s = time.perf_counter() - t0
    model.eval()
    out: dict = {"final_loss": loss.item(), "train_seconds": train_s}
    with torch.no_grad():
        noise = torch.randn(num_eval, dim, generator=g).to(device)
        data = (sample_latent(4 * num_eval, g) @ p.T).to(device)
        for n in eval_steps:
            x = euler_sample(model, noise, n, prediction=prediction)
            suffix = "" if n == 4 else f"@{n}"
            out["off_manifold" + suffix] = (x - (x @ pd) @ pd.T).norm(dim=-1).mean().item()
            out["to_data" + suffix] = nearest_distance(x, data).mean().item()
            out["coverage" + suffix] = nearest_distance(data, x).mean().item()
            out["samples_2d" + suffix] = (x @ pd)[:400].cpu().tolist()
    return out


def markdown_table(
    results: dict,
    dims,
    metric_names=("off_manifold", "to_data", "coverage"),
    *,
    floor: float | None = None,
) -> str:
    head = "| D | prediction | " + " | ".join(metric_names) + " |"
    lines = [head, "|" + "---|" * (2 + len(metric_names))]
    for d in dims:
        for pred in PREDICTIONS:
            r = results[str(d)][pred]
            cells = [f"{r[m]['mean']:.3f} ± {r[m]['std']:.3f}" for m in metric_names]
            lines.append(f"| {d} | {pred} | " + " | ".join(cells) + " |")
    if floor is not None:
        lines.append(f"| data | (fresh samples of the data) | 0 | {floor:.3f} | {floor:.3f} |")
    return "\n".join(lines) + "\n"


def plot(results: dict, dims, path: Path, data_2d: Tensor, ref: str) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        len(PREDICTIONS), len(dims) + 1, figsize=(3 * (len(dims) + 1), 3 * len(PREDICTIONS))
    )
    for i, pred in enumerate(PREDICTIONS):
        for j, d in enumerate(dims):
            ax = axes[i, j]
            r = results[str(d)][pred]
            ax.scatter(data_2d[:, 0], data_2d[:, 1], s=1, c="0.8")
            s_ref = torch.tensor(r["samples_2d" + ref])
            ax.scatter(s_ref[:, 0], s_ref[:, 1], s=2, c="C1", alpha=0.6)
            s = torch.tensor(r["samples_2d"])
            ax.scatter(s[:, 0], s[:, 1], s=2, c="C0")
            ax.set_xlim(-3, 3)
            ax.set_ylim(-3, 3)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"D = {d}")
            if j == 0:
                ax.set_ylabel(f"{pred}-prediction")
        ax = axes[i, -1]
        for k, metric in enumerate(("off_manifold", "to_data")):
            for suffix, style in (("", "-"), (ref, "--")):
                ys = [results[str(d)][pred][metric + suffix]["mean"] for d in dims]
                label = metric + (suffix or "@4")
                ax.plot(dims, ys, style, marker="o", label=label, color=f"C{k + 2}")
        ax.set_xscale("log", base=2)
        ax.set_yscale("symlog", linthresh=0.01)
        ax.legend(fontsize=7)
        ax.set_xlabel("ambient dim D")
    fig.suptitle(
        f"Samples projected on the data plane: 4 Euler steps (blue), {ref[1:]} steps (orange); "
        "grey = data"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    """Run the study; returns the document written to ``<out>/results.json``."""
    ap = parser("manifold", __doc__.split("\n")[0], seeds=2, batch_size=256, device=True)
    ap.add_argument("--dims", type=int, nargs="+", default=list(DIMS))
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--num-eval", type=int, default=1000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument(
        "--reference-steps",
        type=int,
        default=50,
        help="also sample with this many Euler steps, to separate the prediction target from "
        "the few-step discretisation error",
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.dims, args.seeds, args.steps, args.num_eval = [2, 16], 1, 30, 200
    t0 = start(args)
    kw = dict(
        steps=args.steps,
        batch_size=args.batch_size,
        num_eval=args.num_eval,
        lr=args.lr,
        eval_steps=(4, args.reference_steps),
    )
    results: dict = {}
    print(f"manifold study: D in {args.dims}, {args.seeds} seed(s), {args.steps} steps each")
    for d in args.dims:
        results[str(d)] = {}
        for pred in PREDICTIONS:
            runs = [
                unit(
                    args.out,
                    f"D{d}_{pred}_seed{s}",
                    {"dim": d, "prediction": pred, "seed": s, **kw},
                    lambda d=d, pred=pred, s=s: run_one(d, pred, s, device=args.device, **kw),
                )
                for s in range(args.seeds)
            ]
            entry = {}
            for m, v0 in runs[0].items():
                if m.startswith("samples_2d"):
                    entry[m] = v0
                    continue
                v = torch.tensor([r[m] for r in runs])
                std = v.std().item() if len(v) > 1 else 0.0
                entry[m] = {"mean": v.mean().item(), "std": std, "runs": v.tolist()}
            results[str(d)][pred] = entry
            print(
                f"  D={d:4d} {pred:8s} off={entry['off_manifold']['mean']:.3f} "
                f"to_data={entry['to_data']['mean']:.3f} cov={entry['coverage']['mean']:.3f} "
                f"({entry['train_seconds']['mean']:.1f} s/run)",
                flush=True,
            )
    # the floor of to_data / coverage: fresh data against the same number of data points
    g = torch.Generator().manual_seed(7)
    floor = nearest_distance(sample_latent(args.num_eval, g), sample_latent(4 * args.num_eval, g))
    data_floor = floor.mean().item()
    print(f"data floor (fresh data to data): {data_floor:.3f}")
    table = markdown_table(results, args.dims, floor=data_floor)
    ref = f"@{args.reference_steps}"
    table_ref = markdown_table(
        results,
        args.dims,
        (f"off_manifold{ref}", f"to_data{ref}", f"coverage{ref}"),
        floor=data_floor,
    )
    print(f"{args.reference_steps} Euler steps:\n" + table_ref)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table_reference.md").write_text(table_ref)
    data_2d = sample_latent(3000, torch.Generator().manual_seed(123))
    print("4 Euler steps:")
    return finish(
        "manifold",
        args,
        argv,
        {"euler_steps": 4, "data_floor": data_floor, "by_dim": results},
        table=table,
        started=t0,
        plot=lambda doc, path: plot(results, args.dims, path, data_2d, ref),
    )


if __name__ == "__main__":
    main()
