"""The policy-frozen depth probe: its CI version on a tiny policy and a tiny collection."""

import pytest
import torch

from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.studies import policy_depth_probe as pdp
from geometry.io.digest import weights_fingerprint
from tests.benchmarks._schema import check_document


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    pytest.importorskip("metaworld")
    from examples.envs.metaworld.collect import collect
    from examples.envs.metaworld.env import MetaWorldCameras
    from tests.examples._tiny import tiny_policy

    root = tmp_path_factory.mktemp("pdp")
    rig = MetaWorldCameras(image_size=32)
    collect(["drawer-close"], 1, root / "data", rig=rig, frame_stride=8, progress=False)
    collect(
        ["drawer-close"],
        1,
        root / "test",
        rig=rig,
        frame_stride=8,
        progress=False,
        layout_seed_offset=50_000,
    )
    policy = tiny_policy()
    with torch.no_grad():  # a G3T whose views matter: away from the zero-initialised layers
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.save_pretrained(root / "policy")
    return root, policy


def test_masked_views_leave_the_tokens_that_views_would_move(inputs):
    root, policy = inputs
    frames = pdp.load_frames(root / "test", policy.cfg.image_size, 8)
    f = pdp.features(policy.eval(), frames)
    tok, d = f["tokens"], f["diagnostics"]
    assert set(tok) == set(pdp.PROBES)
    assert not torch.allclose(tok["g3t"], tok["g3t_no_views"])
    assert d["views_move_vggt_tokens"] > 0 and d["synth_latent_mse"] >= 0
    # with every view masked G3T's output does not depend on the latents
    again = policy.g3t(
        tok["mono"],
        torch.randn_like(policy.synthesizer(frames["main"])),
        view_mask=torch.zeros(len(tok["mono"]), 2, dtype=torch.bool),
    )
    torch.testing.assert_close(again.tokens[:, : tok["mono"].shape[1]], tok["g3t_no_views"])


def test_quick_run(inputs, tmp_path):
    root, policy = inputs
    mine = tmp_path / "policy"
    policy.save_pretrained(mine)
    argv = ["--quick", "--out", str(tmp_path / "out"), "--policy", str(mine)]
    argv += ["--data", str(root / "data"), "--test-data", str(root / "test")]
    results = check_document(pdp.main(argv), tmp_path / "out", "policy_depth_probe", argv)
    assert set(results["probes"]) == set(pdp.PROBES)
    assert all(r["abs_rel"]["mean"] > 0 for r in results["probes"].values())
    assert results["policy_weights"] == weights_fingerprint({"policy": policy})
    # the units are keyed by the weights: a policy retrained into the same folder is new
    unit = tmp_path / "out" / "units" / "mono_seed0.json"
    stamp = unit.stat().st_mtime_ns
    pdp.main(argv)
    assert unit.stat().st_mtime_ns == stamp  # same weights: reused
    changed = MultiViewVLAPolicy.from_pretrained(mine)
    with torch.no_grad():
        next(changed.geometry_encoder.parameters()).add_(0.01)
    changed.save_pretrained(mine)
    again = pdp.main(argv)
    assert again["results"]["policy_weights"] != results["policy_weights"]
    assert unit.stat().st_mtime_ns != stamp  # recomputed


def test_diagnostics_only(inputs, tmp_path):
    root, policy = inputs
    argv = ["--quick", "--diagnostics-only", "--out", str(tmp_path), "--policy"]
    argv += [str(root / "policy"), "--test-data", str(root / "test")]
    doc = pdp.main(argv)
    d = doc["results"]["diagnostics"]
    want = pdp.features(policy.eval(), pdp.load_frames(root / "test", policy.cfg.image_size, 16))
    assert d == pytest.approx(want["diagnostics"])
    assert not (tmp_path / "units").exists()  # no probe trained
    assert "gate mean" in (tmp_path / "table.md").read_text()


def test_a_missing_policy_is_named():
    with pytest.raises(FileNotFoundError, match="--policy"):
        pdp.main(["--quick", "--policy", "/nonexistent"])
