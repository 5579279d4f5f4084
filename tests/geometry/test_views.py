"""View sources on real diffusers classes: EncodedViews, DiffusersEditViews, the size dispatcher.

Real classes exercised (from tiny configs, see conftest.py): ``diffusers.AutoencoderKL`` and
``diffusers.LongCatImageEditPipeline`` (with its real transformer, scheduler, Qwen2.5-VL text
encoder, tokenizer and processor).
"""

from __future__ import annotations

import sys
import threading
import types

import pytest
import torch
from einops import rearrange
from torch import nn

from geometry.adapters.latents import pack_latents
from geometry.adapters.views import (
    LONGCAT_PROMPTS,
    DiffusersEditViews,
    EncodedViews,
    SizeDispatcher,
    fixed_dimensions,
)
from tests.geometry.test_packing import reference_pack

# ----------------------------------------------------------------------------- EncodedViews


def test_encoded_views_with_a_real_autoencoder(tiny_vae):
    views = torch.rand(2, 2, 3, 64, 64)
    source = EncodedViews(tiny_vae)
    out = source(views)
    assert out.shape == (2, 2, 16, 64)  # 64 px -> 8x8 latent -> 16 tokens of 64
    with torch.no_grad():
        raw = tiny_vae.encode(views.reshape(4, 3, 64, 64) * 2 - 1).latent_dist.mode()
    want = reference_pack((raw - 0.1159) * 0.3611).reshape(2, 2, 16, 64)
    torch.testing.assert_close(out, want)
    assert not out.requires_grad
    chunked = EncodedViews(tiny_vae, chunk_size=1)(views)
    torch.testing.assert_close(chunked, out, atol=1e-5, rtol=1e-5)
    one_view = EncodedViews(tiny_vae)(views[:, 0])
    torch.testing.assert_close(one_view, out[:, :1], atol=1e-5, rtol=1e-5)
    unpacked = EncodedViews(tiny_vae, pack=False)(views)  # one token per latent pixel
    assert unpacked.shape == (2, 2, 64, 16)
    grid = rearrange(unpacked, "b v (h w) c -> (b v) c h w", h=8)
    torch.testing.assert_close(rearrange(pack_latents(grid), "(b v) m c -> b v m c", v=2), out)
    resized = EncodedViews(tiny_vae, size=128)(views)
    assert resized.shape == (2, 2, 64, 64)
    big = torch.nn.functional.interpolate(
        views.flatten(0, 1), size=(128, 128), mode="bilinear", align_corners=False, antialias=True
    )
    want = EncodedViews(tiny_vae)(big.unflatten(0, (2, 2)))
    torch.testing.assert_close(resized, want, atol=1e-5, rtol=1e-5)


def test_encoded_views_match_longcat_image_latents(tiny_longcat_edit):
    """The edit pipeline's own image-latent path gives the same tokens."""
    pipe = tiny_longcat_edit
    images = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        theirs = pipe._encode_vae_image(images * 2 - 1, generator=None)
        theirs = pipe._pack_latents(theirs, 1, 16, 8, 8)
    ours = EncodedViews(pipe.vae)(images)[:, 0]
    torch.testing.assert_close(ours, theirs)


def test_encoded_views_sampling_and_other_encoders(tiny_vae):
    views = torch.rand(1, 2, 3, 32, 32)
    sampler = EncodedViews(tiny_vae, sample=True)
    a = sampler(views, generator=torch.Generator().manual_seed(3))
    b = sampler(views, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, EncodedViews(tiny_vae)(views))

    class Conv(nn.Module):  # any module whose encode returns a latent tensor
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, 4, 8, stride=8)

        def encode(self, x):
            return self.conv(x)

    conv = Conv()
    out = EncodedViews(conv, shift=0.5, scale=2.0)(views)
    assert out.shape == (1, 2, 4, 16)
    with torch.no_grad():
        raw = conv.encode(views[0] * 2 - 1)  # [V, 4, 2, 2]
    torch.testing.assert_close(out[0], pack_latents((raw - 0.5) * 2.0))
    with pytest.raises(ValueError, match="encode"):
        EncodedViews(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="views must be"):
        EncodedViews(tiny_vae)(torch.rand(1, 2, 4, 32, 32))


