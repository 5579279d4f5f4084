"""Pinhole cameras and camera rigs for multi-view scenes.

Conventions: OpenCV camera axes (``x`` right, ``y`` down, ``z`` forward), pixel centres at
``(u + 0.5, v + 0.5)``, ``cam_to_world [4, 4]`` maps camera to world coordinates (metres, ``z``
up). Side views are the main camera rotated about the vertical axis through the scene centre by
``-angle, +angle, -2 angle, ...`` (left first), so each looks at the centre from the same distance
and height.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass
class Camera:
    """A pinhole camera.

    Attributes:
        K: ``[3, 3]`` intrinsics (pixels).
        cam_to_world: ``[4, 4]`` pose, OpenCV axes.
        height: image rows ``H``.
        width: image columns ``W``.
    """

    K: np.ndarray
    cam_to_world: np.ndarray
    height: int
    width: int

    @classmethod
    def look_at(
        cls,
        eye: Sequence[float],
        target: Sequence[float],
        *,
        up: Sequence[float] = (0.0, 0.0, 1.0),
        fov_deg: float = 60.0,
        size: int | Sequence[int] = 64,
    ) -> Camera:
        """A camera at ``eye`` looking at ``target`` with a horizontal field of view.

        Args:
            eye: ``[3]`` camera centre (world).
            target: ``[3]`` the point on the optical axis.
            up: ``[3]`` world up (the image's ``-y`` leans towards it).
            fov_deg: horizontal field of view in degrees.
            size: ``W = H`` or ``(H, W)``.
        """
        h, w = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
        forward = target - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("the viewing direction is parallel to up: choose another up")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([right, down, forward], axis=1)
        pose[:3, 3] = eye
        f = 0.5 * w / math.tan(math.radians(fov_deg) / 2)
        k = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
        return cls(k, pose, h, w)

    @property
    def center(self) -> np.ndarray:
        """``[3]`` camera centre (world)."""
        return self.cam_to_world[:3, 3]

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel rays, row-major.

        Returns:
            ``origins [H*W, 3]`` and ``directions [H*W, 3]`` (world), each direction scaled so
            its camera ``z`` is 1: the hit at ``origin + t * direction`` has z-depth ``t``.
        """
        v, u = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        pix = np.stack([u + 0.5, v + 0.5, np.ones_like(u, dtype=np.float64)], axis=-1)
        d_cam = pix.reshape(-1, 3) @ np.linalg.inv(self.K).T
        d_world = d_cam @ self.cam_to_world[:3, :3].T
        origins = np.broadcast_to(self.center, d_world.shape).copy()
        return origins, d_world

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points ``[n, 3]`` -> pixel coordinates ``[n, 2]`` (u, v) and z-depth ``[n]``."""
        world_to_cam = np.linalg.inv(self.cam_to_world)
        p = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        uv = (p @ self.K.T)[:, :2] / p[:, 2:3]
        return uv, p[:, 2]


def backproject(camera: Camera, depth: np.ndarray, *, valid_only: bool = True) -> np.ndarray:
    """Lift a z-depth image to world points.

    Args:
        camera: the camera that rendered ``depth``.
        depth: ``[H, W]`` z-depth (0 = invalid).
        valid_only: return only the points of pixels with ``depth > 0``.

    Returns:
        ``[n, 3]`` world points (``n = H*W`` when not ``valid_only``), row-major.
    """
    if depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"depth must be [{camera.height}, {camera.width}] for this camera; got {depth.shape}"
        )
    origins, dirs = camera.rays()
    d = depth.reshape(-1)
    pts = origins + dirs * d[:, None]
    return pts[d > 0] if valid_only else pts


def rotate_about_vertical(camera: Camera, angle_deg: float, center: Sequence[float]) -> Camera:
    """The camera rotated by ``angle_deg`` about the world ``z`` axis through ``center``."""
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1]])
    c = np.asarray(center, dtype=np.float64)
    pose = camera.cam_to_world.copy()
    pose[:3, :3] = rot @ pose[:3, :3]
    pose[:3, 3] = rot @ (pose[:3, 3] - c) + c
    return Camera(camera.K.copy(), pose, camera.height, camera.width)


def side_offsets(num_views: int) -> list[int]:
    """Multiples of the rig angle for ``num_views`` side views: ``-1, +1, -2, +2, ...``."""
    return [(-1 if i % 2 == 0 else 1) * (i // 2 + 1) for i in range(num_views)]


@dataclass
class CameraRig:
    """A main camera and ``V`` side cameras rotated about the scene centre.

    Attributes:
        main: the main camera.
        sides: ``V`` side cameras.
        side_angles_deg: their rotation about the vertical axis, degrees.
        center: ``[3]`` the scene centre the rig turns around.
    """

    main: Camera
    sides: list[Camera]
    side_angles_deg: list[float]
    center: np.ndarray

    @property
    def cameras(self) -> list[Camera]:
        """``[main, *sides]``."""
        return [self.main, *self.sides]


def camera_rig(
    center: Sequence[float] = (0.0, 0.0, 0.0),
    *,
    distance: float = 1.5,
    elevation_deg: float = 40.0,
    azimuth_deg: float = -90.0,
    angle_deg: float = 30.0,
    num_views: int = 2,
    fov_deg: float = 60.0,
    size: int | Sequence[int] = 64,
) -> CameraRig:
    """A main camera on a sphere around ``center`` plus ``num_views`` rotated side cameras.

    Args:
        center: ``[3]`` the point every camera looks at.
        distance: camera distance from ``center`` (metres).
        elevation_deg: the main camera's elevation above the horizontal plane.
        azimuth_deg: its azimuth (0 = on ``+x``; -90 = on ``-y``, looking along ``+y``).
        angle_deg: the rig angle between neighbouring views.
        num_views: side views ``V``.
        fov_deg: horizontal field of view.
        size: ``W = H`` or ``(H, W)``.
    """
    c = np.asarray(center, dtype=np.float64)
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    eye = c + distance * np.array(
        [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
    )
    main = Camera.look_at(eye, c, fov_deg=fov_deg, size=size)
    angles = [float(angle_deg * k) for k in side_offsets(num_views)]
    sides = [rotate_about_vertical(main, a, c) for a in angles]
    return CameraRig(main, sides, angles, c)
