"""Depth study: does fusing side-view latents with G3T improve a DPT depth probe?

The paper's depth table at this machine's scale. On held-out seeded trimesh tabletop scenes
(:mod:`geometry.sim.scenes`: a main camera and two side cameras rotated by ``--angle`` degrees
about the scene centre, 64 px), a DPT probe (:class:`geometry.depth.dpt.DPTHead`) is trained on

* ``mono``: the patch tokens of a monocular geometry encoder of the main view, and
* ``g3t``: those tokens fused by :class:`g3t.G3T` with the latents of the two side views,

and, as a control, ``g3t_no_views``: the same G3T with every view masked (G3T's geometry-only
fallback), which has ``g3t``'s trainable parameters but none of its side-view information.

Stand-ins, trained here from scratch and then frozen:

* the monocular encoder (for VGGT) is a small timm ViT (patch 8, an 8 x 8 token grid plus a
  class token) trained on monocular depth of every view of the training scenes with a DPT
  head that is then thrown away;
* the view latents (for the diffusion VAE) come from a small convolutional autoencoder
  (factor 8, 16 channels, normalised per channel) trained to reconstruct the training scenes'
  images, packed 2 x 2 like the Flux / LongCat latents: 16 tokens of 64 channels per view.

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

Run: ``python -m examples.benchmarks.depth_probe`` (about 12 minutes on 2 CPU cores);
``--quick`` for a smoke run; ``--out DIR`` for ``table.md``, ``results.json`` and
``depth_probe.png``. Needs the ``scenes`` extra (trimesh, embreex) and matplotlib.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from examples.schedule import cosine_with_warmup
from g3t import G3T
from geometry.adapters.latents import pack_latents
from geometry.depth.dpt import DPTHead
from geometry.depth.metrics import METRICS, depth_metrics
from geometry.io.atomic import read_json, write_json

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


def images(rgb: Tensor) -> Tensor:
    """uint8 ``[.., 3, H, W]`` -> float in [0, 1]."""
    return rgb.float() / 255.0


# ----------------------------------------------------------------------------- stand-ins


class MonoEncoder(nn.Module):
    """A small timm ViT: ``images [B, 3, H, W] -> tokens [B, 1 + h*w, C]`` (class token first)."""

    def __init__(self, *, size: int, patch: int, dim: int, depth: int, heads: int) -> None:
        super().__init__()
        from timm.models.vision_transformer import VisionTransformer

        self.vit = VisionTransformer(
            img_size=size,
            patch_size=patch,
            num_classes=0,
            embed_dim=dim,
            depth=depth,
            num_heads=heads,
            mlp_ratio=2.0,
        )
        self.patch_start_idx = self.vit.num_prefix_tokens
        self.grid = (size // patch, size // patch)
        self.register_buffer("mean", torch.tensor([0.5, 0.5, 0.5])[:, None, None])
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25])[:, None, None])

    def forward(self, x: Tensor) -> Tensor:
        return self.vit.forward_features((x - self.mean) / self.std)


class TinyAutoencoder(nn.Module):
    """Convolutional autoencoder, factor 8: ``[B, 3, H, W] -> [B, 16, H/8, W/8] -> [B, 3, H, W]``.

    (``forward`` reconstructs; ``encoder`` alone gives the latent.)
    """

    def __init__(self, *, width: int = 32, latent_channels: int = 16) -> None:
        super().__init__()
        w = width
        self.encoder = nn.Sequential(
            nn.Conv2d(3, w, 3, stride=2, padding=1),
            nn.SiLU(),
            nn.Conv2d(w, w, 3, stride=2, padding=1),
            nn.SiLU(),
            nn.Conv2d(w, w, 3, stride=2, padding=1),
            nn.SiLU(),
            nn.Conv2d(w, latent_channels, 1),
        )
        self.decoder = nn.Sequential(
            nn.Conv2d(latent_channels, w, 3, padding=1),
            nn.SiLU(),
            nn.Upsample(scale_factor=2),
            nn.Conv2d(w, w, 3, padding=1),
            nn.SiLU(),
            nn.Upsample(scale_factor=2),
            nn.Conv2d(w, w, 3, padding=1),
            nn.SiLU(),
            nn.Upsample(scale_factor=2),
            nn.Conv2d(w, 3, 3, padding=1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.decoder(self.encoder(x))


def log_l1(pred: Tensor, gt: Tensor) -> Tensor:
    """Mean ``|ln pred - ln gt|`` over pixels with ``gt > 0``; ``pred, gt [B, 1, H, W]``."""
    valid = gt > 0
    diff = torch.log(pred.clamp(min=1e-4)) - torch.log(gt.clamp(min=1e-4))
    return diff.abs()[valid].mean()


def _schedule(opt: torch.optim.Optimizer, steps: int, warmup: int):
    return torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: cosine_with_warmup(i, warmup=warmup, total=steps)
    )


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


def train_encoder(data: dict[str, Tensor], args: argparse.Namespace) -> MonoEncoder:
    """Train the monocular encoder on every view's depth, then freeze it."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    enc = MonoEncoder(
        size=args.size, patch=args.patch, dim=args.dim, depth=args.enc_depth, heads=args.heads
    )
    head = probe_head(args.dim, args)
    x_all = rearrange(data["rgb"], "n v c h w -> (n v) c h w")
    d_all = rearrange(data["depth"], "n v h w -> (n v) 1 h w")
    params = [*enc.parameters(), *head.parameters()]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-4)
    sched = _schedule(opt, args.enc_steps, args.warmup)
    for _ in range(args.enc_steps):
        idx = torch.randint(len(x_all), (args.batch,), generator=g)
        x, d = images(x_all[idx]), d_all[idx]
        flip = torch.rand(len(idx), generator=g) < 0.5
        x = torch.where(flip[:, None, None, None], x.flip(-1), x)
        d = torch.where(flip[:, None, None, None], d.flip(-1), d)
        tokens = enc(x)
        loss = log_l1(head(tokens, grid=enc.grid, patch_start_idx=enc.patch_start_idx), d)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    print(f"  encoder: final train loss {loss.item():.4f}", flush=True)
    return enc.eval().requires_grad_(False)