# ----------------------------------------------------------------------------- DiffusersEditViews


def longcat_direct(pipe, image, prompt, size):
    """Call the real pipeline by hand, fixing its output size the documented way."""
    from diffusers.pipelines.longcat_image import pipeline_longcat_image_edit as module

    from geometry.adapters.views import _to_pil

    original = module.calculate_dimensions
    module.calculate_dimensions = lambda area, ratio: (size, size)
    try:
        out = pipe(
            image=_to_pil(image),
            prompt=prompt,
            num_inference_steps=2,
            output_type="latent",
            generator=torch.Generator().manual_seed(0),
        )
    finally:
        module.calculate_dimensions = original
    return out.images[0]


def test_diffusers_edit_views_on_a_real_longcat_pipeline(tiny_longcat_edit, monkeypatch):
    from diffusers.pipelines.longcat_image import pipeline_longcat_image_edit as module

    def never_decode(*args, **kwargs):
        raise AssertionError("view latents must never be decoded")

    monkeypatch.setattr(tiny_longcat_edit.vae, "decode", never_decode)

    original = module.calculate_dimensions
    source = DiffusersEditViews(tiny_longcat_edit, height=64, width=64)
    assert source.prompts == LONGCAT_PROMPTS and source.num_views == 2
    images = torch.rand(2, 3, 48, 40)
    out = source(images)
    assert out.shape == (2, 2, 16, 64)  # 64 px -> 4x4 packed tokens of 64
    assert tiny_longcat_edit._num_timesteps == 2
    assert module.calculate_dimensions is original
    for v, prompt in enumerate(LONGCAT_PROMPTS):
        torch.testing.assert_close(
            out[1, v], longcat_direct(tiny_longcat_edit, images[1], prompt, 64)
        )
    # a sample's latents do not depend on its batch
    torch.testing.assert_close(source(images[1:]), out[1:])
    assert source.fingerprint()["prompts"] == list(LONGCAT_PROMPTS)


def test_diffusers_edit_views_from_a_local_folder(tiny_longcat_edit, tmp_path):
    tiny_longcat_edit.save_pretrained(tmp_path)
    loaded = DiffusersEditViews.from_pretrained(tmp_path, height=32, width=32)
    images = torch.rand(1, 3, 32, 32)
    direct = DiffusersEditViews(tiny_longcat_edit, height=32, width=32)
    torch.testing.assert_close(loaded(images), direct(images))


class StandInEditPipeline:
    """A pipeline with diffusers' edit call and ``output_type="latent"`` output."""

    vae_scale_factor = 8

    def __init__(self, packed=True):
        self.calls, self.packed = [], packed

    def __call__(self, image, prompt, *, num_inference_steps, height, width, output_type, **kw):
        self.calls.append(dict(prompt=prompt, steps=num_inference_steps, size=(height, width)))
        assert output_type == "latent"
        fill = float(len(self.calls))
        h, w = height // 8, width // 8
        z = torch.full((1, 16, h, w), fill)
        return type("Out", (), {"images": pack_latents(z) if self.packed else z})()


@pytest.mark.parametrize("packed", [True, False])
def test_diffusers_edit_views_call_format(packed):
    pipe = StandInEditPipeline(packed=packed)
    out = DiffusersEditViews(pipe)(torch.rand(2, 3, 224, 224))
    assert out.shape == (2, 2, 256, 64)  # the paper's [B, V, 256, 64]
    assert [c["prompt"] for c in pipe.calls] == list(LONGCAT_PROMPTS) * 2
    assert all(c["steps"] == 2 and c["size"] == (256, 256) for c in pipe.calls)
    assert out[1, 0].unique().tolist() == [3.0]


