"""First look: does a trained policy read the layout from its first image?

Before the hand moves, the only thing that says where a task's target is lies in the images
(the robot state ``obs[:4]`` is the same at every reset). So the first action a policy takes
in a fresh layout shows whether it sees the layout: the scripted expert's first action
points at the target, and a policy that reads the image should follow it from layout to
layout. For every task, on ``--layouts`` training layouts (seeds from 0, the layouts of the
demonstrations) and as many unseen ones (seeds from 100000, the evaluation's), this resets
the simulator, renders what the policy reads and measures

* ``action_r2``: how much of the expert's first-action variation across layouts the policy's
  first action explains, ``1 - sum |a_policy - a_expert|^2 / sum |a_expert - mean|^2`` over
  the three motion dims (xyz): 1 = it follows the expert from layout to layout, 0 = no better
  than one action for every layout (a policy blind to the layout), negative = worse;
* ``action_spread``: the policy's spread of first actions across layouts over the expert's
  (RMS about the mean), 0 = the same action everywhere;
* with ``--told TASK ...``, whether it reads the instruction: its first action at the same
  layout when given each named task's instruction instead (``instruction_shift``: the RMS over
  layouts of its change, xyz) beside how much that task's expert's first action differs from
  the own task's expert at that layout (``expert_shift``: what the change should be where the
  scenes are alike, as in reach, push and pick-place, which share their layouts);
* for a policy trained with the auxiliary state probe (``PolicyConfig.aux_state_dims`` =
  Meta-World's object and goal xyz): the probe's object and goal error in metres on the first
  frame, beside ``blind``, the error of the best constant guess (the mean over these layouts).

The noise of the first chunk comes from the same seeded generator as in a rollout
(:func:`examples.eval.metaworld.rollout`), so the first action is the one the rollout takes.

Run: ``python -m examples.studies.first_look --policy NAME=DIR [NAME=DIR ...]`` (about
a minute a policy); ``--quick`` for CI (a random tiny policy, two layouts of one task).
"""

from __future__ import annotations

import argparse
import hashlib
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from examples.envs.metaworld.env import MetaWorldCameras, expert_for, make_env, proprio
from examples.envs.metaworld.tasks import TASKS_MT10, check_task
from examples.harness import finish, parser, start, unit
from examples.policies.multiview.configuration import OBJECT_GOAL_DIMS
from examples.tables import markdown_table

__all__ = ["action_measures", "action_r2", "build_parser", "first_looks", "main", "summarise"]

TRAIN_OFFSET, UNSEEN_OFFSET = 0, 100_000  # the demonstrations' and the evaluation's seeds


def build_parser() -> argparse.ArgumentParser:
    ap = parser("first_look", __doc__, threads=1)
    ap.add_argument(
        "--policy",
        nargs="+",
        default=[],
        metavar="NAME=DIR",
        help="policies to measure: a name and a folder from save_pretrained",
    )
    ap.add_argument("--tasks", nargs="+", default=list(TASKS_MT10))
    ap.add_argument("--layouts", type=int, default=20, help="training and unseen layouts each")
    ap.add_argument(
        "--told",
        nargs="*",
        default=[],
        metavar="TASK",
        help="also give each task's scenes these tasks' instructions (MT10 tasks)",
    )
    return ap


#: below this RMS spread (env action units) the expert's first action does not depend on the
#: layout (it is saturated or fixed), and the measures relative to it are not defined
MIN_EXPERT_SPREAD = 1e-3


def _rms(d: np.ndarray) -> float:
    """The RMS length of the rows of ``d [N, D]``."""
    return float(np.sqrt((d**2).sum(-1).mean()))


def _spread(a: np.ndarray) -> float:
    return float(np.sqrt(((a - a.mean(0)) ** 2).sum(-1).mean()))


