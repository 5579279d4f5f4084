"""The first-look measurement: exact cases of its measures, and that its first action is the
one a rollout takes."""

import numpy as np
import pytest
import torch

from examples.studies import first_look as fl
from tests.benchmarks._schema import check_document

pytest.importorskip("metaworld")


def test_action_r2_exact_cases():
    rng = np.random.default_rng(0)
    expert = rng.normal(size=(7, 3))
    assert fl.action_r2(expert, expert) == pytest.approx(1.0)
    # one action for every layout: the expert's mean scores 0, any other constant below 0
    mean = np.broadcast_to(expert.mean(0), expert.shape)
    assert fl.action_r2(mean, expert) == pytest.approx(0.0, abs=1e-12)
    assert fl.action_r2(mean + 0.1, expert) < 0
    # half-way to the expert from its mean: 1 - 1/4
    assert fl.action_r2((mean + expert) / 2, expert) == pytest.approx(0.75)
    assert np.isnan(fl.action_r2(expert, np.ones((7, 3))))  # nothing to explain


def test_summarise_probe_errors_against_the_blind_guess():
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(5, 6))
    looks = {
        "seeds": list(range(5)),
        "policy": rng.normal(size=(5, 3)),
        "expert": rng.normal(size=(5, 3)),
        "truth": truth,
    }
    exact = fl.summarise({**looks, "probe": truth.copy()})
    assert exact["goal_error"] == 0.0 and exact["object_error"] == 0.0
    blind = fl.summarise({**looks, "probe": np.broadcast_to(truth.mean(0), truth.shape)})
    assert blind["goal_error"] == pytest.approx(blind["goal_blind"])
    assert blind["object_error"] == pytest.approx(blind["object_blind"])
    expected = np.linalg.norm(truth[:, 3:] - truth[:, 3:].mean(0), axis=-1).mean()
    assert blind["goal_blind"] == pytest.approx(expected)
    # the same action everywhere has no spread
    const = fl.summarise({**looks, "policy": np.zeros((5, 3))})
    assert const["action_spread"] == 0.0


def test_the_first_action_is_the_rollouts(tmp_path):
    from examples.datasets.chunks import Normalizer
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.envs.metaworld.env import MetaWorldCameras, make_env
    from examples.eval.metaworld import rollout
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    policy = MultiViewVLAPolicy.from_pretrained(fl.quick_policy(tmp_path)).eval()
    looks = fl.first_looks(policy, "reach", [3, 4])
    cfg = policy.cfg
    rig = MetaWorldCameras.from_dict(cfg.rig)
    for k, seed in enumerate([3, 4]):
        taken = []
        with make_env("reach", rig=rig) as env:
            step = env.step
            env.step = lambda a, step=step, taken=taken: taken.append(np.array(a)) or step(a)
            rollout(
                policy,
                "reach",
                seed,
                rig=rig,
                normalizer=Normalizer(cfg.stats, clip=False),
                tokenizer=InstructionTokenizer.from_config(cfg.tokenizer),
                env=env,
                max_steps=1,
            )
        np.testing.assert_allclose(looks["policy"][k], taken[0][:3], atol=1e-6)
    assert looks["truth"].shape == (2, 6) and looks["probe"].shape == (2, 6)
    assert not np.allclose(looks["truth"][0], looks["truth"][1])  # two layouts


def test_quick_run(tmp_path):
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(fl.main(argv), tmp_path, "first_look", argv)
    r = results["policies"]["random"]["reach"]
    assert set(r) == {"train", "unseen"} and r["train"]["layouts"] == 2
    assert r["train"]["goal_blind"] > 0 and np.isfinite(r["unseen"]["action_r2"])


def test_bad_policy_arguments(tmp_path):
    with pytest.raises(ValueError, match="NAME=DIR"):
        fl.main(["--policy", "nodir", "--out", str(tmp_path)])
    with pytest.raises(FileNotFoundError, match=r"no config\.json"):
        fl.main(["--policy", f"x={tmp_path}", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="--layouts must be >= 2"):
        fl.main(["--policy", f"x={tmp_path}", "--layouts", "1", "--out", str(tmp_path)])


def test_told_instructions_shift_the_first_action_only_when_read(tmp_path):
    """Its own instruction shifts nothing; a residual-fusion policy moves with another task's
    instruction; the told expert's shift is that expert's first action minus the scene's."""
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    path = fl.quick_policy(tmp_path, fusion_variant="residual")
    policy = MultiViewVLAPolicy.from_pretrained(path).eval()
    torch.manual_seed(0)
    with torch.no_grad():  # away from the zero-initialised output layers
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.2)
    looks = fl.first_looks(policy, "reach", [3, 4], told=("reach", "pick-place"))
    r = fl.summarise(looks)["told"]
    assert r["reach"]["instruction_shift"] == 0.0 and r["reach"]["expert_shift"] == 0.0
    assert r["pick-place"]["instruction_shift"] > 0
    want = np.sqrt(((looks["told"]["pick-place"]["expert"] - looks["expert"]) ** 2).sum(-1).mean())
    assert r["pick-place"]["expert_shift"] == pytest.approx(want) and want > 0
    with pytest.raises(ValueError, match="--told takes MT10 tasks"):
        fl.main(["--policy", f"x={path}", "--told", "reach-wall", "--out", str(tmp_path)])
