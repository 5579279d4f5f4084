"""The head-speed benchmark: its reference head works, its sizes match, its figures add up."""

import json

import pytest
import torch

from examples.benchmarks import head_speed
from examples.benchmarks.reference_head import ReferenceHead
from examples.harness import CPU_FLAGS
from tests.benchmarks._schema import check_document

PROBLEM = head_speed.QUICK_PROBLEM


def _reference(**kw):
    torch.manual_seed(0)
    p = PROBLEM
    return ReferenceHead(
        p["action_dim"], p["horizon"], p["context_dim"], state_dim=p["state_dim"],
        **(head_speed.QUICK_REFERENCE | kw),
    )  # fmt: skip


def _batch(b=4, seed=0):
    return head_speed._inputs(PROBLEM, b, seed)


@pytest.mark.parametrize("steps", [1, 4])
def test_reference_sampler_is_euler_over_the_grid(steps, monkeypatch):
    # a network whose velocity is constant moves the noise by exactly that velocity
    head, x = _reference(), _batch()
    seen = []

    def constant(x_t, t, context, state, mask=None):
        seen.append(t.clone())
        return torch.full_like(x_t, 0.5)

    monkeypatch.setattr(head, "velocity", constant)
    out = head.predict_action(x["context"], state=x["state"], noise=x["noise"], num_steps=steps)
    torch.testing.assert_close(out, x["noise"] + 0.5)
    assert [float(t[0]) for t in seen] == [k / steps for k in range(steps)]


def test_reference_head_learns_a_context_to_action_map():
    head, x = _reference(), _batch(8)
    opt = torch.optim.Adam(head.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(150):
        loss = head(x["context"], x["actions"], state=x["state"], generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    # the velocity loss of a fresh net is about 2 (|A - eps|^2 per entry); it must fall well
    assert sum(losses[-10:]) / 10 < 0.5 * sum(losses[:10]) / 10
    # and its samples land nearer the data than noise does
    head.eval()
    out = head.predict_action(x["context"], state=x["state"], noise=x["noise"], num_steps=8)
    assert (out - x["actions"]).square().mean() < 0.5 * (x["noise"] - x["actions"]).square().mean()


def test_reference_recomputes_the_context_every_step_and_honours_its_mask():
    head, x = _reference(), _batch(2)
    with torch.no_grad():
        for p in head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    mask = torch.ones(2, PROBLEM["context_len"], dtype=torch.bool)
    mask[:, -3:] = False
    ctx2 = x["context"].clone()
    ctx2[:, -3:] = 100.0  # masked: must not matter
    a = head.predict_action(x["context"], state=x["state"], noise=x["noise"], context_mask=mask)
    b = head.predict_action(ctx2, state=x["state"], noise=x["noise"], context_mask=mask)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, head.predict_action(ctx2, state=x["state"], noise=x["noise"]))


def test_equal_width_is_the_closest_parameter_count():
    ref = _reference()
    heads = head_speed.QUICK_REFERENCE["num_heads"]
    width = head_speed.equal_width(ref.num_parameters(), depth=2, num_heads=heads, **PROBLEM)
    counts = {}
    for w in (width - heads, width, width + heads):
        with torch.device("meta"):
            counts[w] = head_speed._aml(w, depth=2, num_heads=heads, **PROBLEM).num_parameters()
    gaps = {w: abs(n - ref.num_parameters()) for w, n in counts.items()}
    assert gaps[width] == min(gaps.values())


def test_quick_run(tmp_path):
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(head_speed.main(argv), tmp_path, "head_speed", argv)
    calls = [(r["call"], r["batch_size"]) for r in results["rows"]]
    assert calls == [("predict_action", 1), ("predict_action", 4), ("train_step", 4)]
    for r in results["rows"]:
        assert r["speedup"] == r["reference_ms"] / r["aml_ms"]
        assert r["reference_flops"] > 0 and r["aml_flops"] > 0
    # the two heads are of equal size, within one width step
    sizes = results["heads"]
    assert abs(sizes["aml"]["parameters"] / sizes["reference"]["parameters"] - 1) < 0.1
    s = results["split"]
    staged = s["context_ms"] + s["modulation_ms"] + sum(s["step_ms"]) + s["overhead_ms"]
    assert len(s["step_ms"]) == 4 and abs(staged - s["predict_ms"]) < 1e-9
    assert s["loop_over_bare"] == s["predict_ms"] / (4 * s["bare_forward_ms"])
    g = results["goal"]
    assert g["met"] == (all(g["speedups_met"].values()) and g["loop_met"])
    assert set(g["speedups"]) == {"predict_action_b1", "predict_action_b4", "train_step_b4"}
    # the linear layer's rate at the token counts of one sample of each head and the context
    h, f, n = (
        PROBLEM["horizon"],
        head_speed.QUICK_REFERENCE["num_future_tokens"],
        PROBLEM["context_len"],
    )
    width = sizes["aml"]["config"]["hidden_dim"]
    assert [r["rows"] for r in results["gemm"]] == [1, h + 1, h + 1 + f, n]
    for r in results["gemm"]:
        assert abs(r["gflops"] - 8 * r["rows"] * width**2 / r["ms"] / 1e6) < 1e-9
    flags = json.loads((tmp_path / "results.json").read_text())["environment"]["cpu_flags"]
    assert set(flags) <= set(CPU_FLAGS)


def test_interleaved_reference_attends_to_the_context_in_every_second_block_only():
    head = _reference(interleave=True, depth=4)
    assert [b.cross for b in head.blocks] == [True, False, True, False]
    x = _batch(2)
    with torch.no_grad():
        for p in head.parameters():
            p.add_(0.05 * torch.randn_like(p))
        # a cross block's keys come from the context's channels, a self block's from the tokens'
        assert head.blocks[1].attn.to_k.in_features == head.hidden_dim
        assert head.blocks[0].attn.to_k.in_features == PROBLEM["context_dim"]
    out = head.predict_action(x["context"], state=x["state"], noise=x["noise"])
    assert out.shape == x["noise"].shape and torch.isfinite(out).all()
