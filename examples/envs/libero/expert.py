"""A privileged scripted pick-and-place expert for LIBERO, generic over object geometry.

One policy for every task whose BDDL goal is ``(in OBJ REGION)`` or ``(on OBJ TARGET)`` (all of
LIBERO-Object; the pick-and-place tasks of LIBERO-Spatial): it reads the object's and the
target's collision geometry from the simulator (:meth:`LiberoEnv.collision_points`), never a
per-task script.

The plan, each phase a proportional controller on the OSC_POSE deltas with a step limit:

1. ``settle``: a few no-op steps (objects start sunk 1-4 cm into the table and pop up).
2. Grasp choice: the closing axis (a yaw about world z) and the grasp point. An object that
   fits the open hand (at most :attr:`ExpertConfig.max_width` across the closing axis) is
   grasped at its centre, the closing axis along its narrowest horizontal direction; of the
   directions within :attr:`ExpertConfig.width_slack` of the narrowest, the one whose hand
   footprint (:attr:`ExpertConfig.hand_length` x :attr:`ExpertConfig.hand_width`) overlaps the
   fewest points of the neighbours' geometry wins. A wider object (a bowl) is gripped at its
   rim: the grasp point lies :attr:`ExpertConfig.rim_inset` inside the edge, the closing axis
   radial, on the side whose footprint is freest. Grasp height: ``max(bottom + 1.2 cm,
   centre, top - 2.2 cm)`` for a centre grasp, ``top - 2 cm`` at a rim.
3. ``above``: move over the grasp point, at the grasp height plus a clearance, turning the
   hand to the chosen yaw; ``descend``; ``close``.
4. ``lift``: up until the object's bottom clears the target's top by
   :attr:`ExpertConfig.lift_clearance` and has risen :attr:`ExpertConfig.min_lift`;
   ``carry``: over the target (the object, not the hand, centred on it); ``lower``: until
   the object's bottom is :attr:`ExpertConfig.place_height` above the target's top (the rim
   of a basket, the top of a plate); ``release``; ``retreat``.

Options, off by default (the collections in the docs used none): :attr:`ExpertConfig.rim_opening`
approaches a rim with the hand part open, so the outer finger clears a wall close to the
bowl, and :attr:`ExpertConfig.rim_reopen_steps` opens it fully if the descent then stalls;
:attr:`ExpertConfig.integral_gain` adds an integral term near the target of the moves through
free space (``above``, ``carry``), which closes the steady error the arm's controller leaves
at the edge of its workspace, and :attr:`ExpertConfig.integral_descend` and
:attr:`ExpertConfig.integral_lower` add it to ``descend`` and ``lower``;
:attr:`ExpertConfig.lower_step` lets ``lower`` descend faster from high up.

:func:`run_expert` rolls one episode out and reports success by the environment's own check.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from examples.envs.libero.env import LiberoEnv

__all__ = ["ExpertConfig", "PickPlaceExpert", "run_expert"]


@dataclass(frozen=True)
class ExpertConfig:
    """The expert's geometry (metres) and gains."""

    settle_steps: int = 10
    max_width: float = 0.07  # the Panda hand opens to 8 cm
    width_slack: float = 0.01  # directions this close to the narrowest count as narrow
    hand_length: float = 0.21  # the hand's footprint along the closing axis
    hand_width: float = 0.064  # ... and across it
    rim_inset: float = 0.015
    # the fingers' opening (metres) for a rim grasp; None opens the hand fully (8 cm). The
    # gripper is an integrator (each step of open or close moves its command by a quarter of
    # its range), so the expert holds a narrower opening by sending 0 once there
    rim_opening: float | None = None
    # with rim_opening: a descent that has gained less than 2 mm over this many steps (a
    # finger resting on the rim) opens the hand fully for the rest of the descent. 0 = never
    rim_reopen_steps: int = 0
    approach_height: float = 0.08
    lift_clearance: float = 0.03
    min_lift: float = 0.08
    place_height: float = 0.01
    position_gain: float = 10.0  # action per metre of error (1.0 = 5 cm a step at most)
    # action per metre of error summed over a phase's steps, on the moves through free space
    # (above, carry): the arm's controller leaves a steady error of up to 2 cm near the edge of
    # its workspace, which the proportional term alone never closes. 0 = proportional only
    integral_gain: float = 0.0
    integral_limit: float = 0.3  # the integral term's largest action
    integral_zone: float = 0.03  # errors are summed only this close to the target (no wind-up)
    # the integral term on descend too: the steady error there leaves the hand a centimetre
    # above a rim grasp, whose fingers then close over the rim
    integral_descend: bool = False
    # ... and on lower: the hand drifts up to 2 cm sideways as it lowers at the edge of its
    # workspace, which leaves a bowl on a plate's rim
    integral_lower: bool = False
    # lower holds at the release height, moving the object sideways, until its centre lies
    # this close (m, in xy) to the target's centre: a bowl released off centre slides further
    # as it levels on a plate. None = release at the height alone
    place_tolerance: float | None = None
    lower_step: float = 0.05  # the most the lower phase's target lies below the hand (m)
    rotation_gain: float = 2.0  # action per radian of error
    tolerance: float = 0.01
    yaw_tolerance: float = 0.08
    close_steps: int = 12
    release_steps: int = 10
    phase_limit: int = 80  # steps before a phase gives up and the next begins

    def __post_init__(self) -> None:
        for name in ("integral_gain", "integral_limit", "integral_zone"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0; got {getattr(self, name)}")
        if not self.rim_reopen_steps >= 0:
            raise ValueError(f"rim_reopen_steps must be >= 0; got {self.rim_reopen_steps}")
        if not self.lower_step > 0:
            raise ValueError(f"lower_step must be > 0; got {self.lower_step}")
        if self.place_tolerance is not None and not self.place_tolerance > 0:
            raise ValueError(f"place_tolerance must be None or > 0 (m); got {self.place_tolerance}")
        if self.rim_opening is not None and not 0.0 < self.rim_opening <= 0.08:
            raise ValueError(
                f"rim_opening must be None or in (0, 0.08] m (the hand opens to 8 cm); "
                f"got {self.rim_opening}"
            )


def _yaw(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _wrap_half_turn(a: float) -> float:
    """``a`` wrapped into [-pi/2, pi/2): a hand turned by pi grasps the same way."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


def _rotvec(rot: np.ndarray) -> np.ndarray:
    """The rotation vector (axis x angle) of rotation matrix ``rot``."""
    cos = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # angle near pi: the axis from the symmetric part
        w, v = np.linalg.eigh((rot + rot.T) / 2.0)
        axis = v[:, int(np.argmax(w))]
        return axis * angle
    return axis / norm * angle


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _footprint_hits(points: np.ndarray, centre: np.ndarray, yaw: float, cfg: ExpertConfig) -> int:
    """How many ``points`` ([P, 2]) lie inside the hand's footprint at ``centre`` and ``yaw``."""
    if len(points) == 0:
        return 0
    u = np.array([np.cos(yaw), np.sin(yaw)])
    w = np.array([-u[1], u[0]])
    rel = points - centre
    return int(
        np.sum((np.abs(rel @ u) <= cfg.hand_length / 2) & (np.abs(rel @ w) <= cfg.hand_width / 2))
    )


def _densify(points: np.ndarray) -> np.ndarray:
    """Box corners plus the points between them on a 2 cm grid of each box's xy hull, so a
    footprint inside a big box still counts as overlapping it."""
    if len(points) < 2:
        return points
    lo, hi = points.min(0), points.max(0)
    n = np.maximum(np.ceil((hi - lo) / 0.02).astype(int) + 1, 2)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], n[0]), np.linspace(lo[1], hi[1], n[1]))
    return np.concatenate([points, np.stack([gx.ravel(), gy.ravel()], 1)])


