"""Closed-loop evaluation of an exported policy on LIBERO, the standard protocol.

Per task, one trial from each of the suite's init states (50 in the standard protocol): the
scene is reset to the init state, the robot waits 10 no-op steps while the objects settle (as
LIBERO's own evaluation does), then the policy acts until the environment's
``check_success()`` holds or the suite's step limit passes. The policy sees what it was trained
on: the main (agentview) and wrist images from the same fast renderer as the demonstrations
(:mod:`examples.envs.libero.render`), the robot state (:func:`examples.envs.libero.env.proprio`) and
the task's instruction, through its LeRobot-batch interface, so its actions come back in the
environment's units.

Writes ``<out>/eval.json`` (per task: successes, steps, seconds; the mean), ``table.md`` and a
GIF of each task's first trial. Each task's trials are also kept, as they finish, in
``<out>/tasks/``: a run that was stopped resumes from the tasks it finished when started again
with the same policy (its weights, by digest) and settings, and refuses other ones. Runs in the
LIBERO environment with torch (``bash scripts/setup_libero.sh``)::

    .venv-libero/bin/python -m examples.eval.libero --policy RUN/policy \\
        --suite libero_object --trials 50 --out RUN/eval_libero --workers 2
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from examples.datasets.splits import TrainedStateError, check_untrained
from examples.tables import markdown_table
from examples.workers import spawn_pool

WAIT_STEPS = 10
MOVED = 0.03  # an object whose centre ends this far (m) from where it settled counts as moved


def trial_seed(seed: int, task: int, init: int) -> int:
    """The torch seed of one trial: a function of the run's ``seed``, the task and the init
    state only, so a trial's action noise does not depend on which trials its worker ran
    before it (and a rerun of any subset repeats the same trials)."""
    for name, v in (("seed", seed), ("task", task), ("init", init)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"trial_seed: {name} must be a non-negative int; got {v!r}")
    if task >= 1000 or init >= 1000:
        raise ValueError(f"trial_seed: task and init must be < 1000; got {task}, {init}")
    return seed * 1_000_000 + task * 1000 + init


def moved_objects(settled: dict[str, np.ndarray], now: dict[str, np.ndarray]) -> list[str]:
    """The objects whose centre in ``now`` lies more than :data:`MOVED` from ``settled``
    (both from :meth:`examples.envs.libero.env.LiberoEnv.object_centres`), sorted."""
    return sorted(n for n, c in now.items() if np.linalg.norm(c - settled[n]) > MOVED)


def _episode(
    policy: Any,
    env: Any,
    renderer: Any,
    init: int,
    frames: list | None,
    instruction: str,
    seed: int | None = None,
) -> dict:
    import torch

    if seed is not None:
        torch.manual_seed(seed)
    obs = env.reset(init)
    policy.reset()
    for _ in range(WAIT_STEPS):
        obs = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0])).obs
    from examples.envs.libero.env import proprio

    history = proprio(obs)
    settled = env.object_centres() if hasattr(env, "object_centres") else None

    def outcome(success: bool, steps: int) -> dict[str, Any]:
        result: dict[str, Any] = {"success": success, "steps": steps}
        if settled is not None:
            result["moved"] = moved_objects(settled, env.object_centres())
        return result

    for t in range(env.max_steps):
        images = renderer.render(("main", "wrist"))
        if frames is not None and t % 4 == 0:
            frames.append(np.concatenate([images["main"], images["wrist"]], 1))
        state = proprio(obs)
        batch: dict[str, Any] = {
            f"observation.images.{v}": torch.from_numpy(images[v]).permute(2, 0, 1)[None]
            for v in ("main", "wrist")
        }
        s = torch.from_numpy(state)[None]
        if policy.cfg.proprio_history:  # [previous, current]
            s = torch.stack([torch.from_numpy(history)[None], s], dim=1)
        batch["observation.state"] = s
        batch["task"] = [instruction]
        with torch.inference_mode():
            action = policy.select_action(batch)[0].float().numpy()
        history = state
        step = env.step(np.clip(action, -1.0, 1.0))
        obs, success = step.obs, step.success
        if success:
            return outcome(True, t + 1)
    return outcome(False, env.max_steps)


def _task_file(out: str | Path, task: int) -> Path:
    return Path(out) / "tasks" / f"task{task:02d}.json"


def policy_digest(policy: str | Path) -> str:
    """The SHA-256 of an exported policy folder's files (names and contents)."""
    from geometry.io.atomic import sha256_file
    from geometry.io.digest import fingerprint_digest

    folder = Path(policy)
    files = {
        f.relative_to(folder).as_posix(): sha256_file(f) for f in folder.rglob("*") if f.is_file()
    }
    if not files:
        raise FileNotFoundError(f"policy: no files in {folder}")
    return fingerprint_digest(files)


