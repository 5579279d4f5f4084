"""Small versions of the studies: they run end to end and write what they promise."""

import json

from examples.benchmarks import aml_head, manifold


def test_manifold_quick(tmp_path):
    report = manifold.main(["--quick", "--out", str(tmp_path), "--no-plot"])
    data = json.loads((tmp_path / "results.json").read_text())
    assert set(data["results"]) == {"2", "16"}
    for d in ("2", "16"):
        for pred in ("action", "velocity", "noise"):
            r = data["results"][d][pred]
            for m in ("off_manifold", "to_data", "coverage"):
                assert r[m]["mean"] >= 0
    # in D = 2 the data plane is the whole space: nothing can be off it
    assert all(
        data["results"]["2"][p]["off_manifold"]["mean"] < 1e-5
        for p in ("action", "velocity", "noise")
    )
    assert "| 16 | action |" in (tmp_path / "table.md").read_text()
    assert report["euler_steps"] == 4


def test_manifold_embedding_is_orthonormal():
    import torch

    p = manifold.embedding(64, 0)
    torch.testing.assert_close(p.T @ p, torch.eye(2), atol=1e-5, rtol=0)


def test_aml_head_benchmark_quick(tmp_path):
    rows = aml_head.main(["--quick", "--out", str(tmp_path)])
    assert rows[0]["preset"] == "small" and rows[0]["parameters"] > 0
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["rows"][0]["cached_ms_float32"] > 0
    assert (tmp_path / "aml_head.png").exists()
