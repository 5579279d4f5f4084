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
