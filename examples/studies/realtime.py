"""Real-time chunking on Meta-World: success and chunk-boundary jumps under inference latency.

Trained policies are evaluated in closed loop on unseen layouts with a simulated inference
delay of ``d`` control steps per chunk (:class:`examples.eval.metaworld.Realtime`: the
simulator advances ``d`` steps while a chunk is inferred), acting through it with each
strategy of :mod:`examples.policies.realtime`: synchronous (the robot holds still), naive
asynchronous switching, ACT's temporal ensembling, training-free guided real-time chunking,
and, for a policy trained with ``realtime_max_delay``, training-time real-time chunking
(``"conditioned"``). For each (policy, strategy, delay): the success rate with its 95% Wilson
interval and its difference from the same policy's ``d = 0`` (Newcombe's interval), and the
largest arm-action jump at chunk boundaries and inside chunks (mean over episodes, against the
expert demonstrations' largest step-to-step jump). The cost of a chunk in each sampling mode is
timed in the same run (batch 1, median of interleaved calls) against the plain sampler.

Run: ``python -m examples.studies.realtime --policy aml=RUN/policy --policy aml_rtc=RTC/policy
--data DEMOS`` (delays 0 2 4 8, 10 test layouts per task; each (policy, strategy, delay) is one
evaluation of 100 episodes, stored in ``<out>/units/`` as it finishes). ``--quick`` for CI.
Goal (issue 46): at ``d = 4`` the training-time mode keeps the success of ``d = 0`` (the
difference's interval above -5 points) at no more than 1.1x the plain sampler's time, guided
mode at no more than 2x, and both halve the boundary jump of naive switching.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from examples.datasets.splits import METAWORLD_OFFSETS
from examples.eval.metaworld import ARM_DIMS, Realtime, evaluate_trained
from examples.harness import finish, parser, start, unit
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.policies.realtime import STRATEGIES
from examples.studies.stats import difference_interval, difference_record, wilson_interval
from examples.tables import markdown_table
from geometry.io.atomic import read_json

__all__ = ["build_parser", "chunk_costs", "expert_jumps", "main", "recorded_units", "summarize"]

GOAL_DELAY = 4
GOAL_MARGIN = 0.05  # the success difference from d = 0 must be excluded beyond 5 points
GOAL_COST = {"conditioned": 1.1, "guided": 2.0}


def build_parser() -> argparse.ArgumentParser:
    ap = parser("realtime", __doc__)
    add = ap.add_argument
    add(
        "--policy",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="a trained policy folder (repeat); one trained with realtime_max_delay also runs "
        "the training-time mode",
    )
    add(
        "--recorded",
        action="append",
        default=[],
        metavar="NAME",
        help="a policy whose evaluations are all recorded under <out>/units (its folder may be "
        "gone, e.g. on another machine): its cells are read from there, nothing is evaluated "
        "or timed for it (repeat)",
    )
    add("--delays", type=int, nargs="+", default=[0, 2, 4, 8], help="inference delays (steps)")
    add(
        "--strategies",
        nargs="+",
        default=list(STRATEGIES),
        choices=list(STRATEGIES),
        help="strategies (conditioned only for a policy trained for the delay)",
    )
    add("--episodes", type=int, default=10, help="unseen layouts per task")
    add("--seed-offset", type=int, default=METAWORLD_OFFSETS["test"], help="first layout seed")
    add("--nproc", type=int, default=2, help="evaluation workers")
    add("--data", type=Path, default=None, help="demonstrations: the expert's action jumps")
    add("--cost-calls", type=int, default=20, help="timed chunks per sampling mode")
    add("--max-steps", type=int, default=500, help="episode step limit")
    return ap


def _policies(specs: list[str]) -> dict[str, Path]:
    out = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--policy must be NAME=DIR; got {spec!r}")
        if not (Path(path) / "config.json").is_file():
            raise ValueError(f"--policy {name}: {path} holds no policy (config.json)")
        out[name] = Path(path)
    if not out:
        raise ValueError("--policy: name at least one trained policy (NAME=DIR)")
    return out


def recorded_units(out: Path, name: str) -> dict[str, Any]:
    """The recorded evaluations of policy ``name``: ``{"strategy@d": result}`` from
    ``<out>/units/<name>_<strategy>_d<d>.json``."""
    found = {}
    for path in sorted((Path(out) / "units").glob(f"{name}_*_d*.json")):
        stored = read_json(path)
        config = stored.get("config", {})
        if path.stem == f"{name}_{config.get('strategy')}_d{config.get('delay')}":
            found[f"{config['strategy']}@{config['delay']}"] = stored["result"]
    if not found:
        raise ValueError(f"--recorded {name}: no units {name}_<strategy>_d<delay>.json in {out}")
    return found


def plan(policy: MultiViewVLAPolicy, strategies: list[str], delays: list[int]) -> list[tuple]:
    """The (strategy, delay) pairs a policy runs: ``d = 0`` once for the strategies that equal
    the plain policy there (sync, naive, conditioned); a policy trained with
    ``realtime_max_delay`` runs its own (conditioned) mode only, up to that delay."""
    trained = policy.cfg.realtime_max_delay
    pairs: list[tuple[str, int]] = []
    for d in delays:
        for s in strategies:
            if s == "conditioned" and (trained == 0 or d > trained):
                continue
            if s != "conditioned" and trained:
                continue  # a policy trained for real-time chunking is measured in its own mode
            if d == 0 and s in ("sync", "naive", "conditioned"):
                s = "plain"
            if (s, d) not in pairs:
                pairs.append((s, d))
    return pairs


def _evaluate(args, policy_dir: Path, strategy: str, delay: int) -> dict[str, Any]:
    policy = MultiViewVLAPolicy.from_pretrained(policy_dir).eval()
    report = evaluate_trained(
        policy,
        episodes=args.episodes,
        seed_offset=args.seed_offset,
        max_steps=args.max_steps,
        gifs=False,
        workers=args.nproc,
        realtime=None if strategy == "plain" else Realtime(delay, strategy),
        log=lambda m: None,
    )
    keep = ("successes", "steps", "boundary_jumps", "inner_jumps")
    return {
        "tasks": {t: {k: r[k] for k in keep} for t, r in report["tasks"].items()},
        "split": report["split"],
        "trained_states_evaluated": report["trained_states_evaluated"],
        "seconds": report["seconds"],
    }


def expert_jumps(data: Path) -> dict[str, float]:
    """The demonstrations' largest arm-action step-to-step jump per episode: mean and max."""
    from safetensors import safe_open

    per_episode = []
    for path in sorted((Path(data) / "episodes").glob("*.safetensors")):
        with safe_open(str(path), framework="pt") as f:
            a = f.get_tensor("action").numpy()[:, :ARM_DIMS]
        if len(a) > 1:
            per_episode.append(float(np.linalg.norm(np.diff(a, axis=0), axis=1).max()))
    if not per_episode:
        raise ValueError(f"--data {data}: no episodes with actions under episodes/")
    return {
        "mean": float(np.mean(per_episode)),
        "max": float(np.max(per_episode)),
        "episodes": len(per_episode),
    }


