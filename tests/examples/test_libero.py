"""The LIBERO example's parts that need no LIBERO: the expert's geometry and phase machine on a
kinematic stand-in of the simulator, and the renderer's mesh decimation on a MuJoCo model.

The simulator itself lives in its own environment (``scripts/setup_libero.sh``); its smoke
test is ``tests/examples/test_libero_sim.py``, skipped where LIBERO is not installed.
"""

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from examples.envs.base import Step
from examples.envs.libero import expert as E


def _rotation(rv: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: the rotation matrix of rotation vector ``rv``."""
    angle = np.linalg.norm(rv)
    if angle < 1e-12:
        return np.eye(3)
    k = rv / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1, 1), min_size=3, max_size=3),
    st.floats(0.0, np.pi - 1e-3),
)
def test_rotvec_inverts_rodrigues(direction, angle):
    d = np.asarray(direction)
    if np.linalg.norm(d) < 1e-3:
        d = np.array([0.0, 0.0, 1.0])
    rv = d / np.linalg.norm(d) * angle
    np.testing.assert_allclose(E._rotvec(_rotation(rv)), rv, atol=2e-5)


def test_rotvec_of_a_half_turn_has_the_right_axis_and_angle():
    rv = E._rotvec(_rotation(np.array([0.0, np.pi, 0.0])))
    assert abs(np.linalg.norm(rv) - np.pi) < 1e-9
    np.testing.assert_allclose(np.abs(rv / np.pi), [0, 1, 0], atol=1e-9)  # +y or -y


@given(st.floats(-20, 20))
def test_wrap_half_turn_lands_in_range_and_keeps_the_axis(a):
    w = E._wrap_half_turn(a)
    assert -np.pi / 2 <= w < np.pi / 2
    k = (a - w) / np.pi
    assert abs(k - round(k)) < 1e-9  # differs by whole half turns: the same closing axis


def test_footprint_is_a_rotated_rectangle():
    cfg = E.ExpertConfig()
    pts = np.array([[0.10, 0.0], [0.0, 0.03], [0.0, 0.04], [0.12, 0.0]])
    inside = [E._footprint_hits(p[None], np.zeros(2), 0.0, cfg) for p in pts]
    assert inside == [1, 1, 0, 0]  # 21 cm along the closing axis, 6.4 cm across
    turned = [E._footprint_hits(p[None, ::-1], np.zeros(2), np.pi / 2, cfg) for p in pts]
    assert turned == inside


def _box_points(centre, size, yaw=0.0):
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    local = signs * np.asarray(size) / 2
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return local @ rot.T + np.asarray(centre)


class KinematicEnv:
    """A stand-in for :class:`examples.envs.libero.env.LiberoEnv`: the hand moves exactly by the
    commanded deltas; a closed hand around the object carries it; an opened hand drops it onto
    whatever lies below. Success: the object rests inside the target's footprint."""

    max_steps = 300

    def __init__(
        self,
        obj_size,
        obj_yaw=0.0,
        target="basket_1",
        neighbours=(),
        round=False,
        sag=0.0,
        drift=0.0,
    ):
        self.obj_size, self.obj_yaw = np.asarray(obj_size, float), obj_yaw
        self.sag = sag  # a steady pull down, in action units, as an arm's controller leaves
        self.drift = drift  # ... and a steady push along +x whenever the hand moves down
        self.round = round
        self.target_name = target
        self.neighbours = dict(neighbours)
        self.goal = [["in" if target.startswith("basket") else "on", "thing_1", f"{target}"]]
        self.objects = ["thing_1", target, *self.neighbours]
        self.fixtures = []

    def reset(self, init_index=0):
        self.openness = 0.0  # robosuite's gripper: an integrator, half open at the start
        self.obs = self._obs()
        self.eef = np.array([-0.2, 0.0, 1.2])
        self.rot = np.diag([1.0, -1.0, -1.0])  # pointing down, fingers along -y
        self.obj = np.array([0.05, 0.02, 0.9 + self.obj_size[2] / 2])
        self.held, self.closed_steps = False, 0
        self.target = {"centre": np.array([0.0, 0.25, 0.93]), "size": np.array([0.16, 0.16, 0.06])}
        return self.obs

    def _obs(self):
        opening = 0.04 * (1.0 + self.openness)  # 0 closed ... 8 cm open
        return {"robot0_gripper_qpos": np.array([opening / 2, -opening / 2])}

    def collision_points(self, name):
        if name == "thing_1" and self.round:  # a 24-gon prism: a bowl's outline
            a = np.deg2rad(np.arange(0, 360, 15))
            r, h = self.obj_size[0] / 2, self.obj_size[2] / 2
            ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
            pts = [np.column_stack([ring, np.full(len(a), z)]) for z in (-h, h)]
            return np.concatenate(pts) + self.obj
        if name == "thing_1":
            return _box_points(self.obj, self.obj_size, self.obj_yaw)
        if name == self.target_name:
            return _box_points(self.target["centre"], self.target["size"])
        return _box_points(*self.neighbours[name])

    def eef_pose(self):
        return self.eef.copy(), self.rot.copy()

    def finger_axis(self):
        return self.rot[:, 1]

    def step(self, action):
        action = np.clip(np.asarray(action, float), -1, 1)
        # each step of open (-1) or close (+1) moves the command a quarter of its range
        self.openness = float(np.clip(self.openness - 0.25 * np.sign(action[6]), -1, 1))
        self.obs = self._obs()
        push = np.array([self.drift if action[2] < 0 else 0.0, 0.0, -self.sag])
        self.eef = self.eef + (action[:3] + push) * 0.05
        self.rot = _rotation(action[3:6] * 0.5) @ self.rot
        lo, hi = self.collision_points("thing_1").min(0), self.collision_points("thing_1").max(0)
        if action[6] > 0:
            self.closed_steps += 1
            # fingers around the object: the hand's point over its outline, 5 mm inside
            near = np.all((self.eef[:2] > lo[:2] + 0.005) & (self.eef[:2] < hi[:2] - 0.005))
            if self.closed_steps >= 3 and near and lo[2] - 0.01 <= self.eef[2] <= hi[2]:
                if not self.held:
                    self.grip_offset = self.obj - self.eef
                self.held = True
        else:
            self.closed_steps = 0
            if self.held:  # dropped: lands on the target if above it, else on the table
                self.held = False
                t_lo = self.target["centre"] - self.target["size"] / 2
                t_hi = self.target["centre"] + self.target["size"] / 2
                over = np.all((self.obj[:2] > t_lo[:2]) & (self.obj[:2] < t_hi[:2]))
                floor = self._rest_height() if over else 0.9
                self.obj[2] = floor + self.obj_size[2] / 2
        if self.held:
            self.obj = self.eef + self.grip_offset
        return Step(self.obs, self.success())

    def _rest_height(self):
        """Where a dropped object's bottom comes to rest: in a basket, on a plate."""
        t_lo = self.target["centre"] - self.target["size"] / 2
        return t_lo[2] + 0.01 if self.goal[0][0] == "in" else t_lo[2] + self.target["size"][2]

    def success(self):
        t_lo = self.target["centre"] - self.target["size"] / 2
        t_hi = self.target["centre"] + self.target["size"] / 2
        inside = np.all((self.obj[:2] > t_lo[:2]) & (self.obj[:2] < t_hi[:2]))
        bottom = self.obj[2] - self.obj_size[2] / 2
        return bool(inside and not self.held and abs(bottom - self._rest_height()) < 1e-6)


@pytest.mark.parametrize("yaw", [0.0, 0.4, 1.2, 2.5])
def test_the_hand_closes_across_the_narrow_side(yaw):
    env = KinematicEnv(obj_size=(0.04, 0.10, 0.05), obj_yaw=yaw)
    env.reset()
    ex = E.PickPlaceExpert(env)
    ex.plan["down"], ex.plan["start_yaw"] = env.rot, E._yaw(env.finger_axis())
    ex._choose_grasp()
    assert ex.plan["kind"] == "centre"
    # the 4 cm side lies along the box's own x axis, turned by yaw
    assert abs(E._wrap_half_turn(ex.plan["yaw"] - yaw)) <= np.deg2rad(5) + 1e-9
    lo, hi = env.collision_points("thing_1").min(0), env.collision_points("thing_1").max(0)
    expected = max(lo[2] + 0.012, (lo[2] + hi[2]) / 2, hi[2] - 0.022)  # 2.8 cm below the top
    assert ex.plan["grasp"][2] == pytest.approx(expected)


def test_a_round_object_is_grasped_with_the_hand_away_from_its_neighbour():
    # a 5 cm square can with a box 9 cm to its +x side: a closing axis along x would put the
    # 21 cm hand over the box, along y leaves it free
    env = KinematicEnv(
        obj_size=(0.05, 0.05, 0.08), neighbours={"box_1": ((0.14, 0.02, 0.95), (0.04, 0.04, 0.1))}
    )
    env.reset()
    ex = E.PickPlaceExpert(env)
    ex.plan["down"], ex.plan["start_yaw"] = env.rot, E._yaw(env.finger_axis())
    ex._choose_grasp()
    assert abs(np.cos(ex.plan["yaw"])) < np.cos(np.deg2rad(60))


def test_an_object_wider_than_the_hand_is_gripped_at_the_rim_nearest_the_hand():
    env = KinematicEnv(obj_size=(0.14, 0.14, 0.05), round=True)
    env.reset()
    ex = E.PickPlaceExpert(env)
    ex.plan["down"], ex.plan["start_yaw"] = env.rot, E._yaw(env.finger_axis())
    ex._choose_grasp()
    assert ex.plan["kind"] == "rim"
    g = ex.plan["grasp"]
    # the hand starts at -x (and 2 cm to -y): the rim point faces it, rim_inset inside
    assert g[0] == pytest.approx(env.obj[0] - 0.07 + E.ExpertConfig().rim_inset, abs=1e-9)
    assert g[1] == pytest.approx(env.obj[1], abs=1e-9)


@pytest.mark.parametrize(
    ("size", "yaw", "target", "round_"),
    [
        ((0.04, 0.10, 0.05), 0.7, "basket_1", False),
        ((0.05, 0.05, 0.12), 0.0, "plate_1", False),
        ((0.13, 0.13, 0.05), 0.0, "plate_1", True),  # a bowl, gripped at its rim
    ],
)
def test_the_expert_completes_the_task_on_a_kinematic_stand_in(size, yaw, target, round_):
    env = KinematicEnv(obj_size=size, obj_yaw=yaw, target=target, round=round_)
    result = E.run_expert(env, 0, steps_after_success=3)
    assert result["success"], result["phases"]
    names = [p.split(":")[0] for p in result["phases"]]
    assert names[:8] == ["settle", "above", "descend", "close", "lift", "carry", "lower", "release"]
    assert len(result["successes"]) == result["length"]
    # the object and the target come from the goal, the target without its region suffix
    ex = E.PickPlaceExpert(env)
    assert ex.obj == "thing_1" and ex.target == target


@pytest.mark.parametrize("opening", [0.05, 0.065])
def test_a_rim_grasp_approaches_with_the_hand_opened_to_rim_opening(opening):
    env = KinematicEnv(obj_size=(0.13, 0.13, 0.05), target="plate_1", round=True)
    cfg = E.ExpertConfig(rim_opening=opening)
    ex_phases = []
    obs = env.reset(0)
    ex = E.PickPlaceExpert(env, cfg)
    for _ in range(env.max_steps):
        action = ex.act(obs)
        ex_phases.append((ex.phase, float(action[6])))
        obs = env.step(action).obs
        if ex.phase == "close":
            break
    assert ex.plan["kind"] == "rim"
    grips = {g for ph, g in ex_phases if ph in ("above", "descend")}
    assert grips <= {-1.0, 0.0, 1.0} and 0.0 in grips  # reaches the opening, then holds it
    fingers = env.obs["robot0_gripper_qpos"]
    assert abs(fingers[0] - fingers[1] - opening) <= 0.005 + 1e-9
    result = E.run_expert(env, 0, steps_after_success=3, cfg=cfg)
    assert result["success"], result["phases"]
    # without the option, the hand opens fully on the way (the collected default)
    ex = E.PickPlaceExpert(env)
    ex.plan["kind"] = "rim"
    assert ex._approach_grip() == -1.0


def test_the_integral_term_closes_a_steady_error_the_proportional_one_leaves():
    # a 0.15 pull: the proportional step balances it 1.5 cm short, outside the 1 cm tolerance
    env = KinematicEnv(obj_size=(0.05, 0.05, 0.08), sag=0.15)
    plain = E.run_expert(env, 0, steps_after_success=3)
    assert "above:81" in plain["phases"]  # never arrives; gives up at the phase limit
    cfg = E.ExpertConfig(integral_gain=1.0)
    result = E.run_expert(env, 0, steps_after_success=3, cfg=cfg)
    above = int(next(p for p in result["phases"] if p.startswith("above")).split(":")[1])
    assert result["success"] and above < 40, result["phases"]


def test_a_stalled_rim_descent_reopens_the_hand_and_the_descend_integral_arrives():
    # a 0.15 push up (a finger on the rim) stops the proportional descent 1.5 cm short
    env = KinematicEnv(obj_size=(0.13, 0.13, 0.05), target="plate_1", round=True, sag=-0.15)

    def descend(cfg):
        obs = env.reset(0)
        ex = E.PickPlaceExpert(env, cfg)
        grips = []
        while ex.phase != "close":
            action = ex.act(obs)
            if ex.phase == "descend":
                grips.append(float(action[6]))
            obs = env.step(action).obs
        return ex, grips

    held = E.ExpertConfig(integral_gain=1.0, rim_opening=0.065)
    ex, grips = descend(held)
    assert "descend:81" in ex.trace and not ex.plan.get("reopened")
    assert 0.0 in grips[-10:]  # holds the part opening to the end
    ex, grips = descend(dataclasses.replace(held, rim_reopen_steps=8))
    assert "descend:81" in ex.trace and ex.plan["reopened"]
    assert grips[-10:] == [-1.0] * 10  # the stall opened the hand fully
    assert env.obs["robot0_gripper_qpos"][0] == pytest.approx(0.04)
    ex, _ = descend(dataclasses.replace(held, integral_descend=True))
    steps = int(next(p for p in ex.trace if p.startswith("descend")).split(":")[1])
    assert steps < 60 and env.eef[2] - ex.plan["grasp"][2] < 0.01, ex.trace
    result = E.run_expert(
        env, 0, steps_after_success=3, cfg=dataclasses.replace(held, integral_descend=True)
    )
    assert result["success"], result["phases"]


# a lower of about 20 steps from 10 cm up, as slow as the real arm's (20-40 steps there)
_SLOW_LOWER = E.ExpertConfig(
    integral_gain=1.0, integral_descend=True, lift_clearance=0.1, lower_step=0.01
)


def _drifting_env():
    # a 0.15 push along x while the hand moves down: the proportional lower balances it 1.5 cm
    # past the target's centre
    return KinematicEnv(obj_size=(0.05, 0.05, 0.08), target="plate_1", drift=0.15)


def _at_release(env, cfg):
    """(the held object's xy offset from the target's centre, its bottom's height above the
    target's top, the phase trace) as release begins."""
    obs = env.reset(0)
    ex = E.PickPlaceExpert(env, cfg)
    while ex.phase != "release":
        obs = env.step(ex.act(obs)).obs
    lo, _ = ex._box(ex.obj)
    return env.obj[:2] - env.target["centre"][:2], lo[2] - ex.plan["target_top"], ex.trace


def test_the_lower_integral_centres_what_a_drifting_lowering_hand_places_off_centre():
    env, carried = _drifting_env(), _SLOW_LOWER
    off, _, trace = _at_release(env, carried)
    assert 0.014 < off[0] < 0.016 and abs(off[1]) < 1e-3 and "lower:19" in trace, (off, trace)
    off, _, trace = _at_release(env, dataclasses.replace(carried, integral_lower=True))
    assert np.abs(off).max() < 5e-3, (off, trace)
    result = E.run_expert(
        env, 0, steps_after_success=3, cfg=dataclasses.replace(carried, integral_lower=True)
    )
    assert result["success"], result["phases"]


def test_the_place_tolerance_holds_the_release_until_the_object_is_over_the_centre():
    env, carried = _drifting_env(), _SLOW_LOWER
    off, _, trace = _at_release(env, carried)  # released 1.5 cm past the centre (as above)
    assert off[0] > 0.014 and "lower:19" in trace, (off, trace)
    for tol in (0.008, 0.002):
        off, held, trace = _at_release(env, dataclasses.replace(carried, place_tolerance=tol))
        # the release height reached first (within the 3 mm the lower allows), then held
        # while the hand moves sideways, without the drift of a hand moving down
        assert np.linalg.norm(off) <= tol, (tol, off)
        assert carried.place_height <= held <= carried.place_height + 3e-3, (tol, held)
        lower = int(next(t for t in trace if t.startswith("lower:")).split(":")[1])
        assert lower > 19, trace
    result = E.run_expert(
        env, 0, steps_after_success=3, cfg=dataclasses.replace(carried, place_tolerance=0.002)
    )
    assert result["success"], result["phases"]


def test_expert_settings_parse_and_round_trip_through_the_manifest():
    from examples.envs.libero.collect import expert_overrides, parse_expert

    cfg = parse_expert(["rim_opening=0.065", "close_steps=14", "integral_gain=1"])
    assert cfg == E.ExpertConfig(rim_opening=0.065, close_steps=14, integral_gain=1.0)
    assert expert_overrides(cfg) == {"rim_opening": 0.065, "integral_gain": 1.0, "close_steps": 14}
    assert (
        E.ExpertConfig(**expert_overrides(cfg)) == cfg and expert_overrides(E.ExpertConfig()) == {}
    )
    assert parse_expert(["rim_opening=none"]).rim_opening is None
    assert parse_expert(["integral_descend=True"]).integral_descend is True
    assert parse_expert(["integral_descend=false"]) == E.ExpertConfig()
    assert parse_expert(["integral_lower=true"]).integral_lower is True
    assert parse_expert(["place_tolerance=0.005"]).place_tolerance == 0.005
    assert parse_expert(["place_tolerance=none"]) == E.ExpertConfig()
    for bad, match in [
        (["speed=1"], "FIELD one of"),
        (["rim_opening"], "FIELD one of"),
        (["close_steps=1", "close_steps=2"], "distinct"),
        (["close_steps=1.5"], "close_steps takes an int"),
        (["lower_step=fast"], "lower_step takes a number"),
        (["rim_opening=0.2"], "rim_opening must be"),
        (["integral_gain=-1"], "integral_gain must be >= 0"),
        (["integral_zone=-0.01"], "integral_zone must be >= 0"),
        (["integral_limit=nan"], "integral_limit must be >= 0"),
        (["lower_step=0"], "lower_step must be > 0"),
        (["close_steps=none"], "close_steps needs a number"),
        (["lower_step=None"], "lower_step needs a number"),
        (["integral_descend=1"], "integral_descend takes true or false"),
        (["rim_reopen_steps=-1"], "rim_reopen_steps must be >= 0"),
        (["place_tolerance=0"], "place_tolerance must be None or > 0"),
    ]:
        with pytest.raises(ValueError, match=match):
            parse_expert(bad)


def test_the_expert_refuses_a_goal_it_cannot_do():
    env = KinematicEnv(obj_size=(0.04, 0.04, 0.04))
    env.goal = [["open", "drawer_1"]]
    with pytest.raises(ValueError, match="one \\(in\\|on OBJ TARGET\\) goal"):
        E.PickPlaceExpert(env)


def test_decimation_keeps_the_surface_and_shrinks_only_big_meshes():
    mujoco = pytest.importorskip("mujoco")
    pytest.importorskip("fast_simplification")
    trimesh = pytest.importorskip("trimesh")
    from examples.envs.libero.render import decimate_meshes

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)  # 5,120 faces
    small = trimesh.creation.box(extents=(0.1, 0.1, 0.1))  # 12 faces

    def mesh(name, m):
        v = " ".join(f"{x:.6f}" for x in m.vertices.ravel())
        f = " ".join(str(i) for i in m.faces.ravel())
        return f'<mesh name="{name}" vertex="{v}" face="{f}"/>'

    xml = (
        f"<mujoco><asset>{mesh('sphere', sphere)}{mesh('box', small)}</asset><worldbody>"
        '<geom type="mesh" mesh="sphere"/><geom type="mesh" mesh="box" pos="1 0 0"/>'
        "</worldbody></mujoco>"
    )
    model = mujoco.MjModel.from_xml_string(xml)
    before = model.mesh_facenum.copy()
    report = decimate_meshes(model, max_faces=500)
    assert report["meshes_simplified"] == 1 and report["faces_before"] == int(before.sum())
    assert model.mesh_facenum[0] <= 500 and model.mesh_facenum[1] == before[1]
    va, nv = model.mesh_vertadr[0], model.mesh_vertnum[0]
    verts = model.mesh_vert[va : va + nv]
    # every kept vertex is still near the sphere (quadric placement: within 12% of r at a
    # tenth of the faces), the faces cover it (no hole: the mean radius stays)
    radius = np.linalg.norm(verts, axis=1)
    assert np.abs(radius - 0.1).max() < 0.012 and abs(radius.mean() - 0.1) < 0.004
    faces = model.mesh_face[model.mesh_faceadr[0] : model.mesh_faceadr[0] + model.mesh_facenum[0]]
    assert faces.min() >= 0 and faces.max() < nv
    na = model.mesh_normaladr[0]
    normals = model.mesh_normal[na : na + nv]
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    outward = np.einsum("ij,ij->i", normals, verts)
    assert (outward > 0).all()
    # the decimated model still renders (the faces index valid vertices and normals)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)


