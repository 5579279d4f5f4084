"""Depth study: does fusing side-view latents with G3T improve a DPT depth probe?

The paper's depth table at this machine's scale. On held-out seeded trimesh tabletop scenes
(:mod:`geometry.sim.scenes`: a main camera and two side cameras rotated by ``--angle`` degrees
about the scene centre, 64 px), a DPT probe (:class:`geometry.depth.dpt.DPTHead`) is trained on

* ``mono``: the patch tokens of a monocular geometry encoder of the main view, and
* ``g3t``: those tokens fused by :class:`g3t.G3T` with the latents of the two side views,

and, as a control, ``g3t_no_views``: the same G3T with every view masked (G3T's geometry-only
fallback), which has ``g3t``'s trainable parameters but none of its side-view information.

Stand-ins, the policy's own (:mod:`examples.policies.multiview.encoders`), trained here from scratch
for a fixed number of steps (:func:`examples.train.pretrain.fit_with_budget`, warm-up and cosine)
and frozen:

* the monocular encoder (for VGGT) is :class:`~examples.policies.multiview.encoders.DepthViT` (patch
  8, an 8 x 8 token grid) trained on monocular depth of every view of the training scenes through
  its own DPT head, which the probes do not use;
* the view latents (for the diffusion VAE) come from
  :class:`~examples.policies.multiview.encoders.ImageAutoencoder` (factor 8, 16 channels, normalised
  per channel) trained to reconstruct the training scenes' images, packed 2 x 2 like the Flux /
  LongCat
  latents: 16 tokens of 64 channels per view.

The probes read one token map used at all four DPT levels (G3T returns one map). The ``g3t``
probe reads the first ``N`` tokens of ``G3TOutput.tokens``, the VGGT part: they lie on the
main view's patch grid, which the DPT reshapes, and the refinement stage has already let them
attend to the fused side-view latents; the latent part lies on the side views' grid, which is
not aligned with the main image. Every probe trains with the same DPT, optimiser, schedule,
steps, batches (the same order for the same seed) and loss (L1 on log depth over valid
pixels); only the trainable fusion module differs. Seeds vary the probe's initialisation and
batch order; the scenes and the frozen encoders are shared.

Metrics: :func:`geometry.depth.metrics.depth_metrics` on the held-out scenes' main views, metric
depth without alignment (valid pixels: ground truth within [1e-3, 10] m), mean and standard
deviation over seeds; the JSON also holds the median-aligned metrics.

Run: ``python -m examples.studies.depth_probe`` (about 12 minutes on 2 CPU cores);
``--quick`` for a smoke run; ``--out DIR`` for ``table.md``, ``results.json`` and ``plot.png``.
The frozen encoders (``<out>/encoders/``) and each (probe, seed) run (``<out>/units/``) are
stored as they finish, so a killed run resumes. Needs the ``scenes`` extra (trimesh, embreex).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from examples.harness import finish, parser, start, unit
from examples.policies.multiview.encoders import DepthViT, ImageAutoencoder, to_float_image
from examples.train.pretrain import fit_with_budget
from examples.train.schedule import cosine_with_warmup
from g3t import G3T
from geometry.adapters.latents import pack_latents
from geometry.depth.dpt import DPTHead
from geometry.depth.metrics import METRICS, depth_metrics
from geometry.io.atomic import load_tensors, read_json, save_tensors, sha256_file, write_json

PROBES = ("mono", "g3t", "g3t_no_views")
LABELS = {
    "mono": "(a) DPT on monocular tokens",
    "g3t": "(b) DPT on G3T-fused tokens",
    "g3t_no_views": "(c) control: G3T, views masked",
}
MAX_DEPTH = 10.0
TEST_SEED_OFFSET = 1_000_000


# ----------------------------------------------------------------------------- data


def load_scenes(data_dir: Path, seeds: list[int], *, size: int, angle: float) -> dict[str, Tensor]:
    """Render (or reuse) a scene data set with a main and two side views per sample."""
    from geometry.sim.scene_data import read_scene_dataset, write_scene_dataset

    manifest = data_dir / "manifest.json"
    want = {"size": size, "num_views": 2, "angle_deg": angle}
    if manifest.exists():
        m = read_json(manifest)
        if m["config"] == want and m["num_samples"] == len(seeds):
            data = read_scene_dataset(data_dir)
            if data["seed"].tolist() == seeds:
                return data
    write_scene_dataset(data_dir, seeds, shard_size=512, **want)
    return read_scene_dataset(data_dir)


def log_l1(pred: Tensor, gt: Tensor) -> Tensor:
    """Mean ``|ln pred - ln gt|`` over pixels with ``gt > 0``; ``pred, gt [B, 1, H, W]``."""
    valid = gt > 0
    diff = torch.log(pred.clamp(min=1e-4)) - torch.log(gt.clamp(min=1e-4))
    return diff.abs()[valid].mean()


def probe_head(dim: int, args: argparse.Namespace) -> DPTHead:
    f = args.features
    return DPTHead(
        dim,
        features=f,
        out_channels=(f, 2 * f, 2 * f, 2 * f),
        head_dim=16,
        patch_size=args.patch,
        activation="exp",
        frames_chunk_size=None,
    )


def _lr_scale(steps: int, warmup: int) -> Callable[[int, float], float]:
    """The step-budgeted schedule: warm-up, then a cosine over ``steps``."""
    return lambda step, _progress: cosine_with_warmup(step, warmup=warmup, total=steps)


def _fit(
    model: nn.Module,
    batch_loss,
    n: int,
    *,
    steps: int,
    lr: float,
    wd: float,
    seed: int,
    label: str,
    args: argparse.Namespace,
) -> dict[str, float]:
    """:func:`fit_with_budget` with a step budget only, so a run is reproducible."""
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=wd)
    return fit_with_budget(
        model,
        batch_loss,
        n,
        optimizer=opt,
        seconds=float("inf"),
        max_steps=steps,
        batch_size=args.batch_size,
        seed=seed,
        label=label,
        lr_scale=_lr_scale(steps, args.warmup),
        log=lambda msg: None,
    )


def train_encoder(data: dict[str, Tensor], args: argparse.Namespace) -> DepthViT:
    """Train the monocular encoder on every view's depth (random flips), then freeze it."""
    torch.manual_seed(0)
    flips = torch.Generator().manual_seed(0)
    enc = DepthViT(
        image_size=args.size,
        patch_size=args.patch,
        dim=args.dim,
        depth=args.enc_depth,
        num_heads=args.heads,
    ).to(args.device)
    x_all = rearrange(data["rgb"], "n v c h w -> (n v) c h w")
    d_all = rearrange(data["depth"], "n v h w -> (n v) 1 h w")

    def batch_loss(idx: Tensor) -> Tensor:
        x, d = x_all[idx].to(args.device), d_all[idx].to(args.device)
        flip = (torch.rand(len(idx), generator=flips) < 0.5).to(args.device)[:, None, None, None]
        x, d = torch.where(flip, x.flip(-1), x), torch.where(flip, d.flip(-1), d)
        return log_l1(enc(x), d)

    info = _fit(
        enc,
        batch_loss,
        len(x_all),
        steps=args.enc_steps,
        lr=args.lr,
        wd=1e-4,
        seed=0,
        label="encoder",
        args=args,
    )
    print(f"  encoder: final train loss {info['loss']:.4f}", flush=True)
    return enc