def _timing_batch(policy: MultiViewVLAPolicy) -> dict[str, Any]:
    cfg = policy.cfg
    g = torch.Generator().manual_seed(0)
    s = cfg.image_size
    images = {
        k: torch.randint(0, 256, (1, 3, s, s), generator=g, dtype=torch.uint8)
        for k in cfg.image_views
    }
    return {
        "images": images,
        "instruction_ids": torch.randint(2, cfg.vocab_size, (1, cfg.max_text_len), generator=g),
        "instruction_mask": torch.ones(1, cfg.max_text_len, dtype=torch.bool),
        "proprio": torch.zeros(1, cfg.proprio_dim),
    }


def chunk_costs(
    policy: MultiViewVLAPolicy, *, delay: int, calls: int, modes: list[str]
) -> dict[str, Any]:
    """Median seconds of one chunk at batch 1 in each of ``modes`` (``plain``, ``guided``,
    ``conditioned``): the whole policy's (encoders, fusion and head: what a robot waits for)
    and the action head's alone (its context computed once); the calls interleaved so that
    load changes hit every mode alike, and each mode's ratio to ``plain``."""
    cfg = policy.cfg
    batch = _timing_batch(policy)
    prefix = torch.zeros(1, cfg.horizon - cfg.n_action_steps, cfg.action_dim)
    context, mask = policy.fused_context(batch)

    def policy_call(mode: str) -> None:
        if mode == "plain":
            policy.predict_action_chunk(batch)
        else:
            policy.predict_action_chunk(batch, prefix=prefix, delay=delay, realtime=mode)

    def head_call(mode: str) -> None:
        extra = {} if mode == "plain" else {"prefix": prefix, "delay": delay, "realtime": mode}
        policy.head.predict_action(context, state=batch["proprio"], context_mask=mask, **extra)

    out: dict[str, Any] = {"calls": calls, "delay": delay}
    for part, call in (("policy", policy_call), ("head", head_call)):
        for mode in modes:
            call(mode)  # warm-up
        times: dict[str, list[float]] = {m: [] for m in modes}
        for _ in range(calls):
            for mode in modes:
                t0 = time.perf_counter()
                call(mode)
                times[mode].append(time.perf_counter() - t0)
        median = {m: statistics.median(v) for m, v in times.items()}
        ratio = {m: median[m] / median["plain"] for m in modes}
        key = "" if part == "policy" else "head_"
        out[f"{key}seconds"], out[f"{key}ratio_to_plain"] = median, ratio
    return out


