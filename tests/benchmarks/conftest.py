"""The quick studies' demonstrations, collected once per test process.

The ablation ladder, its grid and the robustness study all collect the same tiny Meta-World
data set in ``--quick`` mode (two tasks, two demonstrations each, one held-out demonstration).
``quick_work`` gives a test a work folder that already holds it, so the study's own collection
stage finds every episode finished and resumes past it, as a rerun of the real study would.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def _quick_demonstrations(tmp_path_factory) -> Path:
    pytest.importorskip("metaworld")
    from examples.studies import ablation

    out = tmp_path_factory.mktemp("quick_demonstrations")
    args = ablation.build_parser().parse_args(["--quick", "--out", str(out)])
    ablation._quick(args)
    ablation.collect_data(args)
    return Path(args.work)


@pytest.fixture
def quick_work(_quick_demonstrations) -> Callable[[Path], Path]:
    """``quick_work(folder)`` copies the quick demonstrations (``data``, ``heldout``) into
    ``folder`` and returns it."""

    def fill(folder: Path) -> Path:
        for name in ("data", "heldout"):
            shutil.copytree(_quick_demonstrations / name, Path(folder) / name)
        return Path(folder)

    return fill
