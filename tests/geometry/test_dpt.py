import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from geometry.depth.dpt import DPTHead, FeatureFusionBlock, ResidualConvUnit, output_activation


def small_head(in_dim=16, **kw):
    kw = {"features": 8, "out_channels": (4, 8, 16, 16), "head_dim": 8, **kw}
    return DPTHead(in_dim, **kw)


@given(
    h=st.integers(1, 6),
    w=st.integers(1, 6),
    patch=st.sampled_from([4, 8, 14, 16]),
    b=st.integers(1, 3),
)
def test_output_size_follows_grid_and_patch_size(h, w, patch, b):
    torch.manual_seed(0)
    head = small_head(patch_size=patch)
    x = torch.randn(b, h * w, 16)
    out = head(x, grid=(h, w))
    assert out.shape == (b, 1, h * patch, w * patch)
    raw = small_head(patch_size=patch, activation="identity")
    raw.load_state_dict(head.state_dict())
    torch.testing.assert_close(out, raw(x, grid=(h, w)).exp())  # the exp output activation
    # each sample is decoded on its own: the batch is not mixed
    torch.testing.assert_close(head(x[-1:], grid=(h, w)), out[-1:], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    ("grid", "patch", "image"),
    [((4, 4), 8, None), ((5, 7), 14, None), ((16, 16), 14, (224, 224)), ((3, 5), 16, (50, 83))],
)
def test_frames_with_special_tokens(grid, patch, image):
    """VGGT's layout: a list of ``[B, S, 5 + h*w, C]`` layers and ``patch_start_idx = 5``."""
    b, s, c = 2, 3, 16
    layers = [torch.randn(b, s, 5 + grid[0] * grid[1], c) for _ in range(6)]
    head = small_head(c, patch_size=patch, layers=(0, 2, 3, 5), frames_chunk_size=2)
    out = head(layers, grid=grid, image_size=image, patch_start_idx=5)
    hw = image or (grid[0] * patch, grid[1] * patch)
    assert out.shape == (b, s, 1, *hw)
    # picking the four layers by index equals passing those four
    four = small_head(c, patch_size=patch, frames_chunk_size=2)
    four.load_state_dict(head.state_dict())
    picked = [layers[i] for i in (0, 2, 3, 5)]
    torch.testing.assert_close(four(picked, grid=grid, image_size=image, patch_start_idx=5), out)


def test_one_layer_used_four_times_and_grid_inference():
    torch.manual_seed(0)
    head = small_head(patch_size=8)
    x = torch.randn(2, 36, 16)
    ref = head([x, x, x, x], grid=(6, 6))
    torch.testing.assert_close(head(x), ref)  # square grid inferred
    torch.testing.assert_close(head([x]), ref)
    torch.testing.assert_close(head(x, image_size=(48, 48)), ref)  # grid from image size
    # the four levels see different tokens when given different layers
    assert not torch.allclose(head([x, x, x, torch.randn_like(x)], grid=(6, 6)), ref)


def test_chunking_does_not_change_the_result():
    torch.manual_seed(0)
    head = small_head(patch_size=4, frames_chunk_size=None)
    x = torch.randn(2, 5, 12, 16)
    full = head(x, grid=(3, 4))
    head.frames_chunk_size = 3
    torch.testing.assert_close(head(x, grid=(3, 4)), full)


def test_feature_only_and_out_dim():
    torch.manual_seed(0)
    x = torch.randn(2, 9, 16)
    head = small_head(patch_size=4, feature_only=True)
    seen = {}
    head.output_conv1.register_forward_hook(lambda m, i, o: seen.update(conv1=o))
    out = head(
        x, grid=(3, 3), image_size=(24, 24)
    )  # the finest fused map is 8 x 3 = 24: no resampling
    assert out.shape == (2, 8, 24, 24)
    torch.testing.assert_close(out, seen["conv1"])  # features right after the first conv
    # output channels are independent: channel k of out_dim=3 is an out_dim=1 head
    three = small_head(patch_size=4, out_dim=3, activation="identity")
    one = small_head(patch_size=4, out_dim=1, activation="identity")
    state = three.state_dict()
    out3 = three(x)
    assert out3.shape == (2, 3, 12, 12)
    for k in range(3):
        sliced = {
            n: (v[k : k + 1] if n.startswith("output_conv2.2") else v) for n, v in state.items()
        }
        one.load_state_dict(sliced)
        torch.testing.assert_close(one(x), out3[:, k : k + 1])


def test_activations():
    x = torch.linspace(-30, 30, 101)
    assert torch.equal(output_activation(x, "relu"), torch.where(x > 0, x, 0.0))
    torch.testing.assert_close(output_activation(x, "exp"), x.exp())
    y = output_activation(x, "sigmoid", max_depth=10.0)
    torch.testing.assert_close(y, 10.0 / (1.0 + torch.exp(-x)))
    assert y[50].item() == pytest.approx(5.0, abs=1e-5)
    assert torch.equal(output_activation(x, "identity"), x)
    head = small_head(patch_size=4, activation="sigmoid", max_depth=3.0)
    raw = small_head(patch_size=4, activation="identity")
    raw.load_state_dict(head.state_dict())
    tokens = torch.randn(1, 4, 16)
    torch.testing.assert_close(head(tokens), 3.0 * torch.sigmoid(raw(tokens)))