def _pool(tasks: dict[str, dict[str, list]], key: str) -> list:
    return [x for t in tasks.values() for x in t[key]]


def summarize(units: dict[str, dict[str, Any]], expert: dict[str, float] | None) -> dict[str, Any]:
    """``units[policy]["strategy@d"]`` -> per cell: success and interval, the difference from
    the policy's plain ``d = 0`` and the jumps; plus the goal's verdicts."""
    cells: dict[str, dict[str, Any]] = {}
    for name, by_key in units.items():
        base = by_key.get("plain@0")
        k0 = sum(_pool(base["tasks"], "successes")) if base else None
        n0 = len(_pool(base["tasks"], "successes")) if base else None
        for key, u in by_key.items():
            succ = _pool(u["tasks"], "successes")
            k, n = sum(succ), len(succ)
            lo, hi = wilson_interval(k, n)
            cell = {
                "policy": name,
                "strategy": key.split("@")[0],
                "delay": int(key.split("@")[1]),
                "success_rate": k / n,
                "interval": [lo, hi],
                "episodes": n,
                "boundary_jump": float(np.mean(_pool(u["tasks"], "boundary_jumps"))),
                "inner_jump": float(np.mean(_pool(u["tasks"], "inner_jumps"))),
                "split": u["split"],
                "trained_states_evaluated": u["trained_states_evaluated"],
            }
            if base is not None and key != "plain@0":
                cell["difference_from_d0"] = difference_record(*difference_interval(k, n, k0, n0))
            cells[f"{name}:{key}"] = cell
    return {"cells": cells, "expert_jump": expert}


