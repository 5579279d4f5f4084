"""Depth probe of a trained policy's frozen geometry: do its synthesised views carry depth?

The paper's depth study, done as the paper does it: the geometry modules come frozen from a
trained policy (the ablation study's ``full`` row: its depth encoder, its view synthesiser and
the G3T trained end to end for actions), not trained with the probe. On Meta-World main views
(training frames from the study's demonstrations, test frames from its held-out
demonstrations, whose layouts neither training nor evaluation uses), a DPT probe
(:class:`geometry.depth.dpt.DPTHead`, the only trained part) reads

* ``mono``: the depth encoder's tokens of the main view (VGGT's place);
* ``g3t``: the VGGT part of the policy's G3T output, with the side-view latents synthesised
  from the main view (the paper's setting);
* ``g3t_no_views``: the same G3T with every view masked (the control: same tokens, no views);
* ``g3t_rendered``: the same G3T with latents of rendered side views (an oracle).

Every probe trains with the same steps, batches (the same order for a seed) and loss (L1 on
log depth over valid pixels); metrics are :func:`geometry.depth.metrics.depth_metrics` on the
test frames, metric depth without alignment, mean and standard deviation over seeds. To tell
why views would add nothing, it also reports the synthesiser's latent error on the test frames
against the rendered views' latents (and the mean-latent baseline), how much the views move
G3T's VGGT tokens (``||g3t - g3t_no_views|| / ||g3t_no_views||``) and the statistics of G3T's
gate.

Run: ``python -m examples.studies.policy_depth_probe`` (a few minutes on 2 CPU cores, after
the ablation study trained its ``full`` row); ``--quick`` for CI.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from examples.datasets.chunks import ChunkDataset
from examples.harness import finish, parser, start, unit
from examples.policies.multiview.encoders import MAX_DEPTH, to_float_image
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.policies.multiview.synthesizer import encode_side_views
from examples.studies.depth_probe import _fit, log_l1, probe_head
from examples.tables import markdown_table
from examples.train.features import resize_images
from geometry.depth.metrics import depth_metrics
from geometry.io.digest import weights_fingerprint

__all__ = ["PROBES", "build_parser", "features", "main"]

PROBES = ("mono", "g3t", "g3t_no_views", "g3t_rendered")
METRICS = ("abs_rel", "rmse", "delta1")


def build_parser() -> argparse.ArgumentParser:
    ap = parser("policy_depth_probe", __doc__, seeds=2, batch_size=32, threads=None)
    add = ap.add_argument
    add("--policy", type=Path, default=Path("outputs/ablation/runs/full/seed0/policy"))
    add("--data", type=Path, default=Path("outputs/ablation/data"), help="training frames")
    add("--test-data", type=Path, default=Path("outputs/ablation/heldout"), help="test frames")
    add("--steps", type=int, default=1500, help="probe training steps")
    add("--lr", type=float, default=1e-3)
    add("--warmup", type=int, default=50)
    add("--features", type=int, default=32, help="DPT features")
    add("--max-frames", type=int, default=4000, help="training frames used (every k-th)")
    add(
        "--diagnostics-only",
        action="store_true",
        help="only the views' diagnostics on the test frames (seconds): no probe is trained",
    )
    return ap


def load_frames(data: Path, size: int, max_frames: int) -> dict[str, Tensor]:
    """Main, left and right views and main-view depth of up to ``max_frames`` frames of the
    collection ``data`` (evenly strided), at ``size`` px; depth outside the valid range is 0."""
    ds = ChunkDataset(data, horizon=1, include_depth=True, clip=False)
    stride = max(1, -(-len(ds) // max_frames))
    items = [ds[i] for i in range(0, len(ds), stride)]
    images = {
        v: resize_images(torch.stack([it["images"][v] for it in items]), size)
        for v in ("main", "left", "right")
    }
    depth = torch.stack([it["depth"] for it in items]).float()
    depth = F.interpolate(depth, size=(size, size), mode="nearest")
    depth = torch.where((depth > 1e-3) & (depth < MAX_DEPTH), depth, torch.zeros_like(depth))
    return {**images, "depth": depth}


@torch.no_grad()
def features(policy: MultiViewVLAPolicy, frames: dict[str, Tensor], batch: int = 128) -> dict:
    """Each probe's input tokens ``[F, N, C]``, and the diagnostics of the views."""
    if policy.g3t is None or policy.synthesizer is None:
        raise ValueError("--policy must be a policy with G3T and learned views (the full model)")
    out: dict[str, list[Tensor]] = {p: [] for p in PROBES}
    synth, rendered, gates = [], [], []
    rec_sq, sum_x, sum_x2, count = 0.0, 0.0, 0.0, 0  # the autoencoder on the side views
    for i in range(0, len(frames["main"]), batch):
        main = frames["main"][i : i + batch]
        side = torch.cat([frames["left"][i : i + batch], frames["right"][i : i + batch]])
        x = to_float_image(side)
        rec_sq += float((policy.view_encoder(side) - x).pow(2).sum())
        sum_x, sum_x2, count = sum_x + x.sum(0), sum_x2 + x.pow(2).sum(0), count + len(x)
        tokens = policy.geometry_encoder.tokens(main)
        z_syn = policy.synthesizer(main)
        z_ren = encode_side_views(
            policy.view_encoder, [frames["left"][i : i + batch], frames["right"][i : i + batch]]
        )
        n, b = tokens.shape[1], len(main)
        g = policy.g3t(tokens, z_syn)
        out["mono"].append(tokens)
        out["g3t"].append(g.tokens[:, :n])
        none = torch.zeros(b, z_syn.shape[1], dtype=torch.bool)
        out["g3t_no_views"].append(policy.g3t(tokens, z_syn, view_mask=none).tokens[:, :n])
        out["g3t_rendered"].append(policy.g3t(tokens, z_ren).tokens[:, :n])
        synth.append(z_syn)
        rendered.append(z_ren)
        gates.append(g.gate)
    tok = {p: torch.cat(v) for p, v in out.items()}
    z_syn, z_ren, gate = torch.cat(synth), torch.cat(rendered), torch.cat(gates)
    mean_latent = z_ren.mean(0, keepdim=True)
    views_move = (tok["g3t"] - tok["g3t_no_views"]).norm() / tok["g3t_no_views"].norm()
    diagnostics = {
        "synth_latent_mse": float((z_syn - z_ren).pow(2).mean()),
        "mean_latent_mse": float((mean_latent - z_ren).pow(2).mean()),
        "views_move_vggt_tokens": float(views_move),
        "rendered_views_move_vggt_tokens": float(
            (tok["g3t_rendered"] - tok["g3t_no_views"]).norm() / tok["g3t_no_views"].norm()
        ),
        # reconstruction MSE of the side views in [-1, 1], and that of their mean image
        "autoencoder_recon_mse": rec_sq / (count * sum_x[0].numel() * 3),
        "mean_image_mse": float((sum_x2 / count - (sum_x / count).pow(2)).mean()),
        "gate_mean": float(gate.float().mean()),
        "gate_std_over_tokens": float(gate.float().std(dim=1).mean()),
    }
    return {"tokens": tok, "diagnostics": diagnostics}