def test_the_expert_table_counts_each_task_and_pools_a_wilson_interval(tmp_path):
    from examples.envs.libero.collect import write_summary
    from examples.studies.stats import wilson_interval

    def ep(task, ok, length):
        return {
            "task": task,
            "success": ok,
            "length": length,
            "seconds": 2.0,
            "render_seconds": 0.5,
            "num_frames": 10,
        }

    manifest = {
        "suite": "libero_object",
        "rig": {"kind": "libero"},
        "tasks": ["a", "b", "c"],
        "instructions": {"a": ["pick a"], "b": ["pick b"], "c": ["pick c"]},
        "episodes": [ep("a", True, 100), ep("a", False, 200), ep("c", True, 150)],
    }
    doc = write_summary(manifest, tmp_path)
    assert [(r["task_index"], r["successes"], r["episodes"]) for r in doc["rows"]] == [
        (0, 1, 2),
        (2, 1, 1),
    ]  # task b has no episode yet: no row
    assert doc["rows"][0]["mean_length"] == 150 and doc["rows"][0]["render_ms_per_frame"] == 50
    assert (doc["successes"], doc["episodes"]) == (2, 3)
    assert doc["ci95"] == pytest.approx(list(wilson_interval(2, 3)))
    assert "| all | | 3 | **2/3**" in (tmp_path / "table.md").read_text()


