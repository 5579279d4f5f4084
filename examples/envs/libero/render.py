"""A fast renderer for LIBERO scenes: a render-only copy of the model with decimated meshes.

Glossary: ``H = W`` the image side, ``F`` faces of a mesh.

LIBERO's visual meshes hold about 380k triangles, and the software renderer here is bound by
them: robosuite's own cameras cost about 110 ms a step for agentview + wrist at 128 px.
:class:`LiberoRenderer` copies the simulator's compiled model once, replaces each visual mesh
with a simplified one of at most ``max_faces`` faces (PyPI ``fast-simplification``; texture
coordinates are taken from the nearest original vertex, normals recomputed), and renders that
copy after copying the simulator's ``qpos`` into it and running forward kinematics. Physics
never sees the copy; only the images change (a few grey levels on average).

Views (all upright ``uint8 [H, W, 3]``; depth metric along the camera axis, ``float32
[H, W]``):

* ``main``: LIBERO's ``agentview`` camera (the paper's third-person view);
* ``wrist``: ``robot0_eye_in_hand``;
* ``left`` / ``right``: free cameras at the main camera's distance and elevation, turned
  ``side_angle`` degrees about the vertical through its look-at point (the side views the
  synthesiser learns to predict from ``main``).

The training data and the closed-loop evaluation must use the same renderer.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["LiberoCameras", "LiberoRenderer", "decimate_meshes"]


@dataclass(frozen=True)
class LiberoCameras:
    """The rig: image side, side-view angle (degrees) and the decimation budget."""

    image_size: int = 128
    side_angle: float = 30.0
    max_faces: int = 1500
    look_distance: float = 0.9  # from the agentview camera to its look-at point (metres)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "libero", **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LiberoCameras:
        return cls(**{k: v for k, v in d.items() if k != "kind"})


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.zeros_like(v)
    face = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
    for k in range(3):
        np.add.at(n, f[:, k], face)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _nearest(query: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Index of the nearest of ``points`` for each row of ``query``."""
    from scipy.spatial import cKDTree

    return cKDTree(points).query(query)[1]


def decimate_meshes(model: Any, max_faces: int) -> dict[str, int]:
    """Simplify, in place, every mesh of ``model`` (a ``mujoco.MjModel``) with more than
    ``max_faces`` faces; each keeps its slots, so only the counts shrink.

    Returns:
        ``{"faces_before", "faces_after", "meshes_simplified"}``.
    """
    import fast_simplification

    before, simplified = int(model.mesh_facenum.sum()), 0
    for i in range(model.nmesh):
        nf = int(model.mesh_facenum[i])
        if nf <= max_faces:
            continue
        va, nv = int(model.mesh_vertadr[i]), int(model.mesh_vertnum[i])
        fa = int(model.mesh_faceadr[i])
        verts = np.array(model.mesh_vert[va : va + nv], dtype=np.float64)
        faces = np.array(model.mesh_face[fa : fa + nf], dtype=np.int64)
        # merge duplicated vertices (split at texture seams) so the surface is connected
        uniq, inverse = np.unique(np.round(verts, 6), axis=0, return_inverse=True)
        merged = inverse.reshape(-1)[faces]
        keep = (merged[:, 0] != merged[:, 1]) & (merged[:, 1] != merged[:, 2])
        keep &= merged[:, 0] != merged[:, 2]
        v2, f2 = fast_simplification.simplify(
            uniq.astype(np.float32), merged[keep].astype(np.int32), 1.0 - max_faces / nf
        )
        v2, f2 = np.asarray(v2, dtype=np.float64), np.asarray(f2, dtype=np.int64)
        if len(f2) == 0 or len(f2) >= nf or len(v2) > nv:
            continue
        if len(v2) > int(model.mesh_normalnum[i]):
            continue
        ta, tn = int(model.mesh_texcoordadr[i]), int(model.mesh_texcoordnum[i])
        if ta >= 0 and len(v2) > tn:
            continue
        model.mesh_vert[va : va + len(v2)] = v2
        model.mesh_face[fa : fa + len(f2)] = f2
        na = int(model.mesh_normaladr[i])
        model.mesh_normal[na : na + len(v2)] = _vertex_normals(v2, f2)
        model.mesh_facenormal[fa : fa + len(f2)] = f2
        if ta >= 0:  # each new vertex takes the texture coordinate of the nearest old one
            tex_of_vertex = np.zeros(nv, dtype=np.int64)
            ftex = np.array(model.mesh_facetexcoord[fa : fa + nf], dtype=np.int64)
            tex_of_vertex[faces.reshape(-1)] = ftex.reshape(-1)
            near = _nearest(v2, verts)
            model.mesh_texcoord[ta : ta + len(v2)] = model.mesh_texcoord[ta + tex_of_vertex[near]]
            model.mesh_facetexcoord[fa : fa + len(f2)] = f2
        model.mesh_vertnum[i] = len(v2)
        model.mesh_normalnum[i] = len(v2)
        if ta >= 0:
            model.mesh_texcoordnum[i] = len(v2)
        model.mesh_facenum[i] = len(f2)
        simplified += 1
    return {
        "faces_before": before,
        "faces_after": int(model.mesh_facenum.sum()),
        "meshes_simplified": simplified,
    }


