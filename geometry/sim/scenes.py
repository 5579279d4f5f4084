"""Seeded tabletop scenes with trimesh, rendered by ray casting to z-depth and shaded RGB.

Glossary: H x W image size, F mesh faces. The table top lies at ``z = 0`` centred on the origin,
inside a room so that almost every ray hits something. Depth is metric z-depth along the optical
axis, ``0`` where a ray hits nothing. Ray casting uses trimesh's embree backend (``embreex``;
the pure-Python fallback is thousands of times slower and warns). RGB is Lambertian shading of
per-face colours under one directional light plus ambient light.

trimesh is the ``scenes`` extra (``pip install 'aml-g3t[scenes]'``), imported only when a scene
is built.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geometry.sim.cameras import Camera

SCENES_INSTALL = "install the scenes extra: pip install 'aml-g3t[scenes]' (trimesh, embreex, rtree)"
PRIMITIVES = ("box", "sphere", "cylinder", "cone", "capsule")
LIGHT = (0.35, -0.45, 0.82)  # direction towards the light, world frame
AMBIENT = 0.35
BACKGROUND = (0.8, 0.85, 0.9)


def _trimesh() -> Any:
    try:
        import trimesh
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(f"geometry.sim.scenes needs trimesh: {SCENES_INSTALL}") from e
    return trimesh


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
