"""The registry of the README's headline claims: each figure read from its results file.

A :class:`Claim` names the README claims-table row it belongs to, the results file and the
value in it, how the value is written, and (where the claim has a goal) the rule that turns the
value into the verdict the row must state. ``tests/test_claims.py`` fails when the README's row
does not show the figure its file holds, or a verdict its rule does not give, so a figure is
never typed by hand out of step with its file. ``python -m examples.studies.claims`` prints the
table of what the files say.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["CLAIMS", "Claim", "check", "main", "percent", "points"]

from examples.envs.metaworld.tasks import TASKS_MT10

ROOT = Path(__file__).resolve().parents[2]


def percent(x: float) -> str:
    """A rate as the docs write it: ``0.5725 -> "57.2%"`` (round half to even, as ``format``)."""
    return f"{100 * x:.1f}%"


def points(x: float) -> str:
    """A difference of rates in signed points: ``0.0625 -> "+6.2"``."""
    return f"{100 * x:+.1f}"


def interval(ci: list[float]) -> str:
    """A 95% interval in percent: ``[0.587, 0.681] -> "[58.7, 68.1]"``."""
    return f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


@dataclass(frozen=True)
class Claim:
    """One figure of the README's claims table.

    Args:
        row: text that starts the row's first cell.
        file: the results file, relative to the repository root.
        value: the figure, read from the file's JSON.
        text: how the README writes it.
        verdict: the words the row's verdict must hold, from the file's JSON (None: no rule).
    """

    row: str
    file: str
    value: Callable[[dict[str, Any]], Any]
    text: Callable[[Any], str] = percent
    verdict: Callable[[dict[str, Any]], str] | None = None

    def data(self) -> dict[str, Any]:
        return json.loads((ROOT / self.file).read_text())

    def figure(self) -> str:
        return self.text(self.value(self.data()))


def _rows(results: dict[str, Any]) -> dict[str, Any]:
    return results["results"]["rows"]


def _comparison(results: dict[str, Any], a: str, b: str) -> dict[str, Any]:
    return next(c for c in results["results"]["comparisons"] if (c["a"], c["b"]) == (a, b))


def _kept_goal(results: dict[str, Any]) -> str:
    """The robustness goal, as the study's own rule decides it
    (:func:`examples.studies.robustness.goal`)."""
    return "met" if results["results"]["goals"]["full_prior_brightness"]["met"] else "not met"


def _trained_states(report: dict[str, Any]) -> str:
    """What a LIBERO figure was measured on: every trial on an init state a demonstration
    started from (these reports predate ``trained_states_evaluated``; their first init and
    the collection's 50 init states a task say so)."""
    count = report.get("trained_states_evaluated")
    if count is None:  # the policy was trained on init states 0-49 of every task
        count = sum(len(t["inits"]) for t in report["tasks"])
    return f"trained_states_evaluated {count} of {report['trials']}"


_MAIN = "docs/results/metaworld/report.json"
_MAIN_EVAL = "docs/results/metaworld/eval.json"
_INRUN = "docs/results/metaworld_inrun_priors/report.json"
_INRUN_EVAL = "docs/results/metaworld_inrun_priors/eval.json"
_LADDER = "docs/results/ablation_priors_seeds/results.json"
_ROBUST = "docs/results/robustness_prior_brightness/results.json"
_LIBERO = "docs/results/libero_policy/steps8000_all50_eval_standard/eval.json"
_LIBERO_HELDOUT = "docs/results/libero_policy/steps4000_eval_heldout_pooled/eval.json"
_PRIORS = "docs/results/prior_transfer/results.json"
_PRIORS_ROW = "priors pre-trained on the 40 other Meta-World tasks"


_SEMANTIC = "docs/results/metaworld_semantic/report.json"
_SEMANTIC_EVAL = "docs/results/metaworld_semantic/eval.json"
_SEMANTIC_ROW = "(beyond the paper) the semantic encoder pre-trained on the 40 other tasks"
# the choice among the three, made on validation layouts (10 a task)
_SEMANTIC_VALIDATION = {
    "from scratch": "docs/results/metaworld_rerun/eval_validation/eval.json",
    "fine-tuned": "docs/results/metaworld_semantic/eval_validation/eval.json",
    "fixed": "docs/results/metaworld_semantic_fixed/eval_validation/eval.json",
}

_ORACLE_EVAL = "docs/results/metaworld_oracle_state/eval.json"
_ORACLE_ROW = "(an upper bound outside the paper's setting) the policy told where the object"
_ORACLE_RESIDUAL_EVAL = "docs/results/metaworld_oracle_residual/eval.json"
_RESIDUAL = "docs/results/metaworld_residual"
_RESIDUAL_ROW = "(beyond the paper) a residual fusion that hands the semantic tokens on"

_LAYOUTS = "docs/results/metaworld_mt10layouts_residual_aux"
_LAYOUTS_ROW = "(beyond the paper) the semantic encoder pre-trained on MT10's own rendered layouts"

_REALTIME = "docs/results/realtime/results.json"
_REALTIME_ROW = "(beyond the paper) real-time chunking at an inference delay of 4 steps"


def _cell(results: dict[str, Any], key: str) -> dict[str, Any]:
    return results["results"]["summary"]["cells"][key]


def _realtime_goal(results: dict[str, Any]) -> str:
    """Issue 46's goal as the study's own rule decides it (:func:`examples.studies.realtime.
    goal`): met when a mode meets it."""
    goals = results["results"]["goal"].values()
    return "met" if any(isinstance(g, dict) and g["met"] for g in goals) else "not met"


def _priors(results: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The in-run priors (pre-trained on MT10's own demonstrations) and the others (on tasks
    outside MT10), of the prior-transfer study."""
    rows = results["results"]["priors"]
    own = {n: r for n, r in rows.items() if set(r["corpus"]["tasks"]) <= set(TASKS_MT10)}
    return own, {n: r for n, r in rows.items() if n not in own}


def _best_other(results: dict[str, Any], key: str) -> float:
    """The best figure of the priors pre-trained elsewhere: lowest depth abs_rel, highest PSNR."""
    _, other = _priors(results)
    if key == "abs_rel":
        return min(r["depth"]["abs_rel"] for r in other.values())
    return max(r["synth_psnr"] for r in other.values())


def _own(results: dict[str, Any], key: str) -> float:
    (own,) = _priors(results)[0].values()
    return own["depth"]["abs_rel"] if key == "abs_rel" else own["synth_psnr"]


def _priors_verdict(results: dict[str, Any]) -> str:
    """Whether priors from elsewhere beat the in-run ones on held-out MT10 frames: on depth
    (abs_rel) and on the synthesised views (PSNR) both, one of them, or neither."""
    depth = _best_other(results, "abs_rel") < _own(results, "abs_rel")
    views = _best_other(results, "psnr") > _own(results, "psnr")
    return {2: "ahead of the in-run priors", 1: "mixed", 0: "behind the in-run priors"}[
        depth + views
    ]


def _successes(report: dict[str, Any]) -> tuple[int, int]:
    k = sum(sum(t["successes"]) for t in report["tasks"].values())
    return k, sum(len(t["successes"]) for t in report["tasks"].values())


def _against(report: dict[str, Any], other: str) -> tuple[float, float, float]:
    """``report``'s success minus that of the evaluation in the file ``other``: Newcombe's
    difference and interval."""
    from examples.studies.stats import difference_interval

    return difference_interval(
        *_successes(report), *_successes(json.loads((ROOT / other).read_text()))
    )


def _against_inrun(report: dict[str, Any]) -> tuple[float, float, float]:
    """The main job's success (``report``, the released priors) minus the same job's with
    priors pre-trained on MT10's own demonstrations."""
    return _against(report, _INRUN_EVAL)


def _against_main(report: dict[str, Any]) -> tuple[float, float, float]:
    """A variant of the main job (``report``) minus the main job, on the same test layouts."""
    return _against(report, _MAIN_EVAL)


def _resolved_by(difference: Callable[[dict[str, Any]], tuple[float, float, float]]):
    def verdict(report: dict[str, Any]) -> str:
        _, low, high = difference(report)
        return "resolved" if low > 0 or high < 0 else "unresolved"

    return verdict


_resolved = _resolved_by(_against_inrun)


def _signed(d: tuple[float, float, float]) -> str:
    return f"{points(d[0])} [{points(d[1])}, {points(d[2])}]"


def _wilson(report: dict[str, Any]) -> list[float]:
    from examples.studies.stats import wilson_interval

    k = sum(sum(t["successes"]) for t in report["tasks"].values())
    n = sum(len(t["successes"]) for t in report["tasks"].values())
    return list(wilson_interval(k, n))


def _variant(row: str, file: str) -> tuple[Claim, ...]:
    """A main-job variant's test figure, its interval, and its difference from the main job
    (with the resolved / unresolved verdict)."""
    return (
        Claim(row, file, lambda r: r["mean_success_rate"]),
        Claim(row, file, _wilson, interval),
        Claim(row, file, _against_main, _signed, verdict=_resolved_by(_against_main)),
    )


def _validation(row: str, folder: str) -> Claim:
    """The validation figure of the run whose results are in ``folder``."""
    return Claim(
        row,
        f"{folder}/eval_validation/eval.json",
        lambda r: r["mean_success_rate"],
        lambda x: f"validation {percent(x)}",
    )


def _tasks(row: str, file: str, tasks: tuple[str, ...]) -> tuple[Claim, ...]:
    """Per-task success rates of one evaluation, as ``"reach 25%"``."""
    return tuple(
        Claim(
            row,
            file,
            lambda r, t=t: r["tasks"][t]["success_rate"],
            lambda x, t=t: f"{t} {100 * x:.0f}%",
        )
        for t in tasks
    )


CLAIMS: tuple[Claim, ...] = (
    Claim("the full model on all of MT10", _MAIN, lambda r: r["mean_success_rate"]),
    Claim("the full model on all of MT10", _MAIN_EVAL, _wilson, interval),
    Claim(
        "the full model on all of MT10",
        _MAIN,
        lambda r: r["trained_states_evaluated"],
        lambda n: f"trained_states_evaluated {n}",
    ),
    Claim("the full model on all of MT10", _INRUN, lambda r: r["mean_success_rate"]),
    Claim("the full model on all of MT10", _INRUN_EVAL, _wilson, interval),
    *(
        Claim("each rung of the paper's ladder", _LADDER, lambda r, n=name: _rows(r)[n]["rate"])
        for name in ("baseline", "tokens", "g3t_velocity", "full")
    ),
    Claim(
        "each rung of the paper's ladder",
        _LADDER,
        lambda r: _comparison(r, "full", "baseline")["difference"],
        points,
    ),
    Claim(
        "(beyond the paper) both together",
        _LADDER,
        lambda r: _rows(r)["full_aux_conv"]["ci95"],
        interval,
    ),
    Claim(
        "(beyond the paper) both together",
        _LADDER,
        lambda r: _comparison(r, "full_aux_conv", "full")["difference"],
        points,
    ),
    Claim(
        "robustness",
        _ROBUST,
        lambda r: _rows(r)["full_prior_brightness"]["lighting:1"]["kept"],
        verdict=_kept_goal,
    ),
    Claim("LIBERO-Object", _LIBERO, lambda r: r["mean_success_rate"]),
    Claim("LIBERO-Object", _LIBERO, lambda r: r["ci95"], interval),
    Claim("LIBERO-Object", _LIBERO, lambda r: r, _trained_states),
    Claim("LIBERO-Object", _LIBERO_HELDOUT, lambda r: r["mean_success_rate"]),
    Claim(
        _PRIORS_ROW,
        _PRIORS,
        lambda r: _best_other(r, "abs_rel"),
        lambda x: f"abs_rel {x:.3f}",
        verdict=_priors_verdict,
    ),
    Claim(_PRIORS_ROW, _PRIORS, lambda r: _own(r, "abs_rel"), lambda x: f"{x:.3f}"),
    Claim(_PRIORS_ROW, _PRIORS, lambda r: _best_other(r, "psnr"), lambda x: f"{x:.2f} dB"),
    Claim(_PRIORS_ROW, _PRIORS, lambda r: _own(r, "psnr"), lambda x: f"{x:.2f} dB"),
    Claim(_REALTIME_ROW, _REALTIME, lambda r: _cell(r, "aml:plain@0")["success_rate"]),
    Claim(_REALTIME_ROW, _REALTIME, lambda r: _cell(r, "aml:guided@4")["success_rate"]),
    Claim(
        _REALTIME_ROW,
        _REALTIME,
        lambda r: _cell(r, "aml:naive@4")["boundary_jump"],
        lambda x: f"naive {x:.3f}",
    ),
    Claim(
        _REALTIME_ROW,
        _REALTIME,
        lambda r: _cell(r, "aml:guided@4")["boundary_jump"],
        lambda x: f"guided {x:.3f}",
    ),
    Claim(
        _REALTIME_ROW,
        _REALTIME,
        lambda r: _cell(r, "aml_rtc:conditioned@4")["success_rate"],
        verdict=_realtime_goal,
    ),
    Claim(
        _REALTIME_ROW,
        _REALTIME,
        lambda r: r["results"]["goal"]["conditioned"]["vs_plain_policy_d0"],
        lambda d: f"{points(d['difference'])} [{points(d['ci95'][0])}, {points(d['ci95'][1])}]",
    ),
    Claim(
        _REALTIME_ROW,
        _REALTIME,
        lambda r: r["results"]["goal"]["guided"]["cost_ratio"],
        lambda x: f"{x:.2f}x",
    ),
    Claim(_PRIORS_ROW, _MAIN_EVAL, _against_inrun, _signed, verdict=_resolved),
    Claim(_SEMANTIC_ROW, _SEMANTIC, lambda r: r["mean_success_rate"]),
    Claim(_SEMANTIC_ROW, _SEMANTIC_EVAL, _wilson, interval),
    Claim(
        _SEMANTIC_ROW,
        _SEMANTIC_EVAL,
        _against_main,
        _signed,
        verdict=_resolved_by(_against_main),
    ),
    *_variant(_ORACLE_ROW, _ORACLE_EVAL),
    *_tasks(_ORACLE_ROW, _ORACLE_EVAL, ("reach", "pick-place")),
    Claim(
        _ORACLE_ROW,
        _ORACLE_RESIDUAL_EVAL,
        lambda r: r["mean_success_rate"],
        lambda x: f"with the residual fusion {percent(x)}",
    ),
    Claim(_ORACLE_ROW, _ORACLE_RESIDUAL_EVAL, _wilson, interval),
    Claim(_ORACLE_ROW, _ORACLE_RESIDUAL_EVAL, _against_main, _signed),
    *_tasks(_ORACLE_ROW, _ORACLE_RESIDUAL_EVAL, ("reach", "push", "pick-place", "peg-insert-side")),
    Claim(
        _ORACLE_ROW,
        _ORACLE_RESIDUAL_EVAL.replace("eval.json", "eval_train_layouts/eval.json"),
        lambda r: (r["tasks"]["reach"]["success_rate"], r["tasks"]["pick-place"]["success_rate"]),
        lambda x: (
            f"on its own training layouts reach {100 * x[0]:.0f}% and pick-place {100 * x[1]:.0f}%"
        ),
    ),
    *_variant(_RESIDUAL_ROW, f"{_RESIDUAL}/eval.json"),
    _validation(_RESIDUAL_ROW, _RESIDUAL),
    Claim(
        _RESIDUAL_ROW,
        f"{_RESIDUAL}_aux_conv/eval.json",
        lambda r: r["mean_success_rate"],
        lambda x: f"with --aux-state and the conv stem {percent(x)}",
    ),
    Claim(_RESIDUAL_ROW, f"{_RESIDUAL}_aux_conv/eval.json", _against_main, _signed),
    _validation(_RESIDUAL_ROW, f"{_RESIDUAL}_aux_conv"),
    *_variant(_LAYOUTS_ROW, f"{_LAYOUTS}/eval.json"),
    Claim(
        _LAYOUTS_ROW,
        f"{_LAYOUTS}/eval.json",
        lambda r: _against(r, f"{_RESIDUAL}_aux_conv/eval.json"),
        lambda d: f"{_signed(d)} against the same options from scratch",
    ),
    _validation(_LAYOUTS_ROW, _LAYOUTS),
    Claim(
        _LAYOUTS_ROW,
        f"{_LAYOUTS}/seeds.json",
        lambda r: [s["rate"] for s in r["seeds"]],
        lambda x: "seeds " + " and ".join(percent(v) for v in x),
    ),
    Claim(
        _LAYOUTS_ROW,
        f"{_LAYOUTS}/seeds.json",
        lambda r: r["pooled"],
        lambda p: (
            f"pooled {percent(p['rate'])} of {p['episodes']} {interval(p['wilson95'])}, "
            f"seed-and-layout bootstrap {interval(p['seed_layout_bootstrap95'])}"
        ),
    ),
    *_tasks(
        _LAYOUTS_ROW, f"{_LAYOUTS}/eval.json", ("reach", "push", "pick-place", "peg-insert-side")
    ),
    Claim(
        _LAYOUTS_ROW,
        "docs/results/metaworld_mt10layouts/eval.json",
        lambda r: r["mean_success_rate"],
        lambda x: f"the same release with the paper's fusion {percent(x)}",
    ),
    _validation(_LAYOUTS_ROW, "docs/results/metaworld_mt10layouts"),
    Claim(
        _LAYOUTS_ROW,
        "docs/results/semantic_prior_mt10_layouts/results.json",
        lambda r: r["corpus_tasks_new_layouts"]["per_task_mean_of"],
        lambda e: (
            f"object {e['object']:.1f} cm and goal {e['goal']:.1f} cm (each task's mean: "
            f"{e['object_blind']:.1f} and {e['goal_blind']:.1f})"
        ),
    ),
    *(
        Claim(
            _SEMANTIC_ROW,
            file,
            lambda r: r["mean_success_rate"],
            lambda x, n=name: f"{n} {percent(x)}",
        )
        for name, file in _SEMANTIC_VALIDATION.items()
    ),
)


def readme_rows(text: str) -> dict[str, list[str]]:
    """The README claims table's rows by their first cell: ``{first cell: cells}``."""
    rows = {}
    lines = text.split("| claim tested |", 1)[1].splitlines()[2:]
    for line in lines:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        rows[cells[0]] = cells
    return rows


def check(readme: str, claims: tuple[Claim, ...] = CLAIMS) -> list[str]:
    """Each way ``readme``'s claims table disagrees with the files (empty when it agrees)."""
    rows = readme_rows(readme)
    problems = []
    for claim in claims:
        matches = [cells for first, cells in rows.items() if first.startswith(claim.row)]
        if len(matches) != 1:
            problems.append(f"{len(matches)} README rows start with {claim.row!r}")
            continue
        cells = matches[0]
        if claim.figure() not in cells[1]:
            problems.append(
                f"README row {claim.row!r} does not show {claim.figure()} ({claim.file})"
            )
        if claim.verdict is not None:
            verdict = claim.verdict(claim.data())
            said = cells[-1].lower()
            # "met" must not be read inside "not met"
            if verdict == "met" and ("not met" in said or "met" not in said):
                problems.append(f"README row {claim.row!r}: its file's verdict is 'met'")
            if verdict != "met" and verdict not in said:
                problems.append(f"README row {claim.row!r}: its file's verdict is {verdict!r}")
    return problems


def main() -> list[dict[str, str]]:
    table = []
    for claim in CLAIMS:
        verdict = claim.verdict(claim.data()) if claim.verdict else ""
        table.append({"row": claim.row, "figure": claim.figure(), "verdict": verdict})
        print(f"{claim.row[:40]:40s}  {claim.figure():38s}  {verdict}  ({claim.file})")
    return table


if __name__ == "__main__":
    main()
