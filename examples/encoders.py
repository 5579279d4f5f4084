"""Small frozen encoders that stand in for VGGT and the diffusion VAE at CPU scale.

Glossary: B batch, H x W image, h x w patch/latent grid, N = h*w tokens, C channels.

* :class:`DepthViT` is the monocular geometry encoder (the VGGT stand-in): a timm
  ``VisionTransformer`` trained from scratch on metric depth of the simulator's renders with a
  :class:`geometry.depth.dpt.DPTHead`, then frozen. Its last-layer patch tokens are ``phi_vggt``.
* :class:`ImageAutoencoder` is the latent space of the views (the VAE stand-in): a small
  convolutional autoencoder with a 16-channel latent at 1/8 resolution, trained to reconstruct
  scene images, then frozen. Its latents are packed 2x2 into ``[B, hw/4, 64]`` tokens with
  :func:`geometry.adapters.pack_latents`, exactly as FLUX/LongCat latents are.

Both train in a minute or two on 2 CPU cores (:func:`train_depth_encoder`,
:func:`train_autoencoder`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from safetensors import safe_open
from timm.models.vision_transformer import VisionTransformer
from torch import Tensor, nn

from examples.checkpoint import optimizer_from_tensors, optimizer_tensors
from geometry.adapters.latents import pack_latents
from geometry.depth.dpt import DPTHead
from geometry.io.atomic import load_tensors, read_json, save_tensors, write_json
from geometry.io.checkpoint import PretrainedMixin
from geometry.io.config import retire_options
from geometry.layers.shapes import check_shape

__all__ = [
    "DepthViT",
    "ImageAutoencoder",
    "to_float_image",
    "train_autoencoder",
    "train_depth_encoder",
]


MAX_DEPTH = 4.0  # metres: the DPT head's sigmoid bound (the tabletop scenes lie within 2 m)


def to_float_image(images: Tensor) -> Tensor:
    """uint8 ``[..., 3, H, W]`` in 0..255 (or float in [0, 1]) -> float32 in [-1, 1]."""
    x = images.float()
    if images.dtype == torch.uint8:
        x = x / 255.0
    return x * 2.0 - 1.0


class DepthViT(PretrainedMixin, nn.Module):
    """Monocular geometry encoder: ViT tokens plus a DPT depth head used for pre-training.

    Args:
        image_size: input side ``H = W``.
        patch_size: ViT patch size; the grid is ``image_size // patch_size``.
        dim: token channels ``Cv``.
        depth: transformer blocks.
        num_heads: attention heads.
    """

    @classmethod
    def _upgrade_config(cls, config: dict, *, where: str) -> dict:
        return retire_options(config, {"max_depth": MAX_DEPTH}, owner=cls.__name__, where=where)

    def __init__(
        self,
        *,
        image_size: int = 96,
        patch_size: int = 16,
        dim: int = 128,
        depth: int = 4,
        num_heads: int = 4,
    ) -> None:
        super().__init__()
        self.image_size, self.dim = image_size, dim
        self.grid = image_size // patch_size
        self.vit = VisionTransformer(
            img_size=image_size,
            patch_size=patch_size,
            embed_dim=dim,
            depth=depth,
            num_heads=num_heads,
            num_classes=0,
            global_pool="",
            class_token=False,
            qkv_bias=True,
        )
        self.depth_head = DPTHead(
            dim,
            features=32,
            out_channels=(16, 32, 64, 64),
            patch_size=patch_size,
            activation="sigmoid",
            max_depth=MAX_DEPTH,
        )

    def tokens(self, images: Tensor) -> Tensor:
        """``images [B, 3, H, W]`` (uint8 or float in [0, 1]) -> patch tokens ``[B, N, Cv]``."""
        check_shape("images", images, ("B", 3, self.image_size, self.image_size))
        return self.vit.forward_features(to_float_image(images))

    def forward(self, images: Tensor) -> Tensor:
        """Metric depth ``[B, 1, H, W]`` predicted from the last layer's tokens."""
        tok = self.tokens(images)
        return self.depth_head(
            tok, grid=(self.grid, self.grid), image_size=(self.image_size, self.image_size)
        )


class ImageAutoencoder(PretrainedMixin, nn.Module):
    """Convolutional autoencoder with a ``[16, H/8, W/8]`` latent (a VAE stand-in, no KL).

    Args:
        latent_channels: latent channels (16 as FLUX/LongCat's VAE).
        width: channels of the first conv stage.
    """

    def __init__(self, *, latent_channels: int = 16, width: int = 32) -> None:
        super().__init__()
        self.latent_channels = latent_channels
        w = width

        def down(i: int, o: int) -> nn.Module:
            return nn.Sequential(nn.Conv2d(i, o, 4, 2, 1), nn.GroupNorm(8, o), nn.SiLU())

        def up(i: int, o: int) -> nn.Module:
            return nn.Sequential(nn.ConvTranspose2d(i, o, 4, 2, 1), nn.GroupNorm(8, o), nn.SiLU())

        self.encoder = nn.Sequential(
            down(3, w), down(w, 2 * w), down(2 * w, 4 * w), nn.Conv2d(4 * w, latent_channels, 1)
        )
        self.decoder = nn.Sequential(
            nn.Conv2d(latent_channels, 4 * w, 1),
            up(4 * w, 2 * w),
            up(2 * w, w),
            up(w, w),
            nn.Conv2d(w, 3, 3, padding=1),
        )
        # latent normalisation (as a VAE's shift/scale), set from data after training
        self.register_buffer("latent_shift", torch.zeros(()))
        self.register_buffer("latent_scale", torch.ones(()))

    def encode(self, images: Tensor) -> Tensor:
        """``[B, 3, H, W]`` -> normalised latent ``[B, 16, H/8, W/8]``."""
        check_shape("images", images, ("B", 3, None, None))
        z = self.encoder(to_float_image(images))
        return (z - self.latent_shift) / self.latent_scale

    def decode(self, z: Tensor) -> Tensor:
        """Normalised latent -> image in [-1, 1]."""
        return self.decoder(z * self.latent_scale + self.latent_shift)

    def encode_tokens(self, images: Tensor) -> Tensor:
        """``[B, 3, H, W]`` -> packed latent tokens ``[B, (H/16)(W/16), 64]``."""
        return pack_latents(self.encode(images))

    def forward(self, images: Tensor) -> Tensor:
        return self.decode(self.encode(images))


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
