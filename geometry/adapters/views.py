"""View sources: anything that turns a batch into per-view latent tokens ``[B, V, M, Cz]``.

- :class:`DiffusersEditViews` runs a diffusers image-edit pipeline (LongCat-Image-Edit defaults:
  "Rotate the camera view to the left" / "... right", 2 steps, 256 x 256,
  ``output_type="latent"``, never decoded) on ``images [B, 3, H, W]``;
- :class:`EncodedViews` encodes side views a simulator rendered, ``[B, V, 3, H, W]``, with a VAE.

``diffusers`` is imported only inside :meth:`DiffusersEditViews.from_pretrained` (the ``hf`` extra).
"""

from __future__ import annotations

import contextlib
import contextvars
import inspect
import os
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from einops import rearrange
from torch import Tensor, nn

from geometry.adapters.latents import normalize_latents, pack_latents, vae_shift_scale
from geometry.io.digest import _jsonable, module_digest
from geometry.layers.shapes import check_floating, check_shape

LONGCAT_PROMPTS = ("Rotate the camera view to the left", "Rotate the camera view to the right")

HF_INSTALL = "install the hf extra: pip install 'aml-g3t[hf]'"


@runtime_checkable
class ViewSource(Protocol):
    """Anything that maps a batch to per-view latent tokens ``[B, V, M, Cz]``."""

    num_views: int

    def __call__(self, images: Tensor) -> Tensor: ...

    def fingerprint(self) -> dict[str, Any]: ...


def _to_pil(image: Tensor) -> Any:
    from PIL import Image

    array = (image.detach().float().clamp(0, 1) * 255).round().to(torch.uint8)
    return Image.fromarray(rearrange(array, "c h w -> h w c").cpu().numpy())


# The calling context's output size for a patched ``calculate_dimensions``: a context
# variable, so each thread (and each asyncio task) sees only its own size.
_OUTPUT_SIZE: contextvars.ContextVar[tuple[int, int] | None] = contextvars.ContextVar(
    "geometry_view_output_size", default=None
)
_DISPATCH_LOCK = threading.Lock()
_DISPATCH_USERS: dict[str, int] = {}


class SizeDispatcher:
    """Stands in for a pipeline module's ``calculate_dimensions(target_area, ratio)``.

    Inside :func:`fixed_dimensions` it returns that context's ``(width, height)``; everywhere
    else (other threads, other callers) it calls the original function.
    """

    def __init__(self, original: Callable[[float, float], tuple[int, int]]) -> None:
        self.original = original

    def __call__(self, target_area: float, ratio: float) -> tuple[int, int]:
        size = _OUTPUT_SIZE.get()
        return self.original(target_area, ratio) if size is None else size


@contextlib.contextmanager
def fixed_dimensions(module: Any, height: int, width: int) -> Iterator[None]:
    """Make ``module.calculate_dimensions`` return ``(width, height)`` in this context only.

    The first caller installs a :class:`SizeDispatcher` (under a lock), the last one to leave
    puts the original function back, so concurrent calls at different sizes each get their
    own size and nobody else sees a change.
    """
    name = module.__name__
    with _DISPATCH_LOCK:
        if not isinstance(module.calculate_dimensions, SizeDispatcher):
            module.calculate_dimensions = SizeDispatcher(module.calculate_dimensions)
        _DISPATCH_USERS[name] = _DISPATCH_USERS.get(name, 0) + 1
    token = _OUTPUT_SIZE.set((width, height))
    try:
        yield
    finally:
        _OUTPUT_SIZE.reset(token)
        with _DISPATCH_LOCK:
            _DISPATCH_USERS[name] -= 1
            if not _DISPATCH_USERS[name]:
                del _DISPATCH_USERS[name]
                current = module.calculate_dimensions
                if isinstance(current, SizeDispatcher):
                    module.calculate_dimensions = current.original


