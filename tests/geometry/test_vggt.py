"""VGGT adapter: token slicing, image preparation, grid resampling, the encoder and its loader.

No VGGT weights can be downloaded here and the ``vggt`` package is not on PyPI, so the encoder
is tested on stand-ins with VGGT's exact output format (24 layers of ``[B, S, 5 + h*w, 2048]``
for the slicing test), and the checkpoint loader on a fake ``vggt.models.vggt.VGGT`` module
injected into ``sys.modules``.
"""

from __future__ import annotations

import pickle
import sys
import types

import pytest
import torch
from einops import rearrange
from hypothesis import given
from hypothesis import strategies as st
from safetensors.torch import save_file

from geometry.adapters.vggt import (
    VGGT_DIM,
    VGGT_NUM_LAYERS,
    VGGT_PATCH_START_IDX,
    VGGTEncoder,
    prepare_images,
    resample_token_grid,
    token_grid_size,
    vggt_patch_tokens,
)
from tests.vggt_standin import FakeVGGT, StandInAggregator, install_fake_vggt


def vggt_format(batch=1, frames=2, grid=(16, 16), dim=VGGT_DIM, layers=VGGT_NUM_LAYERS):
    """VGGT's aggregator output with known values: 1e5*layer + 1e3*frame + token index.

    Built with ``expand``, so 24 layers of ``[B, S, 261, 2048]`` cost no memory.
    """
    tokens = VGGT_PATCH_START_IDX + grid[0] * grid[1]
    out = []
    for layer in range(layers):
        value = (
            1e5 * layer
            + 1e3 * torch.arange(frames, dtype=torch.float32)[:, None]
            + torch.arange(tokens, dtype=torch.float32)[None, :]
        )
        out.append(value[None, :, :, None].expand(batch, frames, tokens, dim))
    return out


@pytest.fixture
def fake_vggt_package(monkeypatch):
    return install_fake_vggt(monkeypatch)


# ----------------------------------------------------------------------------- slicing


def test_patch_tokens_of_the_exact_vggt_format():
    tokens_list = vggt_format(batch=1, frames=2)
    assert len(tokens_list) == 24 and tokens_list[-1].shape == (1, 2, 261, 2048)
    out = vggt_patch_tokens(tokens_list, VGGT_PATCH_START_IDX)
    assert out.shape == (1, 256, 2048)
    torch.testing.assert_close(out, tokens_list[-1][:, 0, 5:])
    # last layer (23), frame 0, tokens 5..260: 1e5 * 23 + index
    expected = 1e5 * 23 + torch.arange(5, 261, dtype=torch.float32)
    torch.testing.assert_close(out[0, :, 0], expected)
    torch.testing.assert_close(out[0, :, -1], expected)


@given(
    layer=st.integers(-24, 23),
    frame=st.integers(0, 2),
    start=st.integers(0, 6),
    batch=st.integers(1, 2),
)
def test_patch_tokens_keep_known_values(layer, frame, start, batch):
    tokens_list = vggt_format(batch=batch, frames=3, grid=(2, 3), dim=2)
    out = vggt_patch_tokens(tokens_list, start, layer=layer, frame=frame)
    tokens = 5 + 6
    assert out.shape == (batch, tokens - start, 2)
    expected = 1e5 * (layer % 24) + 1e3 * frame + torch.arange(start, tokens, dtype=torch.float32)
    torch.testing.assert_close(out[:, :, 1], expected.expand(batch, -1))


def test_patch_tokens_all_frames_are_frame_major():
    tokens_list = vggt_format(batch=1, frames=2, grid=(2, 2), dim=1)
    out = vggt_patch_tokens(tokens_list, 5, frame=None)
    assert out.shape == (1, 8, 1)
    expected = 1e5 * 23 + torch.tensor([5, 6, 7, 8, 1005, 1006, 1007, 1008.0])
    torch.testing.assert_close(out[0, :, 0], expected)


def test_patch_tokens_errors():
    tokens_list = vggt_format(batch=1, frames=2, grid=(2, 2), dim=2, layers=3)
    with pytest.raises(ValueError, match="layer must be in"):
        vggt_patch_tokens(tokens_list, 5, layer=3)
    with pytest.raises(ValueError, match="frame must be in"):
        vggt_patch_tokens(tokens_list, 5, frame=2)
    with pytest.raises(ValueError, match="patch_start_idx"):
        vggt_patch_tokens(tokens_list, 9)
    with pytest.raises(ValueError, match="non-empty list"):
        vggt_patch_tokens([], 5)
    with pytest.raises(ValueError, match="non-empty list"):
        vggt_patch_tokens(torch.zeros(3, 1, 2, 9, 2), 5)
    with pytest.raises(ValueError, match=r"aggregated_tokens_list\[-1\] must be"):
        vggt_patch_tokens([torch.zeros(1, 9, 2)], 5)


