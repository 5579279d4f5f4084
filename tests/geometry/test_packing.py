"""VAE latents as tokens: 2x2 packing against diffusers' own functions, normalisation."""

from __future__ import annotations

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


def test_integer_latents_and_odd_shift_shapes_are_refused():
    ints = torch.ones(1, 4, 4, 4, dtype=torch.long)
    for fn in (pack_latents, normalize_latents, denormalize_latents):
        with pytest.raises(
            TypeError, match=r"z must be a floating-point tensor; got dtype torch\.int64"
        ):
            fn(ints)
    with pytest.raises(
        TypeError, match=r"tokens must be a floating-point tensor; got dtype torch\.int32"
    ):
        unpack_latents(torch.ones(1, 4, 16, dtype=torch.int32), 4, 4)
    with pytest.raises(ValueError, match="shift/scale must be"):  # [C, 1] would broadcast
        normalize_latents(torch.zeros(1, 3, 2, 2), scale=torch.ones(3, 1))
    z = torch.randn(1, 3, 2, 2)
    torch.testing.assert_close(normalize_latents(z, shift=torch.tensor(0.5)), z - 0.5)
