"""LIBERO-PRO's perturbation suites, evaluated zero-shot beside the unperturbed score.

The package ships perturbed copies of each suite (same tasks, same 50 init states, changed
scene or language). A policy trained on the standard demonstrations only is evaluated on each
with :func:`examples.eval.libero.evaluate`; the table gives per family the success, the
drop from the unperturbed suite and the fraction kept, each with its 95% interval.

===========  =====================  ===================================================
family       suite suffix           what changes (instruction given to the policy)
===========  =====================  ===================================================
``lan``      ``_lan``               the instruction is paraphrased (the BDDL's text)
``object``   ``_object``            objects replaced by others of the same kind
``swap``     ``_swap``              object positions swapped
``task``     ``_task``              the scene asks for another task (the BDDL's text)
===========  =====================  ===================================================

Run (LIBERO's environment with torch)::

    .venv-libero/bin/python -m examples.envs.libero.perturbations --policy RUN/policy \\
        --suite libero_object --trials 50 --out RUN/eval_pro --workers 2

Each family's report is stored in ``<out>/<family>/eval.json`` as it finishes; a rerun
evaluates only the missing ones. A stored report is reused only if it is the evaluation asked
for: the same suite, policy, instruction, ``--seed``, tasks and init states (a report from
before trials were seeded records no seed and is never reused). The table covers every family
stored under ``<out>`` for that evaluation, so families can be run one at a time
(``--families object``) without the table losing the others.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from examples.studies.stats import difference_interval, wilson_interval
from examples.tables import markdown_table
from geometry.io.atomic import read_json, write_json

__all__ = ["FAMILIES", "format_table", "main", "reusable", "run", "summarize"]

#: family -> (suite suffix, where the policy's instruction comes from)
FAMILIES: dict[str, tuple[str, str]] = {
    "lan": ("_lan", "bddl"),
    "object": ("_object", "benchmark"),
    "swap": ("_swap", "benchmark"),
    "task": ("_task", "bddl"),
}


def summarize(clean: dict[str, Any], perturbed: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Success, drop from ``clean`` (Newcombe interval) and kept fraction per family, from
    :func:`examples.eval.libero.evaluate` reports."""

    def counts(report: dict[str, Any]) -> tuple[int, int]:
        k = sum(sum(t["successes"]) for t in report["tasks"])
        return k, sum(len(t["successes"]) for t in report["tasks"])

    kc, nc = counts(clean)
    rows = {"clean": {"k": kc, "n": nc, "rate": kc / nc, "ci95": list(wilson_interval(kc, nc))}}
    for family, report in perturbed.items():
        k, n = counts(report)
        drop, low, high = difference_interval(kc, nc, k, n)
        rows[family] = {
            "k": k,
            "n": n,
            "rate": k / n,
            "ci95": list(wilson_interval(k, n)),
            "drop": drop,
            "drop_ci95": [low, high],
            "kept": (k / n) / (kc / nc) if kc else None,
            "suite": report["suite"],
            "instruction": report.get("instruction", "benchmark"),
        }
    return {"rows": rows}


def format_table(summary: dict[str, Any]) -> str:
    header = ["family", "suite", "instruction", "trials", "success [95% CI]", "drop [95% CI]"]
    rows = []
    for family, r in summary["rows"].items():
        lo, hi = r["ci95"]
        cell = f"{100 * r['rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"
        if family == "clean":
            rows.append(["clean", "", "benchmark", r["n"], cell, "-", "-"])
            continue
        dlo, dhi = r["drop_ci95"]
        kept = "-" if r["kept"] is None else f"{100 * r['kept']:.0f}%"
        drop = f"{100 * r['drop']:+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}]"
        rows.append([family, r["suite"], r["instruction"], r["n"], cell, drop, kept])
    return markdown_table([*header, "kept"], rows) + "\n"


def reusable(
    report: dict[str, Any], want: dict[str, Any], tasks: Sequence[int], inits: Sequence[int]
) -> bool:
    """Whether a stored ``report`` is the evaluation asked for: the same ``want`` fields
    (suite, policy, instruction, seed; a field the report lacks counts as ``None``) and, for
    exactly the tasks ``tasks``, the init states ``inits`` (a report of 10 trials a task does
    not stand in for one of 50)."""
    if any(report.get(k) != v for k, v in want.items()):
        return False
    rows = {int(r["task"]): list(r["inits"]) for r in report.get("tasks", [])}
    return rows == {int(t): list(inits) for t in tasks}


def run(
    policy: str | Path,
    suite: str,
    out: str | Path,
    *,
    families: Sequence[str] = tuple(FAMILIES),
    trials: int = 50,
    workers: int = 1,
    tasks: Sequence[int] | None = None,
    seed: int = 0,
    allow_trained_states: bool = False,
) -> dict[str, Any]:
    """Evaluate ``policy`` on ``suite`` and each family's variant (trials seeded from
    ``seed``, see :func:`examples.eval.libero.trial_seed`; ``allow_trained_states`` as
    there); the summary of these and of
    every other family already stored under ``out`` for the same evaluation (also written to
    ``<out>/summary.json`` and ``<out>/table.md``)."""
    from examples.eval.libero import evaluate

    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"families must be from {sorted(FAMILIES)}; got {unknown}")
    from examples.envs.libero.env import suite_tasks

    out = Path(out)
    reports = {}
    for family in ("clean", *FAMILIES):
        suffix, instruction = ("", "benchmark") if family == "clean" else FAMILIES[family]
        done = out / family / "eval.json"
        want = {
            "suite": suite + suffix,
            "policy": str(policy),
            "instruction": instruction,
            "seed": seed,
        }
        asked = family == "clean" or family in families
        if not (asked or done.exists()):
            continue
        ids = range(len(suite_tasks(suite + suffix))) if tasks is None else tasks
        stored = read_json(done) if done.exists() else None
        if stored is not None and reusable(stored, want, ids, range(trials)):
            reports[family] = stored
        elif asked:
            reports[family] = evaluate(
                policy,
                suite + suffix,
                out=out / family,
                tasks=tasks,
                trials=trials,
                workers=workers,
                instruction=instruction,
                seed=seed,
                allow_trained_states=allow_trained_states,
            )
    summary = summarize(reports.pop("clean"), reports)
    summary["seed"], summary["trials_per_task"] = seed, trials
    write_json(out / "summary.json", summary)
    (out / "table.md").write_text(format_table(summary))
    return summary


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(
        prog="python -m examples.envs.libero.perturbations",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--policy", required=True)
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    p.add_argument("--tasks", type=int, nargs="+", default=None)
    p.add_argument("--trials", type=int, default=50)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="seeds each trial with (seed, task, init)")
    p.add_argument("--out", required=True)
    p.add_argument(
        "--allow-trained-states",
        action="store_true",
        help="as examples.eval.libero's (a figure reported as measured on training states)",
    )
    args = p.parse_args(argv)
    summary = run(
        args.policy,
        args.suite,
        args.out,
        families=args.families,
        trials=args.trials,
        workers=args.workers,
        tasks=args.tasks,
        seed=args.seed,
        allow_trained_states=args.allow_trained_states,
    )
    print(format_table(summary))
    return summary


if __name__ == "__main__":
    main()