def test_the_perturbation_table_reports_the_drop_and_the_fraction_kept():
    from examples.envs.libero.perturbations import FAMILIES, format_table, summarize
    from examples.studies.stats import difference_interval

    def report(suite, wins, instruction="benchmark"):
        tasks = [{"successes": wins[:5]}, {"successes": wins[5:]}]
        return {"suite": suite, "tasks": tasks, "instruction": instruction}

    clean = report("libero_object", [True] * 8 + [False] * 2)
    lan = report("libero_object_lan", [True] * 4 + [False] * 6, "bddl")
    s = summarize(clean, {"lan": lan})
    row = s["rows"]["lan"]
    assert (row["k"], row["n"]) == (4, 10) and row["kept"] == pytest.approx(0.5)
    assert [row["drop"], *row["drop_ci95"]] == pytest.approx(
        list(difference_interval(8, 10, 4, 10))
    )
    assert "| lan | libero_object_lan | bddl | 10 | 40.0%" in format_table(s)
    assert FAMILIES["lan"] == ("_lan", "bddl") and FAMILIES["swap"][1] == "benchmark"


def test_a_stored_family_report_is_reused_only_for_the_same_trials():
    from examples.envs.libero.perturbations import reusable

    want = {"suite": "libero_object_lan", "policy": "p", "instruction": "bddl"}
    rows = [{"task": t, "inits": list(range(10))} for t in range(2)]
    report = want | {"tasks": rows}
    assert reusable(report, want, range(2), range(10))
    assert not reusable(report, want, range(2), range(50))  # 10 trials a task, 50 asked
    assert not reusable(report, want, range(3), range(10))  # a task missing
    assert not reusable(report, want, [0], range(10))  # a task more than asked
    assert not reusable(report, want | {"policy": "q"}, range(2), range(10))
    shifted = want | {"tasks": [{"task": t, "inits": list(range(25, 35))} for t in range(2)]}
    assert not reusable(shifted, want, range(2), range(10))  # other init states


