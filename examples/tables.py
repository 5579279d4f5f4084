"""The one table formatter of the example's commands (studies, benchmarks, evaluations).

It imports nothing beyond the standard library, so the LIBERO environment (no torch) can use it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

__all__ = ["markdown_table"]


def markdown_table(header: Sequence[Any], rows: Iterable[Sequence[Any]]) -> str:
    """The one table formatter of the studies and benchmarks: a Markdown table of ``header``
    and ``rows`` (each cell ``str()``-ed; an empty cell stays empty), without a final newline."""

    def line(cells: Sequence[Any]) -> str:
        return "|" + "|".join(f" {c} " if str(c) != "" else " " for c in cells) + "|"

    rows = [list(r) for r in rows]
    for r in rows:
        if len(r) != len(header):
            raise ValueError(f"a table row has {len(r)} cells, the header {len(header)}: {r}")
    return "\n".join([line(header), "|" + "---|" * len(header), *map(line, rows)])