def _settings(job: dict[str, Any]) -> dict[str, Any]:
    """What a finished task's trials depend on (the job less where it is written)."""
    return {k: v for k, v in job.items() if k not in ("policy", "out")}


def _finished(job: dict[str, Any]) -> dict[str, Any] | None:
    """The stored report of ``job``'s task, None if it has not finished.

    Raises:
        ValueError: when the stored task was evaluated with other settings or weights.
    """
    from geometry.io.atomic import read_json

    path = _task_file(job["out"], job["task"])
    if not path.exists():
        return None
    stored = read_json(path)
    if stored["settings"] != _settings(job):
        raise ValueError(
            f"{path} holds task {job['task']} evaluated with other settings "
            f"({stored['settings']}, not {_settings(job)}); evaluate into a new --out"
        )
    return stored["row"]


def evaluate_task(job: dict[str, Any]) -> dict[str, Any]:
    """All trials of one task (runs in a worker); its report, also written to
    ``<out>/tasks/taskNN.json`` with the settings it was evaluated with."""
    from geometry.io.atomic import write_json

    row = run_task(job)
    path = _task_file(job["out"], job["task"])
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, {"settings": _settings(job), "row": row})
    return row


def run_task(job: dict[str, Any]) -> dict[str, Any]:
    """The trials of one task in the simulator; their report."""
    import torch

    torch.set_num_threads(1)
    from examples.envs.libero.env import LiberoEnv
    from examples.envs.libero.render import LiberoCameras, LiberoRenderer
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    policy = MultiViewVLAPolicy.from_pretrained(job["policy"]).eval()
    env = LiberoEnv(job["suite"], job["task"])
    rig = policy.cfg.rig if policy.cfg.rig.get("kind") == "libero" else {}
    renderer = LiberoRenderer(env, LiberoCameras.from_dict(rig) if rig else None)
    t0 = time.perf_counter()
    results, frames = [], []
    text = env.bddl_instruction if job["instruction"] == "bddl" else env.instruction
    for init in job["inits"]:
        keep = frames if init == job["inits"][0] else None
        seed = trial_seed(job["seed"], job["task"], init)
        results.append(_episode(policy, env, renderer, init, keep, text, seed))
    out = Path(job["out"])
    if frames:
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        gif = out / f"task{job['task']:02d}_init{job['inits'][0]}.gif"
        images[0].save(gif, save_all=True, append_images=images[1:], duration=200, loop=0)
    renderer.close()
    env.close()
    return {
        "task": job["task"],
        "instruction": text,
        "inits": list(job["inits"]),
        "successes": [r["success"] for r in results],
        "steps": [r["steps"] for r in results],
        "success_rate": float(np.mean([r["success"] for r in results])),
        "seconds": time.perf_counter() - t0,
        "goal": env.goal,
        "moved": [r["moved"] for r in results],
    }


def failure_kinds(row: dict[str, Any]) -> dict[str, int] | None:
    """A task's failed trials by what they left moved (more than :data:`MOVED` from where the
    objects settled): ``target`` (the goal's object moved but the goal does not hold),
    ``other`` (another object moved and the goal's did not: e.g. the wrong bowl), ``none``
    (nothing moved: a missed grasp). None for a report without the objects' movements or a
    goal other than one ``(pred OBJECT TARGET)``."""
    goal = row.get("goal")
    if "moved" not in row or not goal or len(goal) != 1 or len(goal[0]) != 3:
        return None
    target = goal[0][1]
    kinds = {"target": 0, "other": 0, "none": 0}
    for ok, moved in zip(row["successes"], row["moved"], strict=True):
        if not ok:
            kinds["target" if target in moved else "other" if moved else "none"] += 1
    return kinds