def test_perturbation_runs_accumulate_families_and_rerun_other_seeds(tmp_path, monkeypatch):
    from pathlib import Path

    import examples.envs.libero.env as env
    import examples.eval.libero as ev
    from examples.envs.libero.perturbations import run
    from geometry.io.atomic import read_json, write_json

    calls = []

    def fake_evaluate(policy, suite, *, out, tasks, trials, workers, instruction, seed, **kw):
        assert kw == {"allow_trained_states": False}
        calls.append((suite, seed))
        wins = [suite.endswith("_lan") or i % 2 == 0 for i in range(trials)]
        rows = [{"task": t, "inits": list(range(trials)), "successes": wins} for t in range(2)]
        report = {"suite": suite, "policy": str(policy), "instruction": instruction}
        report |= {"seed": seed, "tasks": rows}
        write_json(Path(out) / "eval.json", report)
        return report

    monkeypatch.setattr(ev, "evaluate", fake_evaluate)
    monkeypatch.setattr(env, "suite_tasks", lambda suite: [None, None])
    s = run("p", "libero_object", tmp_path, families=["lan"], trials=4)
    assert calls == [("libero_object", 0), ("libero_object_lan", 0)]
    assert list(s["rows"]) == ["clean", "lan"] and s["rows"]["lan"]["rate"] == 1.0
    calls.clear()
    s = run("p", "libero_object", tmp_path, families=["swap"], trials=4)
    assert calls == [("libero_object_swap", 0)]  # clean and lan are reused
    assert list(s["rows"]) == ["clean", "lan", "swap"]  # the stored family stays in the table
    assert (s["seed"], s["trials_per_task"]) == (0, 4)
    calls.clear()
    s = run("p", "libero_object", tmp_path, families=["swap"], trials=4, seed=1)
    assert calls == [("libero_object", 1), ("libero_object_swap", 1)]
    assert list(s["rows"]) == ["clean", "swap"]  # lan of seed 0 is another evaluation
    unseeded = read_json(tmp_path / "lan" / "eval.json")
    unseeded.pop("seed")
    write_json(tmp_path / "lan" / "eval.json", unseeded)
    calls.clear()
    run("p", "libero_object", tmp_path, families=["lan"], trials=4, seed=1)
    assert calls == [("libero_object_lan", 1)]  # a report without a seed is never reused


