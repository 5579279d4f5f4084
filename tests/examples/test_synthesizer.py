"""The learned latent view synthesiser: shapes, boundary errors, fitting, freezing, checkpoints."""

import math

import pytest
import torch
import torch.nn.functional as F
from einops import rearrange

from examples.policies.multiview.encoders import ImageAutoencoder
from examples.policies.multiview.synthesizer import LatentViewSynthesizer, encode_side_views
from examples.train.pretrain import evaluate_synthesizer, train_synthesizer

TINY = dict(image_size=32, num_views=2, width=8, dim=32, depth=1, num_heads=2)
S, V, M, CZ = 32, 2, 4, 64  # M = (32 / 16)^2
_quiet = lambda msg: None


def tiny(**kw) -> LatentViewSynthesizer:
    torch.manual_seed(0)
    return LatentViewSynthesizer(**{**TINY, **kw})


def synthetic_data(n: int = 16, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth random main images and side latents that are a fixed function of them: each
    view's tokens are a fixed linear map of the 16x16-pooled colours, with the token grid
    mirrored (view 0) or transposed (view 1), as a camera move rearranges the scene."""
    g = torch.Generator().manual_seed(seed)
    low = torch.rand(n, 3, 4, 4, generator=g)
    images = (F.interpolate(low, size=(S, S), mode="bilinear") * 255).round().to(torch.uint8)
    pooled = F.avg_pool2d(images.float() / 255.0, 16)  # [N, 3, 2, 2]
    views = [pooled.flip(-1), pooled.transpose(-1, -2)]
    weight = torch.randn(V, 3, CZ, generator=g)
    side = torch.stack(
        [rearrange(x, "n c h w -> n (h w) c") @ weight[v] for v, x in enumerate(views)], dim=1
    )
    return images, side - side.mean()


@pytest.fixture(scope="module")
def trained() -> tuple[LatentViewSynthesizer, torch.Tensor, torch.Tensor, dict]:
    images, side = synthetic_data()
    model = tiny()
    info = train_synthesizer(
        model, images, side, seconds=math.inf, max_steps=300, batch_size=16, lr=3e-3, log=_quiet
    )
    return model, images, side, info


def test_shapes_and_untrained_output_is_the_mean_latent():
    model = tiny().eval()
    x = torch.randint(0, 256, (3, 3, S, S), dtype=torch.uint8)
    out = model(x)
    assert out.shape == (3, V, M, CZ)
    # the zero-initialised output layer: an untrained model predicts latent_mean exactly
    torch.testing.assert_close(out, model.latent_mean.expand_as(out))
    big = LatentViewSynthesizer(**{**TINY, "image_size": 48, "num_views": 3}).eval()
    assert big(torch.zeros(2, 3, 48, 48, dtype=torch.uint8)).shape == (2, 3, 9, CZ)


def test_uint8_and_unit_float_inputs_agree(trained):
    model, images, _, _ = trained
    with torch.no_grad():
        torch.testing.assert_close(model(images[:4]), model(images[:4].float() / 255.0))


def test_boundary_errors_name_the_tensor():
    model = tiny()
    with pytest.raises(ValueError, match="main_images"):
        model(torch.zeros(2, 3, 48, 48, dtype=torch.uint8))
    with pytest.raises(ValueError, match="main_images"):
        model(torch.zeros(3, S, S, dtype=torch.uint8))
    images, side = synthetic_data(n=4)
    with pytest.raises(ValueError, match="side_latents"):
        train_synthesizer(model, images, side[:, :1], max_steps=1, log=_quiet)
    with pytest.raises(ValueError, match="side_latents"):
        train_synthesizer(model, images, side[:3], max_steps=1, log=_quiet)
    with pytest.raises(ValueError, match="side_latents"):
        evaluate_synthesizer(model, images, side[..., :32])
    with pytest.raises(ValueError, match=r"side_images\[1\]"):
        encode_side_views(ImageAutoencoder(width=8), [images, images[:2]])
    with pytest.raises(ValueError, match="image_size"):
        LatentViewSynthesizer(image_size=40)
    with pytest.raises(ValueError, match="width"):
        LatentViewSynthesizer(width=12)
    with pytest.raises(ValueError, match="num_heads"):
        LatentViewSynthesizer(dim=30, num_heads=4)


def test_overfits_a_tiny_dataset_beyond_the_baselines(trained):
    model, images, side, info = trained
    assert info["steps"] == 300
    res = evaluate_synthesizer(model, images, side, autoencoder=ImageAutoencoder(width=8))
    # train mean == these frames' mean, so the mean baseline is the best constant here
    assert res["mse_mean_baseline"] == pytest.approx(res["mse_mean_oracle"], rel=1e-5)
    assert res["mse_mean_baseline"] == pytest.approx(float((side - side.mean(0)).pow(2).mean()))
    assert info["loss_avg"] < 0.05 * res["mse_mean_baseline"]
    assert res["mse"] < 0.05 * res["mse_mean_baseline"]
    assert res["r2"] > 0.95
    assert len(res["mse_per_view"]) == V
    assert res["mse"] == pytest.approx(sum(res["mse_per_view"]) / V, rel=1e-5)
    assert math.isfinite(res["mse_copy_baseline"])


def test_evaluate_matches_direct_computation_and_ignores_batch_size(trained):
    model, images, side, _ = trained
    ae = ImageAutoencoder(width=8).eval()
    res = evaluate_synthesizer(model, images, side, autoencoder=ae)
    small = evaluate_synthesizer(model, images, side, autoencoder=ae, batch_size=5)
    for key in ("mse", "mse_mean_baseline", "mse_copy_baseline", "mse_mean_oracle"):
        assert small[key] == pytest.approx(res[key], rel=1e-5)
    with torch.no_grad():
        assert res["mse"] == pytest.approx(float((model(images) - side).pow(2).mean()), rel=1e-5)
        copy = ae.encode_tokens(images)[:, None].expand_as(side)
        assert res["mse_copy_baseline"] == pytest.approx(float((copy - side).pow(2).mean()))
    assert math.isnan(evaluate_synthesizer(model, images, side)["mse_copy_baseline"])


def test_frozen_after_training(trained):
    model = trained[0]
    assert not model.training
    assert all(not p.requires_grad for p in model.parameters())


def test_save_load_round_trip(trained, tmp_path):
    model, images, _, _ = trained
    model.save_pretrained(tmp_path / "synth")
    loaded = LatentViewSynthesizer.from_pretrained(tmp_path / "synth").eval()
    assert loaded.config == model.config
    torch.testing.assert_close(loaded.latent_mean, model.latent_mean, rtol=0, atol=0)
    with torch.no_grad():
        torch.testing.assert_close(loaded(images), model(images), rtol=0, atol=0)


def test_training_is_deterministic_given_a_seed():
    images, side = synthetic_data(n=8)

    def run(seed: int) -> dict[str, torch.Tensor]:
        model = tiny()
        train_synthesizer(
            model, images, side, seconds=math.inf, max_steps=10, batch_size=4, seed=seed, log=_quiet
        )
        return model.state_dict()

    a, b, c = run(1), run(1), run(2)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_encode_side_views_stacks_the_autoencoder_tokens():
    ae = ImageAutoencoder(width=8).eval()
    images, _ = synthetic_data(n=5)
    left, right = images, images.flip(-1)
    z = encode_side_views(ae, [left, right], batch_size=2)
    assert z.shape == (5, 2, M, CZ)
    with torch.no_grad():
        torch.testing.assert_close(z[:, 1], ae.encode_tokens(right))
