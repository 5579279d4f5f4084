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
    out = head(torch.randn(b, h * w, 16), grid=(h, w))
    assert out.shape == (b, 1, h * patch, w * patch)
    assert torch.isfinite(out).all() and (out > 0).all()  # exp output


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
    head = small_head(patch_size=4, feature_only=True)
    assert head(torch.randn(2, 9, 16)).shape == (2, 8, 12, 12)
    head = small_head(patch_size=4, out_dim=3, activation="identity")
    assert head(torch.randn(2, 9, 16)).shape == (2, 3, 12, 12)


def test_activations():
    x = torch.linspace(-30, 30, 101)
    assert (output_activation(x, "relu") >= 0).all()
    torch.testing.assert_close(output_activation(x, "exp"), x.exp())
    y = output_activation(x, "sigmoid", max_depth=10.0)
    assert (y >= 0).all() and (y <= 10).all() and y[50].item() == pytest.approx(5.0, abs=1e-5)
    head = small_head(patch_size=4, activation="sigmoid", max_depth=3.0)
    out = head(torch.randn(1, 4, 16) * 100)
    assert (out >= 0).all() and (out <= 3.0).all()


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
    ],
)
def test_bad_construction_raises(kw):
    with pytest.raises(ValueError):
        small_head(**kw)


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
    out = block(torch.randn(1, 4, 3, 5), torch.randn(1, 4, 3, 5), size=(7, 9))
    assert out.shape == (1, 4, 7, 9)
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


def test_depth_probe_quick(tmp_path):
    """The depth study runs end to end in its smoke setting and writes what it promises."""
    pytest.importorskip("trimesh")
    import json

    from examples.benchmarks import depth_probe

    report = depth_probe.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "results.json").read_text())
    assert set(data["results"]) == {"mono", "g3t", "g3t_no_views"}
    assert (
        data["results"]["g3t"]["trainable_parameters"]
        == (data["results"]["g3t_no_views"]["trainable_parameters"])
    )
    for probe in data["results"]:
        for metric in ("abs_rel", "rmse", "delta1", "silog"):
            entry = data["results"][probe][metric]
            assert len(entry["runs"]) == data["config"]["seeds"]
            assert entry["mean"] == pytest.approx(sum(entry["runs"]) / len(entry["runs"]))
    for m, clear in data["g3t_beats_mono_beyond_seed_std"].items():
        assert data["g3t_beats_mono"][m] or not clear
    table = (tmp_path / "table.md").read_text()
    assert "| abs_rel" in table and "G3T" in table
    assert (tmp_path / "depth_probe.png").stat().st_size > 1000
    assert report["alignment"] == "none"