# ----------------------------------------------------------------------------- images


@pytest.mark.parametrize(("side", "grid"), [(224, 16), (518, 37)])
@pytest.mark.parametrize("mode", ["resize", "crop", "pad"])
def test_multiples_of_14_pass_through(side, grid, mode):
    images = torch.rand(1, 3, side, side)
    out = prepare_images(images, mode=mode)
    assert torch.equal(out, images)
    assert token_grid_size(*out.shape[-2:]) == (grid, grid)


def test_prepare_modes_without_size():
    images = torch.rand(2, 3, 230, 300)
    assert prepare_images(images, mode="resize").shape == (2, 3, 224, 294)
    crop = prepare_images(images, mode="crop")
    assert crop.shape == (2, 3, 224, 294)
    torch.testing.assert_close(crop, images[..., 3:227, 3:297])  # centred, not resampled
    pad = prepare_images(images, mode="pad", pad_value=1.0)
    assert pad.shape == (2, 3, 238, 308)
    torch.testing.assert_close(pad[..., 4:234, 4:304], images)
    assert torch.all(pad[..., :4, :] == 1.0) and torch.all(pad[..., :, 304:] == 1.0)


def test_prepare_modes_with_size():
    images = torch.rand(1, 3, 300, 200)
    assert prepare_images(images, size=224, mode="resize").shape == (1, 3, 224, 224)
    assert prepare_images(images, size=(518, 280), mode="crop").shape == (1, 3, 518, 280)
    pad = prepare_images(images, size=224, mode="pad", pad_value=0.5)
    assert pad.shape == (1, 3, 224, 224)
    # 300x200 fits as 224x149: 75 columns of padding, 37 on the left
    assert torch.all(pad[..., :37] == 0.5) and torch.all(pad[..., 37 + 149 :] == 0.5)
    constant = prepare_images(torch.full((1, 3, 300, 200), 0.25), size=224, mode="crop")
    torch.testing.assert_close(constant, torch.full_like(constant, 0.25))
    frames = prepare_images(torch.rand(2, 3, 3, 100, 100), size=56)
    assert frames.shape == (2, 3, 3, 56, 56)


@given(
    height=st.integers(14, 60),
    width=st.integers(14, 60),
    mode=st.sampled_from(["resize", "crop", "pad"]),
)
def test_prepare_gives_multiples_of_14(height, width, mode):
    out = prepare_images(torch.rand(1, 3, height, width), mode=mode)
    h, w = out.shape[-2:]
    assert h % 14 == 0 and w % 14 == 0 and h >= 14 and w >= 14
    if mode == "crop":
        assert h <= height and w <= width and height - h < 14 and width - w < 14
    if mode == "pad":
        assert h >= height and w >= width and h - height < 14 and w - width < 14


def test_prepare_errors():
    with pytest.raises(ValueError, match="mode must be"):
        prepare_images(torch.rand(1, 3, 28, 28), mode="stretch")
    with pytest.raises(ValueError, match="multiples of the patch size"):
        prepare_images(torch.rand(1, 3, 28, 28), size=30)
    with pytest.raises(ValueError, match="images must be"):
        prepare_images(torch.rand(1, 4, 28, 28))
    with pytest.raises(ValueError, match="not a multiple of the patch size"):
        token_grid_size(225, 224)


# ----------------------------------------------------------------------------- resampling


@given(h=st.integers(1, 6), w=st.integers(1, 6), align=st.booleans())
def test_resample_to_same_size_is_identity(h, w, align):
    tokens = torch.randn(2, h * w, 3)
    out = resample_token_grid(tokens, (h, w), grid_size=(h, w), align_corners=align)
    assert torch.equal(out, tokens)


@given(
    h=st.integers(1, 6),
    w=st.integers(1, 6),
    th=st.integers(1, 8),
    tw=st.integers(1, 8),
    align=st.booleans(),
    value=st.floats(-10, 10),
)
def test_constant_grid_stays_constant(h, w, th, tw, align, value):
    tokens = torch.full((1, h * w, 2), value)
    out = resample_token_grid(tokens, (th, tw), grid_size=(h, w), align_corners=align)
    assert out.shape == (1, th * tw, 2)
    torch.testing.assert_close(out, torch.full_like(out, value))


