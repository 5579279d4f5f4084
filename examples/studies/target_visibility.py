"""Target visibility: how many pixels the goal and the object cover in the main camera.

reach, push and pick-place mark their target with one thing only: the site named ``goal``
(a 2 cm sphere moved on every reset). A policy that sees the scene through one camera must find
it in the image, so the camera's distance and the image size decide whether those tasks can be
learned at all. For each main-camera distance in ``--distances`` this renders a segmentation
of the main view (``mujoco.Renderer.enable_segmentation_rendering``) on ``--layouts`` seeded
layouts of each task and counts the pixels of

* ``goal``: the goal site (reach, push, pick-place);
* ``object``: the geoms of the body ``obj`` (the puck of push and pick-place);

at the rendered size (``--image-size``) and, scaled by area, at the policy's input size
(``--policy-size``, the rendered image is resized to it). It also runs the scripted expert
on ``--layouts`` layouts of every MT10 task and reports the smallest margin, as a fraction of
the image side, between the image border and the projections of the end-effector, the object
and the goal (``obs[:3]``, ``obs[4:7]``, ``obs[36:39]``): a negative margin means the camera
loses something the task needs.

Run: ``python -m examples.studies.target_visibility`` (about a minute); ``--quick`` for CI.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from examples.envs.metaworld.env import MetaWorldCameras, expert_for, import_mujoco, make_env
from examples.envs.metaworld.tasks import TASKS_MT10
from examples.harness import finish, parser, start, unit
from examples.tables import markdown_table

__all__ = ["build_parser", "main", "main_camera", "margins", "pixel_counts", "project"]

GOAL_TASKS = ("reach", "push", "pick-place")


def build_parser() -> argparse.ArgumentParser:
    ap = parser("target_visibility", __doc__)
    ap.add_argument("--distances", type=float, nargs="+", default=[0.9, 1.0, 1.2])
    ap.add_argument("--image-size", type=int, default=128, help="rendered image side")
    ap.add_argument("--policy-size", type=int, default=96, help="the policy's image side")
    ap.add_argument("--layouts", type=int, default=5, help="layouts per task")
    ap.add_argument("--expert-steps", type=int, default=300, help="expert steps for the margin")
    return ap


def main_camera(env) -> dict[str, Any]:
    """The main camera as MuJoCo renders a mono image: the average of the two eyes of
    ``scene.camera`` after ``update_scene`` (as ``mjr_render`` takes it), with its position,
    axes and near-plane frustum."""
    r = env._get_renderer()
    r.update_scene(env.data, camera=env._cameras["main"])
    eyes = r.scene.camera
    mean = lambda name: (np.array(getattr(eyes[0], name)) + np.array(getattr(eyes[1], name))) / 2
    forward, up = mean("forward"), mean("up")
    top, bottom = float(mean("frustum_top")), float(mean("frustum_bottom"))
    width = float(mean("frustum_width")) or (top - bottom) / 2 * r.width / r.height
    return {
        "pos": mean("pos").astype(float),
        "forward": forward / np.linalg.norm(forward),
        "up": up / np.linalg.norm(up),
        "center": float(mean("frustum_center")),
        "width": width,  # half width of the near plane (0 in the scene: from the aspect ratio)
        "bottom": bottom,
        "top": top,
        "near": float(mean("frustum_near")),
    }


def project(camera: dict[str, Any], points: np.ndarray) -> np.ndarray:
    """Image coordinates ``[..., 2]`` (u right, v down, in [0, 1] inside the image) of world
    points ``[..., 3]`` seen by ``camera`` (:func:`main_camera`)."""
    forward, up = camera["forward"], camera["up"]
    right = np.cross(forward, up)
    d = np.asarray(points, dtype=float) - camera["pos"]
    x, y, z = d @ right, d @ up, d @ forward
    xn, yn = x / z * camera["near"], y / z * camera["near"]  # on the near plane
    left = camera["center"] - camera["width"]
    u = (xn - left) / (2 * camera["width"])
    v = 1 - (yn - camera["bottom"]) / (camera["top"] - camera["bottom"])
    return np.stack([u, v], axis=-1)


def pixel_counts(task: str, rig: MetaWorldCameras, layouts: int) -> dict[str, list[int]]:
    """Pixels of the goal site and of the object's geoms in the main view, per layout."""
    mujoco = import_mujoco()
    out: dict[str, list[int]] = {"goal": [], "object": []}
    with make_env(task, rig=rig) as env:
        m, r = env.model, env._get_renderer()
        goal = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "goal")
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "obj")
        geoms = [g for g in range(m.ngeom) if body >= 0 and m.geom_bodyid[g] == body]
        for k in range(layouts):
            env.reset(10_000 + k)
            r.update_scene(env.data, camera=env._cameras["main"])
            r.enable_segmentation_rendering()
            try:
                seg = r.render()
            finally:
                r.disable_segmentation_rendering()
            ids, types = seg[..., 0], seg[..., 1]
            is_site, is_geom = types == mujoco.mjtObj.mjOBJ_SITE, types == mujoco.mjtObj.mjOBJ_GEOM
            out["goal"].append(int((is_site & (ids == goal)).sum()) if goal >= 0 else 0)
            out["object"].append(int((is_geom & np.isin(ids, geoms)).sum()))
    return out


