"""The frozen stand-in encoders: captured configs, checkpoint round trips, token shapes."""

import math

import pytest
import torch

from examples.encoders import (
    DepthViT,
    ImageAutoencoder,
    to_float_image,
    train_autoencoder,
    train_depth_encoder,
)
from examples.synthesizer import LatentViewSynthesizer

ENCODERS = [
    (DepthViT, dict(image_size=32, patch_size=8, dim=16, depth=1, num_heads=2)),
    (ImageAutoencoder, dict(latent_channels=8, width=8)),
    (LatentViewSynthesizer, dict(image_size=32, num_views=3, width=8, dim=16, depth=1)),
]


def perturbed(cls, kwargs, seed=0):
    torch.manual_seed(seed)
    model = cls(**kwargs).eval()
    with torch.no_grad():  # off the initialisation, buffers included
        for t in [*model.parameters(), *model.buffers()]:
            t.add_(0.1 * torch.randn_like(t))
    return model


@pytest.mark.parametrize(("cls", "kwargs"), ENCODERS, ids=lambda x: getattr(x, "__name__", ""))
def test_config_is_captured_and_round_trips(cls, kwargs, tmp_path):
    model = perturbed(cls, kwargs)
    assert {k: model.config[k] for k in kwargs} == kwargs  # captured, not written by hand
    assert cls(**model.config).config == model.config
    model.save_pretrained(tmp_path)
    loaded = cls.from_pretrained(tmp_path).eval()
    assert loaded.config == model.config
    images = torch.randint(0, 256, (2, 3, 32, 32), generator=torch.Generator().manual_seed(1))
    images = images.to(torch.uint8)
    with torch.no_grad():
        assert torch.equal(loaded(images), model(images))


def test_token_shapes_follow_the_config():
    vit = perturbed(DepthViT, ENCODERS[0][1])
    ae = perturbed(ImageAutoencoder, ENCODERS[1][1])
    x = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    with torch.no_grad():
        assert vit.tokens(x).shape == (2, (32 // 8) ** 2, 16)
        assert vit(x).shape == (2, 1, 32, 32)
        z = ae.encode(x)
        assert z.shape == (2, 8, 4, 4)
        tokens = ae.encode_tokens(x)  # 2x2 packing: [B, (H/16)(W/16), 4 * latent_channels]
        assert tokens.shape == (2, 4, 32)
        torch.testing.assert_close(tokens[:, 0, ::4], z[:, :, 0, 0])  # (c dy dx) order
    # uint8 in 0..255 and float in [0, 1] are the same image
    torch.testing.assert_close(to_float_image(x), to_float_image(x.float() / 255))
    with pytest.raises(ValueError, match="images"):
        vit.tokens(torch.zeros(2, 3, 16, 16))


def _scenes(n=8, seed=0):
    """Images whose metric depth is a function of their brightness (a learnable map)."""
    g = torch.Generator().manual_seed(seed)
    low = torch.rand(n, 1, 4, 4, generator=g)
    gray = torch.nn.functional.interpolate(low, size=(32, 32), mode="bilinear")
    images = (gray.expand(n, 3, 32, 32) * 255).round().to(torch.uint8)
    return images, 0.5 + 2.0 * gray


def test_depth_encoder_training_is_seeded_learns_and_freezes():
    images, depth = _scenes()
    kw = dict(seconds=math.inf, max_steps=40, batch_size=4, lr=3e-3, log=lambda m: m)

    def run(seed):
        model = perturbed(DepthViT, ENCODERS[0][1])
        info = train_depth_encoder(model, images, depth, seed=seed, **kw)
        return model, info

    (a, info), (b, _), (c, _) = run(0), run(0), run(1)
    assert info["steps"] == 40
    assert not a.training and not any(p.requires_grad for p in a.parameters())
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    assert any(not torch.equal(v, c.state_dict()[k]) for k, v in a.state_dict().items())
    untrained = perturbed(DepthViT, ENCODERS[0][1])
    with torch.no_grad():
        err = lambda m: (m(images).clamp_min(1e-3).log() - depth.log()).abs().mean()
        assert err(a) < 0.5 * err(untrained)
    with pytest.raises(ValueError, match="depth"):
        train_depth_encoder(untrained, images, depth[:, :, :16], **kw)


def test_autoencoder_training_normalises_its_latent():
    images, _ = _scenes(n=16)
    model = perturbed(ImageAutoencoder, ENCODERS[1][1])
    info = train_autoencoder(
        model, images, seconds=math.inf, max_steps=5, batch_size=4, lr=1e-3, log=lambda m: m
    )
    assert info["steps"] == 5 and not any(p.requires_grad for p in model.parameters())
    with torch.no_grad():  # latent_shift / latent_scale: the latent's mean and std, so the
        z = model.encode(images)  # normalised latent has mean 0 and std 1 on these images
    torch.testing.assert_close(z.mean(), torch.tensor(0.0), atol=1e-4, rtol=0)
    torch.testing.assert_close(z.std(), torch.tensor(1.0), atol=1e-4, rtol=0)
