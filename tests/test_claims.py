"""The README's headline figures agree with their results files (examples.studies.claims)."""

from pathlib import Path

import pytest

from examples.studies.claims import CLAIMS, check, readme_rows

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_every_registered_figure_and_verdict_is_the_one_its_file_holds():
    assert check(README) == []


def test_every_claims_table_row_is_found_once():
    rows = readme_rows(README)
    assert len(rows) >= 10
    for claim in CLAIMS:
        assert sum(first.startswith(claim.row) for first in rows) == 1, claim.row


@pytest.mark.parametrize(
    ("old", "new", "problem"),
    [
        ("semantic baseline 57.0%", "semantic baseline 57.5%", "does not show 57.0%"),
        ("89.8% [86.8, 92.2]", "89.8% [86.8, 92.9]", "does not show [86.8, 92.2]"),
        ("79.6% [59.6, 106.3] kept", "80.0% [59.6, 106.3] kept", "does not show 79.6%"),
        ("| not met (lighting below 80%", "| met (lighting below 80%", "verdict is 'not met'"),
        ("abs_rel 0.063 against", "abs_rel 0.061 against", "does not show abs_rel 0.063"),
        (
            "| ahead of the in-run priors as",
            "| behind the in-run priors as",
            "'ahead of the in-run",
        ),
    ],
)
def test_a_figure_or_verdict_typed_otherwise_than_its_file_fails(old, new, problem):
    assert old in README
    problems = check(README.replace(old, new, 1))
    assert any(problem in p for p in problems), problems
