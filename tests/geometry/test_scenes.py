import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("embreex")

from geometry.sim import (  # noqa: E402
    Camera,
    backproject,
    camera_rig,
    make_tabletop_scene,
    read_scene_dataset,
    render,
    render_sample,
    write_scene_dataset,
)


def test_embree_is_the_ray_caster():
    assert "embree" in type(trimesh.creation.box().ray).__module__


@given(
    dist=st.floats(0.3, 8.0),
    yaw=st.floats(-180, 180),
    pitch=st.floats(-60, 60),
    fov=st.floats(30, 100),
)
def test_a_plane_at_known_distance_renders_that_depth(dist, yaw, pitch, fov):
    """A plane perpendicular to the optical axis has z-depth ``dist`` at every pixel."""
    eye = np.array([0.2, -0.1, 0.5])
    y, p = math.radians(yaw), math.radians(pitch)
    fwd = np.array([math.cos(p) * math.cos(y), math.cos(p) * math.sin(y), math.sin(p)])
    cam = Camera.look_at(eye, eye + fwd, fov_deg=fov, size=(48, 64))
    plane = trimesh.creation.box(extents=(1000.0, 1000.0, 1e-3))
    # turn the plane's normal (z) onto the optical axis, centre it dist ahead
    align = trimesh.geometry.align_vectors([0, 0, 1], fwd)
    plane.apply_transform(align)
    plane.apply_translation(eye + (dist + 5e-4) * fwd)  # the near face at dist
    out = render(plane, cam)
    assert out.depth.shape == (48, 64) and (out.object_id == 0).all()
    np.testing.assert_allclose(out.depth, dist, rtol=1e-5, atol=1e-5)


def test_backprojected_points_land_on_the_mesh():
    scene = make_tabletop_scene(3)
    rig = camera_rig(scene.center, distance=1.4, elevation_deg=45, size=64)
    for cam in rig.cameras:
        out = render(scene, cam)
        assert (out.depth > 0).mean() > 0.95  # the room closes the view
        pts = backproject(cam, out.depth)
        idx = np.random.default_rng(0).choice(len(pts), size=300, replace=False)
        _, dist, _ = trimesh.proximity.closest_point(scene.mesh, pts[idx])
        assert dist.max() < 1e-4
        # and projecting them again lands on the pixel centres they came from
        uv, z = cam.project(pts[idx])
        v, u = np.nonzero(out.depth > 0)
        np.testing.assert_allclose(uv, np.stack([u, v], 1)[idx] + 0.5, atol=1e-3)
        np.testing.assert_allclose(z, out.depth[out.depth > 0][idx], rtol=1e-5)


def test_rig_geometry():
    center = np.array([0.05, -0.02, 0.0])
    rig = camera_rig(center, distance=1.5, elevation_deg=40, angle_deg=25, num_views=4)
    assert rig.side_angles_deg == [-25.0, 25.0, -50.0, 50.0]
    main = rig.main
    for cam, angle in zip(rig.sides, rig.side_angles_deg):
        assert np.linalg.norm(cam.center - center) == pytest.approx(1.5)
        assert cam.center[2] == pytest.approx(main.center[2])
        a, b = (main.center - center)[:2], (cam.center - center)[:2]
        turned = math.degrees(math.atan2(a[0] * b[1] - a[1] * b[0], a @ b))
        assert turned == pytest.approx(angle)
        uv, _ = cam.project(center[None])  # still looking at the centre
        np.testing.assert_allclose(uv[0], [32, 32], atol=1e-6)
    # the first side view (negative angle) is the left one: it sits on the main camera's left
    right_axis = main.cam_to_world[:3, 0]
    assert (rig.sides[0].center - main.center) @ right_axis < 0
    assert (rig.sides[1].center - main.center) @ right_axis > 0


def test_scenes_are_seeded_and_varied():
    a, b = render_sample(7), render_sample(7)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    c = render_sample(8)
    assert not torch.equal(a["depth"], c["depth"])
    assert a["rgb"].shape == (3, 3, 64, 64) and a["rgb"].dtype == torch.uint8
    assert a["depth"].shape == (3, 64, 64) and a["K"].shape == (3, 3, 3)
    scenes = [make_tabletop_scene(s) for s in range(12)]
    counts = {len(s.objects) for s in scenes}
    kinds = {o["kind"] for s in scenes for o in s.objects}
    assert len(counts) > 1 and len(kinds) >= 4
    for s in scenes:
        for o in s.objects:  # objects stand on the table
            ids = s.face_object == 2 + s.objects.index(o)
            z = s.mesh.vertices[np.unique(s.mesh.faces[ids])][:, 2]
            assert z.min() == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="size"):
        render_sample(0, size=32)


def test_shading_and_object_ids():
    scene = make_tabletop_scene(1)
    rig = camera_rig(scene.center, distance=1.2, elevation_deg=50, size=64)
    out = render(scene, rig.main)
    assert 1 in out.object_id and (out.object_id >= 2).any()  # the table and some object
    n = out.normal[out.object_id >= 0]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-5)
    # Lambertian: a grey floor seen from above has colour * (ambient + (1 - ambient) n.l)
    floor = trimesh.creation.box(extents=(10.0, 10.0, 0.01))
    cam = Camera.look_at((0, 0, 2.0), (0, 0, 0), up=(0, 1, 0), size=64)
    light = np.array([0.3, -0.2, 0.9])
    lit = render(floor, cam, light=light, ambient=0.25)
    expected = 0.6 * (0.25 + 0.75 * light[2] / np.linalg.norm(light))
    np.testing.assert_allclose(lit.rgb, expected, atol=1e-6)
    np.testing.assert_allclose(lit.normal[..., 2], 1.0)
    dark = render(floor, cam, light=-light, ambient=0.25)  # lit from below: ambient only
    np.testing.assert_allclose(dark.rgb, 0.6 * 0.25, atol=1e-6)


def test_dataset_round_trip(tmp_path):
    seeds = [11, 12, 13, 14, 15]
    manifest = write_scene_dataset(tmp_path / "ds", seeds, shard_size=2, num_views=2)
    assert manifest["num_samples"] == 5 and len(manifest["shards"]) == 3
    assert manifest["tensors"]["rgb"]["shape"] == [3, 3, 64, 64]
    data = read_scene_dataset(tmp_path / "ds")
    assert data["depth"].shape == (5, 3, 64, 64)
    assert data["seed"].tolist() == seeds
    one = render_sample(13, num_views=2)
    for k in one:
        assert torch.equal(data[k][2], one[k]), k
    shard = tmp_path / "ds" / manifest["shards"][1]["file"]
    shard.write_bytes(shard.read_bytes()[:-1] + b"\0")
    with pytest.raises(ValueError, match="checksum"):
        read_scene_dataset(tmp_path / "ds")