def train_probe(
    kind: str,
    seed: int,
    train: dict,
    test: dict,
    grid: int,
    patch: int,
    dim: int,
    args: argparse.Namespace,
) -> dict[str, Any]:
    torch.manual_seed(seed)
    head = probe_head(dim, argparse.Namespace(features=args.features, patch=patch))
    x, y = train["tokens"][kind], train["depth"]

    def batch_loss(idx: Tensor) -> Tensor:
        return log_l1(head(x[idx], grid=(grid, grid)), y[idx])

    info = _fit(
        head,
        batch_loss,
        len(x),
        steps=args.steps,
        lr=args.lr,
        wd=1e-4,
        seed=seed,
        label=kind,
        args=args,
    )
    with torch.no_grad():
        pred = torch.cat(
            [
                head(test["tokens"][kind][i : i + 64], grid=(grid, grid))
                for i in range(0, len(test["depth"]), 64)
            ]
        )
    gt = test["depth"]
    metrics = depth_metrics(pred, gt, valid_mask=gt > 0, min_depth=1e-3, max_depth=MAX_DEPTH)
    return {"metrics": {m: float(metrics[m]) for m in METRICS}, "final_loss": info["loss"]}


def format_table(results: dict[str, Any]) -> str:
    rows = [
        [p, *(f"{r[m]['mean']:.4f} ± {r[m]['std']:.4f}" for m in METRICS)]
        for p, r in results["probes"].items()
    ]
    table = markdown_table(["probe", *METRICS], rows)
    return table + "\n\n" + format_diagnostics(results["diagnostics"])