def ramp(h, w, a, b, c, *, align):
    """``a + b * y + c * x`` at token positions: index (align) or centre coordinates."""
    if align:
        y = torch.arange(h) / max(h - 1, 1)
        x = torch.arange(w) / max(w - 1, 1)
    else:
        y, x = (torch.arange(h) + 0.5) / h, (torch.arange(w) + 0.5) / w
    grid = a + b * y[:, None] + c * x[None, :]
    return rearrange(grid, "h w -> 1 (h w) 1")


@given(
    h=st.integers(2, 7),
    w=st.integers(2, 7),
    th=st.integers(2, 9),
    tw=st.integers(2, 9),
    coef=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5)),
)
def test_ramp_stays_linear_with_align_corners(h, w, th, tw, coef):
    out = resample_token_grid(
        ramp(h, w, *coef, align=True), (th, tw), grid_size=(h, w), align_corners=True
    )
    torch.testing.assert_close(out, ramp(th, tw, *coef, align=True), atol=1e-4, rtol=1e-4)


@given(
    h=st.integers(2, 9),
    w=st.integers(2, 9),
    data=st.data(),
    coef=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5)),
)
def test_ramp_at_patch_centres_survives_downsampling(h, w, data, coef):
    th, tw = data.draw(st.integers(1, h)), data.draw(st.integers(1, w))
    out = resample_token_grid(ramp(h, w, *coef, align=False), (th, tw), grid_size=(h, w))
    torch.testing.assert_close(out, ramp(th, tw, *coef, align=False), atol=1e-4, rtol=1e-4)


def test_resample_vggt_grids_and_errors():
    tokens = torch.randn(2, 37 * 37, 8, dtype=torch.bfloat16)
    out = resample_token_grid(tokens, 16)
    assert out.shape == (2, 256, 8) and out.dtype == torch.bfloat16
    torch.testing.assert_close(out, resample_token_grid(tokens.float(), 16).bfloat16())
    with pytest.raises(ValueError, match="not a square grid"):
        resample_token_grid(torch.randn(1, 6, 2), 4)
    with pytest.raises(ValueError, match="does not match"):
        resample_token_grid(torch.randn(1, 6, 2), 4, grid_size=(2, 2))
    with pytest.raises(ValueError, match="tokens must be"):
        resample_token_grid(torch.randn(6, 2), 4)


# ----------------------------------------------------------------------------- encoder


def test_encoder_on_a_stand_in_callable_matches_manual_slicing():
    torch.manual_seed(0)
    aggregator = StandInAggregator()
    encoder = VGGTEncoder(aggregator)
    images = torch.rand(2, 3, 224, 224)
    out = encoder(images)
    tokens_list, start = aggregator(images[:, None])
    assert out.shape == (2, 256, 8)
    torch.testing.assert_close(out, tokens_list[-1][:, 0, start:])
    intermediate = VGGTEncoder(aggregator, layer=0)(images)
    torch.testing.assert_close(intermediate, tokens_list[0][:, 0, start:])


def test_encoder_prepares_frames_and_resamples():
    torch.manual_seed(0)
    aggregator = StandInAggregator()
    encoder = VGGTEncoder(aggregator, image_size=518, output_grid=16)
    images = torch.rand(1, 3, 300, 400)
    out = encoder(images)
    tokens_list, start = aggregator(prepare_images(images, size=518)[:, None])
    want = resample_token_grid(tokens_list[-1][:, 0, start:], 16, grid_size=(37, 37))
    assert out.shape == (1, 256, 8)
    torch.testing.assert_close(out, want)
    all_frames = VGGTEncoder(aggregator, frame=None, output_grid=(2, 3))
    frames = torch.rand(2, 3, 3, 56, 56)
    out = all_frames(frames)
    assert out.shape == (2, 3 * 6, 8)
    for s in range(3):  # frame-major, each frame resampled on its own
        one = VGGTEncoder(aggregator, frame=s, output_grid=(2, 3))(frames)
        torch.testing.assert_close(out[:, 6 * s : 6 * (s + 1)], one)
    strict = VGGTEncoder(StandInAggregator(), image_mode=None)
    with pytest.raises(ValueError, match="not a multiple of the patch size"):
        strict(torch.rand(1, 3, 50, 56))