def format_table(report: dict[str, Any]) -> str:
    kinds = [failure_kinds(r) for r in report["tasks"]]
    detail = all(k is not None for k in kinds)
    header = ["task", "instruction", "trials", "success"]
    header += ["failed: target moved / other moved / nothing moved"] if detail else []
    rows = []
    for r, k in zip(report["tasks"], kinds, strict=True):
        row = [r["task"], r["instruction"], len(r["successes"]), f"{100 * r['success_rate']:.0f}%"]
        rows.append(row + ([f"{k['target']} / {k['other']} / {k['none']}"] if detail else []))
    lo, hi = report["ci95"]
    mean = f"**{100 * report['mean_success_rate']:.1f}%** [{100 * lo:.1f}, {100 * hi:.1f}]"
    row = ["mean", "", report["trials"], mean]
    if detail:  # the failures of every task, by kind
        row.append(" / ".join(str(sum(k[c] for k in kinds)) for c in ("target", "other", "none")))
    rows.append(row)
    return markdown_table(header, rows) + "\n"


def _summarise(report: dict[str, Any], out: Path) -> dict[str, Any]:
    """Add the mean and its Wilson interval to ``report``; write ``eval.json`` and ``table.md``."""
    from examples.studies.stats import wilson_interval
    from geometry.io.atomic import atomic_write, write_json

    k = sum(sum(r["successes"]) for r in report["tasks"])
    n = sum(len(r["successes"]) for r in report["tasks"])
    report |= {"trials": n, "mean_success_rate": k / n, "ci95": list(wilson_interval(k, n))}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "eval.json", report)
    table = format_table(report)
    atomic_write(out / "table.md", lambda tmp: Path(tmp).write_text(table))
    return report


def pool(reports: Sequence[dict[str, Any]], out: str | Path) -> dict[str, Any]:
    """One report of the trials of several ``eval.json`` reports of the same policy, suite and
    instruction on disjoint init states (e.g. ``--first-init 25 --trials 10`` and
    ``--first-init 35 --trials 15``); written to ``out`` like :func:`evaluate`'s."""
    if not reports:
        raise ValueError("pool: no reports given")
    keys = ("policy", "suite", "instruction")
    for r in reports[1:]:
        for key in keys:
            if r[key] != reports[0][key]:
                raise ValueError(
                    f"pool: reports differ in {key}: {reports[0][key]!r} vs {r[key]!r}"
                )
    tasks: dict[int, dict[str, Any]] = {}
    for r in reports:
        for row in r["tasks"]:
            empty = {"inits": [], "successes": [], "steps": []} | (
                {"moved": []} if "moved" in row else {}
            )
            t = tasks.setdefault(row["task"], {**row, **empty})
            if t is not row and set(t["inits"]) & set(row["inits"]):
                raise ValueError(f"pool: task {row['task']} has init states in two reports")
            if t["inits"]:
                t["seconds"] += row["seconds"]
            for key in ("inits", "successes", "steps", "moved"):
                if key in t and key in row:
                    t[key] = t[key] + list(row[key])
                else:  # a report without the objects' movements: the pool has none either
                    t.pop(key, None)
    rows = [tasks[k] for k in sorted(tasks)]
    for row in rows:
        row["success_rate"] = float(np.mean(row["successes"]))
    report = {key: reports[0][key] for key in (*keys, "inputs", "wait_steps")}
    counts = [r.get("trained_states_evaluated") for r in reports]
    trained = None if any(c is None for c in counts) else sum(counts)
    report |= {"pooled_from": len(reports), "trained_states_evaluated": trained, "tasks": rows}
    return _summarise(report, Path(out))


def trained_states(policy: str | Path) -> dict[str, list[str]]:
    """The states the exported policy's demonstrations started from, per task (from its
    ``config.json``; :mod:`examples.datasets.splits`); empty for a policy that does not record
    them."""
    config = json.loads((Path(policy) / "config.json").read_text())
    states = config.get("trained_states") or {}
    if not isinstance(states, dict):
        raise ValueError(f"{policy}/config.json: trained_states must be a dict; got {states!r}")
    return states


