"""``python -m examples.studies.seeds``: one configuration's closed-loop evaluations over
several training seeds, each seed's figure beside two intervals for their mean.

Every seed's policy is evaluated on the same layouts (``examples.eval.metaworld`` on one
split), so the episodes are not independent: the pooled Wilson interval treats them as if they
were, and the two-stage bootstrap over seeds and layouts
(:func:`examples.studies.stats.seed_layout_bootstrap`) treats each seed and each layout as a
cluster. Both are reported; the bootstrap is the one to read when seeds disagree.

Example::

    python -m examples.studies.seeds --evals outputs/a/eval/eval.json outputs/b/eval/eval.json \\
        --out docs/results/NAME/seeds.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from examples.studies.stats import seed_layout_bootstrap, wilson_interval
from geometry.io.atomic import write_json

__all__ = ["main", "pool"]


def _outcomes(report: dict[str, Any]) -> tuple[list[tuple[str, int]], list[bool]]:
    keys, wins = [], []
    for task, t in report["tasks"].items():
        if len(t["layout_seeds"]) != len(t["successes"]):
            raise ValueError(f"tasks[{task!r}]: layout_seeds and successes differ in length")
        keys += [(task, int(s)) for s in t["layout_seeds"]]
        wins += [bool(x) for x in t["successes"]]
    return keys, wins


def pool(reports: list[dict[str, Any]], names: list[str]) -> dict[str, Any]:
    """Each report's mean success and its Wilson interval, the pooled rate with the pooled
    Wilson interval and the seed-and-layout bootstrap's, and per task the seeds' rates.

    Raises:
        ValueError: fewer than two reports, reports on other splits or other layouts (every
            seed must meet the same tasks and layouts), or a report that evaluated trained
            states.
    """
    if len(reports) < 2:
        raise ValueError(f"--evals needs at least 2 evaluations (seeds); got {len(reports)}")
    keys0, _ = _outcomes(reports[0])
    rows, seeds = [], []
    for name, r in zip(names, reports):
        if r.get("split") != reports[0].get("split"):
            raise ValueError(
                f"{name}: split {r.get('split')!r}, but {names[0]} is on "
                f"{reports[0].get('split')!r}; pool evaluations of one split"
            )
        if r.get("trained_states_evaluated", 0):
            raise ValueError(
                f"{name}: trained_states_evaluated {r['trained_states_evaluated']}; pool only "
                "evaluations on states no demonstration started from"
            )
        keys, wins = _outcomes(r)
        if keys != keys0:
            raise ValueError(
                f"{name}: its tasks and layouts differ from {names[0]}'s; every seed must be "
                "evaluated on the same layouts"
            )
        rows.append(wins)
        k, n = sum(wins), len(wins)
        seeds.append(
            {
                "eval": name,
                "policy_digest": r.get("policy_digest"),
                "successes": k,
                "episodes": n,
                "rate": k / n,
                "wilson95": list(wilson_interval(k, n)),
            }
        )
    k, n = sum(map(sum, rows)), sum(map(len, rows))
    mean, low, high = seed_layout_bootstrap(rows)
    tasks = {
        task: [r["tasks"][task]["success_rate"] for r in reports] for task in reports[0]["tasks"]
    }
    return {
        "split": reports[0].get("split"),
        "trained_states_evaluated": 0,
        "seeds": seeds,
        "pooled": {
            "successes": k,
            "episodes": n,
            "rate": k / n,
            "wilson95": list(wilson_interval(k, n)),
            "seed_layout_bootstrap95": [low, high],
            "bootstrap_estimate": mean,
        },
        "per_task_rates": tasks,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(
        prog="python -m examples.studies.seeds",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--evals", type=Path, nargs="+", required=True, help="eval.json, one a seed")
    ap.add_argument("--out", type=Path, default=None, help="write the summary JSON here")
    args = ap.parse_args(argv)
    reports = []
    for path in args.evals:
        if not path.is_file():
            ap.error(f"--evals {path}: no such file")
        reports.append(json.loads(path.read_text()))
    try:
        out = pool(reports, [str(p) for p in args.evals])
    except ValueError as e:
        ap.error(str(e))
    out["command"] = ["python", "-m", "examples.studies.seeds", *(argv or sys.argv[1:])]
    for s in out["seeds"]:
        lo, hi = s["wilson95"]
        print(f"{s['eval']}: {100 * s['rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]")
    p = out["pooled"]
    (wl, wh), (bl, bh) = p["wilson95"], p["seed_layout_bootstrap95"]
    print(
        f"pooled: {100 * p['rate']:.1f}% of {p['episodes']}, Wilson [{100 * wl:.1f}, "
        f"{100 * wh:.1f}], seed-and-layout bootstrap [{100 * bl:.1f}, {100 * bh:.1f}]"
    )
    if args.out is not None:
        write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
