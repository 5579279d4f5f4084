import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

pytest.importorskip("pytorch_kinematics")
pytest.importorskip("pybullet_data")

from geometry.sim.kinematics import RobotKinematics, panda_urdf_path, rotation_error

F64 = torch.float64
PK_TOL = 1e-6  # pytorch-kinematics parses the URDF's origins in float32


@pytest.fixture(scope="module")
def panda():
    return RobotKinematics.panda(dtype=F64)


def _rot(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _tf(r=None, t=(0, 0, 0)):
    m = np.eye(4)
    m[:3, :3] = np.eye(3) if r is None else r
    m[:3, 3] = t
    return m


def urdf_fk(q, end="panda_hand"):
    """FK written from the URDF's joint origins and axes (numpy, independent of pk)."""
    root = ET.parse(panda_urdf_path()).getroot()
    by_child = {j.find("child").get("link"): j for j in root.iter("joint")}
    chain, link = [], end
    while link in by_child:
        j = by_child[link]
        chain.append(j)
        link = j.find("parent").get("link")
    t, i = np.eye(4), 0
    for j in reversed(chain):
        o = j.find("origin")
        xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
        r, p, y = (float(v) for v in o.get("rpy", "0 0 0").split())
        rpy = _rot((0, 0, 1), y) @ _rot((0, 1, 0), p) @ _rot((1, 0, 0), r)
        t = t @ _tf(rpy, xyz)
        if j.get("type") == "revolute":
            axis = [float(v) for v in j.find("axis").get("xyz").split()]
            t = t @ _tf(_rot(axis, q[i]))
            i += 1
    return t


# Franka's published modified (Craig) DH parameters: a, d, alpha per joint, then the flange
DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
]


def dh_fk(q):
    """The flange (panda_link8) pose from Franka's DH table."""
    t = np.eye(4)
    for (a, d, alpha), th in zip([*DH, (0.0, 0.107, 0.0)], [*q, 0.0]):
        t = t @ _tf(_rot((1, 0, 0), alpha)) @ _tf(t=(a, 0, 0))
        t = t @ _tf(_rot((0, 0, 1), th)) @ _tf(t=(0, 0, d))
    return t


