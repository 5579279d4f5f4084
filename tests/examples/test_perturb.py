"""Evaluation-time perturbations: each changes what it names, and is undone exactly."""

import numpy as np
import pytest

from examples.datasets.tokenizer import InstructionTokenizer
from examples.envs.metaworld.env import MetaWorldCameras, make_env
from examples.envs.metaworld.perturb import FAMILIES, UNSEEN_INSTRUCTIONS, Perturbation
from examples.envs.metaworld.tasks import INSTRUCTIONS, TASKS_MT10

pytest.importorskip("metaworld")
RIG = MetaWorldCameras(image_size=32)
SIMULATOR = ("camera", "lighting", "colors", "initial_state", "layout")


def _state(env) -> dict:
    """Everything a perturbation may touch, copied."""
    m, cam = env.model, env._cameras["main"]
    return {
        "light_diffuse": m.light_diffuse.copy(),
        "light_ambient": m.light_ambient.copy(),
        "headlight": (m.vis.headlight.diffuse.copy(), m.vis.headlight.ambient.copy()),
        "mat_rgba": m.mat_rgba.copy(),
        "camera": (cam.azimuth, cam.elevation, cam.distance, tuple(cam.lookat)),
        "hand_init_pos": np.array(env._sim.hand_init_pos).copy(),
        "patched": "_get_state_rand_vec" in vars(env._sim),
    }


def _equal(a: dict, b: dict) -> bool:
    return all(
        all(np.array_equal(x, y) for x, y in zip(a[k], b[k], strict=True))
        if isinstance(a[k], tuple)
        else np.array_equal(a[k], b[k])
        for k in a
    )


@pytest.fixture(scope="module")
def env():
    with make_env("reach", rig=RIG) as e:
        yield e


@pytest.mark.parametrize("family", SIMULATOR)
def test_a_simulator_perturbation_changes_the_episode_and_is_undone_exactly(env, family):
    obs0 = env.reset(11)
    img0 = env.render_views(("main",))["main"]
    before = _state(env)
    with Perturbation(family, 3, seed=2).applied(env):
        obs = env.reset(11)
        img = env.render_views(("main",))["main"]
        assert not _equal(_state(env), before) or family == "layout"
        changed = not np.array_equal(img, img0) or not np.allclose(obs, obs0)
        assert changed, f"{family} changed neither the image nor the observation"
    assert _equal(_state(env), before)
    # after the undo the same layout seed gives the same episode start and image
    np.testing.assert_array_equal(env.reset(11), obs0)
    np.testing.assert_array_equal(env.render_views(("main",))["main"], img0)


def test_a_perturbation_is_undone_when_the_episode_fails(env):
    before = _state(env)
    with pytest.raises(RuntimeError), Perturbation("lighting", 2).applied(env):
        raise RuntimeError("the policy crashed")
    assert _equal(_state(env), before)


def test_layouts_are_drawn_outside_the_training_box_and_reproducibly(env):
    space = env._sim._random_reset_space
    low, high = np.asarray(space.low), np.asarray(space.high)
    free = high > low
    vecs = []
    for _ in range(2):
        with Perturbation("layout", 1).applied(env):
            env.reset(5)
            vecs.append(env._sim._last_rand_vec.copy())
    np.testing.assert_array_equal(vecs[0], vecs[1])  # the same layout seed, the same layout
    assert ((vecs[0] < low) | (vecs[0] > high))[free].any()
    half = (high - low) / 2
    assert (np.abs(vecs[0] - (low + high) / 2) <= 1.25 * half + 1e-9).all()


@pytest.mark.parametrize("severity, metres", [(1, 0.02), (3, 0.08)])
def test_the_gripper_starts_moved_by_the_severitys_offset(env, severity, metres):
    start = env.reset(3)[:3]
    with Perturbation("initial_state", severity, seed=4).applied(env):
        moved = env.reset(3)[:3]
    assert np.linalg.norm(moved - start) == pytest.approx(metres, abs=0.01)


def test_image_noise_is_seeded_per_step_and_spares_depth():
    views = {"main": np.full((8, 8, 3), 128, np.uint8), "depth": np.ones((8, 8), np.float32)}
    p = Perturbation("image_noise", 2, seed=1)
    a, b = p.images(views, step=3), p.images(views, step=3)
    np.testing.assert_array_equal(a["main"], b["main"])
    assert not np.array_equal(a["main"], p.images(views, step=4)["main"])
    assert a["depth"] is views["depth"]
    std = (a["main"].astype(float) - 128).std()
    assert 6 < std < 10  # severity 2: std 8
    assert Perturbation("image_noise", 0).images(views, step=3) is views
    assert Perturbation("camera", 2).images(views, step=3) is views


def test_unseen_instructions_hold_words_the_tokenizer_never_saw():
    tok = InstructionTokenizer()
    assert set(UNSEEN_INSTRUCTIONS) == set(TASKS_MT10)
    for task, phrases in UNSEEN_INSTRUCTIONS.items():
        for severity, text in enumerate(phrases, start=1):
            assert text not in INSTRUCTIONS[task]
            assert Perturbation("instruction", severity).instruction(task, 0) == text
            ids, _ = tok.encode([text], 32)
            assert (ids == tok.UNK).any(), f"{task} severity {severity}: every word is known"
        assert Perturbation("lighting", 1).instruction(task, 1) == INSTRUCTIONS[task][1]


def test_bad_perturbations_are_refused():
    with pytest.raises(ValueError, match="family must be one of"):
        Perturbation("fog")
    with pytest.raises(ValueError, match="severity must be"):
        Perturbation("camera", 4)
    assert set(FAMILIES) == {*SIMULATOR, "image_noise", "instruction"}
