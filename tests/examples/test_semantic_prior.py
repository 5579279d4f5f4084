"""The semantic encoder's pre-training (locate the object and goal), its release, and the
policy options that load it (fine-tuned or kept fixed)."""

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from examples.policies.multiview.modeling import StateProbe
from examples.policies.multiview.semantic import SemanticEncoder
from examples.train.pretrain import localisation_errors, train_semantic_encoder
from examples.train.priors import PRIORS_JSON, load_priors, release_priors

from ._tiny import tiny_policy

CARD = {
    "name": "tiny semantic",
    "corpus": "none",
    "steps": {"semantic": 0},
    "heldout": {"object error (cm)": "n/a"},
    "command": "python -c pass",
}


def _encoder(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = dict(image_size=32, patch_size=8, dim=32, depth=1, num_heads=2, num_images=2)
    cfg |= dict(vocab_size=10, max_text_len=4, stem="conv") | kw
    return SemanticEncoder(**cfg), StateProbe(cfg["dim"], 2, num_heads=2)


def _dots(n, seed=0):
    """Black images with one bright 6x6 square in the main view at one of four places; the
    target is its position."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.randint(0, 2, (n, 2), generator=g) * 16 + 5
    images = torch.zeros(n, 2, 3, 32, 32, dtype=torch.uint8)
    for i, (x, y) in enumerate(xy.tolist()):
        images[i, 0, :, y : y + 6, x : x + 6] = 255
    ids = torch.randint(2, 10, (n, 4), generator=g)
    target = (xy.float() - 13) / 8
    return images, ids, torch.ones(n, 4, dtype=torch.bool), target


def test_localisation_errors_are_distances_in_cm_against_the_mean_guess():
    truth = torch.tensor([[0.0, 0, 0, 1, 0, 0], [0.2, 0, 0, 1, 0.1, 0]])
    errs = localisation_errors(truth, truth)
    assert errs["object"] == 0 and errs["goal"] == 0
    assert errs["object_blind"] == pytest.approx(10.0) and errs["goal_blind"] == pytest.approx(5)
    shifted = localisation_errors(truth + torch.tensor([0.03, 0.04, 0, 0, 0, 0]), truth)
    assert shifted["object"] == pytest.approx(5.0) and shifted["goal"] == 0
    with pytest.raises(ValueError, match="truth"):
        localisation_errors(truth, truth[:, :3])
    # the mean guess scores exactly the blind error
    g = torch.Generator().manual_seed(0)
    truth = torch.rand(8, 6, generator=g, dtype=torch.float64)
    blind = localisation_errors(truth.mean(0).expand_as(truth), truth)
    assert blind["object"] == pytest.approx(blind["object_blind"])
    assert blind["goal"] == pytest.approx(blind["goal_blind"])


def test_the_encoder_learns_to_locate_a_dot_and_resumes_bit_for_bit(tmp_path):
    images, ids, mask, target = _dots(256)
    encoder, probe = _encoder()
    kw = dict(max_steps=300, batch_size=16, lr=1e-3, shift=0, log=lambda m: None)
    info = train_semantic_encoder(encoder, probe, images, ids, mask, target, **kw)
    assert info["steps"] == 300 and not any(p.requires_grad for p in encoder.parameters())
    test_images, test_ids, test_mask, test_target = _dots(64, seed=1)
    with torch.no_grad():
        pred = probe(*encoder(test_images, test_ids, test_mask))
    # the blind guess (a constant) has an MSE of the targets' variance, 1
    assert torch.nn.functional.mse_loss(pred, test_target) < 0.25 * test_target.var()

    # killed after step 4 (state saved every 2 steps), resumed in fresh modules
    kw = dict(max_steps=6, batch_size=8, shift=2, log=lambda m: None, save_every=2)
    whole = _encoder(seed=3)
    train_semantic_encoder(*whole, images, ids, mask, target, **kw)
    killed = _encoder(seed=3)
    calls = {"n": 0}
    forward = killed[1].forward

    def dies_at_the_fifth_step(*a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return forward(*a, **k)

    killed[1].forward = dies_at_the_fifth_step
    with pytest.raises(KeyboardInterrupt):
        train_semantic_encoder(*killed, images, ids, mask, target, **kw, resume=tmp_path / "s")
    torch.manual_seed(999)  # the resumed loop restores its own RNG state
    again = _encoder(seed=4)
    train_semantic_encoder(*again, images, ids, mask, target, **kw, resume=tmp_path / "s")
    for a, b in zip(whole[0].state_dict().values(), again[0].state_dict().values()):
        assert torch.equal(a, b)


def test_bad_training_inputs_are_refused_by_name():
    images, ids, mask, target = _dots(8)
    encoder, probe = _encoder()
    with pytest.raises(ValueError, match="targets"):
        train_semantic_encoder(encoder, probe, images, ids, mask, target[:4], max_steps=1)
    with pytest.raises(ValueError, match="uint8"):
        train_semantic_encoder(encoder, probe, images.float(), ids, mask, target, max_steps=1)
    bad = target.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        train_semantic_encoder(encoder, probe, images, ids, mask, bad, max_steps=1)


def _holder(encoder):
    holder = torch.nn.Module()
    holder.semantic = encoder
    return holder


@pytest.mark.parametrize("freeze", [False, True])
def test_a_semantic_release_loads_into_a_policy_fine_tuned_or_fixed(tmp_path, freeze):
    source = tiny_policy(seed=1, semantic_stem="conv")
    out = release_priors(_holder(source.semantic), tmp_path / "r", card=CARD, names=("semantic",))
    assert list(json.loads((out / PRIORS_JSON).read_text())["modules"]) == ["semantic"]
    target = tiny_policy(seed=2, semantic_stem="conv", freeze_semantic=freeze)
    load_priors(target, out, names=("semantic",), freeze=freeze)
    for key, value in source.semantic.state_dict().items():
        assert torch.equal(target.semantic.state_dict()[key], value.half().float()), key
    assert all(p.requires_grad != freeze for p in target.semantic.parameters())
    groups = {g["name"]: g["params"] for g in target.param_groups(lr=1e-3)}
    assert (len(groups["semantic"]) == 0) == freeze and groups["action_expert"]
    target.train()
    assert target.semantic.training != freeze and target.head.training
    # a release of other priors is refused for the semantic encoder, and the other way round
    with pytest.raises(ValueError, match="holds no geometry_encoder"):
        load_priors(target, out)
    with pytest.raises(ValueError, match="the policy has no semantic"):
        load_priors(torch.nn.Module(), out, names=("semantic",))


def test_a_semantic_release_of_another_stem_is_refused_naming_the_key(tmp_path):
    source = tiny_policy(seed=1, semantic_stem="conv")
    out = release_priors(_holder(source.semantic), tmp_path / "r", card=CARD, names=("semantic",))
    with pytest.raises(ValueError, match=r"semantic config differs .*'stem'.*'conv'.*'patch'"):
        load_priors(tiny_policy(), out, names=("semantic",))


def test_freeze_semantic_survives_a_save_and_load(tmp_path):
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    policy = tiny_policy(freeze_semantic=True)
    policy.save_pretrained(tmp_path / "p")
    again = MultiViewVLAPolicy.from_pretrained(tmp_path / "p")
    assert again.cfg.freeze_semantic and not any(
        p.requires_grad for p in again.semantic.parameters()
    )
    with pytest.raises(TypeError, match="freeze_semantic must be a bool"):
        tiny_policy(freeze_semantic="yes")


def _args(**kw):
    base = dict(semantic_from=None, semantic_stem=None, freeze_semantic=False)
    return argparse.Namespace(**(base | kw))


def test_the_pipeline_takes_the_stem_of_the_semantic_release(tmp_path):
    from examples.pipeline.cli import resolve_semantic_stem

    assert resolve_semantic_stem(_args()) == "patch"
    assert resolve_semantic_stem(_args(semantic_stem="conv")) == "conv"
    with pytest.raises(ValueError, match="--freeze-semantic needs --semantic-from"):
        resolve_semantic_stem(_args(freeze_semantic=True))
    with pytest.raises(ValueError, match=r"no priors\.json"):
        resolve_semantic_stem(_args(semantic_from=tmp_path))
    out = release_priors(
        _holder(tiny_policy(semantic_stem="conv").semantic),
        tmp_path / "r",
        card=CARD,
        names=("semantic",),
    )
    assert resolve_semantic_stem(_args(semantic_from=out)) == "conv"
    with pytest.raises(ValueError, match="differs from the --semantic-from release's stem"):
        resolve_semantic_stem(_args(semantic_from=out, semantic_stem="patch"))
    other = release_priors(tiny_policy(), tmp_path / "priors", card=CARD)
    with pytest.raises(ValueError, match="no semantic encoder"):
        resolve_semantic_stem(_args(semantic_from=other))


def test_a_run_prepared_with_another_semantic_release_is_not_reused():
    from examples.pipeline.prepare import reuse_conflicts

    summary = {"config": {}, "pretraining": {"frozen_from": "None", "semantic_from": "a"}}
    assert reuse_conflicts(summary, {}, None, None, Path("a")) == []
    assert "semantic_from='None'" in reuse_conflicts(summary, {}, None, None, None)[0]


def test_the_command_pre_trains_scores_and_releases_an_encoder(tmp_path, capsys):
    """A one-episode corpus of a task outside MT10, two steps, one held-out MT10 layout: the
    release loads into the default policy with the conv stem."""
    from examples.envs.metaworld.collect import collect
    from examples.envs.metaworld.env import MetaWorldCameras
    from examples.policies.multiview.configuration import PolicyConfig
    from examples.policies.multiview.modeling import MultiViewVLAPolicy
    from examples.train.semantic_prior import main

    data = tmp_path / "corpus"
    collect(
        ["button-press-wall"],
        1,
        data,
        rig=MetaWorldCameras(image_size=32),
        frame_stride=8,
        max_steps=40,
        progress=False,
    )
    out = tmp_path / "release"
    argv = [
        "--data",
        str(data),
        "--run",
        str(tmp_path / "run"),
        "--steps",
        "2",
        "--batch-size",
        "4",
        "--heldout-tasks",
        "reach",
        "--heldout-layouts",
        "2",
        "--corpus-layouts",
        "1",
        "--release",
        str(out),
    ]
    results = main(argv)
    held = results["heldout_first"]
    assert held["tasks"] == ["reach"] and set(held["mean"]) >= {"object", "goal_blind"}
    assert results["corpus"]["tasks"] == ["button-press-wall"]
    assert results["corpus_tasks_new_layouts"]["layouts_per_task"] == 1
    assert set(results["corpus_tasks_new_layouts"]["per_task_mean_of"]) >= {"object", "goal"}
    meta = json.loads((out / PRIORS_JSON).read_text())
    assert meta["card"]["steps"] == {"semantic": 2} and "--steps 2" in meta["card"]["command"]
    assert meta["card"]["heldout_tasks"] == ["reach"] and meta["card"]["corpus_split"] == "train"
    from examples.envs.metaworld.tasks import TASKS_MT10

    assert meta["card"]["for_tasks"] == list(TASKS_MT10)
    collect = "python -m examples.pipeline collect --tasks button-press-wall --episodes 1"
    assert (
        meta["card"]["command"].startswith(collect)
        and "--frame-stride 8" in meta["card"]["command"]
    )
    assert meta["card"]["corpus_tasks"] == ["button-press-wall"]
    assert "1 Meta-World task outside MT10" in meta["card"]["summary"]
    from examples.datasets.tokenizer import InstructionTokenizer

    vocab = InstructionTokenizer().vocab_size  # what prepare gives a Meta-World policy
    policy = MultiViewVLAPolicy(**asdict(PolicyConfig(semantic_stem="conv", vocab_size=vocab)))
    load_priors(policy, out, names=("semantic",), freeze=False)
    with pytest.raises(SystemExit):
        main([*argv[:-2], "--heldout-tasks", "button-press-wall"])
    assert "are in the corpus" in capsys.readouterr().err


def test_rendered_layouts_repeat_their_seeds_and_the_cache_answers_only_its_request(
    tmp_path, monkeypatch
):
    """The same layout seeds and arm seed give the same frames; no arm steps leave the hand at
    its reset; a cached task is read back, and a different request renders again."""
    from examples.envs.metaworld.env import MetaWorldCameras, make_env
    from examples.train import semantic_prior as sp

    rig = MetaWorldCameras(image_size=32).to_dict()
    a = sp.render_layouts("push-wall", rig, 3, 32, offset=7, arm_steps=12, seed=1)
    b = sp.render_layouts("push-wall", rig, 3, 32, offset=7, arm_steps=12, seed=1)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert a["images"].shape == (3, 2, 3, 32, 32) and a["images"].dtype == torch.uint8
    assert ((a["steps"] >= 0) & (a["steps"] <= 12)).all() and (a["steps"] > 0).any()
    still = sp.render_layouts("push-wall", rig, 2, 32, offset=7, arm_steps=0)
    assert (still["steps"] == 0).all()
    with make_env("push-wall", rig=MetaWorldCameras(image_size=32)) as env:
        obs = env.reset(8)
    assert torch.equal(still["targets"][1], torch.as_tensor(obs[[4, 5, 6, 36, 37, 38]]))

    job = (tmp_path, "push-wall", rig, 2, 32, 7, 0, 0)
    first = sp._render_cached(job)
    monkeypatch.setattr(sp, "render_layouts", lambda *a, **k: pytest.fail("rendered again"))
    again = sp._render_cached(job)
    assert all(torch.equal(first[k], again[k]) for k in first)
    monkeypatch.setattr(sp, "render_layouts", lambda *a, **k: {"steps": torch.ones(1)})
    assert sp._render_cached((tmp_path, "push-wall", rig, 2, 32, 7, 5, 0))["steps"].tolist() == [1]


def test_a_corpus_of_rendered_layouts_alone_pre_trains_and_releases(tmp_path, capsys):
    """Without a collection the corpus is rendered layouts of the named tasks; the card's
    rebuild command is the one command, and a command without any corpus is refused."""
    from examples.train.semantic_prior import main

    out = tmp_path / "release"
    argv = ["--run", str(tmp_path / "run"), "--steps", "2", "--batch-size", "4"]
    argv += ["--layout-frames", "2", "--tasks", "reach-wall", "--workers", "1"]
    argv += ["--heldout-tasks", "reach", "--heldout-layouts", "1", "--corpus-layouts", "0"]
    results = main([*argv, "--release", str(out)])
    assert results["corpus"]["layout_frames"] == 2 and results["corpus"]["data"] is None
    assert results["corpus"]["tasks"] == ["reach-wall"] and results["corpus"]["episodes"] == 0
    card = json.loads((out / PRIORS_JSON).read_text())["card"]
    assert card["command"].startswith("python -m examples.train.semantic_prior --run")
    assert "2 rendered layouts of each of 1 tasks" in card["corpus"]
    with pytest.raises(SystemExit):
        main(["--run", str(tmp_path / "r2")])
    assert "give a corpus" in capsys.readouterr().err


def test_the_card_says_when_the_corpus_holds_mt10_tasks():
    from examples.train.semantic_prior import _corpus_tasks_phrase

    assert _corpus_tasks_phrase(["reach-wall", "push-wall"]) == ("2 Meta-World tasks outside MT10")
    phrase = _corpus_tasks_phrase(["reach", "push-wall", "drawer-open"])
    assert phrase.startswith("3 Meta-World tasks, 2 of them MT10's") and "no validation" in phrase
    mixed = _corpus_tasks_phrase(["reach", "push-wall"], "mixed")
    assert "outside the train split" in mixed and "no validation" not in mixed
