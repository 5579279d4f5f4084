"""Frozen priors on frames they never saw: depth, view synthesis, against blind baselines.

The paper's frozen priors (VGGT, the image-edit generator) are trained on data the evaluation
never sees. Here each prior comes from a prepared run (its ``init_policy``, or any policy
folder): pre-trained on the main job's own MT10 demonstrations, or on a corpus of other tasks
(the 40 Meta-World tasks outside MT10: ``python -m examples.pipeline prepare --tasks other40``).
Each is measured on held-out MT10 frames (``--test-data``: a collection of validation layouts,
:mod:`examples.datasets.splits`), the quality that matters for its role:

* the depth encoder (VGGT's role): its depth head's metric depth against the rendered depth,
  ``abs_rel`` and ``delta1`` (:func:`geometry.depth.metrics.depth_metrics`, no alignment),
  beside the best constant (the test frames' own per-pixel mean depth, a blind predictor that
  knows the test set);
* the view synthesiser with its autoencoder (the image-edit model and its VAE): the side views
  decoded from the synthesised latents against the rendered side views, PSNR in dB over
  ``[-1, 1]`` images, beside the autoencoder's own reconstruction of the rendered views (the
  ceiling of any synthesiser through it) and the test frames' mean image (blind); and the
  latents' ``r2`` against the rendered views' latents (0: the mean latent, 1: exact).

Run: ``python -m examples.studies.prior_transfer --priors NAME=DIR [NAME=DIR ...]
--test-data DIR``; ``--quick`` for CI (tiny random priors on a few frames).
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from examples.harness import finish, parser, start
from examples.policies.multiview.encoders import to_float_image
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.policies.multiview.synthesizer import encode_side_views
from examples.studies.policy_depth_probe import load_frames
from examples.tables import markdown_table
from geometry.adapters.latents import unpack_latents
from geometry.depth.metrics import depth_metrics
from geometry.io.atomic import read_json

__all__ = ["build_parser", "main", "prior_quality", "psnr"]


def psnr(mse: float) -> float:
    """PSNR in dB of images in ``[-1, 1]`` (peak-to-peak 2) with mean squared error ``mse``."""
    return 10.0 * math.log10(4.0 / mse) if mse > 0 else math.inf


def _policy_dir(path: Path) -> Path:
    """A policy folder: ``path`` itself, or a prepared run's ``init_policy``."""
    return path / "init_policy" if (path / "init_policy" / "config.json").exists() else path


@torch.no_grad()
def prior_quality(policy: MultiViewVLAPolicy, frames: dict[str, Tensor], batch: int = 64) -> dict:
    """The held-out quality of ``policy``'s frozen priors on ``frames`` (:func:`load_frames`)."""
    if policy.geometry_encoder is None or policy.synthesizer is None:
        raise ValueError("the priors' policy needs a depth encoder and learned views")
    policy.eval()
    gt = frames["depth"][:, 0]
    valid = gt > 0
    pred, sq_syn, sq_rec, n_img = [], 0.0, 0.0, 0
    z_syn_all, z_ren_all = [], []
    for i in range(0, len(frames["main"]), batch):
        main = frames["main"][i : i + batch]
        sides = [frames["left"][i : i + batch], frames["right"][i : i + batch]]
        pred.append(policy.geometry_encoder(main)[:, 0])
        z_syn = policy.synthesizer(main)  # [B, V, M, Cz]
        z_ren = encode_side_views(policy.view_encoder, sides)
        h = w = main.shape[-1] // 8
        for v, side in enumerate(sides):
            target = to_float_image(side)
            decoded = policy.view_encoder.decode(unpack_latents(z_syn[:, v], h, w))
            sq_syn += float((decoded - target).pow(2).sum())
            sq_rec += float((policy.view_encoder(side) - target).pow(2).sum())
            n_img += target.numel()
        z_syn_all.append(z_syn)
        z_ren_all.append(z_ren)
    pred_depth = torch.cat(pred)
    blind_depth = (gt * valid).sum(0) / valid.sum(0).clamp(min=1)  # per-pixel mean map
    sides = torch.cat([frames["left"], frames["right"]])
    x = to_float_image(sides)
    blind_sq = float((x - x.mean(0, keepdim=True)).pow(2).sum())
    z_syn, z_ren = torch.cat(z_syn_all), torch.cat(z_ren_all)
    latent_var = float((z_ren - z_ren.mean(0, keepdim=True)).pow(2).mean())
    keys = ("abs_rel", "delta1", "rmse")
    depth = depth_metrics(pred_depth, gt, valid_mask=valid)
    blind = depth_metrics(blind_depth.expand_as(gt), gt, valid_mask=valid)
    return {
        "frames": len(gt),
        "depth": {k: depth[k] for k in keys},
        "depth_blind": {k: blind[k] for k in keys},
        "synth_psnr": psnr(sq_syn / n_img),
        "recon_psnr": psnr(sq_rec / n_img),
        "mean_image_psnr": psnr(blind_sq / n_img),
        "latent_r2": 1.0 - float((z_syn - z_ren).pow(2).mean()) / latent_var,
    }