def test_diffusers_edit_views_errors(monkeypatch):
    class WrongSize(StandInEditPipeline):
        def __call__(self, image, prompt, **kw):
            return (torch.zeros(1, 4096, 64),)

    with pytest.raises(ValueError, match="4096 latent tokens, not 256"):
        DiffusersEditViews(WrongSize())(torch.rand(1, 3, 32, 32))
    with pytest.raises(ValueError, match="multiples of 16"):
        DiffusersEditViews(StandInEditPipeline(), height=100)
    monkeypatch.setitem(sys.modules, "diffusers", None)
    with pytest.raises(ImportError, match=r"aml-g3t\[hf\]"):
        DiffusersEditViews.from_pretrained("/nonexistent")


def test_view_sources_refuse_integer_images(tiny_vae):
    with pytest.raises(
        TypeError, match=r"images must be a floating-point tensor; got dtype torch\.uint8"
    ):
        DiffusersEditViews(StandInEditPipeline())(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))
    with pytest.raises(
        TypeError, match=r"views must be a floating-point tensor; got dtype torch\.int64"
    ):
        EncodedViews(tiny_vae)(torch.zeros(1, 2, 3, 32, 32, dtype=torch.long))


# ----------------------------------------------------------------------------- the size dispatcher


def original_dimensions(target_area, ratio):
    return (1024, 1024)


class ModuleSizedPipeline:
    """Like LongCat-Image-Edit: no height/width; the size comes from its module's
    ``calculate_dimensions``, read twice per call, with a barrier between the reads so that two
    concurrent calls interleave."""

    vae_scale_factor = 8

    def __init__(self, module, barrier):
        self.module, self.barrier, self.seen = module, barrier, []

    def __call__(self, image, prompt, *, num_inference_steps, output_type, **kw):
        first = self.module.calculate_dimensions(1024 * 1024, 1.0)
        self.barrier.wait(timeout=30)  # both calls are inside now
        width, height = self.module.calculate_dimensions(1024 * 1024, 1.0)
        self.seen.append((first, (width, height)))
        return (torch.zeros(1, (height // 16) * (width // 16), 64),)


@pytest.fixture
def sized_module(monkeypatch):
    module = types.ModuleType("fake_edit_pipeline_module")
    module.calculate_dimensions = original_dimensions
    monkeypatch.setitem(sys.modules, module.__name__, module)
    pipeline_class = type(
        "FakeEditPipeline", (ModuleSizedPipeline,), {"__module__": module.__name__}
    )
    return module, pipeline_class


def test_concurrent_calls_at_two_sizes_each_get_their_own(sized_module):
    module, pipeline_class = sized_module
    barrier = threading.Barrier(2)
    sizes, results, errors = (64, 32), {}, []

    def run(size):
        try:
            source = DiffusersEditViews(
                pipeline_class(module, barrier), prompts=("left",), height=size, width=size
            )
            results[size] = (source(torch.rand(1, 3, 16, 16)), source.pipeline.seen)
        except Exception as err:  # reported below
            errors.append(err)
            barrier.abort()

    threads = [threading.Thread(target=run, args=(size,)) for size in sizes]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors
    for size in sizes:
        out, seen = results[size]
        assert out.shape == (1, 1, (size // 16) ** 2, 64)
        assert seen == [((size, size), (size, size))]
    assert module.calculate_dimensions is original_dimensions  # restored for everyone


def test_the_dispatcher_serves_other_callers_the_original(sized_module):
    module, _ = sized_module
    inside, outside = threading.Event(), threading.Event()
    seen = {}

    def other_caller():
        inside.wait(timeout=30)
        seen["other"] = module.calculate_dimensions(1.0, 1.0)
        outside.set()

    thread = threading.Thread(target=other_caller)
    thread.start()
    with fixed_dimensions(module, 48, 80):
        assert isinstance(module.calculate_dimensions, SizeDispatcher)
        with fixed_dimensions(module, 16, 16):  # nested: the inner size, then the outer again
            assert module.calculate_dimensions(1.0, 1.0) == (16, 16)
        assert module.calculate_dimensions(1.0, 1.0) == (80, 48)
        inside.set()
        assert outside.wait(timeout=30)
    thread.join(timeout=30)
    assert seen["other"] == (1024, 1024)
    assert module.calculate_dimensions is original_dimensions
