"""Meta-World tasks behind one small environment object with reproducible layouts and cameras.

Glossary: ``T`` steps in an episode, ``H = W`` the image side (``MetaWorldCameras.image_size``).

* :class:`MetaWorldEnv` wraps ``gym.make("Meta-World/MT1", env_name=f"{task}-v3")``.
  ``reset(layout_seed)`` chooses the layout (object and goal positions) from ``layout_seed`` alone:
  the same seed gives the same layout, in any env and after any history; other seeds draw new
  layouts. (``reset(seed=k)`` of the gym env does not do this in metaworld 3.1.1: it draws one
  of 50 layouts fixed when the env is made.)
* :class:`MetaWorldCameras` is the camera set: a free main camera, left/right views at the same
  distance and elevation ``side_angle`` degrees around it, and the wrist camera. All images come
  out upright, ``uint8 [H, W, 3]``; depth is metric (metres) along the camera axis, ``float32
  [H, W]``, about 113 on the background.
* :func:`proprio` is the only part of the 39-d observation a policy may see: end-effector xyz
  and gripper opening ``obs[:4]`` (optionally the previous step's too). The object and goal
  entries are privileged.

Making a task's env again in the same process reuses Meta-World's seeded sampling of the
task's 50 stored goals (the same tasks, byte for byte): about 0.3 s instead of 3 s here.

Rendering uses one ``mujoco.Renderer`` per env, created on the first ``render_views`` call, with
multisampling, shadows and reflections off.

GL backend: MuJoCo reads ``MUJOCO_GL`` once, when it is first imported. Importing this module
neither imports ``mujoco`` nor touches the environment; making the first env does (through
:func:`import_mujoco`), and sets ``MUJOCO_GL=egl`` (headless rendering) there only when the
variable is unset and ``mujoco`` is not loaded yet. Set it yourself to choose another backend.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from examples.envs.base import Step
from examples.envs.metaworld.tasks import (
    ACTION_DIM,
    MAX_STEPS,
    OBS_DIM,
    PROPRIO_DIM,
    VIEWS,
    check_task,
)

if TYPE_CHECKING:
    import mujoco

__all__ = [
    "MetaWorldCameras",
    "MetaWorldEnv",
    "expert_for",
    "import_mujoco",
    "make_env",
    "proprio",
]


# Expert class names that do not follow Sawyer<CamelName>V3Policy.
_EXPERT_NAMES = {"peg-insert-side": "SawyerPegInsertionSideV3Policy"}


def expert_for(task: str) -> Any:
    """The scripted expert ``metaworld.policies.Sawyer<CamelName>V3Policy()`` for ``task``.

    Its ``get_action(obs [39]) -> [4]`` may exceed [-1, 1]; the env clips (and so does
    :func:`examples.envs.metaworld.collect.collect`, which records the clipped action).
    """
    check_task(task)
    from metaworld import policies

    name = _EXPERT_NAMES.get(
        task, "Sawyer" + "".join(w.title() for w in task.split("-")) + "V3Policy"
    )
    return getattr(policies, name)()


@dataclass(frozen=True)
class MetaWorldCameras:
    """Cameras for :meth:`MetaWorldEnv.render_views`.

    The main camera is a free ``mujoco.MjvCamera``. MuJoCo puts it at ``lookat - distance *
    forward`` with ``forward = (cos el cos az, cos el sin az, sin el)``: azimuth 90 looks along
    +y (from behind the robot's base), elevation < 0 looks down. The default,
    azimuth 145 and elevation -40 at 1.0 m, stands on the robot's side of the table and to its
    right (+x, -y): the handles of the drawer, door and window face the robot, the peg hole
    faces +x, and from here the arm seldom hides them; the end-effector and the objects of the
    expert episodes stay well inside every view's border.

    Args:
        image_size: H = W of every image, in pixels.
        azimuth: main camera azimuth in degrees.
        elevation: main camera elevation in degrees.
        distance: main camera distance to ``lookat`` in metres.
        lookat: the point the cameras look at, world metres.
        side_angle: the left / right views are the main camera at azimuth -/+ side_angle.
        wrist_camera: name of the model camera used for the "wrist" view.
    """

    image_size: int = 128
    azimuth: float = 145.0
    elevation: float = -40.0
    distance: float = 1.0
    lookat: tuple[float, float, float] = (0.0, 0.65, 0.15)
    side_angle: float = 30.0
    wrist_camera: str = "gripperPOV"

    def __post_init__(self) -> None:
        if not 8 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in [8, 1024]; got {self.image_size}")
        if self.distance <= 0:
            raise ValueError(f"distance must be > 0; got {self.distance}")
        if len(self.lookat) != 3:
            raise ValueError(f"lookat must be (x, y, z); got {self.lookat}")
        object.__setattr__(self, "lookat", tuple(float(v) for v in self.lookat))

    def azimuths(self) -> dict[str, float]:
        """Azimuth in degrees of the free cameras: ``{"main", "left", "right"}``."""
        a, s = self.azimuth, self.side_angle
        return {"main": a, "left": a - s, "right": a + s}

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["lookat"] = list(self.lookat)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MetaWorldCameras:
        return cls(**{**d, "lookat": tuple(d["lookat"])})


def import_mujoco() -> Any:
    """``import mujoco``, with ``MUJOCO_GL`` defaulted to ``egl`` first when it is unset and
    ``mujoco`` is not loaded yet (see the module docstring)."""
    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    return mujoco


_SAMPLED_TASKS: dict[tuple, list] = {}


@contextlib.contextmanager
def _stored_tasks_sampled_once() -> Iterator[None]:
    """Within the block, Meta-World's seeded task sampling is done once per process.

    ``gym.make("Meta-World/MT1", seed=s)`` samples the task's 50 stored goals (50 env resets,
    about 1.6 s, most of making an env) through ``metaworld._make_tasks``. With a seed that is a
    pure function of its arguments (it seeds NumPy's global generator and restores it after),
    so its first result is reused for the same arguments; the list of (immutable) tasks is
    copied each time. Unseeded calls, and Meta-World outside the block, are untouched.
    """
    import metaworld

    original = metaworld._make_tasks

    def sampled_once(classes, args_kwargs, kwargs_override, seed=None):
        if seed is None:
            return original(classes, args_kwargs, kwargs_override, seed=seed)
        key = (tuple(classes.items()), repr(args_kwargs), repr(kwargs_override), seed)
        if key not in _SAMPLED_TASKS:
            _SAMPLED_TASKS[key] = original(classes, args_kwargs, kwargs_override, seed=seed)
        return list(_SAMPLED_TASKS[key])

    metaworld._make_tasks = sampled_once
    try:
        yield
    finally:
        metaworld._make_tasks = original


def _free_camera(rig: MetaWorldCameras, azimuth: float) -> mujoco.MjvCamera:
    mujoco = import_mujoco()
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.azimuth = azimuth
    cam.elevation = rig.elevation
    cam.distance = rig.distance
    cam.lookat[:] = rig.lookat
    return cam


class MetaWorldEnv:
    """One Meta-World MT10 task with seeded layouts and a camera rig; see the module docstring.

    Args:
        task: an MT10 name without the "-v3" suffix, e.g. "drawer-open".
        seed: seeds ``gym.make`` (its 50 stored tasks and spaces). Layouts do not depend on it;
            they come from ``reset(layout_seed)`` alone.
        rig: the cameras for ``render_views``.

    The first env made in a process imports ``mujoco`` (:func:`import_mujoco`): with
    ``MUJOCO_GL`` unset it renders headless through EGL; set ``MUJOCO_GL`` before that to
    choose another backend.
    """

    max_steps: int = MAX_STEPS

    def __init__(
        self, task: str, *, seed: int = 0, rig: MetaWorldCameras = MetaWorldCameras()
    ) -> None:
        import_mujoco()  # before metaworld imports it, so the GL default applies
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers the Meta-World/* envs)

        self.task = check_task(task)
        self.rig = rig
        with _stored_tasks_sampled_once():
            self._env = gym.make(
                "Meta-World/MT1", env_name=f"{task}-v3", seed=seed, disable_env_checker=True
            )
        # The reproducible-layout recipe: stop sampling one of the 50 stored tasks on reset and
        # let the env draw its random vector from its own seeded generator instead.
        self._env.reset()
        self._env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
        self._sim = self._env.unwrapped
        self._sim._freeze_rand_vec = False
        self._sim.seeded_rand_vec = True
        self._renderer: mujoco.Renderer | None = None
        self._cameras: dict[str, mujoco.MjvCamera] = {
            view: _free_camera(rig, az) for view, az in rig.azimuths().items()
        }
        self.layout_seed: int | None = None

    @property
    def model(self) -> mujoco.MjModel:
        return self._sim.model

    @property
    def data(self) -> mujoco.MjData:
        return self._sim.data

    def reset(self, layout_seed: int) -> np.ndarray:
        """Start an episode in the layout of ``layout_seed``; returns obs ``float32 [39]``."""
        self._sim.seed(int(layout_seed))
        obs, _ = self._env.reset()
        # Meta-World moves the goal site (model.site_pos) after its last forward pass, so the
        # derived positions that rendering reads (data.site_xpos) would still show the goal
        # elsewhere in the episode's first image. A forward pass recomputes them from the state
        # and changes no state.
        import_mujoco().mj_forward(self.model, self.data)
        self.layout_seed = int(layout_seed)
        return np.asarray(obs, dtype=np.float32)

    def step(self, action: np.ndarray) -> Step:
        """Apply ``action [4]`` (clipped to [-1, 1] by the env): a :class:`~examples.envs.base.Step`
        with ``obs float32 [39]``, the task's success flag (``info["success"]``), ``done`` at
        ``max_steps`` (Meta-World's ``truncated``; it never sets ``terminated``), the reward and
        the env's info.
        """
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must be [{ACTION_DIM}]; got {tuple(action.shape)}")
        obs, reward, terminated, truncated, info = self._env.step(action)
        info = {**info, "success": bool(info["success"])}
        obs = np.asarray(obs, dtype=np.float32)
        return Step(obs, info["success"], bool(terminated or truncated), float(reward), info)

    def _get_renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            mujoco = import_mujoco()
            size = self.rig.image_size
            vis = self.model.vis
            # No multisampling; it must be set before the renderer makes its GL buffers.
            vis.quality.offsamples = 0
            vis.global_.offwidth = max(vis.global_.offwidth, size)
            vis.global_.offheight = max(vis.global_.offheight, size)
            self._renderer = mujoco.Renderer(self.model, size, size)
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return self._renderer

    def render_views(self, views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Render the current state from the cameras of the rig.

        Args:
            views: the images to render, a subset of ``("main", "left", "right", "wrist",
                "depth")``; None renders all of them.

        Returns:
            ``{"main", "left", "right", "wrist"}`` (those asked for): ``uint8 [H, W, 3]`` RGB,
            upright; ``"depth"``: ``float32 [H, W]`` metric depth of the main view (metres).
        """
        wanted = (*VIEWS, "depth") if views is None else tuple(views)
        unknown = sorted(set(wanted) - {*VIEWS, "depth"})
        if unknown:
            raise ValueError(f"views must be among {(*VIEWS, 'depth')}; got unknown {unknown}")
        r = self._get_renderer()
        out: dict[str, np.ndarray] = {}
        if "main" in wanted or "depth" in wanted:
            r.update_scene(self.data, camera=self._cameras["main"])
            if "main" in wanted:
                out["main"] = r.render()
            if "depth" in wanted:
                r.enable_depth_rendering()
                try:
                    out["depth"] = r.render()  # same scene, read back as depth
                finally:
                    r.disable_depth_rendering()
        for view in ("left", "right"):
            if view in wanted:
                r.update_scene(self.data, camera=self._cameras[view])
                out[view] = r.render()
        if "wrist" in wanted:
            r.update_scene(self.data, camera=self.rig.wrist_camera)
            out["wrist"] = r.render()
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    def __enter__(self) -> MetaWorldEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_env(
    task: str, *, seed: int = 0, rig: MetaWorldCameras = MetaWorldCameras()
) -> MetaWorldEnv:
    """A :class:`MetaWorldEnv` for ``task`` (a Meta-World name such as "drawer-open")."""
    return MetaWorldEnv(task, seed=seed, rig=rig)


def proprio(obs: Any, prev_obs: Any = None, oracle_dims: tuple[int, ...] = ()) -> Any:
    """The policy's view of the robot state: ``obs[..., :4]`` (end-effector xyz, gripper).

    Args:
        obs: ``[..., 39]`` observations (numpy or torch).
        prev_obs: the previous step's ``[..., 39]``; when given, its step state is appended.
            At an episode's first step pass ``obs`` itself, which is Meta-World's own
            convention (its frame-stacked ``obs[18:22]`` equals the previous ``obs[:4]``, and
            equals ``obs[:4]`` right after a reset).
        oracle_dims: indices of the simulator's state appended to each step's ``obs[:4]``
            (:attr:`examples.policies.multiview.configuration.PolicyConfig.oracle_state_dims`:
            an oracle outside the paper's setting; ``()``: none).

    Returns:
        ``[..., 4 + K]``, or ``[..., 2 (4 + K)]`` with ``prev_obs`` (``K = len(oracle_dims)``);
        the same array type as ``obs``.
    """
    if obs.shape[-1] != OBS_DIM:
        raise ValueError(f"obs must be [..., {OBS_DIM}]; got {tuple(obs.shape)}")
    bad = [i for i in oracle_dims if not 0 <= i < OBS_DIM]
    if bad:
        raise ValueError(f"oracle_dims must index the {OBS_DIM}-d observation; got {bad}")
    if prev_obs is not None and prev_obs.shape != obs.shape:
        raise ValueError(
            f"prev_obs must have obs's shape {tuple(obs.shape)}; got {tuple(prev_obs.shape)}"
        )
    if isinstance(obs, np.ndarray):
        cat = lambda parts: np.concatenate(parts, axis=-1)
    else:
        import torch

        cat = lambda parts: torch.cat(parts, dim=-1)
    dims = list(oracle_dims)

    def step(o: Any) -> Any:
        return cat([o[..., :PROPRIO_DIM], o[..., dims]]) if dims else o[..., :PROPRIO_DIM]

    return step(obs) if prev_obs is None else cat([step(obs), step(prev_obs)])
