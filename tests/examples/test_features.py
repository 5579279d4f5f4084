import pytest
import torch
import torch.nn.functional as F

from examples.train.features import random_brightness, random_shift


def padded_crop(images, pad, generator):
    """The reference augmentation: replicate-pad in float, crop each sample at its offset."""
    b, _, s, _ = images.shape
    padded = F.pad(images.float(), (pad, pad, pad, pad), mode="replicate")
    ox = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    oy = torch.randint(0, 2 * pad + 1, (b,), generator=generator)
    crops = [padded[i, :, oy[i] : oy[i] + s, ox[i] : ox[i] + s] for i in range(b)]
    return torch.stack(crops).to(torch.uint8)


def test_random_shift_is_the_padded_crop():
    images = torch.randint(0, 256, (16, 3, 24, 24), dtype=torch.uint8)
    for pad in (1, 4, 30):  # 30 > S: offsets past the whole image replicate its border
        out = random_shift(images, pad, torch.Generator().manual_seed(pad))
        ref = padded_crop(images, pad, torch.Generator().manual_seed(pad))
        assert out.dtype == torch.uint8 and torch.equal(out, ref)
    # offsets vary per sample: some sample moved, and the image is not returned unchanged
    assert not torch.equal(random_shift(images, 4, torch.Generator().manual_seed(0)), images)
    assert random_shift(images, 0, torch.Generator()) is images


def test_random_brightness_scales_every_view_of_a_sample_by_one_factor():
    g = torch.Generator().manual_seed(0)
    flat = torch.full((64, 3, 4, 4), 100, dtype=torch.uint8)
    ramp = torch.arange(48, dtype=torch.uint8).reshape(1, 3, 4, 4).expand(64, -1, -1, -1)
    out = random_brightness({"main": flat, "wrist": ramp}, 0.5, g)
    factor = torch.rand(64, generator=torch.Generator().manual_seed(0)) * 2 * 0.5 + 0.5
    # the exact reference: one factor per sample, in [0.5, 1.5], rounded to uint8
    assert torch.equal(
        out["main"], (100 * factor).round().to(torch.uint8)[:, None, None, None].expand(64, 3, 4, 4)
    )
    ref = (ramp.float() * factor[:, None, None, None]).round().to(torch.uint8)
    assert out["wrist"].dtype == torch.uint8 and torch.equal(out["wrist"], ref)
    assert 50 <= int(out["main"].min()) and int(out["main"].max()) <= 150
    assert out["main"][:, 0, 0, 0].unique().numel() > 32  # the factor varies per sample
    # saturation is clipped, never wrapped
    bright = random_brightness({"main": torch.full((64, 3, 2, 2), 250, dtype=torch.uint8)}, 0.5, g)
    assert int(bright["main"].max()) == 255 and int(bright["main"].min()) >= 125
    # off: the images unchanged and nothing drawn from the generator
    g0 = torch.Generator().manual_seed(3)
    assert random_brightness({"main": flat}, 0.0, g0)["main"] is flat
    assert torch.equal(
        torch.rand(1, generator=g0), torch.rand(1, generator=torch.Generator().manual_seed(3))
    )
    with pytest.raises(ValueError, match="spread must lie in"):
        random_brightness({"main": flat}, 1.0, g)


def test_a_training_batch_without_brightness_is_the_one_before_the_option():
    """brightness=0 leaves the batch and the generator's stream as they were, so runs trained
    before the option resume bit for bit; brightness > 0 changes only the images."""
    from tests.examples._tiny import tiny_policy, tiny_training_set

    data = tiny_training_set(tiny_policy())
    idx = torch.arange(8)
    plain = data.batch(idx, torch.Generator().manual_seed(1), shift=2)
    off = data.batch(idx, torch.Generator().manual_seed(1), shift=2, brightness=0.0)
    lit = data.batch(idx, torch.Generator().manual_seed(1), shift=2, brightness=0.5)
    for k in plain["images"]:
        assert torch.equal(plain["images"][k], off["images"][k])
        assert not torch.equal(plain["images"][k], lit["images"][k])
    for k in ("proprio", "actions", "instruction_ids", "vggt_tokens", "view_latents"):
        assert torch.equal(plain[k], lit[k])