class DiffusersEditViews:
    """Novel-view latents from a diffusers image-edit pipeline, one prompt per view.

    For each image and prompt the pipeline runs with ``output_type="latent"``; the packed
    latents it returns (normalised, as the transformer sees them) are the view's tokens and are
    never decoded. LongCat-Image-Edit's diffusers pipeline fixes its output area at 1024^2 and
    takes no ``height``/``width``; for it the adapter routes the pipeline module's
    ``calculate_dimensions`` through a dispatcher that returns ``(width, height)`` to this call
    only (see :func:`fixed_dimensions`; thread-safe, restored when the last call ends), so the
    output is ``height x width``. Pipelines that take ``height``/``width`` get them as
    arguments. Images go in one at a time (LongCat-Image-Edit accepts one prompt per call).

    Args:
        pipeline: a diffusers pipeline called as ``pipeline(image=PIL, prompt=str, ...)``
            returning ``.images`` (or a tuple) with the latents ``[1, M, Cz]`` (packed) or
            ``[1, C, h, w]`` (then packed here).
        prompts: one edit prompt per view (V = ``len(prompts)``).
        num_inference_steps: denoising steps (the paper: 2).
        height: output image height in pixels (the paper: 256, i.e. 256 tokens).
        width: output image width in pixels.
        guidance_scale: passed when not None (else the pipeline's default).
        negative_prompt: passed when not None.
        seed: each call draws its noise from ``torch.Generator().manual_seed(seed)``, so a
            sample's latents do not depend on its batch; None leaves the pipeline unseeded.
        generator_device: device of that generator.
        pipeline_kwargs: extra keyword arguments for every call.
    """

    def __init__(
        self,
        pipeline: Any,
        *,
        prompts: Sequence[str] = LONGCAT_PROMPTS,
        num_inference_steps: int = 2,
        height: int = 256,
        width: int = 256,
        guidance_scale: float | None = None,
        negative_prompt: str | None = None,
        seed: int | None = 0,
        generator_device: str = "cpu",
        pipeline_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not callable(pipeline):
            raise ValueError(f"pipeline must be callable; got {type(pipeline)}")
        if len(prompts) < 1:
            raise ValueError("prompts must hold one prompt per view")
        self.pipeline = pipeline
        self.prompts = tuple(prompts)
        self.num_views = len(self.prompts)
        self.num_inference_steps = num_inference_steps
        self.height, self.width = height, width
        self.guidance_scale, self.negative_prompt = guidance_scale, negative_prompt
        self.seed, self.generator_device = seed, generator_device
        self.pipeline_kwargs = dict(pipeline_kwargs or {})
        factor = int(getattr(pipeline, "vae_scale_factor", 8)) * 2
        if height % factor or width % factor:
            raise ValueError(
                f"height and width must be multiples of {factor} (VAE factor x 2x2 packing); "
                f"got {height}x{width}"
            )
        self.latent_size = (2 * height // factor, 2 * width // factor)
        self.num_tokens = (height // factor) * (width // factor)

    @classmethod
    def from_pretrained(
        cls,
        path: str | os.PathLike,
        *,
        pipeline_class: str = "LongCatImageEditPipeline",
        torch_dtype: torch.dtype | None = None,
        device: str | torch.device | None = None,
        **kwargs: Any,
    ) -> DiffusersEditViews:
        """Load a pipeline from a local folder (``local_files_only``) and wrap it.

        Args:
            path: a local copy of e.g. ``meituan-longcat/LongCat-Image-Edit``.
            pipeline_class: the diffusers class name.
            torch_dtype: e.g. ``torch.bfloat16``.
            device: where to move the pipeline.
            **kwargs: for the constructor (``prompts``, ``num_inference_steps``, ...).

        Raises:
            ImportError: when diffusers is missing, saying to install the ``hf`` extra.
        """
        try:
            import diffusers
        except ImportError as err:
            raise ImportError(f"DiffusersEditViews needs diffusers: {HF_INSTALL}") from err
        klass = getattr(diffusers, pipeline_class)
        pipeline = klass.from_pretrained(str(path), torch_dtype=torch_dtype, local_files_only=True)
        if device is not None:
            pipeline = pipeline.to(device)
        pipeline.set_progress_bar_config(disable=True)
        return cls(pipeline, **kwargs)

    def _size_control(self) -> tuple[dict[str, int], contextlib.AbstractContextManager]:
        params = inspect.signature(self.pipeline.__call__).parameters
        if "height" in params and "width" in params:
            return {"height": self.height, "width": self.width}, contextlib.nullcontext()
        module = sys.modules.get(type(self.pipeline).__module__)
        if module is not None and callable(getattr(module, "calculate_dimensions", None)):
            return {}, fixed_dimensions(module, self.height, self.width)
        return {}, contextlib.nullcontext()

    def fingerprint(self) -> dict[str, Any]:
        """What determines the latents: pipeline class and origin, prompts, steps, size, seed."""
        config = getattr(self.pipeline, "config", None)
        origin = getattr(self.pipeline, "name_or_path", None)
        if origin is None and isinstance(config, dict):
            origin = config.get("_name_or_path")
        return _jsonable(
            dict(
                kind="DiffusersEditViews",
                pipeline=type(self.pipeline).__name__,
                origin=origin,
                prompts=list(self.prompts),
                num_inference_steps=self.num_inference_steps,
                height=self.height,
                width=self.width,
                guidance_scale=self.guidance_scale,
                negative_prompt=self.negative_prompt,
                seed=self.seed,
                pipeline_kwargs=self.pipeline_kwargs,
            )
        )

    def _one(self, image: Tensor, prompt: str) -> Tensor:
        size_kwargs, context = self._size_control()
        kwargs: dict[str, Any] = dict(
            image=_to_pil(image),
            prompt=prompt,
            num_inference_steps=self.num_inference_steps,
            output_type="latent",
            **size_kwargs,
            **self.pipeline_kwargs,
        )
        if self.guidance_scale is not None:
            kwargs["guidance_scale"] = self.guidance_scale
        if self.negative_prompt is not None:
            kwargs["negative_prompt"] = self.negative_prompt
        if self.seed is not None:
            kwargs["generator"] = torch.Generator(self.generator_device).manual_seed(self.seed)
        with context:
            out = self.pipeline(**kwargs)
        latents = out.images if hasattr(out, "images") else out[0]
        if not isinstance(latents, Tensor):
            raise ValueError(
                f"{type(self.pipeline).__name__} returned {type(latents)}, not a latent tensor; "
                "it must honour output_type='latent'"
            )
        if latents.ndim == 4:
            latents = pack_latents(latents)
        check_shape("pipeline latents", latents, (1, "M", "Cz"))
        if latents.shape[1] != self.num_tokens:
            raise ValueError(
                f"{type(self.pipeline).__name__} returned {latents.shape[1]} latent tokens, not "
                f"{self.num_tokens} for {self.height}x{self.width}: it controls its own output "
                "size; resize its input or pass its size arguments through pipeline_kwargs"
            )
        return latents[0]

    @torch.no_grad()
    def __call__(self, images: Tensor) -> Tensor:
        """Latents of every view of every image.

        Args:
            images: ``[B, 3, H, W]`` in [0, 1].

        Returns:
            ``[B, V, M, Cz]`` (``[B, 2, 256, 64]`` with the defaults), float32 on the images'
            device.
        """
        check_shape("images", images, ("B", 3, "H", "W"))
        check_floating("images", images)
        out = [
            torch.stack([self._one(image, prompt) for prompt in self.prompts]) for image in images
        ]
        return torch.stack(out).float().to(images.device)


class EncodedViews(nn.Module):
    """Latent tokens of given side views, encoded with a VAE: ``[B, V, 3, H, W] -> [B, V, M, Cz]``.

    For simulators that render the extra cameras themselves. The encoder is a diffusers
    ``AutoencoderKL`` of any config, or any module whose ``encode(x)`` (``x`` in [-1, 1]) returns
    an object with ``.latent_dist`` (``.mode()`` / ``.sample(generator)``), an object with
    ``.latents``, or a tensor ``[n, C, h, w]``. Latents are normalised with the VAE's
    ``shift_factor`` / ``scaling_factor`` (or the given ``shift`` / ``scale``), then packed 2x2.

    Args:
        vae: the encoder.
        size: resize views to ``(H, W)`` first (bilinear, antialiased); None keeps them.
        sample: draw from the latent distribution instead of taking its mode.
        shift: overrides the VAE's ``shift_factor``.
        scale: overrides the VAE's ``scaling_factor``.
        pack: 2x2 packing (``Cz = 4C``); False gives one token per latent pixel (``Cz = C``).
        chunk_size: encode at most this many images at a time (bounds memory); None: all.
        freeze: no gradients into the VAE, which stays in eval mode.
    """

    def __init__(
        self,
        vae: nn.Module,
        *,
        size: int | Sequence[int] | None = None,
        sample: bool = False,
        shift: float | Tensor | None = None,
        scale: float | Tensor | None = None,
        pack: bool = True,
        chunk_size: int | None = None,
        freeze: bool = True,
    ) -> None:
        super().__init__()
        if not callable(getattr(vae, "encode", None)):
            raise ValueError(f"vae must have an encode(x) method; got {type(vae)}")
        self.vae = vae
        vae_shift, vae_scale = vae_shift_scale(vae)
        self.shift = vae_shift if shift is None else shift
        self.scale = vae_scale if scale is None else scale
        self.size = (
            (size, size) if isinstance(size, int) else (None if size is None else tuple(size))
        )
        self.sample, self.pack, self.chunk_size, self.freeze = sample, pack, chunk_size, freeze
        if freeze:
            vae.requires_grad_(False)
            vae.eval()

    def train(self, mode: bool = True) -> EncodedViews:
        super().train(mode)
        if self.freeze:
            self.vae.eval()
        return self

    def fingerprint(self, *, weights: bool = True) -> dict[str, Any]:
        """The VAE's class, config and (``weights=True``) weight digest, and these options."""
        config = getattr(self.vae, "config", None)
        return _jsonable(
            dict(
                kind="EncodedViews",
                vae=type(self.vae).__name__,
                config=dict(config) if isinstance(config, dict) else repr(config),
                weights=module_digest(self.vae) if weights else None,
                size=self.size,
                sample=self.sample,
                shift=self.shift.tolist() if isinstance(self.shift, Tensor) else self.shift,
                scale=self.scale.tolist() if isinstance(self.scale, Tensor) else self.scale,
                pack=self.pack,
            )
        )

    def encode(self, images: Tensor, *, generator: torch.Generator | None = None) -> Tensor:
        """``images [n, 3, H, W]`` in [0, 1] -> normalised latents ``[n, C, h, w]``."""
        check_shape("images", images, ("n", 3, "H", "W"))
        check_floating("images", images)
        if self.size is not None and tuple(images.shape[-2:]) != self.size:
            images = torch.nn.functional.interpolate(
                images, size=self.size, mode="bilinear", align_corners=False, antialias=True
            )
        chunks = images.split(self.chunk_size or images.shape[0])
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            latents = torch.cat([self._encode(c, generator) for c in chunks])
        return normalize_latents(latents.float(), shift=self.shift, scale=self.scale)

    def _encode(self, images: Tensor, generator: torch.Generator | None) -> Tensor:
        weight = next(iter(self.vae.parameters()), images)
        out = self.vae.encode((images * 2 - 1).to(weight.device, weight.dtype))
        if hasattr(out, "latent_dist"):
            dist = out.latent_dist
            return dist.sample(generator) if self.sample else dist.mode()
        if hasattr(out, "latents"):
            return out.latents
        if isinstance(out, (tuple, list)):
            out = out[0]
            if hasattr(out, "mode"):
                return out.sample(generator) if self.sample else out.mode()
        if not isinstance(out, Tensor):
            raise ValueError(f"vae.encode returned {type(out)}; expected latents")
        return out

    def forward(self, views: Tensor, *, generator: torch.Generator | None = None) -> Tensor:
        """Encode side views.

        Args:
            views: ``[B, V, 3, H, W]`` (or ``[B, 3, H, W]`` for one view) in [0, 1].
            generator: for ``sample=True``.

        Returns:
            ``[B, V, M, Cz]``: ``M = h*w/4, Cz = 4C`` packed (``[B, V, 256, 64]`` for
            256 x 256 views and a 16-channel VAE at 8x), or ``M = h*w, Cz = C`` unpacked.
        """
        if views.ndim == 4:
            views = views[:, None]
        dims = check_shape("views", views, ("B", "V", 3, "H", "W"))
        check_floating("views", views)
        z = self.encode(rearrange(views, "b v c h w -> (b v) c h w"), generator=generator)
        tokens = pack_latents(z) if self.pack else rearrange(z, "n c h w -> n (h w) c")
        return rearrange(tokens, "(b v) m c -> b v m c", v=dims["V"])
