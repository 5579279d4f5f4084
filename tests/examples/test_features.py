import torch
import torch.nn.functional as F

from examples.features import random_shift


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