def train_autoencoder(data: dict[str, Tensor], args: argparse.Namespace) -> TinyAutoencoder:
    """Train the image autoencoder on every view of the training scenes, then freeze it."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    ae = TinyAutoencoder()
    x_all = rearrange(data["rgb"], "n v c h w -> (n v) c h w")
    opt = torch.optim.AdamW(ae.parameters(), lr=2e-3, weight_decay=0.0)
    sched = _schedule(opt, args.ae_steps, args.warmup)
    for _ in range(args.ae_steps):
        x = images(x_all[torch.randint(len(x_all), (args.batch,), generator=g)])
        loss = F.mse_loss(ae(x), x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    print(f"  autoencoder: final reconstruction MSE {loss.item():.5f}", flush=True)
    return ae.eval().requires_grad_(False)


@torch.no_grad()
def encode(data: dict[str, Tensor], enc: MonoEncoder, ae: TinyAutoencoder, chunk: int = 128):
    """Frozen features of every sample.

    Returns:
        main-view tokens ``[n, 1 + N, C]`` and side-view latents ``[n * 2, 16, h, w]``.
    """
    tokens, latents = [], []
    for i in range(0, len(data["rgb"]), chunk):
        rgb = images(data["rgb"][i : i + chunk])
        tokens.append(enc(rgb[:, 0]))
        z = ae.encoder(rearrange(rgb[:, 1:], "n v c h w -> (n v) c h w"))
        latents.append(z)
    z = torch.cat(latents)
    return torch.cat(tokens), z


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
        """``tokens [B, 1 + N, C]``, ``latents [B, 2, M, 64]`` -> depth ``[B, 1, H, W]``, gate."""
        patches = tokens[:, 1:]
        if self.fuser is None:
            return self.head(patches, grid=self.grid), None
        view_mask = None
        if self.kind == "g3t_no_views":
            view_mask = torch.zeros(len(tokens), 2, dtype=torch.bool, device=tokens.device)
        out = self.fuser(patches, latents, view_mask=view_mask)
        n = patches.shape[1]
        return self.head(out.tokens[:, :n], grid=self.grid), out.gate


def train_probe(kind: str, seed: int, feats: dict[str, Tensor], args: argparse.Namespace):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)  # the same batches for every probe of a seed
    probe = Probe(kind, args, feats["grid"])
    opt = torch.optim.AdamW(probe.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = _schedule(opt, args.steps, args.warmup)
    n = len(feats["train_tokens"])
    t0 = time.perf_counter()
    for _ in range(args.steps):
        idx = torch.randint(n, (args.batch,), generator=g)
        pred, _ = probe(feats["train_tokens"][idx], feats["train_latents"][idx])
        loss = log_l1(pred, feats["train_depth"][idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    train_s = time.perf_counter() - t0
    probe.eval()
    preds, gates = [], []
    with torch.no_grad():
        for i in range(0, len(feats["test_tokens"]), 64):
            p, gate = probe(feats["test_tokens"][i : i + 64], feats["test_latents"][i : i + 64])
            preds.append(p)
            gates.append(gate)
    pred = torch.cat(preds)
    gt = feats["test_depth"]
    kw = dict(valid_mask=gt > 0, min_depth=1e-3, max_depth=MAX_DEPTH)
    metrics = depth_metrics(pred, gt, alignment="none", **kw)
    median = depth_metrics(pred, gt, alignment="median", **kw)
    trainable = sum(p.numel() for p in probe.parameters())
    gate = torch.cat(gates) if gates[0] is not None else None
    return {
        "metrics": metrics,
        "median_metrics": median,
        "final_loss": loss.item(),
        "train_seconds": train_s,
        "trainable_parameters": trainable,
        "pred": pred[: args.num_pictures],
        "gate": None if gate is None else gate[: args.num_pictures],
    }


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
    import matplotlib

    matplotlib.use("Agg")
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


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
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
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--no-control", action="store_true", help="skip probe (c)")
    ap.add_argument("--num-pictures", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: fastest when shared)")
    ap.add_argument("--out", type=Path, default=Path("outputs/benchmarks/depth_probe"))
    ap.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="scene cache (default outputs/cache/depth_probe_scenes; with --quick <out>/data)",
    )
    ap.add_argument("--quick", action="store_true", help="tiny smoke run")
    args = ap.parse_args(argv)
    if args.quick:
        args.train_scenes, args.test_scenes, args.seeds = 16, 6, 2
        args.enc_steps = args.ae_steps = args.steps = 3
        args.batch, args.warmup, args.num_pictures = 8, 1, 2
    torch.set_num_threads(args.threads)
    probes = PROBES[:2] if args.no_control else PROBES
    data_dir = args.data_dir or (
        args.out / "data" if args.quick else Path("outputs/cache/depth_probe_scenes")
    )
    t0 = time.perf_counter()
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
    enc = train_encoder(train, args)
    timings["encoder"] = time.perf_counter() - t
    t = time.perf_counter()
    ae = train_autoencoder(train, args)
    timings["autoencoder"] = time.perf_counter() - t

    tr_tok, tr_z = encode(train, enc, ae)
    te_tok, te_z = encode(test, enc, ae)
    mean, std = tr_z.mean(dim=(0, 2, 3), keepdim=True), tr_z.std(dim=(0, 2, 3), keepdim=True)

    def tokens_of(z: Tensor) -> Tensor:  # normalise like a VAE's shift / scale, then pack
        return rearrange(pack_latents((z - mean) / std), "(n v) m c -> n v m c", v=2)

    feats = {
        "grid": enc.grid,
        "train_tokens": tr_tok,
        "train_latents": tokens_of(tr_z),
        "train_depth": train["depth"][:, :1],
        "test_tokens": te_tok,
        "test_latents": tokens_of(te_z),
        "test_depth": test["depth"][:, :1],
    }
    latent_grid = (tr_z.shape[-2] // 2, tr_z.shape[-1] // 2)

    runs: dict[str, list[dict[str, Any]]] = {p: [] for p in probes}
    t = time.perf_counter()
    for seed in range(args.seeds):
        for p in probes:
            r = train_probe(p, seed, feats, args)
            runs[p].append(r)
            print(
                f"  {p:13s} seed {seed}: abs_rel {r['metrics']['abs_rel']:.4f} "
                f"rmse {r['metrics']['rmse']:.4f} delta1 {r['metrics']['delta1']:.4f} "
                f"({r['train_seconds']:.0f} s)",
                flush=True,
            )
    timings["probes"] = time.perf_counter() - t

    results: dict[str, Any] = {}
    for p in probes:
        entry = {m: _mean_std([r["metrics"][m] for r in runs[p]]) for m in METRICS}
        entry["median_aligned"] = {
            m: _mean_std([r["median_metrics"][m] for r in runs[p]]) for m in METRICS
        }
        entry["final_loss"] = _mean_std([r["final_loss"] for r in runs[p]])
        entry["train_seconds"] = _mean_std([r["train_seconds"] for r in runs[p]])
        entry["trainable_parameters"] = runs[p][0]["trainable_parameters"]
        entry["num_images"] = runs[p][0]["metrics"]["num_images"]
        results[p] = entry
    table = markdown_table(results, probes, args.seeds)
    print()
    print(table)
    g3t_beats = beats(results)
    args.out.mkdir(parents=True, exist_ok=True)
    timings["total"] = time.perf_counter() - t0
    report = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "alignment": "none",
        "max_depth": MAX_DEPTH,
        "probes": {p: LABELS[p] for p in probes},
        "g3t_beats_mono": g3t_beats,
        "g3t_beats_mono_on_every_metric": all(g3t_beats.values()),
        "g3t_beats_mono_beyond_seed_std": {m: g3t_beats[m] and _clear(results, m) for m in METRICS},
        "encoder_grid": list(enc.grid),
        "latent_grid": list(latent_grid),
        "seconds": timings,
        "torch": torch.__version__,
        "results": results,
    }
    write_json(args.out / "results.json", report)
    (args.out / "table.md").write_text(table)
    first = {p: runs[p][0] for p in probes}
    k = args.num_pictures
    picture(
        {
            "rgb": images(test["rgb"][:k, 0]),
            "gt": test["depth"][:k, 0],
            "mono": first["mono"]["pred"][:, 0],
            "g3t": first["g3t"]["pred"][:, 0],
            "gate": first["g3t"]["gate"][..., 0],
        },
        args.out / "depth_probe.png",
        latent_grid,
    )
    print(f"wrote {args.out}/results.json, table.md, depth_probe.png ({timings['total']:.0f} s)")
    return json.loads(json.dumps(report))


if __name__ == "__main__":
    main()
