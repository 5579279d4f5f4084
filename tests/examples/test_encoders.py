"""The frozen stand-in encoders: captured configs, checkpoint round trips, token shapes."""

import math

import pytest
import torch

from examples.policies.multiview.encoders import DepthViT, ImageAutoencoder, to_float_image
from examples.policies.multiview.synthesizer import LatentViewSynthesizer
from examples.train.pretrain import fit_with_budget, train_autoencoder, train_depth_encoder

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


class _Killed(RuntimeError):
    pass


def _fit(model, resume, *, kill_at=None, max_steps=10, calls=None):
    """``fit_with_budget`` on a dropout MLP (so the global RNG matters) with a cosine-like
    schedule; ``kill_at`` raises inside that step, as a killed process would stop."""
    x = torch.randn(12, 3, generator=torch.Generator().manual_seed(1))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)

    def batch_loss(idx):
        if calls is not None:
            calls.append(len(calls))
        if kill_at is not None and len(calls) > kill_at:
            raise _Killed
        return model(x[idx]).pow(2).mean()

    return fit_with_budget(
        model,
        batch_loss,
        len(x),
        optimizer=opt,
        seconds=math.inf,
        max_steps=max_steps,
        batch_size=4,
        seed=3,
        label="mlp",
        lr_scale=lambda step, progress: 1.0 - progress,
        log=lambda m: m,
        resume=resume,
        save_every=3,
    )


def _mlp():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Dropout(0.5), torch.nn.Linear(8, 1))


def test_a_killed_pretraining_loop_resumes_to_the_uninterrupted_weights(tmp_path):
    whole = _mlp()
    torch.manual_seed(7)  # the dropout masks come from the global RNG
    info = _fit(whole, None)
    part, calls = _mlp(), []
    torch.manual_seed(7)
    with pytest.raises(_Killed):  # killed in step 7: the state of step 6 was written
        _fit(part, tmp_path / "state", kill_at=7, calls=calls)
    resumed, calls = _mlp(), []
    torch.manual_seed(123)  # another process: its RNG is the saved one, not this
    again = _fit(resumed, tmp_path / "state", calls=calls)
    assert len(calls) == 4  # steps 6-9 only
    assert again["steps"] == info["steps"] == 10
    assert again["loss"] == info["loss"] and again["loss_avg"] == info["loss_avg"]
    for k, v in whole.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    # a finished state returns at once with the trained weights
    done, calls = _mlp(), []
    assert _fit(done, tmp_path / "state", calls=calls)["steps"] == 10 and calls == []
    for k, v in whole.state_dict().items():
        assert torch.equal(v, done.state_dict()[k]), k
    assert not done.training and not any(p.requires_grad for p in done.parameters())


def test_a_resumed_loop_refuses_the_state_of_other_settings(tmp_path):
    _fit(_mlp(), tmp_path / "state", max_steps=4)
    with pytest.raises(ValueError, match=r"max_steps=4.*max_steps=10"):
        _fit(_mlp(), tmp_path / "state", max_steps=10)
    with pytest.raises(ValueError, match="save_every"):
        fit_with_budget(
            _mlp(),
            lambda i: torch.tensor(0.0),
            4,
            optimizer=torch.optim.SGD(_mlp().parameters(), 0.1),
            seconds=1.0,
            max_steps=1,
            batch_size=1,
            seed=0,
            label="x",
            save_every=0,
        )
