"""Seeded tabletop scenes with trimesh, camera rigs, ray-cast metric depth and shaded RGB.

Glossary: H x W image size, V side views, F mesh faces, n samples, K ``[3, 3]`` pinhole
intrinsics, ``cam_to_world [4, 4]`` a camera's pose.

Conventions:

- world: metres, ``z`` up; the table top lies at ``z = 0`` centred on the origin, inside a room
  (floor at the table legs' feet, four walls) so that almost every ray hits something;
- cameras: OpenCV axes (``x`` right, ``y`` down, ``z`` forward), pixel centres at
  ``(u + 0.5, v + 0.5)``; ``cam_to_world`` maps camera to world coordinates;
- depth: metric *z-depth* along the optical axis (not the distance along the ray), ``0`` where a
  ray hits nothing (invalid);
- side views: the main camera rotated about the vertical axis through the scene centre by
  ``-angle, +angle, -2 angle, ...`` (left first: a positive rotation moves the camera to its
  right), so each still looks at the centre from the same distance and height.

Depth is ray cast with trimesh's embree backend (``embreex``): 64 x 64 in about 1 ms, versus
seconds with the pure-Python fallback (a warning says so). The RGB image is Lambertian shading of
per-face colours under one directional light plus ambient light; no shadows, no texture.

Data sets are safetensors shards (``shard-00000.safetensors``, ...) plus ``manifest.json``
(counts, shard checksums, the generating config), written atomically; see
:func:`write_scene_dataset` and :func:`read_scene_dataset`.

trimesh is the ``scenes`` extra (``pip install 'aml-g3t[scenes]'``: trimesh, embreex, rtree)
and is imported only when a scene is built.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from geometry.checkpoint import load_tensors, read_json, save_tensors, sha256_file, write_json

__all__ = [
    "Camera",
    "CameraRig",
    "Rendering",
    "Scene",
    "backproject",
    "camera_rig",
    "make_tabletop_scene",
    "read_scene_dataset",
    "render",
    "render_sample",
    "rotate_about_vertical",
    "write_scene_dataset",
]

SCENES_INSTALL = "install the scenes extra: pip install 'aml-g3t[scenes]' (trimesh, embreex, rtree)"
MANIFEST = "manifest.json"
FORMAT = "geometry.scenes/1"
PRIMITIVES = ("box", "sphere", "cylinder", "cone", "capsule")
LIGHT = (0.35, -0.45, 0.82)  # direction towards the light, world frame
AMBIENT = 0.35
BACKGROUND = (0.8, 0.85, 0.9)


def _trimesh() -> Any:
    try:
        import trimesh
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(f"geometry.scenes needs trimesh: {SCENES_INSTALL}") from e
    return trimesh


# ----------------------------------------------------------------------------- cameras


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


# ----------------------------------------------------------------------------- scenes


@dataclass
class Scene:
    """A tabletop scene: one mesh with a colour and an object id per face.

    Attributes:
        mesh: the ``trimesh.Trimesh`` of everything (room, table, objects).
        face_colors: ``[F, 3]`` float RGB in [0, 1].
        face_object: ``[F]`` int, 0 = room, 1 = table, ``2 + i`` = object ``i``.
        center: ``[3]`` the scene centre (the table top's centre).
        table_size: ``(x, y)`` of the table top, metres.
        objects: one dict per object (``kind``, ``size``, ``position``, ``yaw``, ``color``).
    """

    mesh: Any
    face_colors: np.ndarray
    face_object: np.ndarray
    center: np.ndarray
    table_size: tuple[float, float]
    objects: list[dict[str, Any]] = field(default_factory=list)


def _primitive(kind: str, size: float, rng: np.random.Generator) -> tuple[Any, float, float]:
    """A primitive resting on ``z = 0``, centred on the z axis: (mesh, height, footprint r)."""
    tm = _trimesh()
    if kind == "box":
        ext = size * rng.uniform(0.5, 1.0, size=3)
        m = tm.creation.box(extents=ext)
        height, radius = ext[2], 0.5 * math.hypot(ext[0], ext[1])
    elif kind == "sphere":
        r = 0.5 * size
        m = tm.creation.icosphere(subdivisions=2, radius=r)
        height, radius = 2 * r, r
    elif kind == "cylinder":
        r, height = 0.5 * size * rng.uniform(0.4, 1.0), size * rng.uniform(0.6, 1.6)
        m = tm.creation.cylinder(radius=r, height=height, sections=24)
        radius = r
    elif kind == "cone":
        r, height = 0.5 * size * rng.uniform(0.5, 1.0), size * rng.uniform(0.8, 1.6)
        m = tm.creation.cone(radius=r, height=height, sections=24)
        radius = r
    elif kind == "capsule":
        r, length = 0.5 * size * rng.uniform(0.4, 0.8), size * rng.uniform(0.4, 1.0)
        m = tm.creation.capsule(height=length, radius=r, count=(12, 12))
        height, radius = length + 2 * r, r
    else:
        raise ValueError(f"kind must be one of {PRIMITIVES}; got {kind!r}")
    lo = m.bounds[0][2]
    m.apply_translation((0, 0, -lo))
    return m, float(height), float(radius)


def _color(rng: np.random.Generator, *, saturated: bool = True) -> np.ndarray:
    import colorsys

    h = rng.uniform()
    s = rng.uniform(0.5, 0.95) if saturated else rng.uniform(0.05, 0.3)
    v = rng.uniform(0.55, 1.0) if saturated else rng.uniform(0.45, 0.8)
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def make_tabletop_scene(
    seed: int,
    *,
    num_objects: tuple[int, int] = (3, 7),
    object_size: tuple[float, float] = (0.06, 0.22),
    kinds: Sequence[str] = PRIMITIVES,
    table_height: float = 0.75,
    room_size: float = 4.0,
) -> Scene:
    """A seeded tabletop scene: a room, a table, random primitives on it.

    Random per seed: the table's size and colour, the room's colours, the number of objects
    (inclusive range), and per object its kind, size (``object_size`` range, metres), colour,
    position on the table (non-overlapping footprints where possible) and yaw.

    Args:
        seed: the scene's seed (the same seed gives the same scene).
        num_objects: inclusive range of the object count.
        object_size: range of an object's characteristic size.
        kinds: the primitives to draw from.
        table_height: height of the table top above the floor.
        room_size: the side of the square room.

    Returns:
        A :class:`Scene`.
    """
    tm = _trimesh()
    rng = np.random.default_rng(seed)
    parts: list[tuple[Any, np.ndarray, int]] = []

    # room: floor and four walls, all faces pointing inwards do not matter for ray casting
    wall_h, t = 3.0, 0.05
    floor = tm.creation.box(extents=(room_size, room_size, t))
    floor.apply_translation((0, 0, -table_height - t / 2))
    parts.append((floor, _color(rng, saturated=False), 0))
    wall_color = _color(rng, saturated=False)
    for ax, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
        ext = [room_size, room_size, wall_h]
        ext[ax] = t
        wall = tm.creation.box(extents=ext)
        pos = [0.0, 0.0, -table_height + wall_h / 2]
        pos[ax] = sign * room_size / 2
        wall.apply_translation(pos)
        parts.append((wall, wall_color * rng.uniform(0.85, 1.0), 0))

    # table: a top and four legs
    tx, ty = float(rng.uniform(0.9, 1.4)), float(rng.uniform(0.6, 1.0))
    top_t, leg = 0.04, 0.05
    table_color = _color(rng) * 0.7
    top = tm.creation.box(extents=(tx, ty, top_t))
    top.apply_translation((0, 0, -top_t / 2))
    parts.append((top, table_color, 1))
    for sx in (-1, 1):
        for sy in (-1, 1):
            lg = tm.creation.box(extents=(leg, leg, table_height - top_t))
            lg.apply_translation(
                (sx * (tx / 2 - leg), sy * (ty / 2 - leg), -top_t - (table_height - top_t) / 2)
            )
            parts.append((lg, table_color, 1))

    # objects
    objects: list[dict[str, Any]] = []
    placed: list[tuple[float, float, float]] = []
    count = int(rng.integers(num_objects[0], num_objects[1] + 1))
    for i in range(count):
        kind = str(kinds[int(rng.integers(len(kinds)))])
        size = float(rng.uniform(*object_size))
        mesh, height, radius = _primitive(kind, size, rng)
        xy = None
        for _ in range(30):
            cand = (
                rng.uniform(-tx / 2 + radius, tx / 2 - radius),
                rng.uniform(-ty / 2 + radius, ty / 2 - radius),
            )
            if all(math.dist(cand, p[:2]) > radius + p[2] + 0.01 for p in placed):
                xy = cand
                break
        if xy is None:  # no free spot: let it overlap rather than loop forever
            xy = cand
        yaw = float(rng.uniform(0, 2 * math.pi))
        mesh.apply_transform(tm.transformations.rotation_matrix(yaw, (0, 0, 1)))
        mesh.apply_translation((xy[0], xy[1], 0.0))
        color = _color(rng)
        parts.append((mesh, color, 2 + i))
        placed.append((float(xy[0]), float(xy[1]), radius))
        objects.append(
            dict(
                kind=kind,
                size=size,
                height=height,
                position=[float(xy[0]), float(xy[1])],
                yaw=yaw,
                color=color.tolist(),
            )
        )

    mesh = tm.util.concatenate([p[0] for p in parts])
    face_colors = np.concatenate([np.tile(p[1], (len(p[0].faces), 1)) for p in parts])
    face_object = np.concatenate([np.full(len(p[0].faces), p[2]) for p in parts])
    return Scene(mesh, face_colors.astype(np.float32), face_object, np.zeros(3), (tx, ty), objects)


# ----------------------------------------------------------------------------- rendering


@dataclass
class Rendering:
    """What :func:`render` returns.

    Attributes:
        rgb: ``[H, W, 3]`` float32 in [0, 1].
        depth: ``[H, W]`` float32 z-depth in metres, 0 where nothing was hit.
        object_id: ``[H, W]`` int, the hit face's object (-1 = nothing).
        normal: ``[H, W, 3]`` float32 world normals facing the camera (0 = nothing).
    """

    rgb: np.ndarray
    depth: np.ndarray
    object_id: np.ndarray
    normal: np.ndarray


_warned_no_embree = False


def _intersector(mesh: Any) -> Any:
    global _warned_no_embree
    ray = mesh.ray
    if "embree" not in type(ray).__module__ and not _warned_no_embree:
        _warned_no_embree = True
        warnings.warn(
            "trimesh is ray casting without embree (thousands of times slower): " + SCENES_INSTALL,
            stacklevel=3,
        )
    return ray


def render(
    mesh_or_scene: Any,
    camera: Camera,
    *,
    face_colors: np.ndarray | None = None,
    light: Sequence[float] = LIGHT,
    ambient: float = AMBIENT,
    background: Sequence[float] = BACKGROUND,
) -> Rendering:
    """Ray cast one view: metric z-depth and a Lambertian-shaded RGB image.

    Args:
        mesh_or_scene: a :class:`Scene` or a ``trimesh.Trimesh``.
        camera: the camera.
        face_colors: ``[F, 3]`` per-face RGB for a bare mesh (default mid grey).
        light: ``[3]`` direction towards the light (world).
        ambient: ambient share of the shading, in [0, 1].
        background: RGB where no face is hit.

    Returns:
        A :class:`Rendering`.
    """
    if isinstance(mesh_or_scene, Scene):
        mesh, face_colors = mesh_or_scene.mesh, mesh_or_scene.face_colors
        face_object = mesh_or_scene.face_object
    else:
        mesh = mesh_or_scene
        face_object = np.zeros(len(mesh.faces), dtype=np.int64)
        if face_colors is None:
            face_colors = np.full((len(mesh.faces), 3), 0.6, dtype=np.float32)
    if face_colors.shape != (len(mesh.faces), 3):
        raise ValueError(f"face_colors must be [{len(mesh.faces)}, 3]; got {face_colors.shape}")
    h, w = camera.height, camera.width
    origins, dirs = camera.rays()
    locs, index_ray, index_tri = _intersector(mesh).intersects_location(
        origins, dirs, multiple_hits=False
    )
    forward = camera.cam_to_world[:3, 2]
    depth = np.zeros(h * w)
    depth[index_ray] = (locs - origins[index_ray]) @ forward
    object_id = np.full(h * w, -1, dtype=np.int64)
    object_id[index_ray] = face_object[index_tri]
    normal = np.zeros((h * w, 3))
    n = mesh.face_normals[index_tri]
    n = np.where(((n * dirs[index_ray]).sum(-1) > 0)[:, None], -n, n)  # face the camera
    normal[index_ray] = n
    lvec = np.asarray(light, dtype=np.float64)
    lvec = lvec / np.linalg.norm(lvec)
    shade = ambient + (1 - ambient) * np.clip(n @ lvec, 0.0, 1.0)
    rgb = np.tile(np.asarray(background, dtype=np.float64), (h * w, 1))
    rgb[index_ray] = face_colors[index_tri] * shade[:, None]
    return Rendering(
        rgb.reshape(h, w, 3).clip(0, 1).astype(np.float32),
        depth.reshape(h, w).astype(np.float32),
        object_id.reshape(h, w),
        normal.reshape(h, w, 3).astype(np.float32),
    )


# ----------------------------------------------------------------------------- data sets


def render_sample(
    seed: int,
    *,
    size: int = 64,
    num_views: int = 2,
    angle_deg: float = 30.0,
    distance: tuple[float, float] = (1.2, 1.8),
    elevation_deg: tuple[float, float] = (30.0, 55.0),
    azimuth_deg: tuple[float, float] = (-130.0, -50.0),
    fov_deg: float = 60.0,
    scene_kwargs: dict[str, Any] | None = None,
) -> dict[str, Tensor]:
    """One sample: a seeded scene seen by a rig with a seeded main camera.

    The main camera's distance, elevation and azimuth are drawn from the given ranges (from a
    generator seeded by ``seed``, after the scene's), and it looks at a point jittered by up
    to 10 cm around the table's centre.

    Args:
        seed: the sample's seed.
        size: image side, 64 to 224 pixels.
        num_views: side views ``V``.
        angle_deg: the rig angle.
        distance: range of the main camera's distance (metres).
        elevation_deg: range of its elevation.
        azimuth_deg: range of its azimuth.
        fov_deg: horizontal field of view.
        scene_kwargs: passed to :func:`make_tabletop_scene`.

    Returns:
        ``rgb [1+V, 3, H, W]`` uint8, ``depth [1+V, H, W]`` float32 (0 = invalid),
        ``K [1+V, 3, 3]`` and ``cam_to_world [1+V, 4, 4]`` float32, ``seed`` int64 scalar;
        view 0 is the main view.
    """
    if not 64 <= size <= 224:
        raise ValueError(f"size must be in [64, 224] pixels; got {size}")
    scene = make_tabletop_scene(seed, **(scene_kwargs or {}))
    rng = np.random.default_rng([seed, 1])
    center = np.array([*rng.uniform(-0.1, 0.1, size=2), 0.0])
    rig = camera_rig(
        center,
        distance=float(rng.uniform(*distance)),
        elevation_deg=float(rng.uniform(*elevation_deg)),
        azimuth_deg=float(rng.uniform(*azimuth_deg)),
        angle_deg=angle_deg,
        num_views=num_views,
        fov_deg=fov_deg,
        size=size,
    )
    views = [render(scene, cam) for cam in rig.cameras]
    rgb = np.stack([np.round(v.rgb * 255).astype(np.uint8) for v in views])
    return {
        "rgb": torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous(),
        "depth": torch.from_numpy(np.stack([v.depth for v in views])),
        "K": torch.tensor(np.stack([c.K for c in rig.cameras]), dtype=torch.float32),
        "cam_to_world": torch.tensor(
            np.stack([c.cam_to_world for c in rig.cameras]), dtype=torch.float32
        ),
        "seed": torch.tensor(seed, dtype=torch.int64),
    }


def write_scene_dataset(
    directory: str | os.PathLike,
    seeds: Sequence[int],
    *,
    shard_size: int = 256,
    **sample_kwargs: Any,
) -> dict[str, Any]:
    """Render one sample per seed and write them as safetensors shards plus a manifest.

    Args:
        directory: the output folder (created).
        seeds: one scene seed per sample (use disjoint seeds for held-out splits).
        shard_size: samples per shard.
        **sample_kwargs: passed to :func:`render_sample` (and recorded in the manifest).

    Returns:
        The manifest: ``format``, ``num_samples``, ``config``, ``tensors`` (shape without the
        sample axis and dtype per key) and ``shards`` (``file``, ``num_samples``, ``sha256``).
    """
    directory = Path(directory)
    seeds = [int(s) for s in seeds]
    shards: list[dict[str, Any]] = []
    tensors: dict[str, Any] = {}
    for start in range(0, len(seeds), shard_size):
        samples = [render_sample(s, **sample_kwargs) for s in seeds[start : start + shard_size]]
        batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
        tensors = {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in batch.items()}
        name = f"shard-{len(shards):05d}.safetensors"
        path = save_tensors(directory / name, batch)
        shards.append({"file": name, "num_samples": len(samples), "sha256": sha256_file(path)})
    manifest = {
        "format": FORMAT,
        "num_samples": len(seeds),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in sample_kwargs.items()},
        "tensors": tensors,
        "shards": shards,
    }
    write_json(directory / MANIFEST, manifest)
    return manifest


def read_scene_dataset(directory: str | os.PathLike, *, verify: bool = True) -> dict[str, Tensor]:
    """Read every shard of a data set written by :func:`write_scene_dataset`.

    Args:
        directory: the data set's folder.
        verify: check each shard's SHA-256 against the manifest.

    Returns:
        The tensors of all samples, concatenated along a leading ``n`` axis.

    Raises:
        ValueError: on a foreign manifest, a checksum mismatch or a wrong sample count.
    """
    directory = Path(directory)
    manifest = read_json(directory / MANIFEST)
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{directory} is not a {FORMAT} data set: {manifest.get('format')!r}")
    parts: dict[str, list[Tensor]] = {}
    for shard in manifest["shards"]:
        path = directory / shard["file"]
        if verify and sha256_file(path) != shard["sha256"]:
            raise ValueError(f"{path} does not match its checksum in {MANIFEST}")
        for k, v in load_tensors(path).items():
            parts.setdefault(k, []).append(v)
    out = {k: torch.cat(v) for k, v in parts.items()}
    n = len(next(iter(out.values()))) if out else 0
    if n != manifest["num_samples"]:
        raise ValueError(
            f"{directory} holds {n} samples; its manifest says {manifest['num_samples']}"
        )
    return out