def train_autoencoder(data: dict[str, Tensor], args: argparse.Namespace) -> ImageAutoencoder:
    """Train the image autoencoder on every view of the training scenes, then freeze it."""
    torch.manual_seed(0)
    ae = ImageAutoencoder().to(args.device)
    x_all = rearrange(data["rgb"], "n v c h w -> (n v) c h w")

    def batch_loss(idx: Tensor) -> Tensor:
        x = x_all[idx].to(args.device)
        return F.mse_loss(ae(x), to_float_image(x))

    info = _fit(
        ae,
        batch_loss,
        len(x_all),
        steps=args.ae_steps,
        lr=2e-3,
        wd=0.0,
        seed=1,
        label="autoencoder",
        args=args,
    )
    print(f"  autoencoder: final reconstruction MSE {info['loss']:.5f}", flush=True)
    return ae


M = TypeVar("M", DepthViT, ImageAutoencoder)


def frozen(path: Path, cls: type[M], config: dict[str, Any], train: Callable[[], M]) -> M:
    """The checkpoint at ``path`` if it was trained with ``config``, else ``train()`` saved there.

    ``<path>.json`` (the config it was trained with) is written after the checkpoint and removed
    before training, so a run killed while training or saving retrains.
    """
    meta = path.with_suffix(".json")
    if meta.exists() and read_json(meta) == config:
        return cls.from_pretrained(path).eval().requires_grad_(False)
    meta.unlink(missing_ok=True)
    model = train().cpu()
    model.save_pretrained(path)
    write_json(meta, config)
    return model