def _three_tasks(suite):
    return [SimpleNamespace(name=f"t{i}") for i in range(3)]


@pytest.mark.parametrize(("trials", "first"), [(0, 0), (51, 0), (10, 41), (10, -1)])
def test_the_evaluation_refuses_trials_outside_the_50_init_states(tmp_path, trials, first):
    from examples.eval.libero import evaluate

    with pytest.raises(ValueError, match=r"trials|first_init"):
        evaluate(tmp_path, "libero_object", out=tmp_path, trials=trials, first_init=first)


def test_a_stopped_evaluation_resumes_from_its_finished_tasks_and_only_with_its_settings(
    tmp_path, monkeypatch
):
    import examples.envs.libero.env as env
    import examples.eval.libero as ev

    monkeypatch.setattr(
        env, "suite_tasks", lambda suite: [SimpleNamespace(name=f"t{i}") for i in range(3)]
    )
    ran, stop = [], {"at": 2}

    def fake_run_task(job):
        ran.append(job["task"])
        if job["task"] == stop.get("at"):
            del stop["at"]
            raise KeyboardInterrupt  # the first run is stopped during its second task
        ok = [(i + job["task"] + job["seed"]) % 2 == 0 for i in job["inits"]]
        row = {"task": job["task"], "instruction": "x", "inits": job["inits"], "successes": ok}
        return row | {"steps": [1] * len(ok), "success_rate": float(np.mean(ok)), "seconds": 1}

    monkeypatch.setattr(ev, "run_task", fake_run_task)
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "model.safetensors").write_bytes(b"weights")
    (policy / "config.json").write_text('{"trained_states": {"t0": ["placement:3"]}}')
    out = tmp_path / "eval"
    with pytest.raises(KeyboardInterrupt):
        ev.evaluate(policy, "libero_object", out=out, tasks=[0, 2, 1], trials=4)
    assert ran == [0, 2] and sorted(p.name for p in (out / "tasks").iterdir()) == ["task00.json"]
    ran.clear()
    report = ev.evaluate(policy, "libero_object", out=out, tasks=[0, 2, 1], trials=4)
    assert ran == [2, 1]  # task 0 was not run again
    fresh = ev.evaluate(policy, "libero_object", out=tmp_path / "fresh", tasks=[0, 2, 1], trials=4)
    assert report["tasks"] == fresh["tasks"] and [r["task"] for r in report["tasks"]] == [0, 2, 1]
    for kwargs in ({"seed": 1}, {"trials": 5}, {"first_init": 1, "trials": 4}):
        with pytest.raises(ValueError, match="other settings"):
            ev.evaluate(policy, "libero_object", out=out, tasks=[0], **({"trials": 4} | kwargs))
    (policy / "model.safetensors").write_bytes(b"other weights")
    with pytest.raises(ValueError, match="policy_digest"):
        ev.evaluate(policy, "libero_object", out=out, tasks=[0], trials=4)
    with pytest.raises(ValueError, match="distinct indices in \\[0, 3\\)"):
        ev.evaluate(policy, "libero_object", out=out, tasks=[0, 0], trials=4)
    with pytest.raises(ValueError, match="distinct indices"):
        ev.evaluate(policy, "libero_object", out=out, tasks=[3], trials=4)


