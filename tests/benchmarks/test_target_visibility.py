"""The target-visibility measurement: its projection agrees with MuJoCo's renderer."""

import numpy as np
import pytest

from examples.envs.metaworld.env import MetaWorldCameras, import_mujoco, make_env
from examples.studies import target_visibility as tv
from tests.benchmarks._schema import check_document

pytest.importorskip("metaworld")


def test_a_centred_camera_projects_its_axis_to_the_image_centre():
    camera = {"pos": np.zeros(3), "forward": np.array([0.0, 1.0, 0.0]), "up": np.eye(3)[2]}
    camera |= {"center": 0.0, "width": 0.5, "bottom": -0.5, "top": 0.5, "near": 1.0}
    np.testing.assert_allclose(tv.project(camera, np.array([0.0, 3.0, 0.0])), [0.5, 0.5])
    # the near-plane corners map to the image corners; right is +x, up is +z
    np.testing.assert_allclose(tv.project(camera, np.array([0.5, 1.0, 0.5])), [1.0, 0.0])


@pytest.mark.parametrize("distance", [0.9, 1.2])
def test_the_projected_goal_is_where_the_renderer_draws_it(distance):
    mujoco = import_mujoco()
    rig = MetaWorldCameras(image_size=128, distance=distance)
    with make_env("reach", rig=rig) as env:
        obs = env.reset(4)
        r = env._get_renderer()
        r.update_scene(env.data, camera=env._cameras["main"])
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        goal = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "goal")
        vs, us = np.nonzero((seg[..., 1] == mujoco.mjtObj.mjOBJ_SITE) & (seg[..., 0] == goal))
        assert len(us) > 0
        uv = tv.project(tv.main_camera(env), obs[36:39])
    centroid = np.array([us.mean() + 0.5, vs.mean() + 0.5]) / 128
    np.testing.assert_allclose(uv, centroid, atol=1.5 / 128)  # within 1.5 pixels


def test_quick_run(tmp_path):
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(tv.main(argv), tmp_path, "target_visibility", argv)
    (r,) = results["by_distance"].values()
    assert r["pixels"]["reach"]["goal"]["rendered_min"] > 0  # the goal is in view
    assert set(r["margin"]) == {"reach", "drawer-close"} and r["margin"]["reach"] > 0
