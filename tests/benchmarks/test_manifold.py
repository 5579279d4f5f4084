import torch

from examples.studies import manifold
from tests.benchmarks._schema import check_document

PREDICTIONS = ("action", "velocity", "noise")
METRICS = ("off_manifold", "to_data", "coverage")


def test_quick_run_and_resume(tmp_path, monkeypatch):
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(manifold.main(argv), tmp_path, "manifold", argv)
    by_dim = results["by_dim"]
    assert set(by_dim) == {"2", "16"} and results["euler_steps"] == 4
    for d in ("2", "16"):
        for pred in PREDICTIONS:
            for m in METRICS:
                assert by_dim[d][pred][m]["mean"] >= 0
    # in D = 2 the data plane is the whole space: nothing can be off it
    assert all(by_dim["2"][p]["off_manifold"]["mean"] < 1e-5 for p in PREDICTIONS)
    # at D = 16 a-prediction stays near the plane; eps-prediction is orders of magnitude off
    off = {p: by_dim["16"][p]["off_manifold"]["mean"] for p in PREDICTIONS}
    assert off["action"] < 0.1 * off["noise"] and off["action"] < off["velocity"]
    assert "| 16 | action |" in (tmp_path / "table.md").read_text()
    assert "| 16 | action |" in (tmp_path / "table_reference.md").read_text()

    # a killed run: one configuration missing; only it is recomputed, to the same numbers
    (tmp_path / "units" / "D16_velocity_seed0.json").unlink()
    calls = []
    real = manifold.run_one

    def counted(*args, **kwargs):
        calls.append(args[:3])
        return real(*args, **kwargs)

    monkeypatch.setattr(manifold, "run_one", counted)
    again = manifold.main(argv)["results"]["by_dim"]
    assert calls == [(16, "velocity", 0)]
    for d in ("2", "16"):
        for pred in PREDICTIONS:
            for m in (*METRICS, "off_manifold@50"):
                assert again[d][pred][m] == by_dim[d][pred][m]


def test_embedding_is_orthonormal():
    p = manifold.embedding(64, 0)
    torch.testing.assert_close(p.T @ p, torch.eye(2), atol=1e-5, rtol=0)