def test_pooling_two_reports_adds_their_trials_per_task(tmp_path):
    from examples.eval.libero import pool

    def report(inits, successes):
        row = {"task": 0, "instruction": "x", "inits": inits, "successes": successes}
        row |= {"steps": [100] * len(inits), "success_rate": 0.0, "seconds": 5.0}
        keys = {"policy": "p", "suite": "libero_object", "instruction": "benchmark"}
        return keys | {"inputs": "i", "wait_steps": 10, "tasks": [row]}

    a, b = report([0, 1], [True, False]), report([2, 3, 4], [True, True, False])
    out = pool([a, b], tmp_path)
    (row,) = out["tasks"]
    assert row["inits"] == [0, 1, 2, 3, 4] and row["seconds"] == 10.0
    assert out["trials"] == 5 and out["mean_success_rate"] == row["success_rate"] == 0.6
    assert (tmp_path / "eval.json").exists() and "| 5 | **60.0%**" in (
        tmp_path / "table.md"
    ).read_text()
    with pytest.raises(ValueError, match="init states in two reports"):
        pool([a, a], tmp_path)
    with pytest.raises(ValueError, match="differ in suite"):
        pool([a, b | {"suite": "libero_spatial"}], tmp_path)


def test_failures_are_told_apart_by_what_they_moved_and_pool_keeps_the_movements(tmp_path):
    from examples.eval.libero import failure_kinds, format_table, pool

    goal = [["on", "bowl_1", "plate_1"]]
    row = {"task": 0, "instruction": "x", "inits": [0, 1, 2, 3, 4], "goal": goal}
    row |= {"successes": [True, False, False, False, False], "steps": [9] * 5, "seconds": 1.0}
    row["moved"] = [["bowl_1"], ["bowl_1", "plate_1"], ["bowl_2"], [], ["bowl_2", "plate_1"]]
    assert failure_kinds(row) == {"target": 1, "other": 2, "none": 1}  # a success never counts
    assert failure_kinds({**row, "goal": [["open", "drawer_1"]]}) is None
    assert failure_kinds({k: v for k, v in row.items() if k != "moved"}) is None
    keys = {"policy": "p", "suite": "libero_spatial", "instruction": "benchmark"}
    report = keys | {"inputs": "i", "wait_steps": 10, "tasks": [row | {"success_rate": 0.2}]}
    other = {**row, "inits": [5], "successes": [False], "steps": [9], "moved": [[]]}
    pooled = pool([report, report | {"tasks": [other]}], tmp_path)
    assert pooled["tasks"][0]["moved"] == row["moved"] + [[]]
    assert "| 6 | 17% | 1 / 2 / 2 |" in format_table(pooled)
    old = {k: v for k, v in other.items() if k != "moved"}  # written before the movements
    mixed = pool([report, report | {"tasks": [old]}], tmp_path / "mixed")
    assert "moved" not in mixed["tasks"][0] and "nothing moved" not in format_table(mixed)


