"""Zero-shot robustness: success under evaluation-time perturbations, per family and severity.

The LIBERO-Plus protocol on Meta-World. Policies trained by the ablation study
(:mod:`examples.studies.ablation`, the same ``--work`` folder; a row that is not trained yet
is trained first) are evaluated, unchanged and trained only on the standard demonstrations,
on the same unseen layouts with one perturbation family of :mod:`examples.envs.metaworld.perturb`
at a time (camera pose, lighting, table and background colours, image noise, the gripper's
start, layouts outside the training box, unseen instruction paraphrases), at severities 1-3,
and once clean. For each (row, family, severity): the success rate with its 95% Wilson
interval, the drop from clean (Newcombe's interval: resolved or not) and the fraction of the
clean success it keeps; the goal is to keep at least 80% at the mildest severity. Each row
after the first is compared with the first under every perturbation: the difference of their
successes (Newcombe) and of their drops from clean (MOVER), e.g. ``--rows full baseline``
asks whether the geometry priors lose less than the baseline.

Run: ``python -m examples.studies.robustness`` (rows ``full`` and ``baseline``, seed 0,
10 layouts per task: about 21 perturbed evaluations of 100 episodes per row, roughly 1.5
hours of 2 CPU cores per row); ``--families``, ``--severities``, ``--rows``, ``--episodes``
narrow it; ``--quick`` for CI. Each (row, family, severity) is stored in ``<out>/units/`` as it
finishes, keyed by the work folder and the priors' budgets as well as the protocol. A work
folder whose priors were pre-trained for a step budget takes the same ``--pretrain-steps``
(a row missing from it is trained with them).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from examples.envs.metaworld.perturb import FAMILIES, LIGHT_SCALE, SEVERITIES, Perturbation
from examples.eval.metaworld import evaluate_trained
from examples.harness import finish, parser, start, unit
from examples.pipeline.prepare import add_pretrain_arguments, pretrain_budget_record
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.studies import ablation
from examples.studies.stats import (
    difference_interval,
    difference_record,
    drop_difference_interval,
    ratio_interval,
    wilson_interval,
)
from examples.tables import markdown_table

__all__ = ["build_parser", "main", "summarize", "training_arguments"]

KEEP_TARGET = 0.8  # of the clean success, at severity 1


def build_parser() -> argparse.ArgumentParser:
    ap = parser("robustness", __doc__)
    add = ap.add_argument
    add("--rows", nargs="+", default=["full", "baseline"], choices=list(ablation.CONFIGS))
    add("--seed", type=int, default=0, help="the training seed of the evaluated runs")
    add("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    add("--severities", type=int, nargs="+", default=list(SEVERITIES), choices=list(SEVERITIES))
    add("--episodes", type=int, default=10, help="unseen layouts per task")
    add("--nproc", type=int, default=2, help="evaluation workers")
    add("--work", type=Path, default=Path("outputs/ablation"), help="the ablation study's runs")
    add_pretrain_arguments(ap)  # how a row missing from --work is trained: its priors' budgets
    add(
        "--report-only",
        action="store_true",
        help="rebuild the report from the units stored under --out; train or evaluate nothing",
    )
    return ap


def _evaluate(args: argparse.Namespace, policy_dir: Path, p: Perturbation | None) -> dict:
    policy = MultiViewVLAPolicy.from_pretrained(policy_dir).eval()
    report = evaluate_trained(
        policy,
        episodes=args.episodes,
        max_steps=args.max_steps,
        gifs=False,
        workers=args.nproc,
        perturbation=p,
        log=lambda m: None,
    )
    return {t: r["successes"] for t, r in report["tasks"].items()}


def _policy_dir(args: argparse.Namespace, ab: argparse.Namespace, row: str) -> Path:
    run = Path(args.work) / "runs" / row / f"seed{args.seed}"
    if not (run / "policy" / "config.json").exists():
        ablation.run_one(ab, row, args.seed)  # train (and evaluate) it first
    return run / "policy"


def summarize(units: dict[str, dict[str, dict[str, list[bool]]]]) -> dict[str, Any]:
    """``units[row][key]`` (key ``clean`` or ``family:severity``) -> rates, intervals, drops."""
    out: dict[str, Any] = {}
    for row, by_key in units.items():
        pooled = {}
        for key, tasks in by_key.items():
            k = sum(sum(v) for v in tasks.values())
            n = sum(len(v) for v in tasks.values())
            pooled[key] = {"k": k, "n": n, "rate": k / n, "ci95": list(wilson_interval(k, n))}
        clean = pooled.get("clean")
        for key, r in pooled.items():
            if key == "clean" or clean is None:
                continue
            r["drop"] = difference_record(
                *difference_interval(clean["k"], clean["n"], r["k"], r["n"])
            )
            r["kept"] = r["rate"] / clean["rate"] if clean["rate"] > 0 else None
            r["kept_ci95"] = list(ratio_interval(r["k"], r["n"], clean["k"], clean["n"]))
            r["in_distribution"] = in_distribution(row, key)
        out[row] = pooled
    goals = {row: goal(pooled) for row, pooled in out.items()}
    return {
        "rows": out,
        "comparisons": compare_rows(out),
        "keep_target": KEEP_TARGET,
        "goals": goals,
    }


def training_brightness(row: str) -> tuple[float, float] | None:
    """The range of brightness factors ``row`` was trained under (ablation's CONFIGS), or None
    for a row trained without a brightness augmentation."""
    cfg = ablation.CONFIGS.get(row, {})
    spread = cfg.get("train", {}).get("image_brightness", 0.0)
    levels = cfg.get("prepare", {}).get("brightness_levels", [])
    if levels:
        return (min(1.0, *levels), max(1.0, *levels))
    return (1.0 - spread, 1.0 + spread) if spread > 0 else None


def in_distribution(row: str, key: str) -> bool:
    """Whether the perturbation ``key`` (``family:severity``) lies inside what ``row`` was
    trained on: a lighting level inside its brightness augmentation's range (then its figure
    is not zero-shot)."""
    family, _, severity = key.partition(":")
    trained = training_brightness(row)
    if family != "lighting" or trained is None:
        return False
    return trained[0] <= LIGHT_SCALE[int(severity)] <= trained[1]


def goal(pooled: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """The zero-shot goal at severity 1: ``kept >= KEEP_TARGET`` in every family, none of them
    in-distribution. ``met`` needs every figure at or above the target (not its interval); the
    in-distribution families are listed and never count as met zero-shot."""
    first = {k: r for k, r in pooled.items() if k.endswith(":1") and r.get("kept") is not None}
    if not first:
        return None
    short = sorted(k for k, r in first.items() if r["kept"] < KEEP_TARGET)
    inside = sorted(k for k, r in first.items() if r.get("in_distribution"))
    missing = sorted(set(FAMILIES) - {k.split(":")[0] for k in first})
    return {
        "target": KEEP_TARGET,
        "families": len(first),
        "below_target": short,
        "in_distribution": inside,
        "not_evaluated": missing,
        "met": not short and not inside and not missing,
    }


def compare_rows(rows: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Each later row against the first, under every perturbation both were evaluated on:
    the difference of their successes (Newcombe) and of their drops from clean (MOVER), e.g.
    whether the geometry priors make the policy lose less under a perturbation than the
    baseline does."""
    names = list(rows)
    out = []
    for name in names[1:]:
        first, other = rows[names[0]], rows[name]
        for key in (k for k in other if k in first):
            a, b = other[key], first[key]
            entry: dict[str, Any] = {
                "row": name,
                "against": names[0],
                "perturbation": key,
                "success": difference_record(*difference_interval(a["k"], a["n"], b["k"], b["n"])),
            }
            if key != "clean" and "clean" in first and "clean" in other:
                ca, cb = other["clean"], first["clean"]
                entry["drop"] = difference_record(
                    *drop_difference_interval(
                        ((ca["k"], ca["n"]), (a["k"], a["n"])),
                        ((cb["k"], cb["n"]), (b["k"], b["n"])),
                    )
                )
            out.append(entry)
    return out


