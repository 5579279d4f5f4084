import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from g3t import AdaptiveViewGate, mix_views, sigmoid_gate, softmax_gate

masks2 = st.lists(st.tuples(st.booleans(), st.booleans()), min_size=1, max_size=4)


@given(
    logits=st.lists(st.floats(-60, 60, allow_nan=False, width=32), min_size=1, max_size=12),
    rows=masks2,
)
def test_softmax_with_a_zero_logit_equals_sigmoid(logits, rows):
    b, m = len(rows), len(logits)
    s = torch.tensor(logits).expand(b, m)[..., None]  # [B, M, 1]
    padded = torch.cat([s, torch.zeros_like(s)], dim=-1)  # [s, 0]
    torch.testing.assert_close(softmax_gate(padded), sigmoid_gate(s), atol=1e-7, rtol=1e-6)
    mask = torch.tensor(rows)
    torch.testing.assert_close(
        softmax_gate(padded, mask), sigmoid_gate(s, mask), atol=1e-7, rtol=1e-6
    )


def test_sigmoid_module_equals_softmax_module_with_a_zero_logit():
    """The V=2 softmax gate whose second logit is pinned at 0 is the paper's sigmoid gate."""
    torch.manual_seed(0)
    sig = AdaptiveViewGate(16, form="sigmoid")
    soft = AdaptiveViewGate(16, form="softmax")
    soft.mlp[0].load_state_dict(sig.mlp[0].state_dict())
    with torch.no_grad():
        soft.mlp[-1].weight.copy_(torch.cat([sig.mlp[-1].weight, torch.zeros(1, 16)]))
        soft.mlp[-1].bias.copy_(torch.cat([sig.mlp[-1].bias, torch.zeros(1)]))
    z = torch.randn(3, 2, 5, 16)
    mask = torch.tensor([[True, True], [True, False], [False, False]])
    for view_mask in (None, mask):
        (fa, ga), (fb, gb) = sig(z, view_mask=view_mask), soft(z, view_mask=view_mask)
        torch.testing.assert_close(ga, gb, atol=1e-7, rtol=1e-6)
        torch.testing.assert_close(fa, fb, atol=1e-6, rtol=1e-6)


def test_sigmoid_gate_is_the_paper_formula():
    """G = sigmoid(MLP([z'_l ; z'_r])), z_fused = G z'_l + (1 - G) z'_r."""
    torch.manual_seed(0)
    gate = AdaptiveViewGate(16)
    assert gate.form == "sigmoid" and gate.mlp[-1].out_features == 1
    z = torch.randn(2, 2, 5, 16)
    fused, weights = gate(z)
    g = torch.sigmoid(gate.mlp(torch.cat([z[:, 0], z[:, 1]], dim=-1)))  # [B, M, 1]
    torch.testing.assert_close(weights, torch.cat([g, 1 - g], dim=-1))
    torch.testing.assert_close(fused, g * z[:, 0] + (1 - g) * z[:, 1])


@pytest.mark.parametrize("form", ["sigmoid", "softmax"])
def test_forced_gate_picks_one_view_exactly(form):
    torch.manual_seed(0)
    gate = AdaptiveViewGate(16, form=form)
    z = torch.randn(2, 2, 7, 16)
    for bias, view in ((50.0, 0), (-50.0, 1)):
        with torch.no_grad():
            if form == "sigmoid":
                gate.mlp[-1].bias.fill_(bias)
            else:
                gate.mlp[-1].bias.copy_(torch.tensor([bias, -bias]))
        fused, weights = gate(z)
        assert torch.equal(fused, z[:, view]), (form, bias)
        assert (weights[..., view] == 1).all()


def test_forced_softmax_gate_picks_any_of_v_views():
    torch.manual_seed(0)
    gate = AdaptiveViewGate(8, num_views=4)
    assert gate.form == "softmax"
    z = torch.randn(2, 4, 5, 8)
    for view in range(4):
        with torch.no_grad():
            gate.mlp[-1].bias.fill_(-50.0)
            gate.mlp[-1].bias[view] = 50.0
        fused, _ = gate(z)
        assert torch.equal(fused, z[:, view])


def test_gate_varies_per_token():
    torch.manual_seed(0)
    gate = AdaptiveViewGate(16)
    _, weights = gate(torch.randn(2, 2, 32, 16))
    assert weights.shape == (2, 32, 2)
    assert weights[..., 0].std(dim=1).min() > 1e-3
    assert torch.allclose(weights.sum(-1), torch.ones(2, 32))


@given(
    v=st.integers(1, 4),
    rows=st.lists(st.lists(st.booleans(), min_size=4, max_size=4), min_size=1, max_size=4),
)
def test_masked_views_get_zero_weight_and_no_influence(v, rows):
    torch.manual_seed(0)
    mask = torch.tensor(rows)[:, :v]
    b = mask.shape[0]
    gate = AdaptiveViewGate(8, num_views=v)
    z = torch.randn(b, v, 5, 8)
    fused, weights = gate(z, view_mask=mask)
    assert (weights.permute(0, 2, 1)[~mask] == 0).all()
    sums = weights.sum(-1)  # [B, M]: 1 with any valid view, 0 without
    torch.testing.assert_close(sums, mask.any(-1, keepdim=True).float().expand_as(sums))
    z2 = torch.where(mask[:, :, None, None], z, torch.randn_like(z) * 1e3)
    fused2, weights2 = gate(z2, view_mask=mask)
    assert torch.equal(fused, fused2) and torch.equal(weights, weights2)
    assert (fused[~mask.any(-1)] == 0).all()


@pytest.mark.parametrize("form", ["sigmoid", "softmax"])
def test_all_views_masked_has_no_nan_in_value_or_gradient(form):
    torch.manual_seed(0)
    gate = AdaptiveViewGate(8, form=form)
    z = torch.randn(2, 2, 3, 8, requires_grad=True)
    mask = torch.tensor([[False, False], [True, False]])
    fused, weights = gate(z, view_mask=mask)
    assert (weights[0] == 0).all() and (fused[0] == 0).all()
    fused.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in gate.parameters())
    assert torch.isfinite(z.grad).all()


def test_mix_views_shapes_are_checked():
    with pytest.raises(ValueError, match=r"views must be \[B, V, M, \*\] with B=2, M=3, V=2"):
        mix_views(torch.rand(2, 3, 2), torch.rand(2, 3, 3, 4))


def test_bad_forms_raise_at_construction():
    with pytest.raises(ValueError, match="sigmoid gate mixes exactly two views"):
        AdaptiveViewGate(8, num_views=3, form="sigmoid")
    with pytest.raises(ValueError, match="form must be one of"):
        AdaptiveViewGate(8, form="tanh")


def test_wrong_shapes_name_the_tensor():
    gate = AdaptiveViewGate(8)
    with pytest.raises(ValueError, match=r"aligned_views must be \[B, 2, M, 8\]"):
        gate(torch.randn(2, 3, 4, 8))
    with pytest.raises(ValueError, match=r"view_mask must be \[B, 2\]"):
        gate(torch.randn(2, 2, 4, 8), view_mask=torch.ones(3, 2, dtype=torch.bool))