@pytest.mark.parametrize(
    "kw",
    [
        {"activation": "sigmoid"},
        {"activation": "relu", "max_depth": 5.0},
        {"activation": "softplus"},
        {"out_channels": (4, 8, 16)},
        {"features": 7},
        {"layers": (0, 1)},
        {"frames_chunk_size": 0},
        {"out_channels": (4, 8, 0, 16)},
        {"out_dim": 0},
        {"patch_size": -1},
        {"head_dim": 0},
        {"features": 0},
    ],
)
def test_bad_construction_raises(kw):
    with pytest.raises(ValueError):
        small_head(**kw)


@pytest.mark.parametrize("name", ["in_dim", "features", "out_dim", "patch_size", "head_dim"])
def test_non_positive_sizes_are_refused_by_name(name):
    kw = {"in_dim": 16, "features": 8, "out_dim": 1, "patch_size": 4, "head_dim": 8}
    with pytest.raises(ValueError, match=rf"{name} must be a positive int; got 0"):
        DPTHead(**{**kw, name: 0})
    with pytest.raises(TypeError, match=rf"{name} must be an int"):
        DPTHead(**{**kw, name: 2.0})


def test_an_empty_batch_gives_an_empty_output():
    head = small_head(patch_size=4, frames_chunk_size=2)
    assert head(torch.randn(0, 9, 16)).shape == (0, 1, 12, 12)
    assert head(torch.randn(0, 3, 5 + 6, 16), grid=(2, 3), patch_start_idx=5).shape == (
        0,
        3,
        1,
        8,
        12,
    )
    x = torch.randn(3, 9, 16)
    torch.testing.assert_close(torch.cat([head(x[:0]), head(x)]), head(x))


def test_dtype_mismatches_name_the_tokens_and_both_dtypes():
    head = small_head(patch_size=4)
    with pytest.raises(TypeError, match=r"tokens\[0\] has dtype torch.float64 .* torch.float32"):
        head(torch.randn(2, 9, 16, dtype=torch.float64))
    with pytest.raises(
        TypeError, match=r"tokens\[2\] must be a floating-point tensor; got dtype torch.int64"
    ):
        head([torch.randn(2, 9, 16)] * 2 + [torch.ones(2, 9, 16, dtype=torch.long)] * 2)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # autocast casts for the module
        out = head(torch.randn(2, 9, 16, dtype=torch.bfloat16))
    assert out.shape == (2, 1, 12, 12)


def test_bad_inputs_raise_naming_the_tensor():
    head = small_head(patch_size=4)
    with pytest.raises(ValueError, match=r"tokens\[0\]"):
        head(torch.randn(2, 9, 15))
    with pytest.raises(ValueError, match=r"tokens\[3\]"):
        head([torch.randn(2, 9, 16)] * 3 + [torch.randn(2, 8, 16)])
    with pytest.raises(ValueError, match="grid"):
        head(torch.randn(2, 10, 16), grid=(3, 3))
    with pytest.raises(ValueError, match="square"):
        head(torch.randn(2, 10, 16))
    with pytest.raises(ValueError, match="list of 2"):
        head([torch.randn(2, 9, 16)] * 2)
    with pytest.raises(ValueError, match="patch_start_idx"):
        head(torch.randn(2, 9, 16), patch_start_idx=9)


def test_residual_unit_keeps_the_raw_skip():
    """ReLU is not in place: with zero convs the unit is the identity, negatives included."""
    unit = ResidualConvUnit(4)
    for p in unit.parameters():
        torch.nn.init.zeros_(p)
    x = torch.randn(2, 4, 5, 5)
    torch.testing.assert_close(unit(x), x)
    x = torch.randn(2, 4, 5, 5)
    unit = ResidualConvUnit(4)
    before = x.clone()
    unit(x)
    torch.testing.assert_close(x, before)  # the input is untouched


def test_fusion_block_upsamples_to_the_explicit_size():
    block = FeatureFusionBlock(4)
    with torch.no_grad():  # residual units -> identity, out_conv -> identity
        for p in block.parameters():
            p.zero_()
        block.out_conv.weight[:, :, 0, 0] = torch.eye(4)
    x, skip = torch.randn(1, 4, 3, 5), torch.randn(1, 4, 3, 5)
    out = block(x, skip, size=(7, 9))
    want = torch.nn.functional.interpolate(
        x + skip, size=(7, 9), mode="bilinear", align_corners=True
    )
    torch.testing.assert_close(out, want)
    with pytest.raises(ValueError):
        block(torch.randn(1, 4, 3, 5), size=(6, 10))


def test_save_and_load_round_trip(tmp_path):
    head = small_head(patch_size=4, activation="sigmoid", max_depth=2.0)
    head.save_pretrained(tmp_path)
    back = DPTHead.from_pretrained(tmp_path)
    x = torch.randn(1, 16, 16)
    torch.testing.assert_close(back(x), head(x))


def test_overfits_one_depth_map():
    """A fixed token map can be decoded into a depth map with a plane and a box on it."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    tokens = torch.randn(1, 16, 32, generator=g)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, 32), torch.linspace(0, 1, 32), indexing="ij")
    depth = 1.0 + 1.5 * yy
    depth[8:20, 10:22] -= 0.4  # a box in front of the plane
    target = depth[None, None]
    head = DPTHead(32, features=16, out_channels=(8, 16, 32, 32), head_dim=8, patch_size=8)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 250)
    for _ in range(250):
        loss = ((head(tokens, grid=(4, 4)).log() - target.log()) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        rel = ((head(tokens, grid=(4, 4)) - target).abs() / target).mean().item()
    assert rel < 0.03, rel