def test_encoder_freezes_its_backbone():
    encoder = VGGTEncoder(StandInAggregator())
    encoder.train()
    assert not encoder.backbone.training
    images = torch.rand(1, 3, 28, 28, requires_grad=True)
    out = encoder(images)
    assert not out.requires_grad
    assert all(not p.requires_grad for p in encoder.backbone.parameters())
    trainable = VGGTEncoder(StandInAggregator(), freeze=False)
    trainable(images).sum().backward()
    weight = trainable.backbone.patch_embed.weight
    tokens_list, start = trainable.backbone(images[:, None].detach())
    (want,) = torch.autograd.grad(tokens_list[-1][:, 0, start:].sum(), weight)
    torch.testing.assert_close(weight.grad, want)


def test_encoder_rejects_a_wrong_backbone_output():
    with pytest.raises(ValueError, match="aggregated_tokens_list, patch_start_idx"):
        VGGTEncoder(lambda images: torch.zeros(1))(torch.rand(1, 3, 28, 28))
    with pytest.raises(ValueError, match="exactly one of"):
        VGGTEncoder()
    with pytest.raises(ValueError, match="exactly one of"):
        VGGTEncoder(StandInAggregator(), checkpoint="x.pt")


def test_checkpoint_without_vggt_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "vggt", None)  # makes `import vggt` fail
    with pytest.raises(ImportError, match=r"facebookresearch/vggt.*pip install"):
        VGGTEncoder(checkpoint=tmp_path / "model.pt")


@pytest.mark.parametrize("fmt", ["safetensors", "torch", "torch-wrapped", "folder"])
def test_checkpoint_loads_into_vggt(fake_vggt_package, tmp_path, fmt):
    torch.manual_seed(1)
    reference = FakeVGGT()
    state = reference.state_dict()
    if fmt == "safetensors":
        path = tmp_path / "vggt.safetensors"
        save_file(state, str(path))
    elif fmt == "torch":
        path = tmp_path / "vggt.pt"
        torch.save(state, path)
    elif fmt == "torch-wrapped":
        path = tmp_path / "ckpt.pt"
        torch.save({"model": state, "step": 3}, path)
    else:
        path = tmp_path
        save_file(state, str(tmp_path / "model.safetensors"))
    encoder = VGGTEncoder(checkpoint=path)
    assert isinstance(encoder.backbone, FakeVGGT)
    images = torch.rand(1, 3, 42, 28)
    tokens_list, start = reference.aggregator(images[:, None])
    torch.testing.assert_close(encoder(images), tokens_list[-1][:, 0, start:])


def test_checkpoint_loader_refuses_pickled_objects(fake_vggt_package, tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"model": FakeVGGT().state_dict(), "extra": types.SimpleNamespace(a=1)}, path)
    with pytest.raises(pickle.UnpicklingError):
        VGGTEncoder(checkpoint=path)
    with pytest.raises(FileNotFoundError):
        VGGTEncoder(checkpoint=tmp_path / "missing.pt")


def test_integer_inputs_are_refused_by_name():
    with pytest.raises(
        TypeError, match=r"images must be a floating-point tensor; got dtype torch\.uint8"
    ):
        prepare_images(torch.zeros(1, 3, 28, 28, dtype=torch.uint8))
    with pytest.raises(TypeError, match=r"images must be a floating-point tensor"):
        VGGTEncoder(StandInAggregator(), image_mode=None)(
            torch.zeros(1, 3, 28, 28, dtype=torch.uint8)
        )
    with pytest.raises(
        TypeError, match=r"tokens must be a floating-point tensor; got dtype torch\.int64"
    ):
        resample_token_grid(torch.ones(1, 16, 2, dtype=torch.long), 2)  # would be truncated
    tokens_list = [torch.ones(1, 1, 9, 2, dtype=torch.long)]
    with pytest.raises(TypeError, match=r"aggregated_tokens_list\[-1\] must be a floating-point"):
        vggt_patch_tokens(tokens_list, 5)


def test_encoder_refuses_images_of_another_dtype_than_its_backbone():
    encoder = VGGTEncoder(StandInAggregator())  # float32 weights
    images = torch.rand(1, 3, 28, 28, dtype=torch.float64)
    with pytest.raises(TypeError, match=r"images has dtype torch\.float64 .* torch\.float32"):
        encoder(images)
    torch.testing.assert_close(
        VGGTEncoder(lambda x: encoder.aggregate(x.float()))(images), encoder(images.float())
    )
