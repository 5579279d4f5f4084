"""The pre-training loops of the frozen priors, apart from the models they train.

* :func:`fit_with_budget` is the loop they share: seeded random batches, a step or wall-clock
  budget, resumable state written atomically, then the model frozen.
* :func:`train_depth_encoder` fits :class:`examples.policies.multiview.encoders.DepthViT` (the VGGT
  stand-in) to metric depth; :func:`train_autoencoder` fits
  :class:`examples.policies.multiview.encoders.ImageAutoencoder` (the VAE stand-in) to reconstruct
  scene images; :func:`train_synthesizer` fits
  :class:`examples.policies.multiview.synthesizer.LatentViewSynthesizer` (the image-edit stand-in)
  to map the main image to the side views' latents, and :func:`evaluate_synthesizer` scores it.
* :func:`train_semantic_encoder` fits the policy's semantic encoder
  (:class:`examples.policies.multiview.semantic.SemanticEncoder`, the VLM's place) with a
  :class:`examples.policies.multiview.modeling.StateProbe` to locate the scene's object and goal
  from the images and the instruction; :func:`localisation_errors` scores such estimates in
  centimetres against the blind guess.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from safetensors import safe_open
from torch import Tensor, nn

from examples.policies.multiview.encoders import (
    MAX_DEPTH,
    DepthViT,
    ImageAutoencoder,
    to_float_image,
)
from examples.policies.multiview.synthesizer import LatentViewSynthesizer
from examples.train.checkpoint import optimizer_from_tensors, optimizer_tensors
from examples.train.schedule import cosine_with_warmup
from geometry.io.atomic import load_tensors, read_json, save_tensors, write_json
from geometry.layers.shapes import check_shape

__all__ = [
    "evaluate_synthesizer",
    "fit_with_budget",
    "localisation_errors",
    "predict_targets",
    "train_autoencoder",
    "train_depth_encoder",
    "train_semantic_encoder",
    "train_synthesizer",
]


def fit_with_budget(
    model: nn.Module,
    batch_loss: Callable[[Tensor], Tensor],
    num_samples: int,
    *,
    optimizer: torch.optim.Optimizer,
    seconds: float,
    max_steps: int,
    batch_size: int,
    seed: int,
    label: str,
    lr_scale: Callable[[int, float], float] | None = None,
    log: Callable[[str], None] = print,
    resume: Path | None = None,
    save_every: int = 200,
) -> dict[str, float]:
    """The pre-training loop shared by the frozen encoders: random batches of sample indices
    from a generator seeded by ``(seed, step)``, until ``max_steps`` or ``seconds`` run out,
    then the model is frozen (eval mode, no gradients).

    With ``resume``, the loop's state (weights, optimizer moments, the global RNG, the step,
    the recent losses and the seconds spent) is written atomically to that folder every
    ``save_every`` steps and when the loop ends; a later call with the same folder and
    settings continues from the last state written, and a finished one returns at once. With
    a step budget (``seconds=math.inf``) the resumed run ends with the same weights as an
    uninterrupted one; with a wall-clock budget the seconds already spent count against it.

    Args:
        model: the module being trained (trainable while the loop runs).
        batch_loss: ``indices [batch_size] -> scalar loss``.
        num_samples: indices are drawn from ``range(num_samples)``.
        optimizer: over ``model``'s parameters; its groups' ``"lr"`` are the base rates.
        seconds: wall-clock budget.
        max_steps: step budget.
        batch_size: indices per step.
        seed: batch-order seed.
        label: name in the progress log.
        lr_scale: ``(step, progress) -> multiplier`` of the base learning rates, where
            ``progress = max(step / max_steps, elapsed / seconds)``; ``None`` keeps them.
        log: progress printer (every 200 steps).
        resume: a folder for the loop's resumable state (created if missing); ``None``
            keeps nothing.
        save_every: steps between two writes of the state.

    Returns:
        ``steps``, ``loss`` (last batch), ``loss_avg`` (mean of the last 50), ``seconds``.

    Raises:
        ValueError: ``resume`` holds the state of a loop with other settings (named, with
            both values), or ``save_every`` is not positive.
    """
    if save_every < 1:
        raise ValueError(f"save_every must be a positive number of steps; got {save_every}")
    base = [g["lr"] for g in optimizer.param_groups]
    model.train().requires_grad_(True)
    settings = {
        "label": label,
        "max_steps": max_steps,
        "seconds_budget": str(seconds),
        "batch_size": batch_size,
        "seed": seed,
        "num_samples": num_samples,
    }
    done, spent, loss_value, recent, finished = 0, 0.0, 0.0, [], False
    if resume is not None and (Path(resume) / _LOOP_JSON).exists():
        state = _load_loop_state(Path(resume), model, optimizer, settings)
        done, spent, finished = state["next_step"], state["seconds"], state["finished"]
        loss_value, recent = state["loss"], state["recent"]
        log(f"  {label}: {'finished' if finished else 'resuming'} at step {done} from {resume}")
    t0 = time.perf_counter() - spent
    for step in range(done, max_steps if not finished else done):
        if lr_scale is not None:
            progress = max(step / max_steps, (time.perf_counter() - t0) / seconds)
            for group, lr in zip(optimizer.param_groups, base):
                group["lr"] = lr * lr_scale(step, progress)
        g = torch.Generator().manual_seed(seed * 100_003 + step)
        loss = batch_loss(torch.randint(0, num_samples, (batch_size,), generator=g))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        loss_value, done = loss.item(), step + 1
        recent = [*recent[-49:], loss_value]
        if step % 200 == 0:
            log(f"  {label} step {step}: loss {loss_value:.4f}")
        finished = done == max_steps or time.perf_counter() - t0 > seconds
        if resume is not None and (finished or done % save_every == 0):
            state = {"next_step": done, "finished": finished, "loss": loss_value}
            state |= {"recent": recent, "seconds": time.perf_counter() - t0}
            _save_loop_state(Path(resume), model, optimizer, settings | state)
        if finished:
            break
    model.eval().requires_grad_(False)
    return {
        "steps": done,
        "loss": loss_value,
        "loss_avg": sum(recent) / max(len(recent), 1),
        "seconds": time.perf_counter() - t0,
    }


_LOOP_TENSORS = "loop_state.safetensors"


_LOOP_JSON = "loop_state.json"


def _save_loop_state(
    folder: Path, model: nn.Module, optimizer: torch.optim.Optimizer, state: dict[str, Any]
) -> None:
    """Write the tensors first and the JSON last: the JSON names the step they hold."""
    folder.mkdir(parents=True, exist_ok=True)
    sd = optimizer.state_dict()
    tensors = {f"model/{k}": v for k, v in model.state_dict().items()}
    tensors |= optimizer_tensors(sd)
    tensors["rng/torch"] = torch.get_rng_state()
    save_tensors(folder / _LOOP_TENSORS, tensors, metadata={"next_step": str(state["next_step"])})
    write_json(folder / _LOOP_JSON, {**state, "param_groups": sd["param_groups"]})


def _load_loop_state(
    folder: Path, model: nn.Module, optimizer: torch.optim.Optimizer, settings: dict[str, Any]
) -> dict[str, Any]:
    state = read_json(folder / _LOOP_JSON)
    for key, want in settings.items():
        if state.get(key) != want:
            raise ValueError(
                f"resume={folder} holds the state of a loop with {key}={state.get(key)!r}, this "
                f"loop has {key}={want!r}: remove the folder or use the same settings"
            )
    with safe_open(str(folder / _LOOP_TENSORS), framework="pt") as f:
        step = (f.metadata() or {}).get("next_step")
    if step != str(state["next_step"]):
        raise ValueError(
            f"resume={folder}: {_LOOP_TENSORS} holds step {step}, {_LOOP_JSON} step "
            f"{state['next_step']} (a write was cut short): remove the folder"
        )
    tensors = load_tensors(folder / _LOOP_TENSORS)
    model.load_state_dict(
        {k.removeprefix("model/"): v for k, v in tensors.items() if k.startswith("model/")}
    )
    opt_state = optimizer_from_tensors(tensors)
    optimizer.load_state_dict({"state": opt_state, "param_groups": state["param_groups"]})
    torch.set_rng_state(tensors["rng/torch"])
    return state


def train_depth_encoder(
    model: DepthViT,
    images: Tensor,
    depth: Tensor,
    *,
    seconds: float = 90.0,
    max_steps: int = 3000,
    batch_size: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
    log: Callable[[str], None] = print,
    resume: Path | None = None,
) -> dict[str, float]:
    """Train on ``images [N, 3, H, W]`` uint8 and metric ``depth [N, 1, H, W]``; freeze after.

    The loss is the mean absolute log-depth error over pixels with finite depth within the
    head's range (background pixels at the far plane are clamped to :data:`MAX_DEPTH`).
    ``resume`` is a folder for the loop's resumable state (:func:`fit_with_budget`).
    """
    check_shape("images", images, ("N", 3, model.image_size, model.image_size))
    check_shape("depth", depth, (images.shape[0], 1, model.image_size, model.image_size))
    model.requires_grad_(True)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    max_d = MAX_DEPTH

    def batch_loss(idx: Tensor) -> Tensor:
        gt = depth[idx].float().clamp(0.05, max_d * 0.999)
        pred = model(images[idx]).clamp_min(1e-3)
        return (pred.log() - gt.log()).abs().mean()

    return fit_with_budget(
        model,
        batch_loss,
        images.shape[0],
        optimizer=opt,
        seconds=seconds,
        max_steps=max_steps,
        batch_size=batch_size,
        seed=seed,
        label="depth encoder",
        log=log,
        resume=resume,
    )


def train_autoencoder(
    model: ImageAutoencoder,
    images: Tensor,
    *,
    seconds: float = 60.0,
    max_steps: int = 3000,
    batch_size: int = 32,
    lr: float = 2e-3,
    seed: int = 0,
    log: Callable[[str], None] = print,
    resume: Path | None = None,
) -> dict[str, float]:
    """Train on uint8 ``images [N, 3, H, W]`` with an L1 + MSE loss, set the latent shift and
    scale to the latent's mean and std, and freeze. ``resume`` is a folder for the loop's
    resumable state (:func:`fit_with_budget`)."""
    check_shape("images", images, ("N", 3, None, None))
    model.requires_grad_(True)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)

    def batch_loss(idx: Tensor) -> Tensor:
        x = to_float_image(images[idx])
        rec = model(images[idx])
        return F.l1_loss(rec, x) + F.mse_loss(rec, x)

    info = fit_with_budget(
        model,
        batch_loss,
        images.shape[0],
        optimizer=opt,
        seconds=seconds,
        max_steps=max_steps,
        batch_size=batch_size,
        seed=seed,
        label="autoencoder",
        log=log,
        resume=resume,
    )
    with torch.no_grad():
        z = torch.cat(
            [
                model.encoder(to_float_image(images[i : i + 256]))
                for i in range(0, min(len(images), 2048), 256)
            ]
        )
        model.latent_shift.fill_(z.mean().item())
        model.latent_scale.fill_(z.std().item())
    return info


def _check_data(model: LatentViewSynthesizer, main_images: Tensor, side_latents: Tensor) -> None:
    s = model.image_size
    dims = check_shape("main_images", main_images, ("N", 3, s, s))
    check_shape(
        "side_latents",
        side_latents,
        ("N", model.num_views, model.num_tokens, model.latent_dim),
        dims,
    )


@torch.no_grad()
def _mean_latent(side_latents: Tensor, chunk: int = 1024) -> Tensor:
    """``[N, V, M, Cz]`` (any float dtype) -> the float32 mean over frames ``[V, M, Cz]``."""
    n = len(side_latents)
    return sum(side_latents[i : i + chunk].float().sum(0) for i in range(0, n, chunk)) / n


def train_synthesizer(
    model: LatentViewSynthesizer,
    main_images: Tensor,
    side_latents: Tensor,
    *,
    seconds: float = 120.0,
    max_steps: int = 5000,
    batch_size: int = 32,
    lr: float = 1e-3,
    weight_decay: float = 0.01,
    warmup_steps: int = 50,
    seed: int = 0,
    log: Callable[[str], None] = print,
    resume: Path | None = None,
) -> dict[str, float]:
    """Regress ``side_latents [N, V, M, Cz]`` from ``main_images [N, 3, S, S]`` uint8 with an
    L2 loss, for ``seconds`` or ``max_steps``; freeze after.

    Sets ``model.latent_mean`` to the targets' per-view, per-token mean first (the model's
    output offset). AdamW with a linear warm-up over ``warmup_steps`` and a cosine decay to 0
    over whichever budget binds first (the schedule's progress is ``max(step / max_steps,
    elapsed / seconds)``). Batches are drawn from a generator seeded by ``seed`` and the step,
    so with ``seconds=math.inf`` (only the step budget binds) a run is exactly reproducible.
    ``resume`` is a folder for the loop's resumable state (:func:`fit_with_budget`).

    Returns:
        ``steps``, ``loss`` (the last batch's MSE), ``loss_avg`` (mean of the last 50 steps' MSE),
        ``seconds``.
    """
    _check_data(model, main_images, side_latents)
    n = len(side_latents)
    model.latent_mean.copy_(_mean_latent(side_latents))
    model.requires_grad_(True)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)

    def lr_scale(step: int, progress: float) -> float:
        # the cosine runs over whichever budget (steps or seconds) binds first
        return cosine_with_warmup(step, warmup=warmup_steps, total=max_steps, progress=progress)

    def batch_loss(idx: Tensor) -> Tensor:
        return F.mse_loss(model(main_images[idx]), side_latents[idx].float())

    return fit_with_budget(
        model,
        batch_loss,
        n,
        optimizer=opt,
        seconds=seconds,
        max_steps=max_steps,
        batch_size=batch_size,
        seed=seed,
        label="view synthesizer",
        lr_scale=lr_scale,
        log=log,
        resume=resume,
    )


@torch.no_grad()
def evaluate_synthesizer(
    model: LatentViewSynthesizer,
    main_images: Tensor,
    side_latents: Tensor,
    *,
    autoencoder: ImageAutoencoder | None = None,
    batch_size: int = 256,
) -> dict[str, float | list[float]]:
    """Latent MSE of the synthesiser on ``(main_images, side_latents)`` and of trivial baselines.

    Args:
        model: the (trained) synthesiser.
        main_images: ``[N, 3, S, S]`` uint8, typically held-out frames.
        side_latents: ``[N, V, M, Cz]`` the rendered side views' latents.
        autoencoder: the frozen autoencoder that made ``side_latents``; enables the copy baseline.

    Returns:
        ``mse``; ``mse_per_view`` (list of V); ``mse_mean_baseline`` (predicting
        ``model.latent_mean``, the *training* set's mean latent, for every frame);
        ``mse_mean_oracle`` (predicting these frames' own mean: the best constant, a lower
        bound for any input-independent predictor); ``mse_copy_baseline`` (predicting the
        main view's own latent ``autoencoder.encode_tokens(main)`` for each view; NaN without
        an autoencoder); ``r2 = 1 - mse / mse_mean_oracle`` (fraction of the latents' variance
        explained); ``frames``.
    """
    _check_data(model, main_images, side_latents)
    model.eval()
    n, v = side_latents.shape[:2]
    sq = torch.zeros(v, dtype=torch.float64)  # per-view sums of squared error
    sq_mean = torch.zeros((), dtype=torch.float64)
    sq_copy = torch.zeros((), dtype=torch.float64)
    for i in range(0, n, batch_size):
        x, z = main_images[i : i + batch_size], side_latents[i : i + batch_size].float()
        sq += (model(x) - z).pow(2).sum(dim=(0, 2, 3)).double()
        sq_mean += (model.latent_mean - z).pow(2).sum().double()
        if autoencoder is not None:
            autoencoder.eval()
            sq_copy += (autoencoder.encode_tokens(x)[:, None] - z).pow(2).sum().double()
    per = n * model.num_tokens * model.latent_dim
    # the best constant: these frames' own per-view, per-token mean (two passes)
    mu = _mean_latent(side_latents)
    sq_oracle = sum(
        (side_latents[i : i + 1024].float() - mu).pow(2).sum().double() for i in range(0, n, 1024)
    )
    mse_per_view = (sq / per).tolist()
    mse = float(sq.sum() / (per * v))
    oracle = float(sq_oracle / (per * v))
    return {
        "mse": mse,
        "mse_per_view": mse_per_view,
        "mse_mean_baseline": float(sq_mean / (per * v)),
        "mse_mean_oracle": oracle,
        "mse_copy_baseline": float(sq_copy / (per * v))
        if autoencoder is not None
        else float("nan"),
        "r2": 1.0 - mse / oracle if oracle > 0 else float("nan"),
        "frames": n,
    }


def train_semantic_encoder(
    encoder: nn.Module,
    probe: nn.Module,
    images: Tensor,
    ids: Tensor,
    mask: Tensor,
    targets: Tensor,
    *,
    seconds: float = math.inf,
    max_steps: int = 3000,
    batch_size: int = 32,
    lr: float = 3e-4,
    weight_decay: float = 1e-4,
    warmup_steps: int = 50,
    shift: int = 4,
    seed: int = 0,
    log: Callable[[str], None] = print,
    resume: Path | None = None,
    save_every: int = 200,
) -> dict[str, float]:
    """Train ``encoder`` (a :class:`~examples.policies.multiview.semantic.SemanticEncoder`) and
    ``probe`` (tokens ``[B, L, C]`` and their mask -> ``[B, K]``) to regress standardised
    ``targets [N, K]`` (the object's and the goal's positions) from ``images [N, I, 3, S, S]``
    uint8 and the instruction ``ids [N, T]`` / ``mask [N, T]``, with an L2 loss; freeze after.

    Each sample's images are shifted by up to ``shift`` pixels (the policy's augmentation,
    :func:`examples.train.features.random_shift`, drawn from the global RNG, which
    :func:`fit_with_budget` saves and restores, so a resumed run ends bit for bit where an
    uninterrupted one does). AdamW with a linear warm-up and a cosine decay over the budget.

    Returns:
        ``steps``, ``loss``, ``loss_avg`` (mean of the last 50 steps), ``seconds``.
    """
    from examples.train.features import random_shift

    s = encoder.image_size
    dims = check_shape("images", images, ("N", encoder.num_images, 3, s, s))
    check_shape("ids", ids, ("N", "T"), dims)
    check_shape("mask", mask, ("N", "T"), dims)
    check_shape("targets", targets, ("N", "K"), dims)
    if images.dtype != torch.uint8:
        raise ValueError(f"images must be uint8; got {images.dtype}")
    if not torch.isfinite(targets).all():
        raise ValueError("targets hold non-finite values")
    model = nn.ModuleDict({"encoder": encoder, "probe": probe})
    model.requires_grad_(True)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)

    def lr_scale(step: int, progress: float) -> float:
        return cosine_with_warmup(step, warmup=warmup_steps, total=max_steps, progress=progress)

    def batch_loss(idx: Tensor) -> Tensor:
        x = images[idx]
        x = random_shift(x.flatten(0, 1), shift, None).unflatten(0, x.shape[:2])
        tokens, valid = encoder(x, ids[idx], mask[idx])
        return F.mse_loss(probe(tokens, valid), targets[idx].float())

    return fit_with_budget(
        model,
        batch_loss,
        len(images),
        optimizer=opt,
        seconds=seconds,
        max_steps=max_steps,
        batch_size=batch_size,
        seed=seed,
        label="semantic encoder",
        lr_scale=lr_scale,
        log=log,
        resume=resume,
        save_every=save_every,
    )


@torch.no_grad()
def predict_targets(
    encoder: nn.Module,
    probe: nn.Module,
    images: Tensor,
    ids: Tensor,
    mask: Tensor,
    *,
    batch_size: int = 256,
) -> Tensor:
    """The probe's estimates ``[N, K]`` (in its standardised units) for ``images [N, I, 3, S,
    S]`` and the instruction ``ids`` / ``mask [N, T]``, in eval mode."""
    encoder.eval()
    probe.eval()
    out = [
        probe(
            *encoder(images[i : i + batch_size], ids[i : i + batch_size], mask[i : i + batch_size])
        )
        for i in range(0, len(images), batch_size)
    ]
    return torch.cat(out)


def localisation_errors(pred: Tensor, truth: Tensor) -> dict[str, float]:
    """Mean Euclidean error in centimetres of object and goal estimates, and of the blind guess.

    Args:
        pred: ``[N, 6]`` estimated object xyz and goal xyz, metres.
        truth: ``[N, 6]`` the true ones.

    Returns:
        ``object``, ``goal`` (the estimates' errors) and ``object_blind``, ``goal_blind``: the
        errors of a constant guess, the mean of ``truth`` itself (the best constant in squared
        error: what an estimate that ignores its input learns).
    """
    check_shape("pred", pred, ("N", 6))
    check_shape("truth", truth, (pred.shape[0], 6))
    pred, truth = pred.double(), truth.double()
    err = (pred - truth).reshape(-1, 2, 3).norm(dim=-1).mean(0) * 100
    blind = (truth - truth.mean(0)).reshape(-1, 2, 3).norm(dim=-1).mean(0) * 100
    return {
        "object": float(err[0]),
        "goal": float(err[1]),
        "object_blind": float(blind[0]),
        "goal_blind": float(blind[1]),
    }