def goal(summary: dict[str, Any], costs: dict[str, Any]) -> dict[str, Any]:
    """Issue 46's goal at ``d = 4``, each part decided from the cells and costs by rule."""
    cells = summary["cells"].values()
    at = {(c["policy"], c["strategy"]): c for c in cells if c["delay"] == GOAL_DELAY}
    naive = [c for (p, s), c in at.items() if s == "naive"]
    out: dict[str, Any] = {}
    for mode in ("conditioned", "guided"):
        mine = [c for (p, s), c in at.items() if s == mode]
        if not mine:
            out[mode] = "not measured"
            continue
        c = mine[0]
        # the sampler's cost: the head's time, its context given (the encoders cost the same);
        # a recorded policy's is timed on a measured one (the same head: the ratio is the
        # sampler's)
        timed = c["policy"] if c["policy"] in costs else next(iter(costs), None)
        ratio = costs[timed]["head_ratio_to_plain"].get(mode, float("nan")) if timed else math.nan
        keeps = c.get("difference_from_d0", {}).get("ci95", [-1.0])[0] > -GOAL_MARGIN
        base_jump = next((n["boundary_jump"] for n in naive if n["policy"] == c["policy"]), None)
        if base_jump is None and naive:
            base_jump = naive[0]["boundary_jump"]
        halves = base_jump is not None and c["boundary_jump"] <= 0.5 * base_jump
        record: dict[str, Any] = {"keeps_d0_success": bool(keeps)}
        # a mode of a policy trained for it must also keep the d = 0 success of the policy
        # trained without (the one the naive cells belong to), not only its own
        plain = naive[0]["policy"] if naive else c["policy"]
        base = summary["cells"].get(f"{plain}:plain@0") if plain != c["policy"] else None
        if base is not None:
            vs = difference_record(*difference_interval(*_count(c), *_count(base)))
            record["vs_plain_policy_d0"] = {"policy": plain, **vs}
            record["keeps_plain_policy_d0_success"] = bool(vs["ci95"][0] > -GOAL_MARGIN)
            keeps = keeps and record["keeps_plain_policy_d0_success"]
        out[mode] = {
            **record,
            "cost_ratio": ratio,
            "cost_timed_on": timed,
            "cost_within": bool(ratio <= GOAL_COST[mode]),
            "halves_naive_jump": bool(halves),
            "met": bool(keeps and ratio <= GOAL_COST[mode] and halves),
        }
    return out


def _count(cell: dict[str, Any]) -> tuple[int, int]:
    """A cell's successes and episodes."""
    return round(cell["success_rate"] * cell["episodes"]), cell["episodes"]


