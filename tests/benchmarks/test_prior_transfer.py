"""Frozen priors on held-out frames: exact cases of the metrics, and the CI version."""

import math

import pytest

from examples.policies.multiview.synthesizer import encode_side_views
from examples.studies import prior_transfer as pt
from tests.benchmarks._schema import check_document


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    pytest.importorskip("metaworld")
    from examples.envs.metaworld.collect import collect
    from examples.envs.metaworld.env import MetaWorldCameras
    from examples.studies.policy_depth_probe import load_frames

    root = tmp_path_factory.mktemp("pt")
    rig = MetaWorldCameras(image_size=64)
    collect(["drawer-close"], 1, root, rig=rig, frame_stride=16, progress=False)
    return load_frames(root, 64, 8)


def _policy():
    from tests.examples._tiny import tiny_policy

    return tiny_policy(image_size=64).eval()


def test_a_synthesiser_that_outputs_the_rendered_latents_reaches_the_reconstruction(frames):
    policy = _policy()
    sides = lambda main: [frames["left"][: len(main)], frames["right"][: len(main)]]
    policy.synthesizer.forward = lambda main: encode_side_views(policy.view_encoder, sides(main))
    q = pt.prior_quality(policy, frames, batch=len(frames["main"]))
    assert q["latent_r2"] == pytest.approx(1.0)
    assert q["synth_psnr"] == pytest.approx(q["recon_psnr"], rel=1e-6)


def test_a_depth_head_that_outputs_the_truth_scores_perfectly(frames):
    policy = _policy()
    truth = iter(frames["depth"].split(len(frames["depth"])))
    policy.geometry_encoder.forward = lambda main: next(truth)
    q = pt.prior_quality(policy, frames, batch=len(frames["main"]))
    assert q["depth"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert q["depth"]["delta1"] == 1.0
    assert 0 < q["depth_blind"]["abs_rel"] and q["depth_blind"]["delta1"] <= 1.0


def test_psnr_of_images_in_minus_one_to_one():
    assert pt.psnr(4.0) == 0.0 and pt.psnr(0.04) == pytest.approx(20.0)
    assert pt.psnr(0.0) == math.inf


def test_the_quick_study_writes_its_document(tmp_path):
    pytest.importorskip("metaworld")
    argv = ["--quick", "--out", str(tmp_path)]
    doc = pt.main(argv)
    check_document(doc, tmp_path, "prior_transfer", argv)
    rows = doc["results"]["priors"]
    assert set(rows) == {"random0", "random1"}
    assert rows["random0"]["depth"] != rows["random1"]["depth"]  # each prior is its own
    assert all(r["frames"] == rows["random0"]["frames"] > 0 for r in rows.values())
