"""The small semantic encoder, the encoder factory, and the one-way imports around them."""

import ast
from pathlib import Path

import pytest
import torch

from examples.policies.multiview.semantic import SemanticEncoder, build_semantic_encoder

ROOT = Path(__file__).resolve().parents[2]
SMALL = dict(
    image_size=32,
    patch_size=16,
    dim=16,
    depth=1,
    num_heads=2,
    num_images=2,
    vocab_size=10,
    max_text_len=4,
)


def imported_modules(module: str) -> set[str]:
    """Every module a file imports, at its top or inside a function."""
    tree = ast.parse((ROOT / (module.replace(".", "/") + ".py")).read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_semantic_imports_run_one_way():
    # policy -> semantic -> semantic_hf, and nothing back (not even a lazy import)
    assert "examples.policies.multiview.semantic" in imported_modules(
        "examples.policies.multiview.modeling"
    )
    assert "examples.policies.multiview.semantic_hf" in imported_modules(
        "examples.policies.multiview.semantic"
    )
    assert not {
        "examples.policies.multiview.modeling",
        "examples.policies.multiview.semantic",
    } & imported_modules("examples.policies.multiview.semantic_hf")
    assert "examples.policies.multiview.modeling" not in imported_modules(
        "examples.policies.multiview.semantic"
    )


def test_builder_makes_the_small_encoder_and_refuses_unknown_kinds():
    torch.manual_seed(0)
    built = build_semantic_encoder("small", **SMALL)
    torch.manual_seed(0)
    direct = SemanticEncoder(**SMALL)
    assert isinstance(built, SemanticEncoder) and built.out_dim == 16
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (2, 2, 3, 32, 32), generator=g, dtype=torch.uint8)
    ids = torch.randint(0, 10, (2, 3), generator=g)
    mask = torch.tensor([[True, True, False], [True, True, True]])
    tokens, valid = built.eval()(images, ids, mask)
    assert tokens.shape == (2, 3 + 2 * 4, 16)
    assert torch.equal(valid[:, :3], mask) and valid[:, 3:].all()
    torch.testing.assert_close(tokens, direct.eval()(images, ids, mask)[0])
    with pytest.raises(ValueError, match="kind must be one of"):
        build_semantic_encoder("clip")
    with pytest.raises(ValueError, match="max_text_len"):
        built(images, torch.zeros(2, 5, dtype=torch.long), torch.ones(2, 5, dtype=torch.bool))


@pytest.mark.parametrize("patch", [4, 8, 16])
def test_conv_stem_gives_patch_embeds_grid_in_row_major_order(patch):
    from timm.layers import PatchEmbed

    from examples.policies.multiview.semantic import ConvStem

    torch.manual_seed(0)
    stem = ConvStem(64, patch, 32).eval()
    grid = 64 // patch
    x = torch.zeros(1, 3, 64, 64)
    assert stem(x).shape == PatchEmbed(64, patch, 3, 32)(x).shape == (1, grid * grid, 32)
    # A blob on a plain background, moved by one patch down (then right): the tokens at its
    # place move one row (then one column) of the row-major grid, exactly. The background and
    # the borders are the same in both images, so GroupNorm's statistics are too.
    r, c = grid // 2 - 1, grid // 2 - 1
    blob = torch.zeros(1, 3, 64, 64)
    y0, x0 = r * patch + patch // 4, c * patch + patch // 4
    blob[..., y0 : y0 + patch // 2, x0 : x0 + patch // 2] = torch.tensor([0.9, -0.4, 0.3])[
        :, None, None
    ]
    down, right = torch.roll(blob, patch, dims=2), torch.roll(blob, patch, dims=3)
    with torch.no_grad():
        t0, td, tr = (stem(im).reshape(grid, grid, 32) for im in (blob, down, right))
    torch.testing.assert_close(td[r + 1, c], t0[r, c], rtol=0, atol=1e-5)
    torch.testing.assert_close(tr[r, c + 1], t0[r, c], rtol=0, atol=1e-5)
    assert (t0[r, c] - t0[r + 1, c]).abs().max() > 1e-3  # the blob is seen: tokens differ


def test_conv_stem_in_the_encoder_and_its_errors():
    from examples.policies.multiview.semantic import ConvStem

    torch.manual_seed(0)
    enc = SemanticEncoder(**SMALL, stem="conv").eval()
    assert isinstance(enc.patch_embed, ConvStem)
    images = torch.randint(0, 256, (2, 2, 3, 32, 32), dtype=torch.uint8)
    ids, mask = torch.zeros(2, 3, dtype=torch.long), torch.ones(2, 3, dtype=torch.bool)
    tokens, _ = enc(images, ids, mask)
    assert tokens.shape == (2, 3 + 2 * 4, 16)
    tokens.sum().backward()
    assert all(p.grad is not None for p in enc.patch_embed.parameters())
    with pytest.raises(ValueError, match="stem must be one of"):
        SemanticEncoder(**SMALL, stem="resnet")
    with pytest.raises(ValueError, match="power of 2"):
        ConvStem(36, 12, 16)
    with pytest.raises(ValueError, match="must divide"):
        ConvStem(40, 16, 16)
    with pytest.raises(ValueError, match="images"):
        ConvStem(32, 16, 16)(torch.zeros(1, 3, 32, 48))
