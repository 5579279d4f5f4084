from dataclasses import replace

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from g3t import G3T, EmbeddingOptions, G3TOutput
from tests.g3t._helpers import dtype_error, make_inputs, random_mask, sizes, split_options

OPTIONS = dict(pre_norm=True, ffn=True, source_embed=True, pos_embed=True)


def small(**kw):
    torch.manual_seed(0)
    return G3T(12, 8, 16, num_heads=4, **split_options(kw))


@given(s=sizes(), options=st.fixed_dictionaries({k: st.booleans() for k in OPTIONS}))
def test_output_shapes(s, options):
    torch.manual_seed(0)
    dim = 4 * s["heads"]  # divisible by 4 for the sin-cos option
    grids = dict(vggt_grid=(1, s["n"]), latent_grid=(s["m"], 1)) if options["pos_embed"] else {}
    kw = split_options({**options, **grids})
    model = G3T(s["cv"], s["cz"], dim, num_heads=s["heads"], num_views=s["v"], **kw)
    vggt, views = make_inputs(s["b"], s["n"], s["m"], s["v"], s["cv"], s["cz"])
    out = model(vggt, views)
    assert isinstance(out, G3TOutput)
    b, n, m, v = s["b"], s["n"], s["m"], s["v"]
    assert out.tokens.shape == (b, n + m, dim)
    assert out.gate.shape == (b, m, v) and out.gate.dtype == torch.float32
    assert out.aligned_vggt.shape == (b, n, dim)
    assert out.aligned_views.shape == (b, v, m, dim)
    assert out.fused_latents.shape == (b, m, dim)
    assert out.mask is None
    torch.testing.assert_close(out.gate.sum(-1), torch.ones(b, m))
    masked = model(vggt, views, vggt_mask=torch.ones(b, n, dtype=torch.bool))
    assert masked.mask.shape == (b, n + m) and masked.mask.all()


@pytest.mark.parametrize(
    ("vggt", "views", "kw", "match"),
    [
        ((2, 6, 13), (2, 2, 4, 8), {}, r"vggt_tokens must be \[B, N, 12\]"),
        ((2, 6, 12), (2, 2, 4, 9), {}, r"view_latents must be \[B, 2, M, 8\]"),
        ((2, 6, 12), (2, 1, 4, 8), {}, r"view_latents must be \[B, 2, M, 8\]"),
        ((2, 6, 12), (1, 2, 4, 8), {}, r"view_latents must be .* with B=2"),
        ((2, 6, 12), [(2, 4, 8), (2, 3, 8)], {}, r"view_latents\[1\] must be \[B, M, 8\]"),
        ((2, 6, 12), (2, 2, 4, 8), {"vggt_mask": (2, 4)}, r"vggt_mask must be \[B, N\]"),
        ((2, 6, 12), (2, 2, 4, 8), {"view_mask": (2,)}, r"view_mask must be \[B, 2\]"),
    ],
)
def test_wrong_shapes_name_the_tensor(vggt, views, kw, match):
    model = small()
    views = [torch.randn(s) for s in views] if isinstance(views, list) else torch.randn(views)
    kw = {k: torch.ones(s, dtype=torch.bool) for k, s in kw.items()}
    with pytest.raises(ValueError, match=match):
        model(torch.randn(vggt), views, **kw)


def test_forced_gate_returns_one_aligned_view_exactly():
    model = small()
    vggt, views = make_inputs(m=9)
    for bias, view in ((50.0, 0), (-50.0, 1)):
        with torch.no_grad():
            model.gate.mlp[-1].bias.fill_(bias)
        out = model(vggt, views)
        assert torch.equal(out.fused_latents, out.aligned_views[:, view])
        assert (out.gate[..., view] == 1).all()


def test_gate_varies_per_token():
    out = small()(*make_inputs(m=16))
    assert out.gate[..., 0].std(dim=1).min() > 1e-3


