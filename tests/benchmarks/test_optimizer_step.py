"""The AdamW implementations benchmark: its CI version, and that the implementations agree."""

from examples.benchmarks import optimizer_step
from tests.benchmarks._schema import check_document


def test_quick_run(tmp_path):
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(optimizer_step.main(argv), tmp_path, "optimizer_step", argv)
    rows = {r["implementation"]: r for r in results["rows"]}
    assert set(rows) == set(optimizer_step.IMPLEMENTATIONS)
    assert rows["for-loop"]["speedup"] == 1.0 and rows["for-loop"]["max_param_diff"] == 0.0
    # the same update: float32 rounding apart (3 steps of lr 3e-4)
    assert rows["foreach"]["max_param_diff"] < 1e-6 and rows["fused"]["max_param_diff"] < 1e-6
    assert results["trainer_uses"] == {"fused": True, "foreach": False}
    assert results["tensors"] > 10 and results["parameters"] > 1000