def test_trial_seeds_are_distinct_and_validated():
    from examples.eval.libero import trial_seed

    seeds = {trial_seed(s, t, i) for s in range(3) for t in range(10) for i in range(50)}
    assert len(seeds) == 3 * 10 * 50
    for bad in [(-1, 0, 0), (0, 1000, 0), (0, 0, 1000), (0, 0, 1.5), (True, 0, 0)]:
        with pytest.raises(ValueError, match="trial_seed"):
            trial_seed(*bad)


def test_an_episode_depends_only_on_its_seed_not_on_what_ran_before():
    import torch

    from examples.eval.libero import _episode

    obs = {
        "robot0_eef_pos": np.zeros(3),
        "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
        "robot0_gripper_qpos": np.zeros(2),
    }

    class Env:  # succeeds once the policy's random action crosses a threshold
        max_steps = 50

        def reset(self, init):
            return obs

        def step(self, action):
            return Step(obs, bool(action[0] > 0.9))

    class Renderer:
        def render(self, views):
            return {v: np.zeros((8, 8, 3), np.uint8) for v in views}

    class Policy:  # samples its actions from torch's global generator, as the head does
        class cfg:
            proprio_history = False

        def reset(self):
            pass

        def select_action(self, batch):
            return torch.rand(1, 7)

    def run(seed, burn):
        torch.rand(burn)  # other trials ran before this one in the worker
        return _episode(Policy(), Env(), Renderer(), 0, None, "x", seed)

    a, b = run(7, 3), run(7, 11)
    assert a == b
    assert {run(s, 0)["steps"] for s in range(6)} != {a["steps"]}  # the seed matters


