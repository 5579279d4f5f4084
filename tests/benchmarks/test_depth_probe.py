import pytest

from examples.policies.multiview.encoders import DepthViT, ImageAutoencoder
from examples.studies import depth_probe
from tests.benchmarks._schema import check_document

METRICS = ("abs_rel", "rmse", "delta1", "silog")


def test_quick_run_and_resume(tmp_path, monkeypatch):
    """The depth study runs end to end in its smoke setting, then resumes from its units."""
    pytest.importorskip("trimesh")
    argv = ["--quick", "--out", str(tmp_path)]
    doc = depth_probe.main(argv)
    results = check_document(doc, tmp_path, "depth_probe", argv)
    by_probe = results["by_probe"]
    assert set(by_probe) == {"mono", "g3t", "g3t_no_views"} and results["alignment"] == "none"
    assert (
        by_probe["g3t"]["trainable_parameters"] == by_probe["g3t_no_views"]["trainable_parameters"]
    )
    assert by_probe["g3t"]["trainable_parameters"] > by_probe["mono"]["trainable_parameters"]
    for probe in by_probe:
        for metric in METRICS:
            entry = by_probe[probe][metric]
            assert len(entry["runs"]) == doc["config"]["seeds"]
            assert entry["mean"] == pytest.approx(sum(entry["runs"]) / len(entry["runs"]))
    for m, clear in results["g3t_beats_mono_beyond_seed_std"].items():
        assert results["g3t_beats_mono"][m] or not clear
    table = (tmp_path / "table.md").read_text()
    assert "| abs_rel" in table and "G3T" in table
    # the encoders are the policy's stand-ins, stored as checkpoints
    enc = DepthViT.from_pretrained(tmp_path / "encoders" / "depth_vit")
    assert [enc.grid, enc.grid] == results["encoder_grid"] and enc.dim == doc["config"]["dim"]
    assert (
        ImageAutoencoder.from_pretrained(tmp_path / "encoders" / "autoencoder").latent_channels
        == 16
    )

    # a killed run: one probe run missing; the encoders load, only that probe trains again
    (tmp_path / "units" / "g3t_seed1.json").unlink()
    calls = []
    real = depth_probe.train_probe

    def counted(kind, seed, *args, **kwargs):
        calls.append((kind, seed))
        return real(kind, seed, *args, **kwargs)

    def never(*args, **kwargs):
        raise AssertionError("the frozen encoders were trained again")

    monkeypatch.setattr(depth_probe, "train_probe", counted)
    monkeypatch.setattr(depth_probe, "train_encoder", never)
    monkeypatch.setattr(depth_probe, "train_autoencoder", never)
    again = depth_probe.main(argv)["results"]["by_probe"]
    assert calls == [("g3t", 1)]
    for probe in by_probe:
        for metric in METRICS:
            assert again[probe][metric]["runs"] == pytest.approx(by_probe[probe][metric]["runs"])