@pytest.mark.parametrize("options", [{}, OPTIONS])
def test_masked_view_changes_nothing(options):
    model = small(num_views=3, **options)
    vggt, views = make_inputs(b=3, n=4, m=4, v=3)
    view_mask = torch.tensor([[True, False, True], [False, True, False], [True, True, False]])
    out = model(vggt, views, view_mask=view_mask)
    noise = torch.randn_like(views) * 1e3
    noise[0, 1] = float("nan")  # padding may hold anything
    views2 = torch.where(view_mask[:, :, None, None], views, noise)
    out2 = model(vggt, views2, view_mask=view_mask)
    for field in ("tokens", "gate", "aligned_vggt", "aligned_views", "fused_latents", "mask"):
        assert torch.equal(getattr(out, field), getattr(out2, field)), field
    assert (out.gate.permute(0, 2, 1)[~view_mask] == 0).all()


def test_padded_vggt_tokens_change_nothing():
    model = small(pre_norm=True, ffn=True)
    vggt, views = make_inputs(b=2, n=7)
    vggt_mask = random_mask((2, 7), seed=3)
    out = model(vggt, views, vggt_mask=vggt_mask)
    vggt2 = torch.where(vggt_mask[..., None], vggt, torch.randn_like(vggt) * 1e3)
    out2 = model(vggt2, views, vggt_mask=vggt_mask)
    assert torch.equal(out.tokens, out2.tokens) and torch.equal(out.gate, out2.gate)
    assert (out.tokens[:, :7][~vggt_mask] == 0).all()
    assert torch.equal(out.mask[:, :7], vggt_mask) and out.mask[:, 7:].all()


def test_all_views_masked_falls_back_to_geometry_only():
    model = small()
    vggt, views = make_inputs(b=2, n=5, m=3)
    view_mask = torch.tensor([[False, False], [True, False]])
    out = model(vggt, views, view_mask=view_mask)
    assert all(torch.isfinite(t).all() for t in (out.tokens, out.gate, out.fused_latents))
    assert (out.gate[0] == 0).all() and (out.tokens[0, 5:] == 0).all()
    assert not out.mask[0, 5:].any() and out.mask[1].all()
    # sample 0 equals the two attention stages run on its VGGT tokens alone
    with torch.no_grad():
        x = model.alignment.block(model.alignment.embed.proj_vggt(vggt[:1]))
        alone = model.refinement.block(x)
    torch.testing.assert_close(out.tokens[:1, :5], alone, atol=1e-5, rtol=1e-5)