def action_r2(policy: np.ndarray, expert: np.ndarray) -> float:
    """``1 - SSE / SST`` of ``policy`` ``[N, D]`` as a predictor of ``expert`` ``[N, D]``,
    pooled over the dims; NaN when the expert's actions do not vary across the layouts (RMS
    spread below :data:`MIN_EXPERT_SPREAD`)."""
    if _spread(expert) < MIN_EXPERT_SPREAD:
        return float("nan")
    sst = float(((expert - expert.mean(0)) ** 2).sum())
    return 1.0 - float(((policy - expert) ** 2).sum()) / sst


def action_measures(policy: np.ndarray, expert: np.ndarray) -> dict[str, float]:
    """``action_r2`` and ``action_spread`` (the policy's spread over the expert's; NaN where
    the expert's does not vary)."""
    spread = _spread(expert)
    return {
        "action_r2": action_r2(policy, expert),
        "action_spread": _spread(policy) / spread if spread >= MIN_EXPERT_SPREAD else float("nan"),
    }


@torch.no_grad()
def first_looks(policy, task: str, seeds: list[int], told: tuple[str, ...] = ()) -> dict[str, Any]:
    """The policy's and the expert's first actions (xyz, in the env's units), for each task of
    ``told`` the policy's first action given that task's instruction and that task's expert's
    action on the same observation, and, for a policy with the object-and-goal probe, its
    first-frame estimate and the truth."""
    from examples.datasets.chunks import Normalizer
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.envs.metaworld.tasks import INSTRUCTIONS
    from examples.eval.metaworld import obs_batch

    cfg = policy.cfg
    normalizer = Normalizer(cfg.stats, clip=False)
    tokenizer = InstructionTokenizer.from_config(cfg.tokenizer)
    probe = policy.aux_head is not None and tuple(cfg.aux_state_dims) == OBJECT_GOAL_DIMS
    phrase = INSTRUCTIONS[task][0]
    told_acts: dict[str, list] = {t: [] for t in told}
    told_experts: dict[str, list] = {t: [] for t in told}
    experts_of = {t: expert_for(t) for t in {task, *told}}
    acts, experts, est, truth = [], [], [], []

    def first_action(views, state, said: str) -> np.ndarray:
        ids, mask = tokenizer.encode([said], cfg.max_text_len)
        batch = obs_batch(policy, views, state, normalizer, ids, mask, said)
        batch["generator"] = torch.Generator().manual_seed(0)  # as rollout's first chunk
        policy.reset()
        action = policy.select_action(batch)[0]
        return normalizer.unnormalize_action(action).clamp(-1, 1).numpy()[:3], batch

    with make_env(task, rig=MetaWorldCameras.from_dict(cfg.rig)) as env:
        for seed in seeds:
            obs = env.reset(seed)
            views = env.render_views(policy.required_views)
            state = proprio(obs, obs if cfg.proprio_history else None, cfg.oracle_state_dims)
            action, batch = first_action(views, state, phrase)
            acts.append(action)
            experts.append(np.clip(experts_of[task].get_action(obs), -1, 1)[:3])
            for t in told:
                told_acts[t].append(first_action(views, state, INSTRUCTIONS[t][0])[0])
                told_experts[t].append(np.clip(experts_of[t].get_action(obs), -1, 1)[:3])
            if probe:
                est.append(policy.predict_state(batch)[0].double().numpy())
                truth.append(np.concatenate([obs[4:7], obs[36:39]]).astype(np.float64))
    out = {"seeds": seeds, "policy": np.stack(acts), "expert": np.stack(experts)}
    out["told"] = {
        t: {"policy": np.stack(told_acts[t]), "expert": np.stack(told_experts[t])} for t in told
    }
    if probe:
        out["probe"], out["truth"] = np.stack(est), np.stack(truth)
    return out


