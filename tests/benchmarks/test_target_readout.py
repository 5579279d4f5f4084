"""The target readout: its data loading, a quick run and its arguments (its error measure,
``examples.train.pretrain.localisation_errors``, is tested with the semantic prior's)."""

import numpy as np
import pytest
import torch

from examples.studies import target_readout as tr
from tests.benchmarks._schema import check_document

pytest.importorskip("metaworld")


def test_quick_run_and_its_frames(tmp_path):
    argv = ["--quick", "--out", str(tmp_path), "--stem", "patch", "conv"]
    results = check_document(tr.main(argv), tmp_path, "target_readout", argv)
    assert set(results["units"]) == {"s32_p16_seed0", "s32_p16_conv_seed0"}
    # the linear stem's unit keeps the config it had before the option existed
    stored = tr.read_json(tmp_path / "units" / "s32_p16_seed0.json")
    assert "stem" not in stored["config"]
    assert tr.read_json(tmp_path / "units" / "s32_p16_conv_seed0.json")["config"]["stem"] == "conv"
    # --report-only tabulates what is stored, computes nothing
    again = tr.main(["--report-only", "--out", str(tmp_path)])["results"]
    assert again["units"] == results["units"]
    assert "| 32 | 16 | conv |" in (tmp_path / "table.md").read_text()
    u = results["units"]["s32_p16_seed0"]
    p = u["result"]["per_task"]["reach"]
    assert p["train_layouts"] == 2 and p["unseen_layouts"] == 2
    assert p["unseen_first"]["goal_blind"] > 0
    frames = tr.load_frames(tmp_path / "data", ["reach"])
    # one first frame per episode, targets are the state's object and goal at the kept rows
    assert int(frames["first"].sum()) == 2
    assert frames["targets"].shape == (len(frames["images"]), 6)
    first = frames["targets"][frames["first"]]
    assert not torch.allclose(first[0, 3:], first[1, 3:])  # two layouts, two goals
    # the goal does not move within an episode
    ep0 = frames["episode"] == frames["episode"][0]
    np.testing.assert_allclose(
        frames["targets"][ep0][:, 3:], first[0, 3:].expand(int(ep0.sum()), 3)
    )


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="must be a multiple of 16 and divide"):
        tr.main(["--image-size", "96", "--patch-size", "10", "--out", str(tmp_path)])
    with pytest.raises(FileNotFoundError, match="no manifest"):
        tr.main(["--data", str(tmp_path), "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="power-of-2"):
        tr.main(
            ["--image-size", "96", "--patch-size", "12", "--stem", "conv", "--out", str(tmp_path)]
        )
    with pytest.raises(FileNotFoundError, match="no units"):
        tr.main(["--report-only", "--out", str(tmp_path / "empty")])
