import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from g3t import BASELINES, G3T, G3TOutput
from tests.g3t._helpers import (
    dtype_error,
    make_inputs,
    random_mask,
    reference_mhsa,
    sizes,
    split_options,
)

FUSERS = sorted(BASELINES)


def build(name, **kw):
    torch.manual_seed(0)
    return BASELINES[name](12, 8, 16, num_heads=4, **split_options(kw))


@given(s=sizes(), name=st.sampled_from(FUSERS))
def test_same_output_contract_as_g3t(s, name):
    torch.manual_seed(0)
    fuser = BASELINES[name](s["cv"], s["cz"], s["dim"], num_heads=s["heads"], num_views=s["v"])
    g3t = G3T(s["cv"], s["cz"], s["dim"], num_heads=s["heads"], num_views=s["v"])
    vggt, views = make_inputs(s["b"], s["n"], s["m"], s["v"], s["cv"], s["cz"])
    kw = dict(vggt_mask=random_mask((s["b"], s["n"])), view_mask=random_mask((s["b"], s["v"])))
    a, b = fuser(vggt, views, **kw), g3t(vggt, views, **kw)
    assert isinstance(a, G3TOutput)
    for field in ("tokens", "gate", "aligned_vggt", "aligned_views", "fused_latents", "mask"):
        x, y = getattr(a, field), getattr(b, field)
        assert x.shape == y.shape and x.dtype == y.dtype, field
    assert torch.equal(a.mask, b.mask)


@pytest.mark.parametrize("name", FUSERS)
def test_uniform_gate_over_valid_views(name):
    fuser = build(name, num_views=3)
    vggt, views = make_inputs(b=3, v=3)
    view_mask = torch.tensor([[True, True, True], [True, False, True], [False, False, False]])
    out = fuser(vggt, views, view_mask=view_mask)
    expected = view_mask.float() / view_mask.sum(-1, keepdim=True).clamp(min=1)
    torch.testing.assert_close(out.gate, expected[:, None, :].expand(3, 4, 3))
    mean = (out.aligned_views * expected[:, :, None, None]).sum(1)
    torch.testing.assert_close(out.fused_latents, mean)
    assert torch.isfinite(out.tokens).all() and (out.tokens[2, 6:] == 0).all()


@pytest.mark.parametrize("name", FUSERS)
def test_masked_inputs_change_nothing(name):
    fuser = build(name, pre_norm=True, ffn=True)
    vggt, views = make_inputs(b=3, n=5)
    vggt_mask = random_mask((3, 5), seed=2)
    view_mask = torch.tensor([[True, False], [False, True], [False, False]])
    out = fuser(vggt, views, vggt_mask=vggt_mask, view_mask=view_mask)
    vggt2 = torch.where(vggt_mask[..., None], vggt, torch.full_like(vggt, float("nan")))
    views2 = torch.where(view_mask[:, :, None, None], views, torch.randn_like(views) * 1e3)
    out2 = fuser(vggt2, views2, vggt_mask=vggt_mask, view_mask=view_mask)
    for field in ("tokens", "gate", "aligned_vggt", "aligned_views", "fused_latents"):
        assert torch.equal(getattr(out, field), getattr(out2, field)), (name, field)
    assert (out.tokens[~out.mask] == 0).all()