def summarise(looks: dict[str, Any]) -> dict[str, Any]:
    """The measures of one (policy, task, layout range) from :func:`first_looks`."""
    pol, exp = looks["policy"], looks["expert"]
    out = {
        "layouts": len(looks["seeds"]),
        **action_measures(pol, exp),
        "policy_first_actions": pol.tolist(),
        "expert_first_actions": exp.tolist(),
        "told": {
            t: {
                "instruction_shift": _rms(r["policy"] - pol),
                "expert_shift": _rms(r["expert"] - exp),
                "policy_first_actions": r["policy"].tolist(),
            }
            for t, r in looks.get("told", {}).items()
        },
    }
    if "probe" in looks:
        err = (looks["probe"] - looks["truth"]).reshape(-1, 2, 3)
        blind = (looks["truth"] - looks["truth"].mean(0)).reshape(-1, 2, 3)
        for i, name in enumerate(("object", "goal")):
            out[f"{name}_error"] = float(np.linalg.norm(err[:, i], axis=-1).mean())
            out[f"{name}_blind"] = float(np.linalg.norm(blind[:, i], axis=-1).mean())
    return out


def measure(
    policy_dir: Path, task: str, layouts: int, told: tuple[str, ...] = ()
) -> dict[str, Any]:
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    policy = MultiViewVLAPolicy.from_pretrained(policy_dir).eval()
    return {
        split: summarise(
            first_looks(policy, task, list(range(offset, offset + layouts)), told=told)
        )
        for split, offset in (("train", TRAIN_OFFSET), ("unseen", UNSEEN_OFFSET))
    }


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None or x != x else format(x, spec)


def _cm(r: dict[str, Any], key: str) -> str:
    return _fmt(r[key] * 100, ".1f") if key in r else "-"


def _probe_cell(train: dict[str, Any], unseen: dict[str, Any], what: str) -> str:
    """``error / blind; error / blind`` in cm for the training and the unseen layouts."""
    return "; ".join(
        f"{_cm(r, what + '_error')} / {_cm(r, what + '_blind')}" for r in (train, unseen)
    )


def format_table(results: dict[str, Any]) -> str:
    header = ["policy", "task", "action R2 (train / unseen)", "spread (train / unseen)"]
    header += ["object error / blind, cm (train; unseen)", "goal error / blind, cm (train; unseen)"]
    rows = []
    for name, tasks in results["policies"].items():
        for task, r in tasks.items():
            tr, un = r["train"], r["unseen"]
            rows.append([
                name, task, f"{_fmt(tr['action_r2'], '+.2f')} / {_fmt(un['action_r2'], '+.2f')}",
                f"{_fmt(tr['action_spread'], '.2f')} / {_fmt(un['action_spread'], '.2f')}",
                _probe_cell(tr, un, "object"), _probe_cell(tr, un, "goal"),
            ])  # fmt: skip
    lines = [markdown_table(header, rows)]
    lines += [
        "",
        "Action R2: share of the expert's first-action variation across layouts (xyz) that the",
        "policy's first action explains (0 = one action for every layout; - where the expert's",
        "first action is the same in every layout). Spread: the policy's spread of first actions",
        "over the expert's. Object / goal error: the state probe's first-frame estimate of",
        "obs[4:7] / obs[36:39]; blind: the best constant guess. Train: the demonstrations'",
        "layouts (seeds 0-), unseen: the evaluation's (seeds 100000-).",
    ]
    told = [
        [name, task, t, *(f"{r[s]['told'][t]['instruction_shift']:.3f} / "
                          f"{r[s]['told'][t]['expert_shift']:.3f}" for s in ("train", "unseen"))]
        for name, tasks in results["policies"].items()
        for task, r in tasks.items()
        for t in r["train"].get("told", {})
        if t != task
    ]  # fmt: skip
    if told:
        head = ["policy", "scene", "told"]
        head += [f"policy / expert shift ({s})" for s in ("train", "unseen")]
        lines += ["", markdown_table(head, told)]
        lines += [
            "",
            "Shift: the RMS change of the first action (xyz) when the scene's instruction is",
            "replaced by the told task's (policy), against the told task's expert's first action",
            "minus the scene task's expert's at the same layout (expert).",
        ]
    return "\n".join(lines) + "\n"


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    pols = doc["results"]["policies"]
    fig, ax = plt.subplots(figsize=(7, 3.4))
    width = 0.8 / max(1, 2 * len(pols))
    tasks = list(next(iter(pols.values())))
    x = np.arange(len(tasks))
    for i, (name, by_task) in enumerate(pols.items()):
        for j, split in enumerate(("train", "unseen")):
            vals = [by_task[t][split]["action_r2"] for t in tasks]
            ax.bar(x + (2 * i + j) * width, vals, width, label=f"{name} ({split})")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(x + width * (len(pols) - 0.5), tasks, rotation=40, ha="right", fontsize=8)
    ax.set_ylabel("first-action R2 vs the expert")
    ax.set_ylim(-1, 1)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def quick_policy(out: Path, name: str = "quick_policy", **config) -> Path:
    """A random tiny policy with Meta-World's shapes, statistics and a rig, saved under
    ``out / name``; ``config`` overrides its :class:`PolicyConfig` fields (the CI versions of
    the studies that evaluate a policy in closed loop)."""
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.policies.multiview.configuration import TINY_POLICY, PolicyConfig
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    tok = InstructionTokenizer()
    state = {"mean": [0.0] * 39, "std": [1.0] * 39, "q01": [-1.0] * 39, "q99": [1.0] * 39}
    cfg = PolicyConfig(
        **{
            **TINY_POLICY,
            "stats": {
                "action": {"q01": [-1.0] * 4, "q99": [1.0] * 4},
                "proprio": {"q01": [-1.0] * 4, "q99": [1.0] * 4},
                "state": state,
            },
            "tokenizer": tok.to_config(),
            "vocab_size": tok.vocab_size,
            "rig": MetaWorldCameras(image_size=32).to_dict(),
            "aux_state_dims": OBJECT_GOAL_DIMS,
            **config,
        }
    )
    path = out / name
    MultiViewVLAPolicy(**asdict(cfg)).save_pretrained(path)
    return path


