"""The frozen stand-in encoders: captured configs, checkpoint round trips, token shapes."""

import pytest
import torch

from examples.encoders import DepthViT, ImageAutoencoder, to_float_image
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