@torch.no_grad()
def encode(data: dict[str, Tensor], enc: DepthViT, ae: ImageAutoencoder, *, device: str):
    """Frozen features of every sample.

    Returns:
        main-view tokens ``[n, N, C]`` and side-view latents ``[n * 2, 16, h, w]``.
    """
    enc, ae = enc.to(device), ae.to(device)
    tokens, latents = [], []
    for i in range(0, len(data["rgb"]), 128):
        rgb = data["rgb"][i : i + 128].to(device)
        tokens.append(enc.tokens(rgb[:, 0]).cpu())
        latents.append(ae.encode(rearrange(rgb[:, 1:], "n v c h w -> (n v) c h w")).cpu())
    return torch.cat(tokens), torch.cat(latents)


class Probe(nn.Module):
    """A DPT probe on frozen tokens, optionally behind a G3T fusing side-view latents."""

    def __init__(self, kind: str, args: argparse.Namespace, grid: tuple[int, int]) -> None:
        super().__init__()
        self.kind, self.grid = kind, grid
        self.fuser = (
            None
            if kind == "mono"
            else G3T(args.dim, 64, args.dim, num_heads=args.heads, num_views=2)
        )
        self.head = probe_head(args.dim, args)

    def forward(self, tokens: Tensor, latents: Tensor) -> tuple[Tensor, Tensor | None]:
        """``tokens [B, N, C]``, ``latents [B, 2, M, 64]`` -> depth ``[B, 1, H, W]``, gate."""
        if self.fuser is None:
            return self.head(tokens, grid=self.grid), None
        view_mask = None
        if self.kind == "g3t_no_views":
            view_mask = torch.zeros(len(tokens), 2, dtype=torch.bool, device=tokens.device)
        out = self.fuser(tokens, latents, view_mask=view_mask)
        n = tokens.shape[1]
        return self.head(out.tokens[:, :n], grid=self.grid), out.gate


def train_probe(
    kind: str, seed: int, feats: dict[str, Any], args: argparse.Namespace
) -> tuple[dict[str, Any], dict[str, Tensor]]:
    """Train one probe (the batches depend on the seed only) and evaluate it on the test set.

    Returns:
        the JSON result (metrics, median-aligned metrics, loss, seconds, parameters) and the
        first ``--num-pictures`` test predictions ``pred [k, 1, H, W]`` (and ``gate [k, M, 2]``).
    """
    torch.manual_seed(seed)
    dev = args.device
    probe = Probe(kind, args, feats["grid"]).to(dev)

    def batch_loss(idx: Tensor) -> Tensor:
        pred, _ = probe(feats["train_tokens"][idx].to(dev), feats["train_latents"][idx].to(dev))
        return log_l1(pred, feats["train_depth"][idx].to(dev))

    n = len(feats["train_tokens"])
    info = _fit(
        probe,
        batch_loss,
        n,
        steps=args.steps,
        lr=args.lr,
        wd=1e-4,
        seed=seed,
        label=kind,
        args=args,
    )
    preds, gates = [], []
    with torch.no_grad():
        for i in range(0, len(feats["test_tokens"]), 64):
            p, gate = probe(
                feats["test_tokens"][i : i + 64].to(dev), feats["test_latents"][i : i + 64].to(dev)
            )
            preds.append(p.cpu())
            gates.append(None if gate is None else gate.cpu())
    pred = torch.cat(preds)
    gt = feats["test_depth"]
    kw = dict(valid_mask=gt > 0, min_depth=1e-3, max_depth=MAX_DEPTH)
    result = {
        "metrics": depth_metrics(pred, gt, alignment="none", **kw),
        "median_metrics": depth_metrics(pred, gt, alignment="median", **kw),
        "final_loss": info["loss"],
        "train_seconds": info["seconds"],
        "trainable_parameters": sum(p.numel() for p in probe.parameters()),
    }
    pictures = {"pred": pred[: args.num_pictures]}
    if gates[0] is not None:
        pictures["gate"] = torch.cat(gates)[: args.num_pictures]
    return result, pictures