def format_diagnostics(d: dict[str, float]) -> str:
    lines = [
        "| diagnostic (test frames) | value |",
        "|---|---|",
        f"| synthesised-latent MSE vs rendered views' latents | {d['synth_latent_mse']:.4f} |",
        f"| mean-latent baseline MSE | {d['mean_latent_mse']:.4f} |",
        f"| relative change of G3T's VGGT tokens from the synthesised views | "
        f"{d['views_move_vggt_tokens']:.4f} |",
        f"| the same from rendered views | {d['rendered_views_move_vggt_tokens']:.4f} |",
        f"| autoencoder reconstruction MSE of the side views (in [-1, 1]) | "
        f"{d['autoencoder_recon_mse']:.4f} |",
        f"| mean-image baseline MSE | {d['mean_image_mse']:.4f} |",
        f"| gate mean, std over tokens | {d['gate_mean']:.3f}, {d['gate_std_over_tokens']:.3f} |",
    ]
    return "\n".join(lines) + "\n"


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    probes = doc["results"]["probes"]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    names = list(probes)
    ax.bar(
        names,
        [probes[p]["abs_rel"]["mean"] for p in names],
        yerr=[probes[p]["abs_rel"]["std"] for p in names],
        capsize=4,
    )
    ax.set_ylabel("abs_rel (lower is better)")
    ax.set_title("DPT probe on a trained policy's frozen geometry")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.max_frames, args.seeds, args.batch_size = 3, 1, 16, 1, 4
    started = start(args)
    for flag in ("steps", "max_frames"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1; got {getattr(args, flag)}")
    if not (args.policy / "config.json").exists():
        raise FileNotFoundError(
            f"--policy {args.policy}: no saved policy (train the ablation study's full row: "
            "python -m examples.studies.ablation --configs full --seeds 1)"
        )
    policy = MultiViewVLAPolicy.from_pretrained(args.policy).eval()
    size = policy.cfg.image_size
    weights = weights_fingerprint({"policy": policy})
    test = load_frames(args.test_data, size, args.max_frames)
    if args.diagnostics_only:
        diagnostics = features(policy, test)["diagnostics"]
        results = {"diagnostics": diagnostics, "test_frames": len(test["depth"])}
        results["policy_weights"] = weights
        table = format_diagnostics(diagnostics)
        return finish("policy_depth_probe", args, argv, results, table=table, started=started)
    train = load_frames(args.data, size, args.max_frames)
    train |= features(policy, train)
    test |= features(policy, test)
    grid = policy.geometry_encoder.grid
    patch, dim = size // grid, policy.cfg.g3t_dim
    if policy.geometry_encoder.dim != dim:
        raise ValueError("the probe reads mono and G3T tokens with one head width; they differ")
    runs: dict[str, list[dict]] = {}
    for kind in PROBES:
        for seed in range(args.seeds):
            config = {
                k: getattr(args, k)
                for k in ("steps", "lr", "warmup", "features", "max_frames", "batch_size")
            }
            # keyed by the weights, not only the path: a retrained policy is a new unit
            config |= {"policy": str(args.policy), "policy_weights": weights}
            config |= {"probe": kind, "seed": seed}
            runs.setdefault(kind, []).append(
                unit(
                    args.out,
                    f"{kind}_seed{seed}",
                    config,
                    lambda k=kind, s=seed: train_probe(k, s, train, test, grid, patch, dim, args),
                )
            )
    probes = {}
    for kind, rs in runs.items():
        probes[kind] = {}
        for m in METRICS:
            v = torch.tensor([r["metrics"][m] for r in rs])
            probes[kind][m] = {
                "mean": float(v.mean()),
                "std": float(v.std()) if len(v) > 1 else 0.0,
                "runs": v.tolist(),
            }
    results = {
        "probes": probes,
        "diagnostics": test["diagnostics"],
        "train_frames": len(train["depth"]),
        "test_frames": len(test["depth"]),
        "policy_weights": weights,
    }
    return finish(
        "policy_depth_probe",
        args,
        argv,
        results,
        table=format_table(results),
        started=started,
        plot=plot,
    )


if __name__ == "__main__":
    main()
