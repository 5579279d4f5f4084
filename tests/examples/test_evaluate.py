"""Closed-loop evaluation: env reuse, rendering only what the policy reads, worker processes."""

import numpy as np
import pytest

from examples.datasets.chunks import Normalizer
from examples.datasets.tokenizer import InstructionTokenizer
from examples.envs.metaworld.env import MetaWorldCameras, make_env
from examples.eval.metaworld import evaluate, rollout

from ._tiny import tiny_policy

STATS = {k: {"q01": [-1.0] * 4, "q99": [1.0] * 4} for k in ("action", "proprio")}
RIG = MetaWorldCameras(image_size=32)


def _kw(tokenizer):
    return dict(rig=RIG, normalizer=Normalizer(STATS, clip=False), tokenizer=tokenizer)


@pytest.fixture(scope="module")
def policy_and_tokenizer():
    tokenizer = InstructionTokenizer()
    policy = tiny_policy(vocab_size=tokenizer.vocab_size, tasks=("drawer-close", "reach")).eval()
    return policy, tokenizer


def test_required_views_follow_the_view_source():
    assert tiny_policy().required_views == ("main", "wrist")  # learned: the paper's setting
    rendered = tiny_policy(view_source="rendered")
    assert rendered.required_views == ("main", "wrist", "left", "right")
    assert tiny_policy(geometry="none").required_views == ("main", "wrist")


def test_render_views_renders_the_subset_asked_for():
    with make_env("drawer-close", rig=RIG) as env:
        env.reset(3)
        full = env.render_views()
        part = env.render_views(("wrist", "main"))
        assert set(part) == {"main", "wrist"}
        for k in part:
            np.testing.assert_array_equal(part[k], full[k])
        np.testing.assert_array_equal(env.render_views(("depth",))["depth"], full["depth"])
        with pytest.raises(ValueError, match="views must be among"):
            env.render_views(("top",))


def test_a_reused_env_gives_the_episode_a_fresh_env_gives(policy_and_tokenizer):
    policy, tokenizer = policy_and_tokenizer
    kw = _kw(tokenizer) | dict(max_steps=10, record=True)
    fresh = [rollout(policy, "reach", 100_000 + k, seed=k, **kw) for k in range(2)]
    with make_env("reach", rig=RIG) as env:
        env.reset(7)
        env.step(np.ones(4, dtype=np.float32))  # some history
        reused = [rollout(policy, "reach", 100_000 + k, seed=k, env=env, **kw) for k in range(2)]
    for a, b in zip(fresh, reused, strict=True):
        assert a["steps"] == b["steps"] and a["success"] == b["success"]
        assert all((x == y).all() for x, y in zip(a["frames"], b["frames"], strict=True))
    with make_env("drawer-close", rig=RIG) as env, pytest.raises(ValueError, match="env must"):
        rollout(policy, "reach", 0, env=env, **kw)


@pytest.mark.slow
def test_the_report_does_not_depend_on_the_number_of_workers(policy_and_tokenizer, tmp_path):
    """Episodes shared among two spawned processes give the one-process report (successes,
    steps), so a study may evaluate with any number of workers."""
    policy, tokenizer = policy_and_tokenizer
    kw = _kw(tokenizer) | dict(episodes=2, max_steps=12, gifs=False, log=lambda m: None)
    one = evaluate(policy, ("drawer-close", "reach"), **kw)
    two = evaluate(policy, ("drawer-close", "reach"), workers=2, **kw)
    assert two["workers"] == 2
    for key in ("tasks", "mean_success_rate", "policy_digest"):
        assert one[key] == two[key]
    with pytest.raises(ValueError, match="workers"):
        evaluate(policy, ("reach",), **{**kw, "episodes": 1}, workers=0)


def test_the_first_image_shows_the_goal_where_the_episode_puts_it():
    """After reset the goal site is drawn at the goal of the observation (obs[36:39]), not
    where Meta-World's own reset left the derived site position."""
    mujoco = pytest.importorskip("mujoco")
    with make_env("reach", rig=RIG) as env:
        for seed in (4, 5):
            obs = env.reset(seed)
            goal = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "goal")
            np.testing.assert_allclose(env.data.site_xpos[goal], obs[36:39], atol=1e-6)


def test_a_perturbed_rollout_sees_the_change_and_leaves_the_env_as_it_was(policy_and_tokenizer):
    from examples.envs.metaworld.perturb import Perturbation

    policy, tokenizer = policy_and_tokenizer
    kw = _kw(tokenizer) | dict(max_steps=3, record=True)
    with make_env("reach", rig=RIG) as env:
        rgba, light = env.model.mat_rgba.copy(), env.model.light_diffuse.copy()
        plain = rollout(policy, "reach", 100_000, env=env, **kw)
        for p in (Perturbation("colors", 3), Perturbation("lighting", 3)):
            perturbed = rollout(policy, "reach", 100_000, env=env, perturbation=p, **kw)
            assert not np.array_equal(perturbed["frames"][0], plain["frames"][0])
        np.testing.assert_array_equal(env.model.mat_rgba, rgba)
        np.testing.assert_array_equal(env.model.light_diffuse, light)
        again = rollout(policy, "reach", 100_000, env=env, **kw)
    assert all((x == y).all() for x, y in zip(plain["frames"], again["frames"], strict=True))


def test_layouts_a_demonstration_started_from_are_refused_and_counted(policy_and_tokenizer):
    from examples.datasets.splits import TrainedStateError

    _, tokenizer = policy_and_tokenizer
    trained = {"reach": ["layout:3", "layout:100001"], "drawer-close": ["layout:0"]}
    policy = tiny_policy(vocab_size=tokenizer.vocab_size, tasks=("reach",), trained_states=trained)
    kw = _kw(tokenizer) | dict(episodes=2, max_steps=3, gifs=False, log=lambda m: None)
    with pytest.raises(
        TrainedStateError, match=r"1 evaluated state.*task reach: \['layout:100001'\]"
    ):
        evaluate(policy, ("reach",), **kw)  # test layouts 100000 and 100001
    counted = evaluate(policy, ("reach",), allow_trained_states=True, **kw)
    assert counted["trained_states_evaluated"] == 1 and counted["split"] == "test"
    clean = evaluate(policy, ("reach",), seed_offset=50_000, **kw)
    assert clean["trained_states_evaluated"] == 0 and clean["split"] == "validation"
    unknown = tiny_policy(vocab_size=tokenizer.vocab_size, tasks=("reach",))
    assert evaluate(unknown, ("reach",), **kw)["trained_states_evaluated"] is None
