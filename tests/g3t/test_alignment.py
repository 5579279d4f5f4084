from dataclasses import replace

import pytest
import torch
from hypothesis import given

from g3t import BlockOptions, CrossViewAlignment
from tests.g3t._helpers import make_inputs, random_mask, reference_mhsa, sizes


@given(s=sizes())
def test_matches_the_equation_at_any_size(s):
    """x = [W_v phi ; W_z z_1 ; ... ; W_z z_V]; x = MHSA(x) + x; split, for drawn sizes."""
    torch.manual_seed(0)
    b, n, m, v = s["b"], s["n"], s["m"], s["v"]
    vggt, views = make_inputs(b, n, m, v, s["cv"], s["cz"])
    stage = CrossViewAlignment(s["cv"], s["cz"], s["dim"], num_heads=s["heads"], num_views=v)
    phi, z = stage(vggt, views)
    w_v, w_z = stage.embed.proj_vggt, stage.embed.proj_latent
    x = torch.cat([w_v(vggt), *(w_z(views[:, i]) for i in range(v))], dim=1)
    x = reference_mhsa(stage.block.attn, x) + x
    torch.testing.assert_close(phi, x[:, :n], atol=1e-5, rtol=1e-5)
    for i in range(v):
        torch.testing.assert_close(z[:, i], x[:, n + i * m : n + (i + 1) * m], atol=1e-5, rtol=1e-5)