@pytest.mark.parametrize(
    ("trained", "count"),
    [
        ({"t0": ["placement:0", "placement:1"], "t1": ["placement:7"]}, 0),  # fresh placements
        ({"t1": ["init:2", "init:9"], "t2": ["init:0"]}, 1),  # init 2 of t1 is evaluated
        ({}, None),  # a policy that does not record its states
    ],
)
def test_the_evaluation_counts_and_refuses_states_a_demonstration_started_from(
    tmp_path, monkeypatch, trained, count
):
    import examples.envs.libero.env as env
    import examples.eval.libero as ev
    from examples.datasets.splits import TrainedStateError

    monkeypatch.setattr(
        env, "suite_tasks", lambda suite: [SimpleNamespace(name=f"t{i}") for i in range(3)]
    )
    ran = []

    def fake_run_task(job):
        ran.append(job["task"])
        n = len(job["inits"])
        row = {"task": job["task"], "instruction": "x", "inits": job["inits"], "seconds": 1}
        return row | {"successes": [True] * n, "steps": [1] * n, "success_rate": 1.0}

    monkeypatch.setattr(ev, "run_task", fake_run_task)
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "model.safetensors").write_bytes(b"weights")
    (policy / "config.json").write_text(json.dumps({"trained_states": trained}))
    kw = dict(tasks=[0, 1], trials=4)
    if count:
        with pytest.raises(TrainedStateError, match=r"task t1: \['init:2'\]"):
            ev.evaluate(policy, "libero_object", out=tmp_path / "refused", **kw)
        assert ran == []  # refused before any trial ran
        report = ev.evaluate(
            policy, "libero_object", out=tmp_path / "e", allow_trained_states=True, **kw
        )
    else:
        report = ev.evaluate(policy, "libero_object", out=tmp_path / "e", **kw)
    assert report["trained_states_evaluated"] == count and report["split"] == "test"
    saved = json.loads((tmp_path / "e" / "eval.json").read_text())
    assert saved["trained_states_evaluated"] == count


def test_placement_states_name_the_split_they_come_from():
    from examples.datasets.splits import LIBERO_PLACEMENT_OFFSETS, episode_state, layout_split

    assert (
        episode_state({"placement_seed": 3, "init_index": None, "layout_seed": 3}) == "placement:3"
    )
    assert episode_state({"init_index": 4, "layout_seed": 4}) == "init:4"
    assert episode_state({"layout_seed": 100_007}) == "layout:100007"
    with pytest.raises(ValueError, match="names no starting state"):
        episode_state({"task": "x"})
    assert [layout_split(s) for s in (0, 49_999, 50_000, 99_999, 100_000)] == [
        "train", "train", "validation", "validation", "test"
    ]  # fmt: skip
    assert LIBERO_PLACEMENT_OFFSETS == {"train": 0, "validation": 50_000}
