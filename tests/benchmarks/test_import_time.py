import pytest

from examples.benchmarks import import_time
from tests.benchmarks._schema import check_document


def test_quick_run(tmp_path):
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(import_time.main(argv), tmp_path, "import_time", argv)
    torch_row, aml_row = results["rows"]
    assert torch_row["import"] == "torch" and aml_row["import"] == "aml"
    assert torch_row["seconds"] > 0 and torch_row["modules"] > 100
    assert aml_row["on_top_of"] == "torch" and aml_row["seconds"] > 0 and aml_row["modules"] >= 1
    # one interpreter (one run): the totals add up
    assert aml_row["modules_total"] == torch_row["modules_total"] + aml_row["modules"]
    assert "| `import aml` after torch |" in (tmp_path / "table.md").read_text()


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="runs must be >= 1; got 0"):
        import_time.run(0)
    with pytest.raises(ValueError, match="package must be a top-level module name"):
        import_time.measure("os; import sys")
