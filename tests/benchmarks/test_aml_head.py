from aml import AMLHead
from examples.benchmarks import aml_head
from tests.benchmarks._schema import check_document


def test_quick_run(tmp_path):
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(aml_head.main(argv), tmp_path, "aml_head", argv)
    (row,) = results["rows"]
    head = AMLHead.from_preset("small", action_dim=7, horizon=16, context_dim=64, state_dim=8)
    assert row["preset"] == "small" and row["parameters"] == head.num_parameters()
    for key in ("cached_ms_float32", "uncached_ms_float32", "cached_ms_bfloat16"):
        assert row[key] > 0
    # the bf16 chunk follows the float32 one (same noise), within bf16's precision
    assert 0 <= row["bf16_max_abs_diff"] < 0.5
    assert "| small |" in (tmp_path / "table.md").read_text()
    sized = results["sizing"]
    assert sized["preset"] == "small" and sized["parameters"] == row["parameters"]
    modes = {"float32", "bf16_autocast", "bf16_weights"}
    cases = {(c["batch_size"], c["mode"]) for c in sized["predict"]}
    assert cases == {(b, m) for b in (1, 4) for m in modes}
    for c in sized["predict"]:
        # FLOPs grow with the batch; the rate is FLOPs over time against the measured peak
        assert c["flops"] > 0 and c["ms"] > 0 and c["bare_forward_ms"] > 0
        peak = sized["matmul_gflops"]["float32" if c["mode"] == "float32" else "bfloat16"]
        assert abs(c["pct_of_matmul"] - 100 * c["flops"] / c["ms"] / 1e6 / peak) < 1e-6
        assert c["loop_over_4_bare"] == c["ms"] / 4 / c["bare_forward_ms"]
        assert (
            c["max_abs_diff_vs_float32"] == 0
            if c["mode"] == "float32"
            else 0 < c["max_abs_diff_vs_float32"] < 0.5
        )
    by_batch = {c["batch_size"]: c["flops"] for c in sized["predict"] if c["mode"] == "float32"}
    assert by_batch[4] > 3 * by_batch[1]
    # the same maths in every mode: the same FLOPs
    assert all(c["flops"] == by_batch[c["batch_size"]] for c in sized["predict"])
    assert {c["mode"] for c in sized["train"]} == modes
    assert all(c["batch_size"] == 4 and c["flops"] > 0 for c in sized["train"])