def _corpus(policy_dir: Path) -> dict[str, Any]:
    """What the priors were pre-trained on, from the run's ``prepared.json`` when there is one."""
    prepared = policy_dir.parent / "prepared.json"
    if not prepared.exists():
        return {}
    p = read_json(prepared)
    config = p.get("config", {})
    return {
        "tasks": config.get("tasks"),
        "frames": p.get("frames"),
        "budgets": p.get("pretraining", {}).get("budgets"),
        "fingerprint": p.get("priors_fingerprint"),
    }


def format_table(results: dict[str, Any]) -> str:
    header = ["priors", "pre-trained on", "depth abs_rel", "depth delta1", "synth PSNR (dB)"]
    header += ["latent r2", "recon PSNR (dB)"]
    rows, blind = [], None
    for name, r in results["priors"].items():
        tasks = r["corpus"].get("tasks") or []
        where = f"{len(tasks)} tasks, {r['corpus'].get('frames')} frames" if tasks else "?"
        steps = (r["corpus"].get("budgets") or {}).get("steps")
        where += f", {'/'.join(map(str, steps))} steps" if steps else ""
        rows.append([
            name, where, f"{r['depth']['abs_rel']:.3f}", f"{r['depth']['delta1']:.3f}",
            f"{r['synth_psnr']:.2f}", f"{r['latent_r2']:.3f}", f"{r['recon_psnr']:.2f}",
        ])  # fmt: skip
        blind = r
    if blind is not None:
        rows.append([
            "blind (the test frames' mean)", "-", f"{blind['depth_blind']['abs_rel']:.3f}",
            f"{blind['depth_blind']['delta1']:.3f}", f"{blind['mean_image_psnr']:.2f}", 0, "-",
        ])  # fmt: skip
    return markdown_table(header, rows)


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    rows = doc["results"]["priors"]
    names = list(rows)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    for ax, key, label, blind in (
        (axes[0], lambda r: r["depth"]["abs_rel"], "depth abs_rel (lower is better)",
         lambda r: r["depth_blind"]["abs_rel"]),
        (axes[1], lambda r: r["synth_psnr"], "synthesised side views, PSNR (dB)",
         lambda r: r["mean_image_psnr"]),
    ):  # fmt: skip
        ax.bar(names, [key(rows[n]) for n in names], color="tab:blue")
        if names:
            ax.axhline(blind(rows[names[0]]), color="gray", ls="--", label="blind: test mean")
        ax.set_title(label, fontsize=9)
        ax.tick_params(axis="x", labelrotation=20, labelsize=8)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    ap = parser("prior_transfer", __doc__, threads=None)
    add = ap.add_argument
    add("--priors", nargs="+", default=[], metavar="NAME=DIR", help="prepared runs or policies")
    add("--test-data", type=Path, default=None, help="held-out MT10 frames (a collection)")
    add("--max-frames", type=int, default=1500, help="test frames used (evenly strided)")
    return ap


def _quick_inputs(tmp: Path) -> tuple[dict[str, Path], Path]:
    from examples.envs.metaworld.collect import collect
    from examples.envs.metaworld.env import MetaWorldCameras
    from examples.policies.multiview.configuration import TINY_POLICY, PolicyConfig

    data = tmp / "data"
    collect(["drawer-close"], 1, data, rig=MetaWorldCameras(image_size=64), frame_stride=16,
            progress=False, layout_seed_offset=50_000)  # fmt: skip
    priors = {}
    for seed in (0, 1):
        cfg = PolicyConfig(**{**TINY_POLICY, "seed": seed})
        priors[f"random{seed}"] = MultiViewVLAPolicy(**cfg.__dict__).save_pretrained(
            tmp / f"p{seed}"
        )
    return priors, data


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    started = start(args)
    with tempfile.TemporaryDirectory() as tmp:
        if args.quick:
            named, test_data = _quick_inputs(Path(tmp))
        else:
            if not args.priors or args.test_data is None:
                raise SystemExit("prior_transfer: give --priors NAME=DIR ... and --test-data DIR")
            named = dict(item.split("=", 1) for item in args.priors)
            test_data = args.test_data
        results: dict[str, Any] = {"test_data": str(test_data), "priors": {}}
        frames_by_size: dict[int, dict[str, Tensor]] = {}
        for name, folder in named.items():
            policy_dir = _policy_dir(Path(folder))
            policy = MultiViewVLAPolicy.from_pretrained(policy_dir)
            size = policy.cfg.image_size
            if size not in frames_by_size:
                frames_by_size[size] = load_frames(test_data, size, args.max_frames)
            quality = prior_quality(policy, frames_by_size[size])
            results["priors"][name] = {
                "policy": str(policy_dir), "corpus": _corpus(policy_dir), **quality
            }  # fmt: skip
    return finish(
        "prior_transfer",
        args,
        argv,
        results,
        table=format_table(results),
        started=started,
        plot=plot,
    )


if __name__ == "__main__":
    main()
