"""VAE latents of novel views: 2x2 packing, normalisation, view sources and a disk cache.

Glossary: B batch, V views, C latent channels (16 for the Flux/LongCat VAE), h x w latent grid
(the image size over the VAE's factor 8), M = h * w / 4 packed tokens per view, Cz = 4 * C
packed channels (64), H x W image size, n samples.

Packing follows diffusers' Flux / LongCat-Image ``_pack_latents`` exactly: each 2 x 2 patch of
the latent becomes one token whose channels run ``(c, dy, dx)``, tokens in row-major patch
order; ``[B, 16, 32, 32] -> [B, 256, 64]`` for a 256 x 256 image.

View sources turn a batch into per-view latent tokens with one call, ``[B, V, M, Cz]``:

- :class:`DiffusersEditViews` runs a diffusers image-edit pipeline (LongCat-Image-Edit
  defaults: the prompts "Rotate the camera view to the left" / "... right", 2 steps,
  256 x 256, ``output_type="latent"``, never decoded) on ``images [B, 3, H, W]``;
- :class:`EncodedViews` encodes side views that a simulator rendered,
  ``views [B, V, 3, H, W]``, with a VAE encoder.

:class:`LatentCache` pre-computes latents per sample id into safetensors shards and reads them
back memory-mapped. ``diffusers`` is imported only inside :class:`DiffusersEditViews`'s
``from_pretrained`` (install the ``hf`` extra); nothing here imports it at module import.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import json
import os
import sys
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
from einops import rearrange
from torch import Tensor, nn

from geometry.checkpoint import read_json, save_tensors, write_json
from geometry.shapes import check_shape

__all__ = [
    "LONGCAT_PROMPTS",
    "DiffusersEditViews",
    "EncodedViews",
    "LatentCache",
    "StaleCacheError",
    "ViewSource",
    "denormalize_latents",
    "fingerprint_digest",
    "module_digest",
    "normalize_latents",
    "pack_latents",
    "unpack_latents",
    "vae_shift_scale",
]

LONGCAT_PROMPTS = ("Rotate the camera view to the left", "Rotate the camera view to the right")

HF_INSTALL = "install the hf extra: pip install 'aml-g3t[hf]'"


# ----------------------------------------------------------------------------- packing


def pack_latents(z: Tensor) -> Tensor:
    """Pack a latent ``[B, C, h, w]`` into 2x2 patch tokens ``[B, h*w/4, 4C]``.

    Equals diffusers' ``FluxPipeline._pack_latents(z, B, C, h, w)`` (and LongCat-Image's):
    token ``(i, j)`` holds ``z[:, :, 2i:2i+2, 2j:2j+2]`` flattened as ``(c, dy, dx)``.
    """
    check_shape("z", z, ("B", "C", "h", "w"))
    h, w = z.shape[-2:]
    if h % 2 or w % 2:
        raise ValueError(f"z must have an even latent height and width to pack 2x2; got {h}x{w}")
    return rearrange(z, "b c (h dy) (w dx) -> b (h w) (c dy dx)", dy=2, dx=2)


def unpack_latents(tokens: Tensor, height: int, width: int) -> Tensor:
    """Inverse of :func:`pack_latents`: ``[B, h*w/4, 4C]`` -> ``[B, C, h, w]``.

    Args:
        tokens: ``[B, M, Cz]`` packed tokens, ``Cz`` divisible by 4.
        height: latent height ``h`` (not pixels: diffusers' ``_unpack_latents`` takes the image
            size and the VAE factor, ``h = image_height // vae_scale_factor``).
        width: latent width ``w``.
    """
    if height % 2 or width % 2 or height < 2 or width < 2:
        raise ValueError(f"height and width must be even latent sizes; got {height}x{width}")
    dims = check_shape("tokens", tokens, ("B", (height // 2) * (width // 2), "Cz"))
    if dims["Cz"] % 4:
        raise ValueError(f"tokens' channels must be divisible by 4; got {dims['Cz']}")
    return rearrange(
        tokens, "b (h w) (c dy dx) -> b c (h dy) (w dx)", h=height // 2, w=width // 2, dy=2, dx=2
    )


# ----------------------------------------------------------------------------- normalisation


def _per_channel(value: float | Tensor, z: Tensor) -> float | Tensor:
    if isinstance(value, Tensor) and value.ndim == 1:
        check_shape("shift/scale", value, (z.shape[1],))
        return value.to(z.device, z.dtype)[None, :, None, None]
    return value


def normalize_latents(z: Tensor, *, shift: float | Tensor = 0.0, scale: float | Tensor = 1.0):
    """``(z - shift) * scale``: raw VAE latents ``[B, C, h, w]`` -> the diffusion model's space.

    ``shift`` and ``scale`` are floats (Flux/LongCat VAE: ``vae.config.shift_factor`` and
    ``scaling_factor``) or per-channel ``[C]`` tensors.
    """
    check_shape("z", z, ("B", "C", "h", "w"))
    return (z - _per_channel(shift, z)) * _per_channel(scale, z)


def denormalize_latents(z: Tensor, *, shift: float | Tensor = 0.0, scale: float | Tensor = 1.0):
    """Inverse of :func:`normalize_latents`: ``z / scale + shift`` (what a decoder takes)."""
    check_shape("z", z, ("B", "C", "h", "w"))
    return z / _per_channel(scale, z) + _per_channel(shift, z)


def vae_shift_scale(vae: Any) -> tuple[float, float]:
    """``(shift_factor, scaling_factor)`` from a diffusers VAE's config (0 and 1 when absent)."""
    config = getattr(vae, "config", None)
    get = (
        (lambda k: config.get(k))
        if isinstance(config, dict)
        else (lambda k: getattr(config, k, None))
    )
    shift = get("shift_factor") if config is not None else None
    scale = get("scaling_factor") if config is not None else None
    return float(shift or 0.0), float(1.0 if scale is None else scale)


# ----------------------------------------------------------------------------- fingerprints


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, default=repr))