def test_scale_brightness_is_the_rounded_clipped_product():
    from examples.train.features import scale_brightness

    x = torch.tensor([0, 10, 101, 200, 255], dtype=torch.uint8).reshape(1, 1, 1, 5)
    x = x.repeat(2, 3, 5, 1)
    got = scale_brightness(x, torch.tensor([0.5, 1.5]))
    assert got.dtype == torch.uint8
    assert got[0, 0, 0].tolist() == [0, 5, 50, 100, 128]  # round half to even: 50.5 -> 50
    assert got[1, 0, 0].tolist() == [0, 15, 152, 255, 255]
    assert torch.equal(scale_brightness(x, 1.0), x)
    with pytest.raises(ValueError, match="factor: expected one per image"):
        scale_brightness(x, torch.ones(3))


def test_bad_brightness_levels_are_named():
    from examples.train.features import check_brightness_levels

    assert check_brightness_levels([0.5, 1.5]) == (0.5, 1.5)
    for bad in ([1.0], [0.0], [-0.5], [0.5, 0.5]):
        with pytest.raises(ValueError, match="brightness_levels"):
            check_brightness_levels(bad)


def lit_training_set(levels=(0.5, 1.5)):
    """The tiny training set with lit features that identify their level: level i holds the
    base features times i + 2."""
    from dataclasses import replace

    from tests.examples._tiny import tiny_policy, tiny_training_set

    data = tiny_training_set(tiny_policy())
    lit = {
        name: torch.stack([getattr(data, name) * (i + 2) for i in range(len(levels))])
        for name in ("vggt_tokens", "view_latents")
    }
    return data, replace(data, brightness_levels=levels, lit_features=lit)


def test_relight_lights_images_and_frozen_features_alike():
    """Each sample draws one factor of (1, *levels): its images are the shifted images scaled by
    that factor, and its frozen features are the ones cached for that factor."""
    from examples.train.features import scale_brightness

    plain, data = lit_training_set()
    idx = torch.arange(16) % len(data)
    ref = plain.batch(idx, torch.Generator().manual_seed(3), shift=2)
    got = data.batch(idx, torch.Generator().manual_seed(3), shift=2, relight=True)
    base = ref["vggt_tokens"]
    # the level of each sample, read off its features: base * (1, 2, 3)
    b, t = base.flatten(1), got["vggt_tokens"].flatten(1)
    ratio = (b * t).sum(1) / (b * b).sum(1)
    level = ratio.round().long() - 1
    assert set(level.tolist()) == {0, 1, 2}  # 16 draws of 3 levels reach all of them
    factors = torch.tensor([1.0, 0.5, 1.5])[level]
    for k, v in ref["images"].items():  # the shift draws came first: same crops
        assert torch.equal(got["images"][k], scale_brightness(v, factors))
    for name in ("vggt_tokens", "view_latents"):
        mult = (level + 1).float().view(-1, *[1] * (ref[name].ndim - 1))
        torch.testing.assert_close(got[name], (ref[name].half() * mult.half()).float())
    for k in ("proprio", "actions", "instruction_ids"):
        assert torch.equal(ref[k], got[k])
    # the default path ignores the cached levels
    off = data.batch(idx, torch.Generator().manual_seed(3), shift=2)
    assert torch.equal(off["vggt_tokens"], ref["vggt_tokens"])


def test_relight_needs_levels_and_excludes_brightness():
    from dataclasses import replace

    plain, data = lit_training_set()
    g = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="caches no brightness levels"):
        plain.batch(torch.arange(2), g, relight=True)
    with pytest.raises(ValueError, match="exclude each other"):
        data.batch(torch.arange(2), g, relight=True, brightness=0.2)
    with pytest.raises(ValueError, match=r"lit_features\['vggt_tokens'\]: expected shape"):
        replace(data, brightness_levels=(0.5,))
    with pytest.raises(ValueError, match="expected one tensor per brightness level"):
        replace(plain, brightness_levels=(0.5,))
