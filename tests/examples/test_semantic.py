"""The small semantic encoder, the encoder factory, and the one-way imports around them."""

import ast
from pathlib import Path

import pytest
import torch

from examples.semantic import SemanticEncoder, build_semantic_encoder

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
    assert "examples.semantic" in imported_modules("examples.policy")
    assert "examples.semantic_hf" in imported_modules("examples.semantic")
    assert not {"examples.policy", "examples.semantic"} & imported_modules("examples.semantic_hf")
    assert "examples.policy" not in imported_modules("examples.semantic")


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
