"""Latents: 2x2 packing, normalisation, view sources on real diffusers classes, the cache.

Real classes exercised (from tiny configs, see conftest.py): ``diffusers.AutoencoderKL``,
``diffusers.LongCatImageEditPipeline`` (with its real transformer, scheduler, Qwen2.5-VL text
encoder, tokenizer and processor) and the pipelines' own ``_pack_latents`` /
``_unpack_latents``.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

from geometry.adapters.latents import (
    denormalize_latents,
    normalize_latents,
    pack_latents,
    unpack_latents,
    vae_shift_scale,
)
from geometry.adapters.views import LONGCAT_PROMPTS, DiffusersEditViews, EncodedViews
from geometry.io.cache import LatentCache, StaleCacheError
from geometry.io.digest import fingerprint_digest


def reference_pack(z):
    """diffusers' ``_pack_latents`` body, written out (view, permute, reshape)."""
    b, c, h, w = z.shape
    z = z.view(b, c, h // 2, 2, w // 2, 2).permute(0, 2, 4, 1, 3, 5)
    return z.reshape(b, (h // 2) * (w // 2), c * 4)


# ----------------------------------------------------------------------------- packing


@given(
    b=st.integers(1, 2),
    c=st.integers(1, 5),
    h=st.integers(1, 4),
    w=st.integers(1, 4),
    seed=st.integers(0, 1000),
)
def test_pack_then_unpack_and_back(b, c, h, w, seed):
    z = torch.randn(b, c, 2 * h, 2 * w, generator=torch.Generator().manual_seed(seed))
    tokens = pack_latents(z)
    assert tokens.shape == (b, h * w, 4 * c)
    assert torch.equal(tokens, reference_pack(z))
    assert torch.equal(unpack_latents(tokens, 2 * h, 2 * w), z)
    assert torch.equal(pack_latents(unpack_latents(tokens, 2 * h, 2 * w)), tokens)


def test_pack_layout_and_paper_shape():
    z = torch.arange(2 * 4 * 4, dtype=torch.float32).reshape(1, 2, 4, 4)
    tokens = pack_latents(z)
    # token 0 is the top-left 2x2 patch, channels (c, dy, dx); token 1 the patch to its right
    assert tokens[0, 0].tolist() == [0, 1, 4, 5, 16, 17, 20, 21]
    assert tokens[0, 1].tolist() == [2, 3, 6, 7, 18, 19, 22, 23]
    assert pack_latents(torch.zeros(2, 16, 32, 32)).shape == (2, 256, 64)


def test_pack_matches_diffusers_source():
    diffusers = pytest.importorskip("diffusers")
    z = torch.randn(2, 16, 8, 6)
    for pipeline in (diffusers.FluxPipeline, diffusers.LongCatImageEditPipeline):
        packed = pipeline._pack_latents(z, 2, 16, 8, 6)
        assert torch.equal(pack_latents(z), packed)
        # diffusers' _unpack_latents takes the image size in pixels and the VAE factor
        assert torch.equal(
            unpack_latents(packed, 8, 6), pipeline._unpack_latents(packed, 64, 48, 8)
        )


def test_pack_errors():
    with pytest.raises(ValueError, match="even latent height and width"):
        pack_latents(torch.zeros(1, 16, 5, 4))
    with pytest.raises(ValueError, match="z must be"):
        pack_latents(torch.zeros(16, 4, 4))
    with pytest.raises(ValueError, match="tokens must be"):
        unpack_latents(torch.zeros(1, 5, 64), 4, 4)
    with pytest.raises(ValueError, match="divisible by 4"):
        unpack_latents(torch.zeros(1, 4, 6), 4, 4)
    with pytest.raises(ValueError, match="even latent sizes"):
        unpack_latents(torch.zeros(1, 4, 64), 3, 4)


# ----------------------------------------------------------------------------- normalisation


@given(shift=st.floats(-2, 2), scale=st.floats(0.1, 3), per_channel=st.booleans())
def test_normalize_is_inverted_by_denormalize(shift, scale, per_channel):
    z = torch.randn(2, 3, 4, 4)
    if per_channel:
        shift, scale = torch.tensor([shift, 0.0, 1.0]), torch.tensor([scale, 1.0, 2.0])
    n = normalize_latents(z, shift=shift, scale=scale)
    torch.testing.assert_close(denormalize_latents(n, shift=shift, scale=scale), z)
    if not per_channel:
        torch.testing.assert_close(n, (z - shift) * scale)


def test_vae_shift_scale(tiny_vae):
    assert vae_shift_scale(tiny_vae) == pytest.approx((0.1159, 0.3611))
    assert vae_shift_scale(nn.Linear(1, 1)) == (0.0, 1.0)
    with pytest.raises(ValueError, match="shift/scale must be"):
        normalize_latents(torch.zeros(1, 3, 2, 2), shift=torch.zeros(4))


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
    assert EncodedViews(tiny_vae, pack=False)(views).shape == (2, 2, 64, 16)
    assert EncodedViews(tiny_vae, size=128)(views).shape == (2, 2, 64, 64)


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

    out = EncodedViews(Conv(), shift=0.5, scale=2.0)(views)
    assert out.shape == (1, 2, 4, 16)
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


# ----------------------------------------------------------------------------- LatentCache


def fake_latents(ids):
    """Deterministic per-id latents ``[n, 2, 3]`` (value = the id's number)."""
    return torch.stack([torch.full((2, 3), float(i.removeprefix("s"))) for i in ids])


def test_cache_round_trip_memory_mapped(tmp_path):
    cache = LatentCache(tmp_path, source={"kind": "test"}, shape=(2, 3), shard_size=3)
    ids = [f"s{i}" for i in range(7)]
    cache.write(ids, fake_latents(ids))
    assert len(list(tmp_path.glob("shard-*.safetensors"))) == 3
    again = LatentCache(tmp_path, source={"kind": "test"})
    assert again.ids == ids and again.shape == (2, 3) and "s6" in again and "s7" not in again
    torch.testing.assert_close(again.get_many(["s5", "s0"]), fake_latents(["s5", "s0"]))
    torch.testing.assert_close(again["s3"], fake_latents(["s3"])[0])
    worker = pickle.loads(pickle.dumps(again))  # DataLoader workers reopen lazily
    torch.testing.assert_close(worker["s4"], fake_latents(["s4"])[0])
    with pytest.raises(KeyError):
        again["s9"]


def test_cache_fill_computes_only_missing(tmp_path):
    cache = LatentCache(tmp_path, source="src", shape=(2, 3), shard_size=4, dtype=torch.bfloat16)
    calls = []

    def compute(batch):
        calls.append(list(batch))
        return fake_latents(batch)

    ids = [f"s{i}" for i in range(10)]
    assert cache.fill(ids[:5], compute, batch_size=2) == 5
    assert cache.fill(ids + ids[:3], compute, batch_size=3) == 5
    assert sum(len(c) for c in calls) == 10
    assert cache.get("s9").dtype == torch.bfloat16
    torch.testing.assert_close(cache.get_many(ids).float(), fake_latents(ids))
    with pytest.raises(ValueError, match="already in the cache"):
        cache.write(["s1"], fake_latents(["s1"]))
    with pytest.raises(ValueError, match="distinct"):
        cache.write(["s20", "s20"], fake_latents(["s20", "s20"]))
    with pytest.raises(ValueError, match="latents must be"):
        cache.write(["s20"], torch.zeros(1, 3, 2))


def test_cache_detects_a_changed_source(tmp_path):
    LatentCache(tmp_path, source={"prompts": ["left", "right"]}, shape=(2, 3)).write(
        ["s1"], fake_latents(["s1"])
    )
    with pytest.raises(StaleCacheError, match="source digest"):
        LatentCache(tmp_path, source={"prompts": ["left", "up"]})
    with pytest.raises(StaleCacheError, match="shape"):
        LatentCache(tmp_path, source={"prompts": ["left", "right"]}, shape=(2, 4))
    with pytest.raises(StaleCacheError, match="dtype"):
        LatentCache(tmp_path, source={"prompts": ["left", "right"]}, dtype=torch.float16)
    fresh = LatentCache(tmp_path, source={"prompts": ["left", "up"]}, reset=True)
    assert len(fresh) == 0 and not list(tmp_path.glob("shard-*"))


def test_cache_detects_a_foreign_shard(tmp_path):
    other = LatentCache(tmp_path / "other", source="other", shape=(2, 3))
    other.write(["s1"], fake_latents(["s1"]))
    mine = LatentCache(tmp_path / "mine", source="mine", shape=(2, 3))
    mine.write(["s2"], fake_latents(["s2"]))
    shard = next((tmp_path / "other").glob("shard-*"))
    os.replace(shard, tmp_path / "mine" / "shard-999999-copied.safetensors")
    with pytest.raises(StaleCacheError, match="shard-999999-copied"):
        LatentCache(tmp_path / "mine", source="mine")


def test_cache_detects_changed_vae_weights(tmp_path, tiny_vae, vae_factory):
    views = torch.rand(2, 1, 3, 32, 32)
    source = EncodedViews(tiny_vae)
    cache = LatentCache(tmp_path, source=source.fingerprint(), shape=(1, 4, 64))
    cache.fill(["a", "b"], lambda ids: source(views[[ord(i) - 97 for i in ids]]))
    torch.testing.assert_close(cache.get_many(["a", "b"]), source(views))
    retrained = EncodedViews(vae_factory(seed=1))
    assert fingerprint_digest(retrained.fingerprint()) != cache.digest
    with pytest.raises(StaleCacheError):
        LatentCache(tmp_path, source=retrained.fingerprint())


def test_cache_survives_an_exception_mid_fill(tmp_path):
    ids = [f"s{i}" for i in range(10)]

    def flaky(batch):
        if "s6" in batch:
            raise RuntimeError("worker died")
        return fake_latents(batch)

    cache = LatentCache(tmp_path, source="src", shape=(2, 3), shard_size=4)
    with pytest.raises(RuntimeError):
        cache.fill(ids, flaky, batch_size=2)
    resumed = LatentCache(tmp_path, source="src")
    assert resumed.ids == ids[:4]  # the committed shard; s4, s5 were only buffered
    assert resumed.fill(ids, fake_latents, batch_size=2) == 6
    assert sorted(resumed.ids) == sorted(ids) and len(resumed.ids) == 10
    torch.testing.assert_close(resumed.get_many(ids), fake_latents(ids))


CRASH_SCRIPT = textwrap.dedent(
    """
    import os, sys, torch
    import geometry.io.atomic as checkpoint
    from geometry.io.cache import LatentCache

    real_save, calls = checkpoint.save_file, []

    def crash_on_second_shard(tensors, path, metadata=None):
        calls.append(path)
        real_save(tensors, path, metadata=metadata)
        if len(calls) == 2:  # half the bytes reach the disk, then the process dies
            with open(path, "r+b") as f:
                f.truncate(os.path.getsize(path) // 2)
            os._exit(17)

    checkpoint.save_file = crash_on_second_shard
    cache = LatentCache(sys.argv[1], source="src", shape=(2, 3), shard_size=4)
    ids = [f"s{i}" for i in range(10)]
    compute = lambda b: torch.stack([torch.full((2, 3), float(i[1:])) for i in b])
    cache.fill(ids, compute, batch_size=2)
    """
)


def test_cache_survives_a_crash_mid_write(tmp_path):
    script = tmp_path / "crash.py"
    script.write_text(CRASH_SCRIPT)
    folder = tmp_path / "cache"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, str(script), str(folder)], env=env, timeout=120)
    assert result.returncode == 17
    leftovers = list(folder.glob(".*.tmp"))
    assert len(leftovers) == 1  # the torn temporary file of shard 2, never renamed
    cache = LatentCache(folder, source="src")
    assert not list(folder.glob(".*.tmp"))
    ids = [f"s{i}" for i in range(10)]
    assert cache.ids == ids[:4]
    assert cache.missing(ids) == ids[4:]
    assert cache.fill(ids, fake_latents, batch_size=2) == 6
    reopened = LatentCache(folder, source="src")
    assert sorted(reopened.ids) == sorted(ids) and len(reopened) == 10
    torch.testing.assert_close(reopened.get_many(ids), fake_latents(ids))