def fingerprint_digest(source: str | dict[str, Any]) -> str:
    """SHA-256 of a source description (a string or a JSON-able dict), canonicalised."""
    text = json.dumps(_jsonable(source), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def module_digest(module: nn.Module) -> str:
    """SHA-256 over a module's parameters and buffers (names, dtypes, shapes and values)."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------- view sources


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


@contextlib.contextmanager
def _fixed_dimensions(module: Any, height: int, width: int) -> Iterator[None]:
    original = module.calculate_dimensions
    module.calculate_dimensions = lambda target_area, ratio: (width, height)
    try:
        yield
    finally:
        module.calculate_dimensions = original


class DiffusersEditViews:
    """Novel-view latents from a diffusers image-edit pipeline, one prompt per view.

    For each image and prompt the pipeline runs with ``output_type="latent"``; the packed
    latents it returns (normalised, as the transformer sees them) are the view's tokens and are
    never decoded. LongCat-Image-Edit's diffusers pipeline fixes its output area at 1024^2 and
    takes no ``height``/``width``; for it the adapter overrides the pipeline module's
    ``calculate_dimensions`` during the call (restored afterwards; not thread-safe), so the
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
            return {}, _fixed_dimensions(module, self.height, self.width)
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
        z = self.encode(rearrange(views, "b v c h w -> (b v) c h w"), generator=generator)
        tokens = pack_latents(z) if self.pack else rearrange(z, "n c h w -> n (h w) c")
        return rearrange(tokens, "(b v) m c -> b v m c", v=dims["V"])


# ----------------------------------------------------------------------------- cache


class StaleCacheError(ValueError):
    """The cache on disk was written for another source, shape or dtype."""


_DTYPES = {str(d).removeprefix("torch."): d for d in (torch.float32, torch.float16, torch.bfloat16)}


class LatentCache:
    """Latents per sample id in safetensors shards, read back memory-mapped.

    Layout of ``directory``: ``manifest.json`` (the source fingerprint and its digest, the
    per-sample shape and dtype) and shards ``shard-<n>-<uid>.safetensors``, each holding up to
    ``shard_size`` samples under their ids, with the source digest, shape, dtype and the ordered
    ids in its metadata.

    Crash safety: a shard is written to a temporary file, fsynced and renamed into place, so the
    rename is the only commit point and no index file can disagree with the shards (the shards
    *are* the index). A crash mid-write leaves only a temporary file, removed when the cache is
    next opened; the samples of that shard are simply missing and :meth:`fill` recomputes them,
    so nothing committed is lost and nothing is stored twice. One writer at a time.

    Staleness: opening a cache whose manifest (or any shard) records another source digest,
    shape or dtype raises :class:`StaleCacheError`, unless ``reset=True`` deletes the cache's
    files and starts afresh.

    Args:
        directory: the cache folder (created if missing).
        source: what produced the latents: a string or a JSON-able dict, e.g. a view source's
            ``fingerprint()``.
        shape: per-sample shape, e.g. ``(V, M, Cz)``; None takes it from the manifest or the
            first write.
        dtype: storage dtype (float32, float16 or bfloat16).
        shard_size: samples per shard.
        reset: on a stale cache, delete it instead of raising.
    """

    MANIFEST = "manifest.json"
    FORMAT_VERSION = 1

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        source: str | dict[str, Any],
        shape: Sequence[int] | None = None,
        dtype: torch.dtype = torch.float32,
        shard_size: int = 256,
        reset: bool = False,
    ) -> None:
        if dtype not in _DTYPES.values():
            raise ValueError(f"dtype must be one of {list(_DTYPES)}; got {dtype}")
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1; got {shard_size}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.source = _jsonable(source)
        self.digest = fingerprint_digest(source)
        self.dtype = dtype
        self.shape = None if shape is None else tuple(int(s) for s in shape)
        self.shard_size = shard_size
        self._handles: dict[str, Any] = {}
        self._index: dict[str, str] = {}
        self._order: list[str] = []
        for tmp in self.directory.glob(".*.tmp"):
            tmp.unlink()  # a crashed writer's partial file: never committed
        try:
            self._open()
        except StaleCacheError:
            if not reset:
                raise
            self.clear()
            self._open()

    # -- opening

    def _manifest(self) -> dict[str, Any]:
        return dict(
            format_version=self.FORMAT_VERSION,
            source=self.source,
            source_digest=self.digest,
            shape=None if self.shape is None else list(self.shape),
            dtype=str(self.dtype).removeprefix("torch."),
        )

    def _stale(self, where: str, what: str, recorded: Any, given: Any) -> StaleCacheError:
        return StaleCacheError(
            f"latent cache {self.directory} is stale: {where} records {what} {recorded!r}, "
            f"this run has {given!r}. Delete the folder or pass reset=True to recompute."
        )

    def _check(self, where: str, digest: str, shape: Any, dtype: str) -> None:
        if digest != self.digest:
            raise self._stale(where, "source digest", digest, self.digest)
        mine = str(self.dtype).removeprefix("torch.")
        if dtype != mine:
            raise self._stale(where, "dtype", dtype, mine)
        if shape is not None and self.shape is not None and tuple(shape) != self.shape:
            raise self._stale(where, "shape", tuple(shape), self.shape)

    def _open(self) -> None:
        manifest_path = self.directory / self.MANIFEST
        recorded_shape = None
        if manifest_path.exists():
            manifest = read_json(manifest_path)
            recorded_shape = manifest["shape"]
            self._check(self.MANIFEST, manifest["source_digest"], recorded_shape, manifest["dtype"])
            if self.shape is None and recorded_shape is not None:
                self.shape = tuple(recorded_shape)
        self._index, self._order = {}, []
        for path in self._shard_paths():
            for sample_id in self._scan(path):
                if sample_id in self._index:
                    raise ValueError(
                        f"latent cache {self.directory}: id {sample_id!r} is in both "
                        f"{self._index[sample_id]} and {path.name} (two writers at once?)"
                    )
                self._index[sample_id] = path.name
                self._order.append(sample_id)
        if not manifest_path.exists() or (recorded_shape is None and self.shape is not None):
            write_json(manifest_path, self._manifest())

    def _shard_paths(self) -> list[Path]:
        return sorted(self.directory.glob("shard-*.safetensors"))

    def _scan(self, path: Path) -> list[str]:
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
        except Exception as err:
            raise ValueError(f"latent cache shard {path} is unreadable: {err}") from err
        shape = json.loads(meta.get("shape", "null"))
        self._check(path.name, meta.get("source_digest", ""), shape, meta.get("dtype", ""))
        if self.shape is None and shape is not None:
            self.shape = tuple(shape)
        return json.loads(meta["ids"])

    # -- queries

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, sample_id: object) -> bool:
        return sample_id in self._index

    @property
    def ids(self) -> list[str]:
        """Stored ids in write order."""
        return list(self._order)

    def missing(self, ids: Sequence[str]) -> list[str]:
        """The ids not stored yet, in order, each once."""
        seen: set[str] = set()
        out = []
        for sample_id in ids:
            if sample_id not in self._index and sample_id not in seen:
                seen.add(sample_id)
                out.append(sample_id)
        return out

    def _handle(self, shard: str) -> Any:
        if shard not in self._handles:
            from safetensors import safe_open

            self._handles[shard] = safe_open(str(self.directory / shard), framework="pt")
        return self._handles[shard]

    def get(self, sample_id: str) -> Tensor:
        """One sample's latents ``[*shape]``, read from its memory-mapped shard."""
        if sample_id not in self._index:
            raise KeyError(f"{sample_id!r} is not in the latent cache {self.directory}")
        return self._handle(self._index[sample_id]).get_tensor(sample_id)

    __getitem__ = get

    def get_many(self, ids: Sequence[str]) -> Tensor:
        """Stacked latents ``[n, *shape]``."""
        return torch.stack([self.get(i) for i in ids])

    # -- writing

    def write(self, ids: Sequence[str], latents: Tensor) -> None:
        """Store ``latents [n, *shape]`` under new, distinct ``ids``; each shard atomically."""
        ids = list(ids)
        if any(not isinstance(i, str) or not i or i == "__metadata__" for i in ids):
            raise ValueError("ids must be non-empty strings (and not '__metadata__')")
        if len(set(ids)) != len(ids):
            raise ValueError("ids must be distinct")
        present = [i for i in ids if i in self._index]
        if present:
            raise ValueError(f"ids already in the cache: {present[:5]}; use missing() first")
        if self.shape is None:
            self.shape = tuple(latents.shape[1:])
            write_json(self.directory / self.MANIFEST, self._manifest())
        check_shape("latents", latents, (len(ids), *self.shape))
        latents = latents.detach().to("cpu", self.dtype)
        for start in range(0, len(ids), self.shard_size):
            chunk = ids[start : start + self.shard_size]
            self._write_shard(chunk, latents[start : start + len(chunk)])

    def _write_shard(self, ids: list[str], latents: Tensor) -> None:
        number = len(self._shard_paths())
        name = f"shard-{number:06d}-{uuid.uuid4().hex[:8]}.safetensors"
        metadata = dict(
            source_digest=self.digest,
            shape=json.dumps(list(self.shape or ())),
            dtype=str(self.dtype).removeprefix("torch."),
            ids=json.dumps(ids),
        )
        tensors = {i: latents[k].clone() for k, i in enumerate(ids)}
        save_tensors(self.directory / name, tensors, metadata=metadata)
        for sample_id in ids:
            self._index[sample_id] = name
            self._order.append(sample_id)

    def fill(
        self,
        ids: Sequence[str],
        compute: Callable[[list[str]], Tensor],
        *,
        batch_size: int = 8,
    ) -> int:
        """Compute and store the missing ``ids``; returns how many were computed.

        ``compute(batch_ids)`` returns their latents ``[len(batch_ids), *shape]``. Results are
        buffered and committed a shard (``shard_size`` samples) at a time; after a crash, a
        new :meth:`fill` recomputes only what was not committed.
        """
        todo = self.missing(ids)
        buffer_ids: list[str] = []
        buffer: list[Tensor] = []
        for start in range(0, len(todo), batch_size):
            batch = todo[start : start + batch_size]
            out = compute(batch)
            check_shape("compute(ids)", out, (len(batch), *(self.shape or out.shape[1:])))
            buffer_ids += batch
            buffer.append(out.detach().cpu())
            if len(buffer_ids) >= self.shard_size:
                stacked = torch.cat(buffer)
                cut = len(buffer_ids) - len(buffer_ids) % self.shard_size
                self.write(buffer_ids[:cut], stacked[:cut])
                buffer_ids, buffer = buffer_ids[cut:], [stacked[cut:]]
        if buffer_ids:
            self.write(buffer_ids, torch.cat(buffer))
        return len(todo)

    def clear(self) -> None:
        """Delete this cache's shards and manifest (only files it owns)."""
        self.close()
        for path in self._shard_paths():
            path.unlink()
        (self.directory / self.MANIFEST).unlink(missing_ok=True)
        self._index, self._order = {}, []

    def close(self) -> None:
        """Drop the open shard handles (they are reopened lazily)."""
        self._handles.clear()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_handles"] = {}  # safetensors handles do not pickle (DataLoader workers)
        return state
