"""The action-dimension study: its expert, its chunks and its CI version."""

import pytest
import torch
from einops import rearrange

pytest.importorskip("pytorch_kinematics")

from examples.studies import kinematics_dims as kd
from tests.benchmarks._schema import check_document


@pytest.fixture(scope="module")
def kin():
    return kd._kinematics()


def test_the_expert_reaches_its_targets_around_the_obstacle_on_both_sides(kin):
    data = kd.expert_episodes(kin, 24, 2, 30, seed=3)
    assert data["q"].shape == (24, 31, 14) and data["target"].shape == (24, 2, 3)
    per_arm = rearrange(data["q"], "n t (a j) -> (n a) t j", a=2)
    ee = kin.fk(per_arm)[..., :3, 3]
    target = rearrange(data["target"], "n a c -> (n a) c")
    assert (ee[:, -1] - target).norm(dim=-1).max() < 5e-3  # IK within 5 mm
    assert kd.rollout_expert(kin, data)["near_obstacle"] == 0.0  # the expert goes around
    assert set(data["side"].unique().tolist()) == {-1.0, 1.0}  # both modes occur
    assert (kin.limit_violation(per_arm) == 0).all()
    # the same seed draws the same episodes
    again = kd.expert_episodes(kin, 24, 2, 30, seed=3)
    torch.testing.assert_close(again["q"], data["q"], rtol=0, atol=0)


def test_chunks_hold_the_next_positions_and_pad_past_the_end():
    q = torch.arange(2 * 5 * 1, dtype=torch.float32).reshape(2, 5, 1)
    states, actions, pad = kd._chunks(q, 3)
    assert states.shape == (8, 1) and actions.shape == (8, 3, 1)
    # episode 0, step 2: state q[2], actions q[3], q[4], q[4] (the last one padded)
    assert states[2].item() == 2 and actions[2, :, 0].tolist() == [3, 4, 4]
    assert pad[2].tolist() == [False, False, True]
    assert not pad[0].any()


def test_normalisation_maps_the_limits_to_minus_one_and_one(kin):
    norm, unnorm = kd._normalizer(kin, 2)
    lo, hi = kin.lower.float().repeat(2), kin.upper.float().repeat(2)
    torch.testing.assert_close(norm(lo), -torch.ones(14))
    torch.testing.assert_close(norm(hi), torch.ones(14))
    x = torch.randn(5, 14)
    torch.testing.assert_close(norm(unnorm(x)), x)


def test_quick_run(tmp_path):
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(kd.main(argv), tmp_path, "kinematics_dims", argv)
    runs = results["runs"]
    assert {(r["arms"], r["prediction"]) for r in runs} == {
        (a, p) for a in (1, 2) for p in ("action", "velocity")
    }
    for r in runs:
        assert r["n"] == 4 and 0 <= r["success"] <= 1 and r["final_error_median"] > 0