def margins(task: str, rig: MetaWorldCameras, layouts: int, steps: int) -> float:
    """Smallest border margin of end-effector, object and goal over expert episodes."""
    worst = np.inf
    with make_env(task, rig=rig) as env:
        expert = expert_for(task)
        for k in range(layouts):
            obs = env.reset(k)
            camera = main_camera(env)
            for _ in range(steps):
                uv = project(camera, np.stack([obs[:3], obs[4:7], obs[36:39]]))
                worst = min(worst, float(uv.min()), float((1 - uv).min()))
                step = env.step(np.clip(expert.get_action(obs), -1, 1))
                obs = step.obs
                if step.success:
                    break
    return worst


def measure(args: argparse.Namespace, distance: float) -> dict[str, Any]:
    rig = MetaWorldCameras(image_size=args.image_size, distance=distance)
    scale = (args.policy_size / args.image_size) ** 2
    out: dict[str, Any] = {"pixels": {}, "margin": {}}
    for task in args.goal_tasks:
        counts = pixel_counts(task, rig, args.layouts)
        out["pixels"][task] = {
            name: {
                "rendered_mean": float(np.mean(v)),
                "rendered_min": int(min(v)),
                "policy_mean": float(np.mean(v)) * scale,
            }
            for name, v in counts.items()
        }
    for task in args.tasks:
        out["margin"][task] = margins(task, rig, args.layouts, args.expert_steps)
    return out


def format_table(results: dict[str, Any], policy_size: int) -> str:
    header = ["distance (m)", "task", "goal px (rendered, min)", f"goal px at {policy_size}"]
    rows = [
        [
            dist, task, f"{p['goal']['rendered_mean']:.1f} ({p['goal']['rendered_min']})",
            f"{p['goal']['policy_mean']:.1f}", f"{p['object']['policy_mean']:.1f}",
        ]
        for dist, r in results["by_distance"].items()
        for task, p in r["pixels"].items()
    ]  # fmt: skip
    lines = [markdown_table([*header, f"object px at {policy_size}"], rows), ""]
    tasks = list(next(iter(results["by_distance"].values()))["margin"])
    margins = [
        [dist, *(f"{r['margin'][t]:+.3f}" for t in tasks)]
        for dist, r in results["by_distance"].items()
    ]
    lines += [markdown_table(["distance (m)", *tasks], margins), ""]
    lines.append("Second table: smallest border margin (fraction of the image side) of the")
    lines.append("end-effector, object and goal over expert episodes; negative = out of view.")
    return "\n".join(lines) + "\n"


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    by = doc["results"]["by_distance"]
    dists = [float(d) for d in by]
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for task in next(iter(by.values()))["pixels"]:
        ax.plot(
            dists, [r["pixels"][task]["goal"]["policy_mean"] for r in by.values()], "o-", label=task
        )
    ax.set_xlabel("main camera distance (m)")
    ax.set_ylabel(f"goal pixels at {doc['config']['policy_size']} px")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    args.goal_tasks, args.tasks = list(GOAL_TASKS), list(TASKS_MT10)
    if args.quick:
        args.distances, args.layouts, args.expert_steps = [1.0], 1, 5
        args.goal_tasks, args.tasks = ["reach"], ["reach", "drawer-close"]
    started = start(args)
    for flag in ("image_size", "policy_size", "layouts", "expert_steps"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1; got {getattr(args, flag)}")
    by_distance = {}
    for d in args.distances:
        if d <= 0:
            raise ValueError(f"--distances must be > 0; got {d}")
        config = {
            k: getattr(args, k) for k in ("image_size", "policy_size", "layouts", "expert_steps")
        }
        config |= {"distance": d, "tasks": args.tasks, "goal_tasks": args.goal_tasks}
        by_distance[str(d)] = unit(args.out, f"distance_{d}", config, lambda d=d: measure(args, d))
    results = {"by_distance": by_distance}
    table = format_table(results, args.policy_size)
    return finish("target_visibility", args, argv, results, table=table, started=started, plot=plot)


if __name__ == "__main__":
    main()