def test_matches_the_equation():
    """x = [W_v phi ; W_z z_l ; W_z z_r]; x = MHSA(x) + x; split."""
    torch.manual_seed(0)
    vggt, views = make_inputs(b=2, n=5, m=3)
    stage = CrossViewAlignment(12, 8, 16, num_heads=4)
    phi, z = stage(vggt, views)
    w_v, w_z = stage.embed.proj_vggt, stage.embed.proj_latent
    x = torch.cat([w_v(vggt), w_z(views[:, 0]), w_z(views[:, 1])], dim=1)
    x = reference_mhsa(stage.block.attn, x) + x
    torch.testing.assert_close(phi, x[:, :5], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(z[:, 0], x[:, 5:8], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(z[:, 1], x[:, 8:], atol=1e-5, rtol=1e-5)


def test_permuting_views_permutes_the_aligned_views():
    """One shared W_z and a joint attention: the views are exchangeable (no source embedding)."""
    torch.manual_seed(0)
    stage = CrossViewAlignment(12, 8, 16, num_heads=2, num_views=3, block=dict(ffn=True))
    vggt, views = make_inputs(v=3)
    perm = [2, 0, 1]
    phi, z = stage(vggt, views)
    phi_p, z_p = stage(vggt, views[:, perm])
    torch.testing.assert_close(phi_p, phi, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(z_p, z[:, perm], atol=1e-6, rtol=1e-5)


def test_sequence_of_views_equals_stacked_tensor():
    torch.manual_seed(0)
    vggt, views = make_inputs()
    stage = CrossViewAlignment(12, 8, 16, num_heads=2)
    a = stage(vggt, views)
    b = stage(vggt, [views[:, 0], views[:, 1]])
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize(
    ("vggt_shape", "views", "match"),
    [
        ((2, 6, 11), (2, 2, 4, 8), r"vggt_tokens must be \[B, N, 12\]; got \(2, 6, 11\)"),
        ((2, 6), (2, 2, 4, 8), r"vggt_tokens must be \[B, N, 12\]; got \(2, 6\)"),
        ((2, 6, 12), (2, 2, 4, 7), r"view_latents must be \[B, 2, M, 8\] with B=2"),
        ((2, 6, 12), (2, 3, 4, 8), r"view_latents must be \[B, 2, M, 8\].*\(2, 3, 4, 8\)"),
        ((2, 6, 12), (3, 2, 4, 8), r"view_latents must be .* with B=2; got \(3, 2, 4, 8\)"),
        ((2, 6, 12), (2, 4, 8), r"view_latents must be \[B, 2, M, 8\]"),
        ((2, 6, 12), [(2, 4, 8), (2, 5, 8)], r"view_latents\[1\] must be \[B, M, 8\]"),
        ((2, 6, 12), [(2, 4, 8)], r"view_latents must hold num_views=2 views; got 1"),
    ],
)
def test_wrong_shapes_name_the_tensor(vggt_shape, views, match):
    stage = CrossViewAlignment(12, 8, 16, num_heads=2)
    if isinstance(views, list):
        views = [torch.randn(s) for s in views]
    else:
        views = torch.randn(views)
    with pytest.raises(ValueError, match=match):
        stage(torch.randn(vggt_shape), views)


def test_wrong_masks_name_the_mask():
    stage = CrossViewAlignment(12, 8, 16, num_heads=2)
    vggt, views = make_inputs()
    with pytest.raises(ValueError, match=r"vggt_mask must be \[B, N\] with B=2, N=6"):
        stage(vggt, views, vggt_mask=torch.ones(2, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"view_mask must be \[B, 2\]"):
        stage(vggt, views, view_mask=torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="view_mask must be a bool tensor"):
        stage(vggt, views, view_mask=torch.ones(2, 2))


def test_masked_tokens_do_not_reach_valid_outputs():
    torch.manual_seed(0)
    vggt, views = make_inputs(b=3, n=7, m=5, v=3)
    vggt_mask = random_mask((3, 7), seed=1)
    view_mask = torch.tensor([[True, False, True], [False, False, True], [True, True, True]])
    stage = CrossViewAlignment(12, 8, 16, num_heads=2, num_views=3)
    phi, z = stage(vggt, views, vggt_mask=vggt_mask, view_mask=view_mask)
    vggt2 = torch.where(vggt_mask[..., None], vggt, torch.full_like(vggt, float("nan")))
    views2 = torch.where(view_mask[:, :, None, None], views, 100 * torch.randn_like(views))
    phi2, z2 = stage(vggt2, views2, vggt_mask=vggt_mask, view_mask=view_mask)
    assert torch.equal(phi, phi2) and torch.equal(z, z2)
    assert (phi[~vggt_mask] == 0).all() and (z[~view_mask] == 0).all()


def test_sdpa_matches_reference_path():
    torch.manual_seed(0)
    vggt, views = make_inputs(b=2, n=7, m=5)
    kw = dict(vggt_mask=random_mask((2, 7)), view_mask=torch.tensor([[True, False], [True, True]]))
    block = BlockOptions(pre_norm=True, ffn=True)
    fused = CrossViewAlignment(12, 8, 16, num_heads=4, block=block)
    ref = CrossViewAlignment(12, 8, 16, num_heads=4, block=replace(block, fused_attn=False))
    ref.load_state_dict(fused.state_dict())
    for a, b in zip(fused(vggt, views, **kw), ref(vggt, views, **kw)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_masked_view_is_as_if_absent():
    """A masked view is removed from the attention keys, not just zeroed."""
    torch.manual_seed(0)
    vggt, views = make_inputs(b=2, n=5, m=3, v=3)
    three = CrossViewAlignment(12, 8, 16, num_heads=2, num_views=3, block=dict(ffn=True))
    two = CrossViewAlignment(12, 8, 16, num_heads=2, num_views=2, block=dict(ffn=True))
    two.load_state_dict(three.state_dict())  # no per-view parameters by default
    mask = torch.tensor([[True, False, True]] * 2)
    phi, z = three(vggt, views, view_mask=mask)
    phi2, z2 = two(vggt, views[:, [0, 2]])
    torch.testing.assert_close(phi, phi2, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(z[:, [0, 2]], z2, atol=1e-6, rtol=1e-5)


def test_padding_is_as_if_truncated():
    torch.manual_seed(0)
    vggt, views = make_inputs(b=1, n=7)
    stage = CrossViewAlignment(12, 8, 16, num_heads=2)
    mask = torch.tensor([[True] * 4 + [False] * 3])
    phi, z = stage(vggt, views, vggt_mask=mask)
    phi2, z2 = stage(vggt[:, :4], views)
    torch.testing.assert_close(phi[:, :4], phi2, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(z, z2, atol=1e-6, rtol=1e-5)