def _parse_policies(specs: list[str]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for spec in specs:
        name, sep, folder = spec.partition("=")
        if not sep or not name or not folder:
            raise ValueError(f"--policy takes NAME=DIR; got {spec!r}")
        if name in out:
            raise ValueError(f"--policy: the name {name!r} is given twice")
        if not (Path(folder) / "config.json").exists():
            raise FileNotFoundError(f"--policy {name}: no config.json in {folder}")
        out[name] = Path(folder)
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    started = start(args)
    if args.quick:
        args.tasks, args.layouts = ["reach"], 2
        args.policy = [f"random={quick_policy(Path(args.out))}"]
    if args.layouts < 2:
        raise ValueError(f"--layouts must be >= 2 (a spread across layouts); got {args.layouts}")
    for task in args.tasks:
        check_task(task)
    told = tuple(check_task(t) for t in args.told)
    unknown = [t for t in told if t not in TASKS_MT10]
    if unknown:
        raise ValueError(f"--told takes MT10 tasks (their instructions); got {unknown}")
    policies = _parse_policies(args.policy)
    if not policies:
        raise ValueError("--policy: give at least one NAME=DIR")
    results: dict[str, Any] = {"policies": {}}
    for name, folder in policies.items():
        weights = hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()[:16]
        results["policies"][name] = {
            task: unit(
                args.out,
                f"{name}_{task}",
                {"policy": str(folder), "weights": weights, "task": task, "layouts": args.layouts}
                | ({"told": told} if told else {}),
                lambda folder=folder, task=task: measure(folder, task, args.layouts, told),
            )
            for task in args.tasks
        }
        for by_split in results["policies"][name].values():  # from the stored actions
            for r in by_split.values():
                pol, exp = (np.array(r[f"{k}_first_actions"]) for k in ("policy", "expert"))
                r.update(action_measures(pol, exp))
    return finish(
        "first_look", args, argv, results, table=format_table(results), started=started, plot=plot
    )


if __name__ == "__main__":
    main()
