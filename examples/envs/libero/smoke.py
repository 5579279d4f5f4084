"""A short end-to-end check of the LIBERO example in its own environment: one expert episode,
rendered by the fast renderer, then the episode's first steps replayed after a second reset;
prints a JSON report and exits 1 when the expert fails.

    .venv-libero/bin/python -m examples.envs.libero.smoke --suite libero_object --task 0 --init 0

Needs only the simulator side (``bash scripts/setup_libero.sh --sim-only``): no torch.

``--warm-up`` only makes the env and steps it, with no renderer (no EGL needed): robosuite's
controllers are numba functions compiled on first use into a cache in its package folder, and
that compilation is most of a first episode's time in a new environment (an idle machine: a
first smoke 70 s with an empty cache, 30 s with a warm one). ``scripts/setup_libero.sh`` runs
it once after installing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from examples.envs.base import SimEnv, Step
from examples.envs.libero.env import LiberoEnv
from examples.envs.libero.expert import run_expert
from examples.envs.libero.render import LiberoCameras, LiberoRenderer
from examples.eval.libero import WAIT_STEPS, moved_objects

VIEWS = ("main", "wrist", "left", "right", "depth")
REPLAY_STEPS = 30  # steps replayed after a second reset to the same init state


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="python -m examples.envs.libero.smoke", description=__doc__)
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--init", type=int, default=0)
    p.add_argument(
        "--placement",
        type=int,
        default=None,
        help="start from this fresh placement seed instead of init state --init",
    )
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--frame-stride", type=int, default=10)
    p.add_argument("--out", default=None, help="also write the report to this JSON file")
    p.add_argument(
        "--warm-up",
        action="store_true",
        help="only make the env and step it (fills robosuite's numba cache), then exit",
    )
    args = p.parse_args(argv)
    if args.warm_up:
        return warm_up(args.suite, args.task, args.init)
    t0 = time.perf_counter()
    env = LiberoEnv(args.suite, args.task)
    made = time.perf_counter() - t0
    t0 = time.perf_counter()
    renderer = LiberoRenderer(env, LiberoCameras(image_size=args.image_size))
    built = time.perf_counter() - t0
    shapes: dict[str, list[int]] = {}
    render_s: list[float] = []
    replay: dict[str, list[np.ndarray]] = {"qpos": [], "action": []}

    settled: dict[str, np.ndarray] = {}

    def on_step(t: int, obs: dict[str, np.ndarray], action: np.ndarray) -> None:
        if t == WAIT_STEPS:  # the objects start a few cm up and drop in the first steps
            settled.update(env.object_centres())
        if t < REPLAY_STEPS:
            replay["qpos"].append(env.data.qpos.copy())
            replay["action"].append(np.array(action))
        if t % args.frame_stride == 0:
            r0 = time.perf_counter()
            images = renderer.render(VIEWS)
            render_s.append(time.perf_counter() - r0)
            shapes.update({k: list(v.shape) for k, v in images.items()})

    t0 = time.perf_counter()
    if args.placement is None:
        start, reset = f"init:{args.init}", lambda: env.reset(args.init)
        result = run_expert(env, args.init, on_step=on_step)
    else:
        start, reset = f"placement:{args.placement}", lambda: env.reset_placement(args.placement)
        result = run_expert(env, placement_seed=args.placement, on_step=on_step)
    episode = time.perf_counter() - t0
    moved = moved_objects(settled, env.object_centres())
    body_pos = env.model.body_pos.copy()  # where the episode's reset put the fixtures
    # the same start again, on the env that just ran an episode: the same scene and, under
    # the same actions, the same states (a soft reset must not carry anything over)
    reset()
    same = bool(np.array_equal(env.model.body_pos, body_pos))
    for qpos, action in zip(replay["qpos"], replay["action"], strict=True):
        same &= bool(np.array_equal(env.data.qpos, qpos))
        step = env.step(action)
    # the env protocol every collector and evaluator relies on (examples.envs.base)
    protocol = isinstance(env, SimEnv) and isinstance(step, Step) and not step.done
    report = {
        "suite": args.suite,
        "task": env.instruction,
        "start": start,
        "success": result["success"],
        "length": result["length"],
        "phases": result["phases"],
        "goal": env.goal,
        "objects": env.objects,
        "moved": moved,
        "make_env_s": round(made, 2),
        "build_renderer_s": round(built, 2),
        "decimation": renderer.decimation,
        "step_ms": round(1e3 * (episode - sum(render_s)) / result["length"], 2),
        "render_ms": round(1e3 * float(np.mean(render_s)), 2),
        "image_shapes": shapes,
        "reset_reproducible": same,
        "env_protocol": protocol,
    }
    renderer.close()
    env.close()
    print(json.dumps(report, indent=1))
    if args.out is not None:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)
    if not result["success"]:
        sys.exit(1)
    return report


def warm_up(suite: str, task: int, init: int, steps: int = 5) -> dict[str, Any]:
    """Make the env, reset it and step it ``steps`` times with the hand moving and turning,
    so that every numba function of robosuite's OSC controller is compiled and cached, with
    every signature a smoke episode uses (checked: a smoke leaves the same cache files)."""
    t0 = time.perf_counter()
    env = LiberoEnv(suite, task)
    env.reset(init)
    for t in range(steps):
        env.step(np.array([0.2, -0.2, 0.1, 0.1, 0.1, -0.1, 1.0 if t % 2 else -1.0]))
    env.close()
    report = {
        "suite": suite,
        "task": task,
        "steps": steps,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