@pytest.mark.parametrize("name", FUSERS)
def test_batch_independence(name):
    fuser = build(name)
    vggt, views = make_inputs(b=3, n=5)
    kw = dict(vggt_mask=random_mask((3, 5), seed=4), view_mask=random_mask((3, 2), seed=5))
    out = fuser(vggt, views, **kw)
    for i in range(3):
        one = fuser(vggt[i : i + 1], views[i : i + 1], **{k: m[i : i + 1] for k, m in kw.items()})
        torch.testing.assert_close(out.tokens[i : i + 1], one.tokens, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", FUSERS)
def test_sdpa_matches_reference_path(name):
    fused, ref = build(name), build(name, fused_attn=False)
    ref.load_state_dict(fused.state_dict())
    vggt, views = make_inputs(b=2, n=5)
    kw = dict(vggt_mask=random_mask((2, 5), seed=1), view_mask=torch.tensor([[1, 0], [1, 1]]) > 0)
    torch.testing.assert_close(
        fused(vggt, views, **kw).tokens, ref(vggt, views, **kw).tokens, atol=1e-5, rtol=1e-5
    )


@pytest.mark.parametrize("name", FUSERS)
def test_round_trip_and_gradients(name, tmp_path):
    fuser = build(name, source_embed=True)
    vggt, views = make_inputs()
    fuser.save_pretrained(tmp_path)
    loaded = BASELINES[name].from_pretrained(tmp_path)
    assert torch.equal(fuser(vggt, views).tokens, loaded(vggt, views).tokens)
    fuser(vggt, views).tokens.square().mean().backward()
    grads = [p.grad for n, p in fuser.named_parameters() if "proj_vggt" in n or "proj_latent" in n]
    assert len(grads) == 4 and all(g is not None and g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("name", FUSERS)
def test_wrong_shapes_name_the_tensor(name):
    fuser = build(name)
    with pytest.raises(ValueError, match=r"vggt_tokens must be \[B, N, 12\]"):
        fuser(torch.randn(2, 5, 3), torch.randn(2, 2, 4, 8))
    with pytest.raises(ValueError, match=r"view_latents\[1\] must be \[B, M, 8\]"):
        fuser(torch.randn(2, 5, 12), [torch.randn(2, 4, 8), torch.randn(2, 5, 8)])


def test_concat_is_projection_and_view_mean():
    fuser = build("concat")
    vggt, views = make_inputs()
    out = fuser(vggt, views)
    w_v, w_z = fuser.embed.proj_vggt, fuser.embed.proj_latent
    expected = torch.cat([w_v(vggt), (w_z(views[:, 0]) + w_z(views[:, 1])) / 2], dim=1)
    torch.testing.assert_close(out.tokens, expected)


def test_cross_attention_vggt_queries_latents():
    fuser = build("cross_attention")
    vggt, views = make_inputs()
    out = fuser(vggt, views)
    v, z = fuser.embed(vggt, views)
    attn = fuser.block.attn
    context = torch.cat([z[:, 0], z[:, 1]], dim=1)
    q = v
    # reference_mhsa is self-attention; build cross-attention from the same weights
    full = torch.cat([q, context], dim=1)
    mask = torch.cat([torch.zeros(2, 6), torch.ones(2, 8)], dim=1).bool()
    expected = v + reference_mhsa(attn, full, key_mask=mask)[:, :6]
    torch.testing.assert_close(out.tokens[:, :6], expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.tokens[:, 6:], z.mean(1))


def test_inverse_cross_attention_latents_query_vggt():
    fuser = build("inverse_cross_attention")
    vggt, views = make_inputs()
    out = fuser(vggt, views)
    v, z = fuser.embed(vggt, views)
    torch.testing.assert_close(out.tokens[:, :6], v)
    full = torch.cat([v, z[:, 0], z[:, 1]], dim=1)
    mask = torch.cat([torch.ones(2, 6), torch.zeros(2, 8)], dim=1).bool()
    z2 = torch.cat([z[:, 0], z[:, 1]], dim=1) + reference_mhsa(fuser.block.attn, full, mask)[:, 6:]
    torch.testing.assert_close(out.tokens[:, 6:], (z2[:, :4] + z2[:, 4:]) / 2, atol=1e-5, rtol=1e-5)


def test_self_attention_fuser_is_g3t_with_a_half_gate():
    """With the gate's last layer at zero, G = 1/2: G3T reduces to the no-gating baseline."""
    fuser = build("self_attention", ffn=True)
    g3t = G3T(12, 8, 16, num_heads=4, block=dict(ffn=True))
    g3t.alignment.load_state_dict(fuser.alignment.state_dict())
    g3t.refinement.load_state_dict(fuser.refinement.state_dict())
    with torch.no_grad():
        g3t.gate.mlp[-1].weight.zero_()
        g3t.gate.mlp[-1].bias.zero_()
    vggt, views = make_inputs()
    torch.testing.assert_close(fuser(vggt, views).tokens, g3t(vggt, views).tokens)


@pytest.mark.parametrize("name", FUSERS)
def test_every_fuser_builds_from_a_g3t_config_less_the_gate(name):
    """The documented promise: ``cls(vggt_dim, latent_dim, dim, **options)`` with G3T's options."""
    g3t = G3T(12, 8, 16, num_heads=2, num_views=3, block=dict(pre_norm=True, ffn=True))
    config = {k: v for k, v in g3t.config.items() if not k.startswith("gate_")}
    fuser = BASELINES[name](**config)
    assert fuser.config == config
    assert fuser(*make_inputs(v=3)).tokens.shape == g3t(*make_inputs(v=3)).tokens.shape


@pytest.mark.parametrize("name", FUSERS)
def test_masks_are_as_if_absent(name):
    """A masked view or padded token is removed from attention, not only zeroed."""
    three = build(name, num_views=3, ffn=True)
    two = build(name, num_views=2, ffn=True)
    two.load_state_dict(three.state_dict())  # no per-view parameters by default
    vggt, views = make_inputs(b=1, n=7, m=4, v=3)
    out = three(
        vggt,
        views,
        vggt_mask=torch.tensor([[True] * 5 + [False] * 2]),
        view_mask=torch.tensor([[True, False, True]]),
    )
    ref = two(vggt[:, :5], views[:, [0, 2]])
    torch.testing.assert_close(out.tokens[:, :5], ref.tokens[:, :5], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.tokens[:, 7:], ref.tokens[:, 5:], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", FUSERS)
def test_nan_and_inf_under_masks_never_reach_output_or_gradients(name):
    from tests.g3t._helpers import assert_masked_values_unseen

    fuser = build(name, num_views=3)
    vggt, views = make_inputs(b=3, n=4, m=4, v=3)
    vggt_mask = torch.tensor([[True, False, True, True], [True] * 4, [False, True, True, False]])
    view_mask = torch.tensor([[True, False, True], [False, False, False], [True, True, False]])
    assert_masked_values_unseen(fuser, vggt, views, vggt_mask, view_mask)


@pytest.mark.parametrize("name", FUSERS)
def test_dtype_mismatch_names_the_tensor_and_both_dtypes(name):
    fuser = build(name)
    vggt, views = make_inputs()
    with pytest.raises(TypeError, match=dtype_error("vggt_tokens", torch.float64)):
        fuser(vggt.double(), views)
    with pytest.raises(TypeError, match=dtype_error("view_latents", torch.int64)):
        fuser(vggt, views.long())