@given(b=st.integers(2, 4), masks=st.booleans(), seed=st.integers(0, 2**16))
def test_batch_independence(b, masks, seed):
    model = small(ffn=True, pre_norm=True)
    vggt, views = make_inputs(b=b, n=5, m=4, seed=seed)
    kw = {}
    if masks:
        kw = dict(
            vggt_mask=random_mask((b, 5), seed=seed), view_mask=random_mask((b, 2), seed=seed)
        )
    out = model(vggt, views, **kw)
    for i in range(b):
        one = model(vggt[i : i + 1], views[i : i + 1], **{k: m[i : i + 1] for k, m in kw.items()})
        torch.testing.assert_close(out.tokens[i : i + 1], one.tokens, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(out.gate[i : i + 1], one.gate, atol=1e-6, rtol=1e-5)


@given(
    n=st.integers(2, 9),
    seed=st.integers(0, 2**16),
    options=st.fixed_dictionaries({k: st.booleans() for k in ("pre_norm", "ffn", "source_embed")}),
)
def test_vggt_permutation_equivariance(n, seed, options):
    model = small(**options)
    vggt, views = make_inputs(b=2, n=n, m=4, seed=seed)
    mask = random_mask((2, n), seed=seed)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    out = model(vggt, views, vggt_mask=mask)
    out_p = model(vggt[:, perm], views, vggt_mask=mask[:, perm])
    torch.testing.assert_close(out_p.tokens[:, :n], out.tokens[:, :n][:, perm], atol=1e-5, rtol=0)
    torch.testing.assert_close(out_p.tokens[:, n:], out.tokens[:, n:], atol=1e-5, rtol=0)
    torch.testing.assert_close(out_p.gate, out.gate, atol=1e-6, rtol=0)


def test_positional_embeddings_break_permutation_equivariance():
    model = small(pos_embed=True)
    vggt, views = make_inputs(n=9)
    perm = torch.arange(9).flip(0)
    out, out_p = model(vggt, views), model(vggt[:, perm], views)
    assert not torch.allclose(out_p.tokens[:, :9], out.tokens[:, :9][:, perm], atol=1e-4)


@pytest.mark.parametrize("options", [{}, OPTIONS])
def test_sdpa_matches_reference_path(options):
    fused = small(**options)
    ref = G3T(12, 8, 16, num_heads=4, **split_options({**options, "fused_attn": False}))
    ref.load_state_dict(fused.state_dict())
    vggt, views = make_inputs(b=3, n=9, m=4)
    kw = dict(
        vggt_mask=random_mask((3, 9), seed=1),
        view_mask=torch.tensor([[True, True], [False, True], [False, False]]),
    )
    for mask_kw in ({}, kw):
        a, b = fused(vggt, views, **mask_kw), ref(vggt, views, **mask_kw)
        torch.testing.assert_close(a.tokens, b.tokens, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(a.gate, b.gate, atol=1e-6, rtol=1e-5)


def test_every_attention_gets_the_fused_switch():
    from geometry.layers.attention import MultiHeadAttention

    attns = [m for m in G3T(12, 8, 16, block=dict(fused_attn=False)).modules()]
    attns = [m for m in attns if isinstance(m, MultiHeadAttention)]
    assert len(attns) == 2 and not any(m.fused_attn for m in attns)


def test_gradients_reach_w_v_w_z_and_the_gate():
    model = small()
    vggt, views = make_inputs()
    model(vggt, views).tokens.square().mean().backward()
    params = {
        "W_v": model.alignment.embed.proj_vggt.weight,
        "W_z": model.alignment.embed.proj_latent.weight,
        "gate hidden": model.gate.mlp[0].weight,
        "gate last": model.gate.mlp[-1].weight,
        "refinement": model.refinement.block.attn.to_q.weight,
    }
    for name, p in params.items():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_safetensors_round_trip(tmp_path):
    """The options objects are saved in full and rebuilt (a 2x3 grid cannot be inferred)."""
    model = small(**OPTIONS, num_views=3, gate_hidden_dim=24, vggt_grid=(2, 3), latent_grid=[2, 2])
    assert model.config["embedding"] == EmbeddingOptions(True, True, (2, 3), (2, 2))
    vggt, views = make_inputs(n=6, m=4, v=3)
    model.save_pretrained(tmp_path / "g3t")
    names = {p.name for p in (tmp_path / "g3t").iterdir()}
    assert {"model.safetensors", "config.json"} <= names
    assert not any(name.endswith((".pt", ".pth", ".bin", ".pkl")) for name in names)
    loaded = G3T.from_pretrained(tmp_path / "g3t")
    assert loaded.config == model.config
    a, b = model(vggt, views), loaded(vggt, views)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.gate, b.gate)
    block = replace(model.config["block"], fused_attn=False)
    ref = G3T.from_pretrained(tmp_path / "g3t", block=block)
    assert not ref.refinement.block.attn.fused_attn and ref.config["block"].ffn
    torch.testing.assert_close(ref(vggt, views).tokens, a.tokens, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("options", [{}, OPTIONS])
def test_bf16_autocast(options):
    model = small(**options)
    vggt, views = make_inputs(n=4, m=9)
    view_mask = torch.tensor([[True, False], [True, True]])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(vggt, views, view_mask=view_mask)
    assert out.tokens.dtype == torch.bfloat16 and out.gate.dtype == torch.float32
    reference = model(vggt, views, view_mask=view_mask).tokens
    torch.testing.assert_close(out.tokens.float(), reference, atol=0.1, rtol=0.05)


def test_options_add_their_parameters():
    plain = {n for n, _ in G3T(12, 8, 16, num_heads=2).named_parameters()}
    full = G3T(12, 8, 16, num_heads=2, **split_options(OPTIONS))
    full = {n for n, _ in full.named_parameters()}
    added = full - plain
    assert any("norm" in n for n in added) and any("ffn" in n for n in added)
    assert any("source" in n for n in added)
    assert not any("norm" in n or "ffn" in n or "source" in n for n in plain)


def test_masked_view_is_as_if_absent():
    """With the right view masked, G3T is alignment over [phi ; z_l] and refinement of z'_l."""
    from g3t import CrossViewAlignment

    model = small(ffn=True)
    vggt, views = make_inputs(b=2, n=5, m=4)
    out = model(vggt, views, view_mask=torch.tensor([[True, False]] * 2))
    one = CrossViewAlignment(12, 8, 16, num_heads=4, num_views=1, block=dict(ffn=True))
    one.load_state_dict(model.alignment.state_dict())
    phi, z = one(vggt, views[:, :1])
    torch.testing.assert_close(out.tokens, model.refinement(phi, z[:, 0]), atol=1e-5, rtol=1e-5)


def test_padding_is_as_if_truncated():
    model = small(pre_norm=True)
    vggt, views = make_inputs(b=1, n=7, m=4)
    out = model(vggt, views, vggt_mask=torch.tensor([[True] * 5 + [False] * 2]))
    short = model(vggt[:, :5], views)
    torch.testing.assert_close(out.tokens[:, :5], short.tokens[:, :5], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.tokens[:, 7:], short.tokens[:, 5:], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.gate, short.gate, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("options", [{}, OPTIONS])
def test_nan_and_inf_under_masks_never_reach_output_or_gradients(options):
    from tests.g3t._helpers import assert_masked_values_unseen

    model = small(num_views=3, **options)
    vggt, views = make_inputs(b=3, n=4, m=4, v=3)
    vggt_mask = torch.tensor([[True, False, True, True], [True] * 4, [False, True, True, False]])
    view_mask = torch.tensor([[True, False, True], [False, False, False], [True, True, False]])
    assert_masked_values_unseen(model, vggt, views, vggt_mask, view_mask)


@pytest.mark.parametrize(
    ("which", "dtype"),
    [("vggt_tokens", torch.float64), ("vggt_tokens", torch.int64), ("view_latents", torch.float16)],
)
def test_dtype_mismatch_names_the_tensor_and_both_dtypes(which, dtype):
    model = small()
    vggt, views = make_inputs()
    inputs = {"vggt_tokens": vggt, "view_latents": views}
    inputs[which] = inputs[which].to(dtype)
    with pytest.raises(TypeError, match=dtype_error(which, dtype)):
        model(inputs["vggt_tokens"], inputs["view_latents"])
    with pytest.raises(TypeError, match=dtype_error(r"view_latents\[0\]", torch.float64)):
        model(vggt, [views[:, 0].double(), views[:, 1]])


def test_float64_model_takes_float64_and_autocast_takes_half_precision():
    model = small().double()
    vggt, views = make_inputs()
    out = model(vggt.double(), views.double())
    reference = small()(vggt, views).tokens
    torch.testing.assert_close(out.tokens.float(), reference, atol=1e-5, rtol=1e-5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert small()(vggt.half(), views).tokens.dtype == torch.bfloat16
        # autocast does not cast float64, so it is refused by name rather than deep inside
        with pytest.raises(TypeError, match=dtype_error("vggt_tokens", torch.float64)):
            small()(vggt.double(), views)