class PickPlaceExpert:
    """The scripted expert for one episode of ``env``; call :meth:`act` with each observation.

    Raises:
        ValueError: when the task's goal is not a single ``in`` / ``on`` relation.
    """

    def __init__(self, env: LiberoEnv, cfg: ExpertConfig | None = None) -> None:
        self.env, self.cfg = env, cfg or ExpertConfig()
        goal = env.goal
        if len(goal) != 1 or goal[0][0] not in ("in", "on") or len(goal[0]) != 3:
            raise ValueError(f"the expert handles one (in|on OBJ TARGET) goal; got {goal}")
        relation, self.obj, target = goal[0]
        # a region "basket_1_contain_region" belongs to the object "basket_1"
        self.target = next((o for o in env.objects + env.fixtures if target.startswith(o)), target)
        self.relation = relation
        self.phase, self.phase_steps = "settle", 0
        self.plan: dict[str, Any] = {}
        self.trace: list[str] = []

    # -- geometry -------------------------------------------------------------------------
    def _box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        pts = self.env.collision_points(name)
        return pts.min(0), pts.max(0)

    def _choose_grasp(self) -> None:
        cfg, env = self.cfg, self.env
        pts = env.collision_points(self.obj)
        lo, hi = pts.min(0), pts.max(0)
        centre_xy = (lo[:2] + hi[:2]) / 2
        points = {o: env.collision_points(o) for o in env.objects if o != self.obj}
        others = [  # neighbours tall enough for the hand to hit
            _densify(p[:, :2]) for p in points.values() if p[:, 2].max() > lo[2] + 0.01
        ]
        neighbours = np.concatenate(others) if others else np.zeros((0, 2))
        yaws = np.deg2rad(np.arange(0, 180, 5))
        widths = []
        for a in yaws:
            u = np.array([np.cos(a), np.sin(a)])
            proj = pts[:, :2] @ u
            widths.append(proj.max() - proj.min())
        widths = np.asarray(widths)
        if widths.min() <= cfg.max_width:
            ok = widths <= min(widths.min() + cfg.width_slack, cfg.max_width)
            scores = [
                (_footprint_hits(neighbours, centre_xy, a, cfg), w)
                for a, w, good in zip(yaws, widths, ok, strict=True)
                if good
            ]
            best = min(range(len(scores)), key=lambda i: scores[i])
            yaw = float(yaws[ok][best])
            z = max(lo[2] + 0.012, (lo[2] + hi[2]) / 2, hi[2] - 0.022)
            grasp = np.array([*centre_xy, z])
            kind = "centre"
        else:  # too wide for the hand: grip the rim, closing axis radial
            best_score, grasp, yaw = None, None, 0.0
            hand = env.eef_pose()[0][:2]
            for a in np.deg2rad(np.arange(0, 360, 15)):
                u = np.array([np.cos(a), np.sin(a)])
                reach = (pts[:, :2] - centre_xy) @ u
                point = centre_xy + u * (reach.max() - cfg.rim_inset)
                # the freest side; of equally free ones, the nearest to the hand (far rims
                # lie at the edge of the arm's workspace)
                score = (
                    _footprint_hits(neighbours, point, a, cfg),
                    float(np.linalg.norm(point - hand)),
                )
                if best_score is None or score < best_score:
                    best_score, grasp, yaw = score, point, float(a)
            grasp = np.array([*grasp, hi[2] - 0.02])
            kind = "rim"
        self.plan.update(grasp=grasp, yaw=yaw, kind=kind, obj_bottom=lo[2])

    # -- control --------------------------------------------------------------------------
    def _move(
        self, target: np.ndarray, gripper: float, integrate: bool = False
    ) -> tuple[np.ndarray, bool]:
        cfg = self.cfg
        pos, rot = self.env.eef_pose()
        err = target - pos
        action = np.zeros(7)
        push = err * cfg.position_gain
        if integrate and cfg.integral_gain > 0:
            near = np.linalg.norm(err) < cfg.integral_zone
            self.plan["err_sum"] = self.plan.get("err_sum", np.zeros(3)) + (err if near else 0.0)
            lim = cfg.integral_limit
            push = push + np.clip(self.plan["err_sum"] * cfg.integral_gain, -lim, lim)
        action[:3] = np.clip(push, -1.0, 1.0)
        # the hand pointing down as it started, turned about z to the planned closing axis
        if "orientation" not in self.plan:
            turn = _wrap_half_turn(self.plan["yaw"] - self.plan["start_yaw"])
            self.plan["orientation"] = _rot_z(turn) @ self.plan["down"]
        yaw_err = _wrap_half_turn(self.plan["yaw"] - _yaw(self.env.finger_axis()))
        rv = _rotvec(self.plan["orientation"] @ rot.T)
        action[3:6] = np.clip(rv * cfg.rotation_gain, -1.0, 1.0)
        action[6] = gripper
        reached = np.linalg.norm(err) < cfg.tolerance and abs(yaw_err) < cfg.yaw_tolerance
        return action, reached

    def _approach_grip(self) -> float:
        """The gripper command on the way to the grasp: open, or for a rim grasp with
        :attr:`ExpertConfig.rim_opening`, towards that opening and then held (0)."""
        want = self.cfg.rim_opening
        if want is None or self.plan["kind"] != "rim" or self.plan.get("reopened", False):
            return -1.0
        fingers = self.env.obs["robot0_gripper_qpos"]
        opening = float(fingers[0] - fingers[1])
        if opening > want + 0.005:
            return 1.0
        if opening < want - 0.005:
            return -1.0
        return 0.0

    def _watch_descent(self) -> None:
        """With :attr:`ExpertConfig.rim_reopen_steps`, open the hand fully once the descent
        stalls short of the grasp height (a finger resting on the rim)."""
        n = self.cfg.rim_reopen_steps
        if n == 0 or self.cfg.rim_opening is None or self.plan["kind"] != "rim":
            return
        z = float(self.env.eef_pose()[0][2])
        heights = self.plan.setdefault("descent_z", [])
        heights.append(z)
        short = z - self.plan["grasp"][2] > self.cfg.tolerance
        if short and len(heights) > n and heights[-1 - n] - z < 0.002:
            self.plan["reopened"] = True

    def _next(self, phase: str) -> None:
        self.trace.append(f"{self.phase}:{self.phase_steps}")
        self.phase, self.phase_steps = phase, 0
        self.plan.pop("err_sum", None)  # each phase integrates its own error

    def act(self, obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """The next action ``float32 [7]`` (the observation is read from the env)."""
        cfg, p = self.cfg, self.plan
        self.phase_steps += 1
        timed_out = self.phase_steps > cfg.phase_limit
        open_, closed = -1.0, 1.0
        if self.phase == "settle":
            if self.phase_steps >= cfg.settle_steps:
                _, rot = self.env.eef_pose()
                p["down"], p["start_yaw"] = rot, _yaw(self.env.finger_axis())
                self._choose_grasp()
                self._next("above")
            return np.array([0, 0, 0, 0, 0, 0, open_], dtype=np.float32)
        if self.phase == "above":
            target = p["grasp"] + np.array([0, 0, cfg.approach_height])
            action, done = self._move(target, self._approach_grip(), integrate=True)
            if done or timed_out:
                self._next("descend")
            return action.astype(np.float32)
        if self.phase == "descend":
            self._watch_descent()
            grip = self._approach_grip()
            action, done = self._move(p["grasp"], grip, integrate=cfg.integral_descend)
            if done or timed_out:
                self._next("close")
            return action.astype(np.float32)
        if self.phase == "close":
            action, _ = self._move(p["grasp"], closed)
            if self.phase_steps >= cfg.close_steps:
                lo_t, hi_t = self._box(self.target)
                p["target_top"], p["target_xy"] = hi_t[2], (lo_t[:2] + hi_t[:2]) / 2
                self._next("lift")
            return action.astype(np.float32)
        lo, hi = self._box(self.obj)
        eef, _ = self.env.eef_pose()
        obj_xy = (lo[:2] + hi[:2]) / 2
        offset = obj_xy - eef[:2]  # where the object hangs relative to the hand
        if self.phase == "lift":
            # clear the target's top, and lift at least min_lift (out of a drawer, off a box)
            floor = max(p["target_top"] + cfg.lift_clearance, p["obj_bottom"] + cfg.min_lift)
            rise = floor - lo[2]
            target = eef + np.array([0, 0, float(np.clip(rise, 0.0, 0.05)) + 0.005])
            action, _ = self._move(target, closed)
            if rise <= 0 or timed_out:
                p["carry_z"] = eef[2] + max(rise, 0.0)
                self._next("carry")
            return action.astype(np.float32)
        if self.phase == "carry":
            target = np.array([*(p["target_xy"] - offset), p["carry_z"]])
            action, done = self._move(target, closed, integrate=True)
            if done or timed_out:
                self._next("lower")
            return action.astype(np.float32)
        if self.phase == "lower":
            drop = lo[2] - (p["target_top"] + cfg.place_height)
            # aim 1 cm past the release height: a proportional step never quite arrives
            down = float(np.clip(drop + 0.01, 0.0, cfg.lower_step))
            placed = drop <= 0.003
            if placed and cfg.place_tolerance is not None:  # hold the height, centre sideways
                off_centre = float(np.linalg.norm(obj_xy - p["target_xy"]))
                placed, down = off_centre <= cfg.place_tolerance, 0.0
            target = np.array([*(p["target_xy"] - offset), eef[2] - down])
            action, _ = self._move(target, closed, integrate=cfg.integral_lower)
            if placed or timed_out:
                self._next("release")
            return action.astype(np.float32)
        if self.phase == "release":
            action = np.zeros(7)
            action[6] = open_
            if self.phase_steps >= cfg.release_steps:
                self._next("retreat")
            return action.astype(np.float32)
        action = np.zeros(7)  # retreat: straight up, hand open
        action[2], action[6] = 0.5, open_
        return action.astype(np.float32)


def run_expert(
    env: LiberoEnv,
    init_index: int | None = None,
    *,
    placement_seed: int | None = None,
    max_steps: int | None = None,
    steps_after_success: int = 10,
    cfg: ExpertConfig | None = None,
    on_step: Callable[[int, dict[str, np.ndarray], np.ndarray], None] | None = None,
) -> dict[str, Any]:
    """Roll the expert out from init state ``init_index`` or, given ``placement_seed``
    instead, from that fresh placement (:meth:`LiberoEnv.reset_placement`).

    ``on_step(t, obs, action)`` is called before each step (a collector records there).

    Returns:
        ``{"success", "first_success", "length", "phases", "successes"}`` (``phases``: each
        finished phase with its step count; ``successes``: the check after every step).
    """
    if (init_index is None) == (placement_seed is None):
        raise ValueError(
            f"pass init_index or placement_seed, one of them; got {init_index}, {placement_seed}"
        )
    obs = env.reset(init_index) if placement_seed is None else env.reset_placement(placement_seed)
    expert = PickPlaceExpert(env, cfg)
    limit = env.max_steps if max_steps is None else max_steps
    first = None
    t = 0
    successes = []
    for t in range(limit):
        action = expert.act(obs)
        if on_step is not None:
            on_step(t, obs, action)
        step = env.step(action)
        obs, success = step.obs, step.success
        successes.append(success)
        if success and first is None:
            first = t
        if first is not None and t >= first + steps_after_success:
            break
    return {
        "success": first is not None,
        "first_success": first,
        "length": t + 1,
        "phases": [*expert.trace, f"{expert.phase}:{expert.phase_steps}"],
        "successes": successes,
    }
