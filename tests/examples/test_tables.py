"""The one table formatter: exact Markdown, empty cells, a row of the wrong width refused."""

import pytest

from examples.tables import markdown_table


def test_a_table_is_its_header_separator_and_rows():
    out = markdown_table(["task", "success"], [["reach", "50%"], ["**mean**", 0.5]])
    assert out == "| task | success |\n|---|---|\n| reach | 50% |\n| **mean** | 0.5 |"


def test_an_empty_cell_stays_empty_and_a_short_row_is_refused():
    assert markdown_table(["a", "b"], [["x", ""]]).splitlines()[-1] == "| x | |"
    with pytest.raises(ValueError, match="a table row has 1 cells, the header 2"):
        markdown_table(["a", "b"], [["x"]])


def test_the_formatter_needs_no_torch():
    import subprocess
    import sys

    code = "import sys, examples.tables; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