# ----------------------------------------------------------------------------- report


def _mean_std(values: list[float]) -> dict[str, Any]:
    v = torch.tensor(values, dtype=torch.float64)
    std = v.std().item() if len(v) > 1 else 0.0
    return {"mean": v.mean().item(), "std": std, "runs": list(values)}


def markdown_table(results: dict[str, Any], probes: tuple[str, ...], seeds: int) -> str:
    """Rows: probes; columns: the metrics (mean ± std over seeds) and trainable parameters."""
    arrows = {m: ("↑" if m.startswith("delta") else "↓") for m in METRICS}
    head = "| probe | " + " | ".join(f"{m} {arrows[m]}" for m in METRICS) + " | trainable |"
    lines = [head, "|---|" + "---|" * (len(METRICS) + 1)]
    for p in probes:
        cells = [f"{results[p][m]['mean']:.4f} ± {results[p][m]['std']:.4f}" for m in METRICS]
        params = f"{results[p]['trainable_parameters'] / 1e3:.0f}k"
        lines.append(f"| {LABELS[p]} | " + " | ".join(cells) + f" | {params} |")
    better = [m for m, ok in beats(results).items() if ok]
    clear = [m for m in better if _clear(results, m)]
    lines.append("")
    lines.append(
        f"Mean ± std over {seeds} seeds on held-out scenes, metric depth (no alignment). "
        f"(b) beats (a) on {len(better)} of {len(METRICS)} metrics"
        + (f" ({', '.join(better)})" if better else "")
        + f"; by more than the larger seed std on {len(clear)}"
        + (f" ({', '.join(clear)})." if clear else ".")
    )
    return "\n".join(lines) + "\n"


def beats(results: dict[str, Any], a: str = "mono", b: str = "g3t") -> dict[str, bool]:
    """Per metric: is probe ``b``'s mean better than probe ``a``'s (strictly)?"""
    out = {}
    for m in METRICS:
        ma, mb = results[a][m]["mean"], results[b][m]["mean"]
        out[m] = mb > ma if m.startswith("delta") else mb < ma
    return out


def _clear(results: dict[str, Any], m: str, a: str = "mono", b: str = "g3t") -> bool:
    diff = abs(results[b][m]["mean"] - results[a][m]["mean"])
    return diff > max(results[a][m]["std"], results[b][m]["std"])