def format_table(doc: dict[str, Any]) -> str:
    summary, costs = doc["summary"], doc["costs"]
    rows = []
    for c in summary["cells"].values():
        d0 = c.get("difference_from_d0")
        diff = (
            f"{100 * d0['difference']:+.1f} [{100 * d0['ci95'][0]:+.1f}, "
            f"{100 * d0['ci95'][1]:+.1f}]"
            if d0
            else "-"
        )
        rows.append(
            [
                c["policy"],
                c["strategy"],
                str(c["delay"]),
                f"{100 * c['success_rate']:.1f}% [{100 * c['interval'][0]:.1f}, "
                f"{100 * c['interval'][1]:.1f}] (n={c['episodes']})",
                diff,
                f"{c['boundary_jump']:.3f}",
                f"{c['inner_jump']:.3f}",
            ]
        )
    header = ["policy", "strategy", "delay", "success [95% CI]", "vs d=0 (points)"]
    header += ["boundary jump", "inner jump"]
    text = markdown_table(header, rows)
    expert = summary.get("expert_jump")
    if expert:
        text += (
            f"\nExpert demonstrations' largest arm-action step: mean {expert['mean']:.3f}, "
            f"max {expert['max']:.3f} over {expert['episodes']} episodes.\n"
        )
    cost_rows = [
        [
            name,
            m,
            f"{1000 * v['seconds'][m]:.2f}",
            f"{v['ratio_to_plain'][m]:.2f}x",
            f"{1000 * v['head_seconds'][m]:.2f}",
            f"{v['head_ratio_to_plain'][m]:.2f}x",
        ]
        for name, v in costs.items()
        for m in v["seconds"]
    ]
    header = ["policy", "mode", "ms per chunk (policy)", "vs plain", "ms (head alone)", "vs plain"]
    text += "\n" + markdown_table(header, cost_rows)
    text += "\nGoal at d = 4: " + ", ".join(f"{k}: {v}" for k, v in doc["goal"].items()) + "\n"
    return text


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    doc = doc["results"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    series: dict[tuple[str, str], list[tuple[int, float, float]]] = {}
    for c in doc["summary"]["cells"].values():
        key = (c["policy"], c["strategy"])
        series.setdefault(key, []).append((c["delay"], c["success_rate"], c["boundary_jump"]))
    plain = {c["policy"]: c for c in doc["summary"]["cells"].values() if c["strategy"] == "plain"}
    for (pol, strat), pts in series.items():
        if strat == "plain":
            continue
        if pol in plain:
            p = plain[pol]
            pts = [(0, p["success_rate"], p["boundary_jump"]), *pts]
        pts.sort()
        d = [x[0] for x in pts]
        axes[0].plot(d, [100 * x[1] for x in pts], marker="o", label=f"{pol} {strat}")
        axes[1].plot(d, [x[2] for x in pts], marker="o", label=f"{pol} {strat}")
    axes[0].set(xlabel="inference delay (steps)", ylabel="success (%)")
    axes[1].set(xlabel="inference delay (steps)", ylabel="largest boundary jump")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _quick_policies(out: Path) -> dict[str, Path]:
    """Two random tiny policies: plain, and trained for delays up to 2."""
    from examples.studies.first_look import quick_policy

    return {
        name: quick_policy(out, name, aux_state_dims=(), realtime_max_delay=delay)
        for name, delay in (("tiny", 0), ("tiny_rtc", 2))
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.policy = [f"{k}={v}" for k, v in _quick_policies(Path(args.out)).items()]
        args.delays, args.episodes, args.nproc, args.max_steps = [0, 2], 1, 1, 12
        args.cost_calls = 2
    started = start(args)
    for flag in ("episodes", "nproc", "cost_calls", "max_steps"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1; got {getattr(args, flag)}")
    policies = _policies(args.policy) if args.policy or not args.recorded else {}
    clash = set(policies) & set(args.recorded)
    if clash:
        raise ValueError(f"--recorded {sorted(clash)} is also given as --policy")
    protocol = {"episodes": args.episodes, "seed_offset": args.seed_offset}
    protocol["max_steps"] = args.max_steps
    units: dict[str, dict[str, Any]] = {}
    costs: dict[str, Any] = {}
    for name, folder in policies.items():
        policy = MultiViewVLAPolicy.from_pretrained(folder).eval()
        for strategy, delay in plan(policy, args.strategies, args.delays):
            config = {**protocol, "policy": str(folder), "strategy": strategy, "delay": delay}
            units.setdefault(name, {})[f"{strategy}@{delay}"] = unit(
                args.out,
                f"{name}_{strategy}_d{delay}",
                config,
                lambda f=folder, s=strategy, d=delay: _evaluate(args, f, s, d),
            )
        delay = min(GOAL_DELAY, policy.cfg.horizon - policy.cfg.n_action_steps)
        modes = ["plain", "guided"]
        if policy.cfg.realtime_max_delay >= delay:
            modes.append("conditioned")
        costs[name] = chunk_costs(policy, delay=delay, calls=args.cost_calls, modes=modes)
    for name in args.recorded:
        units[name] = recorded_units(args.out, name)
    expert = expert_jumps(args.data) if args.data is not None else None
    summary = summarize(units, expert)
    doc = {"summary": summary, "costs": costs, "goal": goal(summary, costs)}
    return finish("realtime", args, argv, doc, table=format_table(doc), started=started, plot=plot)


if __name__ == "__main__":
    main()
