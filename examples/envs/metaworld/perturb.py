"""Evaluation-time perturbations of Meta-World episodes (the LIBERO-Plus protocol's families).

A :class:`Perturbation` is a family and a severity (1 mild, 2, 3 strong; 0 none) and a seed.
It changes one thing a policy was never trained on, for one episode, and undoes it after:

=================  ====================================================  =====================
family             what changes                                          severity 1 / 2 / 3
=================  ====================================================  =====================
``camera``         the main camera's azimuth and elevation (sign drawn)  5 / 10 / 20 deg az,
                                                                         half that in elev.
``lighting``       every light's and the headlight's diffuse and         x0.7 / x0.5 / x0.3
                   ambient intensity (dimmed)
``colors``         the floor, table and wall materials' colour, mixed    20% / 40% / 70%
                   toward a drawn colour
``image_noise``    Gaussian noise on every image the policy reads        std 4 / 8 / 16 (uint8)
``initial_state``  the gripper's start position, moved in a drawn        2 / 4 / 8 cm
                   direction
``layout``         object and goal positions drawn outside the training  box x1.25 / x1.5 / x2
                   box, from a box widened about its centre
``instruction``    an unseen paraphrase of the instruction (words the    synonym / new
                   tokenizer never saw)                                  phrasing / + filler
=================  ====================================================  =====================

The simulator changes (camera, lighting, colours, initial state, layout) are made by
:meth:`Perturbation.applied`, a context manager around the episode: it records what it
changes and restores it exactly on exit (``tests/examples/test_perturb.py`` checks the model's
arrays, the cameras and the env's sampling state bit for bit). Image noise and the
instruction are applied to what the policy is given (:meth:`Perturbation.images`,
:meth:`Perturbation.instruction`). The drawn quantities (signs, directions, colours, noise)
come from ``seed`` alone, so an episode's perturbation is reproducible.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from examples.envs.metaworld.tasks import INSTRUCTIONS

if TYPE_CHECKING:
    from examples.envs.metaworld.env import MetaWorldEnv

__all__ = ["FAMILIES", "SEVERITIES", "UNSEEN_INSTRUCTIONS", "Perturbation"]

FAMILIES = (
    "camera",
    "lighting",
    "colors",
    "image_noise",
    "initial_state",
    "layout",
    "instruction",
)
SEVERITIES = (1, 2, 3)

_CAMERA_DEG = {1: 5.0, 2: 10.0, 3: 20.0}
#: The lighting family's factor at each severity (every light's diffuse and ambient colour)
LIGHT_SCALE = {1: 0.7, 2: 0.5, 3: 0.3}
_COLOR_MIX = {1: 0.2, 2: 0.4, 3: 0.7}
_NOISE_STD = {1: 4.0, 2: 8.0, 3: 16.0}
_HAND_OFFSET_M = {1: 0.02, 2: 0.04, 3: 0.08}
_LAYOUT_SCALE = {1: 1.25, 2: 1.5, 3: 2.0}
_BACKGROUND_MATERIALS = ("basic_floor", "table_wood", "wall_metal")

#: Paraphrases outside the training phrasings, per task: severity 1 swaps in a synonym,
#: 2 is a new phrasing, 3 a new phrasing with filler words. Each has a word the training
#: tokenizer never saw (tested).
UNSEEN_INSTRUCTIONS: dict[str, tuple[str, str, str]] = {
    "reach": (
        "reach the target location",
        "bring the hand over to the goal spot",
        "please bring your hand over to the goal spot right now",
    ),
    "push": (
        "shove the puck to the goal",
        "nudge the disc along the table onto the target",
        "okay now nudge the disc along the table onto the target carefully",
    ),
    "pick-place": (
        "lift the puck and place it at the goal",
        "grab the disc and carry it to the target spot",
        "please grab the disc and then carry it over to the target spot",
    ),
    "door-open": (
        "open the gate",
        "swing the door wide using its handle",
        "could you swing the door wide using its handle please",
    ),
    "drawer-open": (
        "open the cabinet drawer",
        "slide the drawer out toward you",
        "go ahead and slide the drawer out toward you gently",
    ),
    "drawer-close": (
        "retract the drawer",
        "slide the drawer back in all the way",
        "please slide the drawer back in all the way now",
    ),
    "button-press-topdown": (
        "press the switch from the top",
        "push down hard on the red switch",
        "now push down hard on the red switch from above please",
    ),
    "peg-insert-side": (
        "insert the stick into the hole",
        "slot the peg sideways into the opening",
        "carefully slot the peg sideways into the opening please",
    ),
    "window-open": (
        "open the pane",
        "slide the glass panel open",
        "please slide the glass panel open for me",
    ),
    "window-close": (
        "close the pane",
        "slide the glass panel shut",
        "please slide the glass panel shut for me",
    ),
}


@dataclass(frozen=True)
class Perturbation:
    """One family at one severity (0: none), with the seed of its drawn quantities.

    Raises:
        ValueError: an unknown family, or a severity outside ``0..3``.
    """

    family: str
    severity: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}; got {self.family!r}")
        if self.severity not in (0, *SEVERITIES):
            raise ValueError(
                f"severity must be 0 (none) or one of {SEVERITIES}; got {self.severity}"
            )

    @property
    def active(self) -> bool:
        return self.severity > 0

    def _rng(self, salt: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, salt, FAMILIES.index(self.family)])

    # ------------------------------------------------------------------ simulator

    @contextlib.contextmanager
    def applied(self, env: MetaWorldEnv) -> Iterator[None]:
        """Apply the simulator-side change to ``env`` for the duration of the block (reset the
        env inside it), then restore exactly what was changed."""
        undo: list[Any] = []
        try:
            if self.active:
                getattr(self, f"_apply_{self.family}", lambda env, undo: None)(env, undo)
            yield
        finally:
            for fn in reversed(undo):
                fn()

    def _apply_camera(self, env: MetaWorldEnv, undo: list) -> None:
        cam = env._cameras["main"]
        old = (cam.azimuth, cam.elevation)
        sign = self._rng(1).choice([-1.0, 1.0], size=2)
        cam.azimuth = old[0] + sign[0] * _CAMERA_DEG[self.severity]
        cam.elevation = old[1] + sign[1] * _CAMERA_DEG[self.severity] / 2

        def restore() -> None:
            cam.azimuth, cam.elevation = old

        undo.append(restore)

    def _apply_lighting(self, env: MetaWorldEnv, undo: list) -> None:
        m, s = env.model, LIGHT_SCALE[self.severity]
        saved = [m.light_diffuse.copy(), m.light_ambient.copy()]
        head = m.vis.headlight
        saved_head = (head.diffuse.copy(), head.ambient.copy())
        m.light_diffuse[:] *= s
        m.light_ambient[:] *= s
        head.diffuse[:] = saved_head[0] * s
        head.ambient[:] = saved_head[1] * s

        def restore() -> None:
            m.light_diffuse[:], m.light_ambient[:] = saved
            head.diffuse[:], head.ambient[:] = saved_head

        undo.append(restore)

    def _apply_colors(self, env: MetaWorldEnv, undo: list) -> None:
        mujoco = _mujoco()
        m, mix = env.model, _COLOR_MIX[self.severity]
        ids = [
            i
            for name in _BACKGROUND_MATERIALS
            if (i := mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, name)) >= 0
        ]
        saved = m.mat_rgba[ids].copy()
        colors = self._rng(2).uniform(0.0, 1.0, size=(len(ids), 3))
        m.mat_rgba[ids, :3] = (1 - mix) * saved[:, :3] + mix * colors

        def restore() -> None:
            m.mat_rgba[ids] = saved

        undo.append(restore)

    def _apply_initial_state(self, env: MetaWorldEnv, undo: list) -> None:
        sim = env._sim
        old = np.array(sim.hand_init_pos, dtype=float).copy()
        direction = self._rng(3).normal(size=3)
        direction /= np.linalg.norm(direction)
        sim.hand_init_pos = old + _HAND_OFFSET_M[self.severity] * direction

        def restore() -> None:
            sim.hand_init_pos = old

        undo.append(restore)

    def _apply_layout(self, env: MetaWorldEnv, undo: list) -> None:
        sim = env._sim
        space = sim._random_reset_space
        low, high = np.asarray(space.low, float), np.asarray(space.high, float)
        centre, half = (low + high) / 2, (high - low) / 2
        scale = _LAYOUT_SCALE[self.severity]
        wide_low, wide_high = centre - scale * half, centre + scale * half
        free = half > 0

        def draw() -> np.ndarray:
            # from the widened box, outside the training box (at least one free coordinate
            # beyond it); the env's own seeded generator, so a layout seed stays reproducible
            vec = sim.np_random.uniform(wide_low, wide_high, size=low.size)
            for _ in range(100):
                if ((vec < low) | (vec > high))[free].any():
                    break
                vec = sim.np_random.uniform(wide_low, wide_high, size=low.size)
            sim._last_rand_vec = vec
            return vec

        had = "_get_state_rand_vec" in vars(sim)
        sim._get_state_rand_vec = draw

        def restore() -> None:
            if had:  # pragma: no cover - nothing else patches it
                return
            del sim._get_state_rand_vec

        undo.append(restore)

    # ------------------------------------------------------------------ policy inputs

    def images(self, views: dict[str, np.ndarray], *, step: int) -> dict[str, np.ndarray]:
        """``views`` with the image noise of this episode's ``step`` (others unchanged)."""
        if self.family != "image_noise" or not self.active:
            return views
        rng = self._rng(1000 + step)
        out = {}
        for name, img in views.items():
            if img.dtype != np.uint8:
                out[name] = img
                continue
            noise = rng.normal(0.0, _NOISE_STD[self.severity], size=img.shape)
            out[name] = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
        return out

    def instruction(self, task: str, phrasing: int) -> str:
        """The instruction the policy is given: an unseen paraphrase for the ``instruction``
        family, else the training phrasing ``phrasing``."""
        if self.family == "instruction" and self.active:
            return UNSEEN_INSTRUCTIONS[task][self.severity - 1]
        return INSTRUCTIONS[task][phrasing % len(INSTRUCTIONS[task])]


def _mujoco():
    from examples.envs.metaworld.env import import_mujoco

    return import_mujoco()
