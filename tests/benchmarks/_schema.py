"""The results-file schema every benchmark shares (examples.harness)."""

import json
from pathlib import Path

import torch

from examples.harness import module_of

PNG = b"\x89PNG\r\n\x1a\n"


def check_document(doc: dict, out: Path, name: str, argv: list[str]) -> dict:
    """``doc`` (what ``main`` returned) is ``<out>/results.json`` and has the shared shape."""
    saved = json.loads((out / "results.json").read_text())
    assert saved == doc
    assert set(saved) == {"command", "config", "environment", "results", "seconds"}
    assert saved["command"] == ["python", "-m", module_of(name), *argv]
    assert saved["config"]["out"] == str(out) and saved["config"]["quick"] is True
    assert {"out", "quick", "threads"} <= set(saved["config"])  # the shared flags
    env = saved["environment"]
    assert env["torch"] == torch.__version__ and env["threads"] >= 1
    assert env["matmul_gflops"]["float32"] > 0 and env["matmul_gflops"]["bfloat16"] > 0
    if "device" in saved["config"]:
        assert env["device"] == saved["config"]["device"]
    assert saved["seconds"] > 0
    assert (out / "table.md").read_text().startswith("|")
    assert (out / "plot.png").read_bytes()[:8] == PNG
    return saved["results"]