def _cell(c: dict[str, Any] | None) -> str:
    """A stored difference (:func:`~examples.studies.stats.difference_record`) in points."""
    if c is None:
        return "-"
    mark = "" if c["resolved"] else " (unresolved)"
    lo, hi = c["ci95"]
    return f"{c['difference'] * 100:+.1f} [{lo * 100:+.1f}, {hi * 100:+.1f}]{mark}"


def format_table(summary: dict[str, Any]) -> str:
    rows, goals = [], []
    for row, pooled in summary["rows"].items():
        for key, r in pooled.items():
            lo, hi = r["ci95"]
            kept = "-"
            if r.get("kept") is not None:
                k_lo, k_hi = r.get("kept_ci95", [None, None])
                kept = f"{r['kept'] * 100:.0f}%"
                if k_lo is not None:
                    kept += f" [{k_lo * 100:.0f}, {k_hi * 100:.0f}]"
                if r.get("in_distribution"):
                    kept += " (in-distribution)"
            rate = f"{r['rate'] * 100:.1f}% [{lo * 100:.1f}, {hi * 100:.1f}]"
            rows.append([row, key, rate, _cell(r.get("drop")), kept])
        g = summary.get("goals", {}).get(row)
        if g is not None:
            why = []
            if g["below_target"]:
                why.append(f"below {g['target'] * 100:.0f}%: {', '.join(g['below_target'])}")
            if g["in_distribution"]:
                why.append(f"in-distribution: {', '.join(g['in_distribution'])}")
            if g.get("not_evaluated"):
                why.append(f"not evaluated: {', '.join(g['not_evaluated'])}")
            verdict = "met" if g["met"] else "not met (" + "; ".join(why) + ")"
            goals.append(f"- {row}: {verdict}")
    header = ["row", "perturbation", "success [95% CI]", "drop from clean [95% CI]", "kept"]
    lines = [markdown_table(header, rows)]
    if goals:
        lines += [
            "",
            f"Zero-shot goal, {summary['keep_target'] * 100:.0f}% of clean success kept at "
            "severity 1 in every family (the figure itself, not its interval; a family the row "
            "was trained to cover never counts):",
            *goals,
        ]
    if summary.get("comparisons"):
        lines += [
            "",
            "| row - first row | perturbation | success difference [95% CI] | "
            "drop difference [95% CI, MOVER] |",
            "|---|---|---|---|",
        ]
    for c in summary.get("comparisons", []):
        lines.append(
            f"| {c['row']} - {c['against']} | {c['perturbation']} | {_cell(c['success'])} | "
            f"{_cell(c.get('drop'))} |"
        )
    return "\n".join(lines) + "\n"


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    rows = doc["results"]["rows"]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    width = 0.8 / max(1, len(rows))
    for i, (row, pooled) in enumerate(rows.items()):
        keys = [k for k in pooled if k != "clean"]
        xs = [j + i * width for j in range(len(keys))]
        ax.bar(xs, [pooled[k]["rate"] * 100 for k in keys], width, label=row)
        if "clean" in pooled:
            ax.axhline(pooled["clean"]["rate"] * 100, ls="--", lw=1, color=f"C{i}")
        ax.set_xticks([j + width * (len(rows) - 1) / 2 for j in range(len(keys))], keys)
    plt.setp(ax.get_xticklabels(), rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("success (%); dashed: clean")
    ax.set_ylim(0, 100)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def training_arguments(args: argparse.Namespace) -> argparse.Namespace:
    """How a row missing from ``--work`` is trained: the ablation study's defaults, with this
    run's work folder, rows and priors' budgets (so a work folder whose priors were pre-trained
    for a step budget is not refused)."""
    ab = ablation.build_parser().parse_args(["--work", str(args.work)])
    ab.configs, ab.inference_steps = list(args.rows), [4]
    for flag in ("encoder_seconds", "autoencoder_seconds", "synthesizer_seconds", "pretrain_steps"):
        setattr(ab, flag, getattr(args, flag))
    return ab


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    ab = training_arguments(args)
    args.max_steps = 500
    if args.quick:
        args.rows, args.families, args.severities = ["full"], ["lighting", "instruction"], [1]
        args.episodes, args.nproc, args.max_steps = 1, 1, 20
        args.work = Path(args.out) / "work"
        ab.out = Path(args.out) / "ablation"
        ablation._quick(ab)
        ab.work = args.work
    started = start(args)
    for flag in ("episodes", "nproc"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag} must be >= 1; got {getattr(args, flag)}")
    priors = pretrain_budget_record(
        [ab.encoder_seconds, ab.autoencoder_seconds, ab.synthesizer_seconds], ab.pretrain_steps
    )
    # a stored unit is reused only for the same runs: the same work folder and priors' budgets
    protocol = {
        "episodes": args.episodes,
        "max_steps": args.max_steps,
        "seed": args.seed,
        "work": str(args.work),
        "priors": priors,
    }
    units: dict[str, dict[str, Any]] = {}
    for row in args.rows:
        policy_dir = None if args.report_only else _policy_dir(args, ab, row)
        keys = [("clean", None)] + [
            (f"{f}:{s}", Perturbation(f, s)) for f in args.families for s in args.severities
        ]
        for key, p in keys:
            config = {**protocol, "row": row, "perturbation": key}
            name = f"{row}_seed{args.seed}_{key.replace(':', '_')}"
            if args.report_only:
                stored = ablation.stored_unit(args.out, name, config)
                if stored is None:
                    raise SystemExit(f"robustness: --report-only, but unit {name} is not stored")
                units.setdefault(row, {})[key] = stored
                continue
            units.setdefault(row, {})[key] = unit(
                args.out, name, config, lambda d=policy_dir, p=p: _evaluate(args, d, p)
            )
    summary = summarize(units)
    table = format_table(summary)
    return finish("robustness", args, argv, summary, table=table, started=started, plot=plot)


if __name__ == "__main__":
    main()