def picture(rows: dict[str, Any], path: Path, grid_latent: tuple[int, int]) -> None:
    import matplotlib.pyplot as plt

    n = len(rows["rgb"])
    gate_title = f"gate: left-view weight ({grid_latent[0]}x{grid_latent[1]} tokens)"
    cols = ["RGB (main view)", "ground truth", "(a) mono", "(b) G3T", gate_title]
    fig, axes = plt.subplots(n, len(cols), figsize=(1.9 * len(cols), 1.9 * n), squeeze=False)
    for i in range(n):
        gt = rows["gt"][i]
        valid = gt > 0
        lo, hi = gt[valid].min().item(), gt[valid].max().item()
        panels = [
            rows["rgb"][i].permute(1, 2, 0).numpy(),
            gt.numpy(),
            rows["mono"][i].numpy(),
            rows["g3t"][i].numpy(),
            rows["gate"][i].reshape(grid_latent).numpy(),
        ]
        for j, (ax, img) in enumerate(zip(axes[i], panels)):
            if j == 0:
                ax.imshow(img)
            elif j < 4:
                ax.imshow(img, cmap="magma_r", vmin=lo, vmax=hi)
            else:
                im = ax.imshow(img, cmap="coolwarm", vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(cols[j], fontsize=7)
    fig.colorbar(im, ax=axes[:, -1].tolist(), fraction=0.05, shrink=0.8)
    fig.suptitle("held-out scenes; depth panels share the ground truth's colour range", fontsize=8)
    fig.savefig(path, dpi=72, bbox_inches="tight")
    plt.close(fig)


# ----------------------------------------------------------------------------- main


ENCODER_ARGS = (
    "train_scenes",
    "size",
    "angle",
    "patch",
    "dim",
    "heads",
    "enc_depth",
    "enc_steps",
    "ae_steps",
    "batch_size",
    "lr",
    "warmup",
    "device",
)
PROBE_ARGS = ("test_scenes", "features", "steps", "num_pictures")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the study; returns the document written to ``<out>/results.json``."""
    ap = parser(
        "depth_probe", __doc__.split("\n")[0], seeds=3, batch_size=32, threads=1, device=True
    )
    ap.add_argument("--train-scenes", type=int, default=800)
    ap.add_argument("--test-scenes", type=int, default=200)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--angle", type=float, default=30.0, help="side-view rotation, degrees")
    ap.add_argument("--patch", type=int, default=8)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--enc-depth", type=int, default=4)
    ap.add_argument("--features", type=int, default=16, help="DPT features")
    ap.add_argument("--enc-steps", type=int, default=450)
    ap.add_argument("--ae-steps", type=int, default=200)
    ap.add_argument("--steps", type=int, default=250, help="probe training steps")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--no-control", action="store_true", help="skip probe (c)")
    ap.add_argument("--num-pictures", type=int, default=4)
    ap.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="scene cache (default outputs/cache/depth_probe_scenes; with --quick <out>/data)",
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.train_scenes, args.test_scenes, args.seeds = 16, 6, 2
        args.enc_steps = args.ae_steps = args.steps = 3
        args.batch_size, args.warmup, args.num_pictures = 8, 1, 2
    t0 = start(args)
    probes = PROBES[:2] if args.no_control else PROBES
    data_dir = args.data_dir or (
        args.out / "data" if args.quick else Path("outputs/cache/depth_probe_scenes")
    )
    print(
        f"depth probe study: {args.train_scenes} train / {args.test_scenes} test scenes, "
        f"{args.size} px, probes {probes}, {args.seeds} seeds x {args.steps} steps",
        flush=True,
    )
    train = load_scenes(
        data_dir / "train", list(range(args.train_scenes)), size=args.size, angle=args.angle
    )
    test_seeds = [TEST_SEED_OFFSET + i for i in range(args.test_scenes)]
    test = load_scenes(data_dir / "test", test_seeds, size=args.size, angle=args.angle)
    timings = {"scenes": time.perf_counter() - t0}
    t = time.perf_counter()
    enc_config = {k: getattr(args, k) for k in ENCODER_ARGS}
    enc = frozen(
        args.out / "encoders" / "depth_vit",
        DepthViT,
        enc_config,
        lambda: train_encoder(train, args),
    )
    ae = frozen(
        args.out / "encoders" / "autoencoder",
        ImageAutoencoder,
        enc_config,
        lambda: train_autoencoder(train, args),
    )
    timings["encoders"] = time.perf_counter() - t

    tr_tok, tr_z = encode(train, enc, ae, device=args.device)
    te_tok, te_z = encode(test, enc, ae, device=args.device)
    mean, std = tr_z.mean(dim=(0, 2, 3), keepdim=True), tr_z.std(dim=(0, 2, 3), keepdim=True)

    def tokens_of(z: Tensor) -> Tensor:  # normalise like a VAE's shift / scale, then pack
        return rearrange(pack_latents((z - mean) / std), "(n v) m c -> n v m c", v=2)

    grid = (enc.grid, enc.grid)
    feats = {
        "grid": grid,
        "train_tokens": tr_tok,
        "train_latents": tokens_of(tr_z),
        "train_depth": train["depth"][:, :1],
        "test_tokens": te_tok,
        "test_latents": tokens_of(te_z),
        "test_depth": test["depth"][:, :1],
    }
    latent_grid = (tr_z.shape[-2] // 2, tr_z.shape[-1] // 2)

    # a probe's unit depends on the frozen encoders (their weights' hashes) and its own flags
    weights = {
        name: sha256_file(args.out / "encoders" / name / "model.safetensors")
        for name in ("depth_vit", "autoencoder")
    }
    probe_config = {**enc_config, **{k: getattr(args, k) for k in PROBE_ARGS}, **weights}

    def run(p: str, seed: int) -> dict[str, Any]:
        key = f"{p}_seed{seed}"

        def compute() -> dict[str, Any]:
            result, pictures = train_probe(p, seed, feats, args)
            save_tensors(args.out / "units" / f"{key}.safetensors", pictures)
            return result

        r = unit(args.out, key, {"probe": p, "seed": seed, **probe_config}, compute)
        print(
            f"  {p:13s} seed {seed}: abs_rel {r['metrics']['abs_rel']:.4f} "
            f"rmse {r['metrics']['rmse']:.4f} delta1 {r['metrics']['delta1']:.4f} "
            f"({r['train_seconds']:.0f} s)",
            flush=True,
        )
        return r

    t = time.perf_counter()
    runs = {p: [] for p in probes}
    for seed in range(args.seeds):
        for p in probes:
            runs[p].append(run(p, seed))
    timings["probes"] = time.perf_counter() - t

    by_probe: dict[str, Any] = {}
    for p in probes:
        entry = {m: _mean_std([r["metrics"][m] for r in runs[p]]) for m in METRICS}
        entry["median_aligned"] = {
            m: _mean_std([r["median_metrics"][m] for r in runs[p]]) for m in METRICS
        }
        entry["final_loss"] = _mean_std([r["final_loss"] for r in runs[p]])
        entry["train_seconds"] = _mean_std([r["train_seconds"] for r in runs[p]])
        entry["trainable_parameters"] = runs[p][0]["trainable_parameters"]
        entry["num_images"] = runs[p][0]["metrics"]["num_images"]
        by_probe[p] = entry
    g3t_beats = beats(by_probe)
    results = {
        "alignment": "none",
        "max_depth": MAX_DEPTH,
        "probes": {p: LABELS[p] for p in probes},
        "g3t_beats_mono": g3t_beats,
        "g3t_beats_mono_on_every_metric": all(g3t_beats.values()),
        "g3t_beats_mono_beyond_seed_std": {
            m: g3t_beats[m] and _clear(by_probe, m) for m in METRICS
        },
        "encoder_grid": list(grid),
        "latent_grid": list(latent_grid),
        "stage_seconds": timings,
        "by_probe": by_probe,
    }

    def plot(doc: dict, path: Path) -> None:
        k = args.num_pictures
        first = {p: load_tensors(args.out / "units" / f"{p}_seed0.safetensors") for p in PROBES[:2]}
        rows = {
            "rgb": test["rgb"][:k, 0].float() / 255.0,
            "gt": test["depth"][:k, 0],
            "mono": first["mono"]["pred"][:, 0],
            "g3t": first["g3t"]["pred"][:, 0],
            "gate": first["g3t"]["gate"][..., 0],
        }
        picture(rows, path, latent_grid)

    print()
    return finish(
        "depth_probe",
        args,
        argv,
        results,
        table=markdown_table(by_probe, probes, args.seeds),
        started=t0,
        plot=plot,
    )


if __name__ == "__main__":
    main()