class LiberoRenderer:
    """Renders ``main``, ``wrist``, ``left``, ``right`` (and main's depth) of a LIBERO env.

    Args:
        env: a :class:`examples.envs.libero.env.LiberoEnv`; its model is copied, never changed.
        rig: image size, side-view angle and the decimation budget.
    """

    def __init__(self, env: Any, rig: LiberoCameras | None = None) -> None:
        import mujoco

        self._mj = mujoco
        self.rig = rig or LiberoCameras()
        self.env = env
        self.model = copy.deepcopy(env.model)
        self.decimation = decimate_meshes(self.model, self.rig.max_faces)
        # robosuite hides collision geoms (group 0) and draws visual ones (group 1)
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 0
        self.option.geomgroup[1] = 1
        self.option.geomgroup[2] = 1
        self.option.sitegroup[:] = 0
        self.data = mujoco.MjData(self.model)
        self.model.vis.quality.offsamples = 0
        size = self.rig.image_size
        self._renderer = mujoco.Renderer(self.model, size, size)
        self._depth = mujoco.Renderer(self.model, size, size)
        self._depth.enable_depth_rendering()
        self._side = self._side_cameras()

    def _side_cameras(self) -> dict[str, Any]:
        mj, m = self._mj, self.model
        cam = mj.mj_name2id(m, mj.mjtObj.mjOBJ_CAMERA, "agentview")
        mj.mj_forward(m, self.data)
        pos = np.array(self.data.cam_xpos[cam])
        forward = -np.array(self.data.cam_xmat[cam]).reshape(3, 3)[:, 2]  # cameras look down -z
        lookat = pos + forward * self.rig.look_distance
        rel = pos - lookat
        azimuth = np.degrees(np.arctan2(rel[1], rel[0]))
        elevation = -np.degrees(np.arcsin(rel[2] / np.linalg.norm(rel)))
        cams = {}
        for name, sign in (("left", 1.0), ("right", -1.0)):
            c = mj.MjvCamera()
            c.type = mj.mjtCamera.mjCAMERA_FREE
            c.lookat[:] = lookat
            c.distance = float(np.linalg.norm(rel))
            c.azimuth = float(azimuth + 180.0 + sign * self.rig.side_angle)
            c.elevation = float(elevation)
            cams[name] = c
        return cams

    def sync(self) -> None:
        """Copy the simulator's joint positions and body placements (LIBERO moves its fixtures
        at every reset) into the render copy; forward kinematics."""
        self.model.body_pos[:] = self.env.model.body_pos
        self.model.body_quat[:] = self.env.model.body_quat
        self.data.qpos[:] = self.env.data.qpos
        self.data.mocap_pos[:] = self.env.data.mocap_pos
        self.data.mocap_quat[:] = self.env.data.mocap_quat
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_camlight(self.model, self.data)

    def render(self, views: tuple[str, ...] = ("main", "wrist")) -> dict[str, np.ndarray]:
        """The current state's images (and ``"depth"`` when asked for), after :meth:`sync`."""
        self.sync()
        out: dict[str, np.ndarray] = {}
        for v in views:
            if v == "depth":
                self._depth.update_scene(self.data, camera="agentview", scene_option=self.option)
                out[v] = np.asarray(self._depth.render(), dtype=np.float32)
                continue
            camera = {"main": "agentview", "wrist": "robot0_eye_in_hand"}.get(v)
            if camera is None:
                if v not in self._side:
                    raise ValueError(
                        f"views must be from main, wrist, left, right, depth; got {v!r}"
                    )
                camera = self._side[v]
            self._renderer.update_scene(self.data, camera=camera, scene_option=self.option)
            out[v] = np.array(self._renderer.render())
        return out

    def close(self) -> None:
        """Free both GL contexts now (MuJoCo 2.3's ``Renderer`` has no ``close``; freeing them
        at interpreter exit prints errors)."""
        for r in (self._renderer, self._depth):
            if hasattr(r, "close"):
                r.close()
                continue
            ctx = getattr(r, "_gl_context", None)
            if ctx is not None:
                ctx.make_current()
                r._mjr_context.free()
                ctx.free()
                r._gl_context = None
