import math

import pytest
import torch

from g3t import G3T, InputEmbedding, resolve_grid, sincos_2d_embedding
from tests.g3t._helpers import make_inputs


def test_sincos_table_values():
    table = sincos_2d_embedding(3, 5, 8)
    assert table.shape == (15, 8) and table.dtype == torch.float32
    # token (row 0, col 0): sin 0 = 0, cos 0 = 1 on both axes
    assert torch.equal(table[0], torch.tensor([0, 0, 1, 1, 0, 0, 1, 1], dtype=torch.float32))
    # token (row 1, col 2) is at index 1 * 5 + 2; first row frequency is 1
    row, col = 1, 2
    t = table[row * 5 + col]
    assert t[0].item() == pytest.approx(math.sin(row)) and t[4].item() == pytest.approx(
        math.sin(col)
    )
    assert t[1].item() == pytest.approx(math.sin(row * 1e-2))  # omega_1 = 10000 ** (-1/2)


def test_sincos_needs_dim_divisible_by_four():
    with pytest.raises(ValueError, match="divisible by 4"):
        sincos_2d_embedding(2, 2, 6)


def test_resolve_grid():
    assert resolve_grid("x", 16, None, "grid") == (4, 4)
    assert resolve_grid("x", 12, (3, 4), "grid") == (3, 4)
    with pytest.raises(ValueError, match=r"x has 12 tokens.*pass grid=\(h, w\)"):
        resolve_grid("x", 12, None, "grid")
    with pytest.raises(ValueError, match=r"grid=\(3, 3\) covers 9 tokens but x has 12"):
        resolve_grid("x", 12, (3, 3), "grid")


def test_pos_embed_non_square_count_needs_a_grid():
    vggt, views = make_inputs(n=6, m=4)
    model = G3T(12, 8, 16, num_heads=2, embedding=dict(pos_embed=True))
    with pytest.raises(ValueError, match=r"vggt_tokens has 6 tokens.*vggt_grid=\(h, w\)"):
        model(vggt, views)
    model = G3T(12, 8, 16, num_heads=2, embedding=dict(pos_embed=True, vggt_grid=(2, 3)))
    assert model(vggt, views).tokens.shape == (2, 10, 16)
    with pytest.raises(ValueError, match=r"latent_grid=\(1, 3\) covers 3 tokens"):
        grids = dict(vggt_grid=(2, 3), latent_grid=(1, 3))
        G3T(12, 8, 16, num_heads=2, embedding=dict(pos_embed=True, **grids))(vggt, views)


def test_pos_embed_needs_dim_divisible_by_four():
    with pytest.raises(ValueError, match="pos_embed=True needs dim divisible by 4"):
        G3T(12, 8, 6, num_heads=2, embedding=dict(pos_embed=True))


def test_pos_embed_adds_the_table_to_every_view():
    torch.manual_seed(0)
    vggt, views = make_inputs(n=4, m=9)
    plain = InputEmbedding(12, 8, 16)
    pos = InputEmbedding(12, 8, 16, options=dict(pos_embed=True))
    pos.load_state_dict(plain.state_dict())
    (v0, z0), (v1, z1) = plain(vggt, views), pos(vggt, views)
    torch.testing.assert_close(v1 - v0, sincos_2d_embedding(2, 2, 16).expand_as(v0))
    torch.testing.assert_close(z1 - z0, sincos_2d_embedding(3, 3, 16).expand_as(z0))


def test_source_embed_tells_views_apart():
    torch.manual_seed(0)
    vggt, views = make_inputs()
    same = views[:, :1].expand_as(views)  # two identical views
    plain = InputEmbedding(12, 8, 16)
    _, z = plain(vggt, same)
    assert torch.equal(z[:, 0], z[:, 1])
    src = InputEmbedding(12, 8, 16, options=dict(source_embed=True))
    _, z = src(vggt, same)
    assert not torch.allclose(z[:, 0], z[:, 1])
    assert {n for n, _ in src.named_parameters()} >= {"vggt_source.offset", "view_source.offset"}