def random_q(robot, n, seed, margin=0.0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.lower + margin, robot.upper - margin
    return lo + (hi - lo) * torch.rand(n, robot.dof, generator=g, dtype=F64)


def test_zero_configuration(panda):
    assert panda.dof == 7 and panda.joint_names[0] == "panda_joint1"
    t = panda.fk(torch.zeros(7, dtype=F64)).numpy()
    # the hand sits 0.088 m forward, 0.333 + 0.316 + 0.384 - 0.107 m up, pointing down,
    # turned -45 degrees about its axis
    np.testing.assert_allclose(t[:3, 3], [0.088, 0.0, 0.926], atol=1e-9)
    c = math.sqrt(0.5)
    np.testing.assert_allclose(t[:3, :3], [[c, c, 0], [c, -c, 0], [0, 0, -1]], atol=1e-9)
    np.testing.assert_allclose(t, urdf_fk(np.zeros(7)), atol=PK_TOL)


def test_ready_pose_matches_the_dh_table():
    """Franka's 'ready' pose, and FK of the flange from the DH table."""
    robot = RobotKinematics.panda(end_link="panda_link8", dtype=F64)
    q = [0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4]
    t = robot.fk(torch.tensor(q, dtype=F64)).numpy()
    np.testing.assert_allclose(t, dh_fk(q), atol=PK_TOL)
    np.testing.assert_allclose(t[:3, 3], [0.307, 0.0, 0.590], atol=5e-4)


@given(seed=st.integers(0, 10_000))
def test_fk_matches_urdf_and_dh_for_random_configurations(panda, seed):
    q = random_q(panda, 1, seed)[0]
    np.testing.assert_allclose(panda.fk(q).numpy(), urdf_fk(q.numpy()), atol=PK_TOL)
    flange = urdf_fk(q.numpy(), end="panda_link8")
    np.testing.assert_allclose(flange, dh_fk(q.numpy()), atol=1e-9)


def test_chunks_and_other_inputs(panda):
    q = random_q(panda, 2 * 5, 0).reshape(2, 5, 7)
    t = panda.fk(q)
    assert t.shape == (2, 5, 4, 4)
    torch.testing.assert_close(t[1, 3], panda.fk(q[1, 3]))
    jac = panda.jacobian(q)
    assert jac.shape == (2, 5, 6, 7)
    torch.testing.assert_close(jac[1, 3], panda.jacobian(q[1, 3]))  # a chunk = its elements
    f32 = RobotKinematics.panda()
    assert f32.fk(q.float()).dtype == torch.float32
    torch.testing.assert_close(f32.fk(q.float()).double(), t, atol=1e-5, rtol=0)
    text = RobotKinematics(panda_urdf_path().read_text(), end_link="panda_hand", dtype=F64)
    torch.testing.assert_close(text.fk(q), t)
    with pytest.raises(ValueError, match="q"):
        panda.fk(torch.zeros(2, 6, dtype=F64))
    with pytest.raises(ValueError, match="goal"):
        panda.ik(torch.zeros(2, 3, 4, dtype=F64))


@given(seed=st.integers(0, 10_000))
def test_jacobian_matches_finite_differences(panda, seed):
    q = random_q(panda, 1, seed, margin=1e-3)[0]
    jac, pose = panda.jacobian(q, return_pose=True)
    h = 1e-6
    cols = []
    for i in range(7):
        dq = torch.zeros(7, dtype=F64)
        dq[i] = h
        tp, tm = panda.fk(q + dq), panda.fk(q - dq)
        lin = (tp[:3, 3] - tm[:3, 3]) / (2 * h)
        ang = rotation_error(tp[:3, :3], tm[:3, :3]) / (2 * h)  # base-frame angular velocity
        cols.append(torch.cat([lin, ang]))
    torch.testing.assert_close(jac, torch.stack(cols, dim=1), atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(pose, panda.fk(q))


def test_ik_then_fk_returns_the_goal(panda):
    q_true = random_q(panda, 48, 1, margin=0.05)
    goal = panda.fk(q_true)
    res = panda.ik(goal, num_restarts=8, generator=torch.Generator().manual_seed(0))
    assert res.q.shape == (48, 7) and res.converged.shape == (48,)
    assert res.converged.float().mean() >= 0.9
    reached = panda.fk(res.q[res.converged])
    torch.testing.assert_close(reached[:, :3, 3], goal[res.converged][:, :3, 3], atol=1e-4, rtol=0)
    rot = rotation_error(goal[res.converged][:, :3, :3], reached[:, :3, :3]).norm(dim=-1)
    assert rot.max() < 1e-3
    assert (res.q >= panda.lower - 1e-12).all() and (res.q <= panda.upper + 1e-12).all()
    # started at the answer, it stays there
    again = panda.ik(goal[:4], q0=q_true[:4], num_restarts=1, max_iters=5)
    assert again.converged.all()
    torch.testing.assert_close(again.q, q_true[:4], atol=1e-6, rtol=0)


def test_chunk_diagnostics(panda):
    lo, hi = panda.lower, panda.upper
    mid = (lo + hi) / 2
    steps = torch.linspace(0, 1, 10, dtype=F64)[:, None]
    line = mid + steps * (hi - mid) * 0.5  # constant joint velocity: zero jerk
    still = mid.expand(10, 7)
    bad = still.clone()
    bad[3, 0] = hi[0] + 0.2  # one joint 0.2 rad past its upper limit, at one step
    bad[4, 3] = lo[3] - 0.1
    q = torch.stack([line, still, bad])
    d = panda.chunk_diagnostics(q, dt=0.05)
    assert d.joint_jerk[0] == pytest.approx(0.0, abs=1e-6)
    assert d.joint_jerk[2] > 0
    assert d.path_length[1] == 0 and d.path_length[0] > 0
    pos = panda.fk(line)[:, :3, 3]
    assert d.path_length[0] == pytest.approx((pos[1:] - pos[:-1]).norm(dim=-1).sum().item())
    assert d.limit_violations.tolist() == [0, 0, 2]
    assert d.max_violation[2] == pytest.approx(0.2)
    s = d.summary()
    assert s["violating_chunks"] == pytest.approx(1 / 3)
    short = panda.chunk_diagnostics(q[:, :3])
    assert torch.isnan(short.joint_jerk).all()
    torch.testing.assert_close(panda.clamp(bad), panda.clamp(panda.clamp(bad)))
    assert (panda.limit_violation(panda.clamp(bad)) == 0).all()