def evaluate(
    policy: str | Path,
    suite: str,
    *,
    out: str | Path,
    tasks: Sequence[int] | None = None,
    trials: int = 50,
    first_init: int = 0,
    workers: int = 1,
    instruction: str = "benchmark",
    seed: int = 0,
    allow_trained_states: bool = False,
) -> dict[str, Any]:
    """Evaluate the exported policy at ``policy`` on ``trials`` init states of each task:
    ``first_init .. first_init + trials - 1`` of the suite's 50 (the standard protocol: all 50,
    the test split of :mod:`examples.datasets.splits`).

    The report records ``trained_states_evaluated``: how many of the evaluated init states a
    demonstration of the policy started from (its ``trained_states``; None when it records
    none). Above 0 the evaluation is refused before any trial runs
    (:class:`examples.datasets.splits.TrainedStateError`) unless ``allow_trained_states``.

    ``instruction``: ``"benchmark"`` gives the policy the text LIBERO's evaluation gives (the
    one the demonstrations carry); ``"bddl"`` the BDDL file's own, where a LIBERO-PRO
    variant puts a paraphrase or a changed task.

    ``seed``: each trial's torch generator is seeded with :func:`trial_seed` of it, the task
    and the init state, so the report does not depend on ``workers`` or on the order trials
    ran in.
    """
    if instruction not in ("benchmark", "bddl"):
        raise ValueError(f"instruction must be 'benchmark' or 'bddl'; got {instruction!r}")
    from examples.envs.libero.env import suite_tasks

    if not 1 <= trials <= 50:
        raise ValueError(f"trials must be in [1, 50]; got {trials}")
    if not 0 <= first_init <= 50 - trials:
        raise ValueError(
            f"first_init must be in [0, {50 - trials}] so that {trials} trials fit in the "
            f"suite's 50 init states; got {first_init}"
        )
    trial_seed(seed, 0, 0)  # validates seed before any worker starts
    listing = suite_tasks(suite)
    tasks = list(range(len(listing))) if tasks is None else [int(t) for t in tasks]
    if len(set(tasks)) != len(tasks) or not all(0 <= t < len(listing) for t in tasks):
        raise ValueError(
            f"tasks must be distinct indices in [0, {len(listing)}) of {suite}; got {tasks}"
        )
    inits = list(range(first_init, first_init + trials))
    evaluated = {listing[t].name: [f"init:{i}" for i in inits] for t in tasks}
    trained = check_untrained(trained_states(policy), evaluated, allow=allow_trained_states)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    digest = policy_digest(policy)
    jobs = [
        {
            "policy": str(policy),
            "suite": suite,
            "task": t,
            "inits": list(range(first_init, first_init + trials)),
            "out": str(out),
            "instruction": instruction,
            "seed": seed,
            "policy_digest": digest,
        }
        for t in tasks
    ]
    done = {j["task"]: row for j in jobs if (row := _finished(j)) is not None}
    todo = [j for j in jobs if j["task"] not in done]
    if done:
        print(f"evaluate: tasks {sorted(done)} already in {out}; {len(todo)} to go", flush=True)
    if workers == 1 or len(todo) <= 1:
        fresh = [evaluate_task(j) for j in todo]
    else:
        with spawn_pool(min(workers, len(todo))) as pool:
            fresh = pool.map(evaluate_task, todo, chunksize=1)
    done |= {row["task"]: row for row in fresh}
    rows = [done[t] for t in tasks]
    report = {
        "suite": suite,
        "policy": str(policy),
        "inputs": "main (agentview) + wrist RGB, instruction, robot state; side-view latents "
        "as the policy's view_source says",
        "wait_steps": WAIT_STEPS,
        "instruction": instruction,
        "tasks": rows,
        "first_init": first_init,
        "seed": seed,
        "split": "test",
        "trained_states_evaluated": trained,
    }
    return _summarise(report, out)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(
        prog="python -m examples.eval.libero",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--policy", help="an exported policy folder")
    p.add_argument(
        "--pool",
        nargs="+",
        metavar="EVAL_JSON",
        help="instead of evaluating: pool these reports (disjoint init states) into --out",
    )
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", type=int, nargs="+", default=None)
    p.add_argument("--trials", type=int, default=50, help="init states per task")
    p.add_argument(
        "--first-init", type=int, default=0, help="the first init state (trials run from it)"
    )
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--instruction", default="benchmark", choices=("benchmark", "bddl"))
    p.add_argument("--seed", type=int, default=0, help="seeds each trial with (seed, task, init)")
    p.add_argument(
        "--allow-trained-states",
        action="store_true",
        help="evaluate even on init states the policy's demonstrations started from (a figure "
        "that must be reported as such; the report counts them in trained_states_evaluated)",
    )
    args = p.parse_args(argv)
    if args.pool:
        report = pool([json.loads(Path(f).read_text()) for f in args.pool], args.out)
        print(format_table(report))
        return report
    if args.policy is None:
        p.error("--policy is required (unless --pool)")
    try:
        report = evaluate(
            args.policy,
            args.suite,
            out=args.out,
            tasks=args.tasks,
            trials=args.trials,
            first_init=args.first_init,
            workers=args.workers,
            instruction=args.instruction,
            seed=args.seed,
            allow_trained_states=args.allow_trained_states,
        )
    except TrainedStateError as err:
        p.error(str(err))
    print(format_table(report))
    return report


if __name__ == "__main__":
    main()
