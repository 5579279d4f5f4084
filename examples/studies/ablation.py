"""The ablation ladder on Meta-World MT10: what each part of the policy adds, with intervals.

The paper's ablation table at this machine's scale. Every row is the main job's policy
(:mod:`examples.pipeline`) trained on the same demonstrations, for the same steps and batch,
with the same frozen encoders, and evaluated in closed loop on the same unseen layouts; rows
differ only in the options below. The inputs are the paper's: the main camera, the wrist
camera, the instruction and ``obs[:4]``; side-view latents come from the frozen learned
synthesiser (main view -> side latents) unless the row says ``rendered``.

The ladder (each row adds one thing to the one before):

* ``baseline``: semantic tokens only, velocity head (the paper's baseline);
* ``tokens``: + the geometry tokens of the frozen depth encoder (VGGT's place), velocity head;
* ``g3t_velocity``: + synthesised side views fused by G3T, velocity head;
* ``full``: + AML (clean-action prediction): the paper's full model.

Extra rows, each against ``full``: ``oracle`` (rendered side cameras instead of synthesised
views: an upper bound, not the paper's setting) and ``concat``, ``cross_attention``,
``inverse_cross_attention``, ``self_attention`` (G3T replaced by each ablation fuser of
:data:`g3t.BASELINES`).

Every row trains with the same time sampler (``LogitNormalTime(-0.8, 0.8)``, AML's default), so
``g3t_velocity`` and ``full`` differ in the prediction target alone. The frozen encoders (depth
encoder, autoencoder, synthesiser) are pre-trained once, in the ``full`` row's first seed, and
copied into every other run (:func:`examples.pipeline.prepare.copy_frozen_encoders`). A seed
``k`` seeds the policy's initialisation and the training batches and noise; the data, the
frozen encoders and the evaluation layouts are shared.

Statistics: a row's mean success pools every (seed, task, layout) episode; its 95% interval
is Wilson's; the spread over seeds is the list of per-seed means. Two rows are compared by
Newcombe's interval of the difference (:mod:`examples.studies.stats`); a difference whose
interval contains 0 is reported as unresolved.

Run: ``python -m examples.studies.ablation`` (all rows, 2 seeds: about 40 minutes of 2 CPU
cores per (row, seed)); ``--configs full baseline`` for some rows; ``--quick`` for the CI
smoke version. Each (row, seed) is stored in ``<out>/units/`` as it finishes (a killed study
recomputes only the missing ones); runs, data and caches live under ``--work``.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np

from examples.envs.metaworld.collect import collect
from examples.envs.metaworld.env import MetaWorldCameras
from examples.envs.metaworld.tasks import TASKS_MT10
from examples.eval.metaworld import heldout_action_error
from examples.harness import finish, parser, start, unit
from examples.pipeline.prepare import (
    add_pretrain_arguments,
    prepare,
    pretrain_budget_record,
    pretrain_budgets,
    priors_fingerprint,
)
from examples.pipeline.stages import (
    collect_stage,
    evaluate_stage,
    export_stage,
    train_stage,
)
from examples.policies.multiview.configuration import OBJECT_GOAL_DIMS
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.studies.stats import (
    difference_interval,
    difference_record,
    drop_difference_interval,
    holm,
    seed_layout_bootstrap,
    wilson_interval,
)
from examples.tables import markdown_table
from examples.train.checkpoint import STATE_JSON, latest_checkpoint
from examples.train.trainer import TrainConfig
from geometry.io.atomic import read_json

__all__ = ["CONFIGS", "GRID", "LADDER", "STUDIES", "build_parser", "main", "summarize"]

HELDOUT_SEED_OFFSET = (
    50_000  # layouts of the held-out demonstrations (training: 0.., eval: 100000..)
)
TIME_SAMPLER = {"name": "LogitNormalTime", "mean": -0.8, "std": 0.8}

#: Each row's PolicyConfig options (on top of the shared ones: learned views, TIME_SAMPLER).
CONFIGS: dict[str, dict[str, Any]] = {
    "baseline": {"geometry": "none", "prediction": "velocity"},
    "tokens": {"geometry": "tokens", "prediction": "velocity"},
    "g3t_velocity": {"geometry": "g3t", "prediction": "velocity"},
    "full": {"geometry": "g3t", "prediction": "action"},
    "oracle": {"geometry": "g3t", "prediction": "action", "view_source": "rendered"},
    "concat": {"geometry": "g3t", "prediction": "action", "fuser": "concat"},
    "cross_attention": {"geometry": "g3t", "prediction": "action", "fuser": "cross_attention"},
    "inverse_cross_attention": {
        "geometry": "g3t",
        "prediction": "action",
        "fuser": "inverse_cross_attention",
    },
    "self_attention": {"geometry": "g3t", "prediction": "action", "fuser": "self_attention"},
    "g3t_noise": {"geometry": "g3t", "prediction": "noise"},
    # the full model trained with photometric augmentation (TrainConfig.image_brightness)
    "full_brightness": {
        "geometry": "g3t",
        "prediction": "action",
        "train": {"image_brightness": 0.5},
    },
    # the same augmentation reaching the frozen priors: their features cached at four more
    # brightness levels, each sample lit at one of them (TrainConfig.prior_brightness)
    "full_prior_brightness": {
        "geometry": "g3t",
        "prediction": "action",
        "prepare": {"brightness_levels": [0.5, 0.75, 1.25, 1.5]},
        "train": {"prior_brightness": True},
    },
    # the full model with an auxiliary loss beyond the paper: it learns to predict the object's
    # and the goal's positions from its fused context (training only; PolicyConfig.aux_state_dims)
    "full_aux": {
        "geometry": "g3t",
        "prediction": "action",
        "aux_state_dims": list(OBJECT_GOAL_DIMS),
    },
    # the full model with a convolutional patch embedding in its semantic encoder, beyond the
    # paper (PolicyConfig.semantic_stem; examples.policies.multiview.semantic.ConvStem)
    "full_conv": {"geometry": "g3t", "prediction": "action", "semantic_stem": "conv"},
    # both: the stem that can locate the small targets and the loss that asks it to
    "full_aux_conv": {
        "geometry": "g3t",
        "prediction": "action",
        "aux_state_dims": list(OBJECT_GOAL_DIMS),
        "semantic_stem": "conv",
    },
}
LADDER = ("baseline", "tokens", "g3t_velocity", "full")
#: The rows with G3T replaced by an ablation fuser, one per entry of g3t.BASELINES.
FUSER_ROWS = ("concat", "cross_attention", "inverse_cross_attention", "self_attention")
DONOR = "full"  # the row whose first seed pre-trains the shared frozen encoders

#: The prediction x chunk grid (the full model's inputs; chunk 16 is the ladder's own rows).
#: A chunk of H actions executes its first H // 2 before the policy looks again.
PREDICTIONS = ("action", "velocity", "noise")
CHUNKS = (8, 16, 30)
GRID: dict[tuple[str, int], str] = {
    ("action", 16): "full",
    ("velocity", 16): "g3t_velocity",
    ("noise", 16): "g3t_noise",
}
for _p in PREDICTIONS:
    for _h in (8, 30):
        GRID[(_p, _h)] = f"{_p}_h{_h}"
        CONFIGS[f"{_p}_h{_h}"] = {
            "geometry": "g3t",
            "prediction": _p,
            "horizon": _h,
            "n_action_steps": _h // 2,
        }
STUDIES = {
    # the ladder, then the extra rows; evaluated with the paper's 4 denoising steps
    "ladder": (
        ["full", *LADDER[:-1], "oracle", *FUSER_ROWS],
        [4],
    ),
    # AML against velocity and noise prediction: chunk x denoising steps
    "grid": ([GRID[(p, h)] for h in CHUNKS for p in PREDICTIONS], [1, 4, 10]),
}

_INPUTS = {
    "none": "main + wrist RGB, instruction, obs[:4]",
    "tokens": "main + wrist RGB, instruction, obs[:4]; depth-encoder tokens of main",
    "g3t": "main + wrist RGB, instruction, obs[:4]; depth tokens + side-view latents",
}


def build_parser() -> argparse.ArgumentParser:
    ap = parser("ablation", __doc__, seeds=2, batch_size=32)
    add = ap.add_argument
    add("--study", default="ladder", choices=list(STUDIES), help="the rows and denoising steps")
    add(
        "--configs",
        nargs="+",
        default=None,
        choices=list(CONFIGS),
        help="rows to run, in this order (seed-major); None: the study's",
    )
    add(
        "--inference-steps",
        type=int,
        nargs="+",
        default=None,
        help="Euler steps each row is evaluated with; None: the study's (ladder 4, grid 1 4 10)",
    )
    add(
        "--first-seed",
        type=int,
        default=0,
        help="seeds FIRST_SEED .. FIRST_SEED + SEEDS - 1 (e.g. a row's second seed alone)",
    )
    add("--heldout-demos", type=int, default=3, help="held-out demonstrations per task")
    add("--tasks", nargs="+", default=list(TASKS_MT10), help="Meta-World tasks")
    add("--demos", type=int, default=20, help="demonstrations per task")
    add("--episodes", type=int, default=20, help="unseen evaluation layouts per task")
    add("--steps", type=int, default=2000, help="training steps of every run")
    add("--max-steps", type=int, default=500, help="environment steps per evaluation episode")
    add("--nproc", type=int, default=2, help="training processes (DDP) and evaluation workers")
    add(
        "--report-only",
        action="store_true",
        help="summarise the (row, seed) units already stored under --out; compute nothing",
    )
    add("--work", type=Path, default=Path("outputs/ablation"), help="data, runs and caches")
    add(
        "--frozen-from",
        type=Path,
        default=None,
        help="a prepared run whose frozen priors every row copies (e.g. another work folder's "
        "donor, for a study on more demonstrations with the same priors): nothing is "
        "pre-trained, and the run's budgets must be the ones given; None: the work folder's "
        "own donor",
    )
    add_pretrain_arguments(ap)
    return ap


def _quick(args: argparse.Namespace) -> None:
    args.tasks, args.demos, args.episodes, args.steps = ["drawer-close", "reach"], 2, 1, 4
    args.max_steps, args.nproc, args.batch_size, args.seeds = 20, 1, 4, 1
    args.configs = ["baseline", "full"] if args.study == "ladder" else ["full", "velocity_h8"]
    args.inference_steps = [4] if args.study == "ladder" else [1, 4]
    args.heldout_demos = 1
    args.encoder_seconds = args.autoencoder_seconds = args.synthesizer_seconds = 2.0
    args.work = Path(args.out) / "work"


def _log(msg: str) -> None:
    print(msg, flush=True)


def collect_data(args: argparse.Namespace) -> tuple[Path, Path]:
    """The study's demonstrations under ``args.work``: ``data`` (training) and ``heldout``
    (layouts neither training nor evaluation uses); finished episodes are kept."""
    work = Path(args.work)
    data, heldout = work / "data", work / "heldout"
    collect_stage(
        data,
        tasks=tuple(args.tasks),
        episodes=args.demos,
        image_size=128,
        frame_stride=2,
        workers=args.nproc,
        log=_log,
    )
    collect(  # demonstrations from layouts neither training nor evaluation uses
        tuple(args.tasks),
        args.heldout_demos,
        heldout,
        rig=MetaWorldCameras(image_size=128),
        frame_stride=2,
        layout_seed_offset=HELDOUT_SEED_OFFSET,
        workers=args.nproc,
        progress=False,
    )
    return data, heldout


def run_one(args: argparse.Namespace, name: str, seed: int) -> dict[str, Any]:
    """Prepare, train, export and evaluate row ``name`` with ``seed``; its result."""
    work = Path(args.work)
    data, heldout = collect_data(args)
    seconds = pretrain_budgets(args)
    donor = work / "runs" / DONOR / "seed0" if args.frozen_from is None else args.frozen_from
    if args.frozen_from is None and not (donor / "prepared.json").exists():
        prepare(data, donor, overrides=overrides(DONOR, 0), log=_log, **seconds)
    check_donor_budgets(donor, seconds)
    run = work / "runs" / name / f"seed{seed}"
    frozen = None if run == donor else donor
    options = overrides(name, seed)
    horizon = options.pop("horizon", 16)
    training = options.pop("train", {})  # TrainConfig options, not PolicyConfig ones
    preparing = options.pop("prepare", {})  # prepare's own options
    prepare(
        data,
        run,
        overrides=options,
        horizon=horizon,
        frozen_from=frozen,
        log=_log,
        **preparing,
        **seconds,
    )
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, seed=seed, **training)
    ckpt = train_stage(run, config, nproc=args.nproc, device="cpu", log=_log)
    policy_dir = export_stage(run, log=_log)
    by_steps = {}
    for k in args.inference_steps:
        report = evaluate_stage(
            policy_dir,
            episodes=args.episodes,
            out=run / ("eval" if k == 4 else f"eval_steps{k}"),
            workers=args.nproc,
            max_steps=args.max_steps,
            num_inference_steps=k,
            log=_log,
        )
        policy = MultiViewVLAPolicy.from_pretrained(policy_dir, num_inference_steps=k)
        error = heldout_action_error(
            policy, heldout, cache_dir=run / "heldout_cache", seed=seed, log=_log
        )
        by_steps[str(k)] = {
            "tasks": {t: r["successes"] for t, r in report["tasks"].items()},
            "steps_to_success": {t: r["steps"] for t, r in report["tasks"].items()},
            "eval_seconds": report["seconds"],
            "heldout": error,
        }
    history = read_json(ckpt / STATE_JSON)
    main_k = str(4 if 4 in args.inference_steps else args.inference_steps[0])
    return {
        "priors": priors_fingerprint(MultiViewVLAPolicy.from_pretrained(policy_dir)),
        "tasks": by_steps[main_k]["tasks"],
        "inference_steps": int(main_k),
        "by_steps": by_steps,
        "train_steps": history["step"],
        # the training's wall time over every call that trained it, as its checkpoint records
        # it (None: a checkpoint written before that was recorded)
        "train_seconds": history.get("seconds"),
        "checkpoint": str(latest_checkpoint(run)),
    }


def check_donor_budgets(donor: Path, budgets: dict[str, Any]) -> None:
    """Refuse a work folder whose shared priors were pre-trained with other budgets than this
    study asks for (they would be reused silently otherwise).

    Raises:
        ValueError: naming both budgets.
    """
    want = pretrain_budget_record(
        [budgets[f"{k}_seconds"] for k in ("encoder", "autoencoder", "synthesizer")],
        budgets["pretrain_steps"],
    )
    # a prepared.json from before budgets were recorded was written with seconds budgets
    have = read_json(donor / "prepared.json").get("pretraining", {}).get("budgets")
    if have is None and want["steps"] is None:
        return
    if have != want:
        raise ValueError(
            f"{donor}: its frozen priors were pre-trained with budgets {have}, this study asks "
            f"for {want}; use another --work (or the same budgets)"
        )


def stored_unit(out: Path, key: str, config: dict[str, Any]) -> dict[str, Any] | None:
    """The stored result of unit ``key`` if it was computed with ``config``, else None."""
    path = Path(out) / "units" / f"{key}.json"
    if not path.exists():
        return None
    stored = read_json(path)
    return stored["result"] if stored.get("config") == json.loads(json.dumps(config)) else None


def overrides(name: str, seed: int) -> dict[str, Any]:
    """The PolicyConfig options of row ``name`` with ``seed``."""
    base = {"view_source": "learned", "fuser": "g3t", "time_sampler": dict(TIME_SAMPLER)}
    return {**base, **CONFIGS[name], "seed": seed}


def _pool(outcomes: list[dict[str, list[bool]]]) -> dict[str, Any]:
    """Pool per-seed ``{task: [success, ...]}`` into counts, a Wilson interval, per-seed and
    per-task rates."""
    tasks = sorted({t for u in outcomes for t in u}, key=_task_order)
    per_task = {}
    for t in tasks:
        episodes = [x for u in outcomes for x in u.get(t, [])]
        per_task[t] = {"k": sum(episodes), "n": len(episodes)}
    k = sum(v["k"] for v in per_task.values())
    n = sum(v["n"] for v in per_task.values())
    per_seed = [sum(sum(v) for v in u.values()) / sum(len(v) for v in u.values()) for u in outcomes]
    return {
        "k": k,
        "n": n,
        "rate": k / n,
        "ci95": list(wilson_interval(k, n)),
        "per_seed": per_seed,
        "per_task": per_task,
    }


def _outcomes(outcomes: list[dict[str, list[bool]]]) -> list[list[bool]] | None:
    """``[seed][task x layout]`` outcomes in one order for every seed (None: the seeds do not
    share their tasks and layout counts)."""
    tasks = sorted(outcomes[0], key=_task_order)
    if any(sorted(u, key=_task_order) != tasks for u in outcomes):
        return None
    if any(len(u[t]) != len(outcomes[0][t]) for u in outcomes for t in tasks):
        return None
    return [[bool(x) for t in tasks for x in u[t]] for u in outcomes]


def _seed_interval(outcomes: list[dict[str, list[bool]]]) -> list[float] | None:
    """The seed-and-layout bootstrap interval of a row with two or more seeds (else None)."""
    flat = _outcomes(outcomes) if len(outcomes) >= 2 else None
    return None if flat is None else list(seed_layout_bootstrap(flat)[1:])


def _compare(
    a: str,
    b: str,
    ra: dict[str, Any],
    rb: dict[str, Any],
    oa: list[dict[str, list[bool]]] | None = None,
    ob: list[dict[str, list[bool]]] | None = None,
) -> dict[str, Any]:
    """Newcombe's interval of ``a - b`` over pooled episodes and, for two rows with the same
    two or more seeds on the same layouts (``oa``, ``ob``: their per-seed outcomes), the paired
    seed-and-layout bootstrap interval beside it (``ci95_seeds``, ``resolved_seeds``)."""
    out = {
        "a": a,
        "b": b,
        **difference_record(*difference_interval(ra["k"], ra["n"], rb["k"], rb["n"])),
    }
    if oa is not None and ob is not None and len(oa) == len(ob) >= 2:
        fa, fb = _outcomes(oa), _outcomes(ob)
        if fa is not None and fb is not None and np.shape(fa) == np.shape(fb):
            _, low, high = seed_layout_bootstrap(fa, fb)
            out |= {"ci95_seeds": [low, high], "resolved_seeds": low > 0 or high < 0}
    return out


def summarize(units: dict[str, list[dict[str, Any]]], *, grid: bool = True) -> dict[str, Any]:
    """Pooled rates, Wilson intervals, per-seed and per-task rates, and the comparisons; with
    ``grid`` and ``by_steps`` results also the prediction x chunk x steps grid and its
    chunk-length drops."""
    rows = {
        name: {**CONFIGS[name], **_pool([u["tasks"] for u in us])} for name, us in units.items()
    }
    outcomes = {name: [u["tasks"] for u in us] for name, us in units.items()}
    for name, outcome in outcomes.items():  # seeds as clusters, beside the pooled Wilson
        rows[name]["ci95_seeds"] = _seed_interval(outcome)
    for name, us in units.items():  # the held-out action error at the row's own steps
        own = [u.get("by_steps", {}).get(str(u.get("inference_steps", 4))) for u in us]
        mses = [b["heldout"]["mse"] for b in own if b is not None]
        rows[name]["heldout_mse"] = sum(mses) / len(mses) if mses else None
        # per seed: the frozen priors' fingerprint (None: no frozen module; "unrecorded":
        # a unit stored before units recorded it)
        frozen = CONFIGS[name]["geometry"] != "none"
        rows[name]["priors"] = [u.get("priors", "unrecorded") if frozen else None for u in us]
    pairs = [(b, a) for a, b in itertools.pairwise(LADDER)]
    pairs += [("full", "baseline")]
    extras = ("oracle", *FUSER_ROWS)
    variants = (
        "full_brightness",
        "full_prior_brightness",
        "full_aux",
        "full_conv",
        "full_aux_conv",
    )
    pairs += [(x, "full") for x in (*extras, *variants)]
    pairs += [("full_aux_conv", "full_aux"), ("full_aux_conv", "full_conv")]
    comparisons = [
        _compare(a, b, rows[a], rows[b], outcomes[a], outcomes[b])
        for a, b in pairs
        if a in rows and b in rows
    ]
    # read from one table: which comparisons survive Holm's rule over all of them
    for c, kept in zip(comparisons, holm(comparisons), strict=True):
        c["resolved_holm"] = kept
    out: dict[str, Any] = {"rows": rows, "comparisons": comparisons, "rows_compared": len(rows)}
    cells: dict[str, Any] = {}
    for (pred, chunk), name in GRID.items() if grid else ():
        for k in sorted({k for u in units.get(name, []) for k in u.get("by_steps", {})}, key=int):
            seeds = [u["by_steps"][k] for u in units[name] if k in u.get("by_steps", {})]
            cell = _pool([s["tasks"] for s in seeds])
            mses = [s["heldout"]["mse"] for s in seeds]
            cell |= {
                "row": name,
                "heldout_mse": sum(mses) / len(mses),
                "heldout_mse_per_seed": mses,
            }
            cells.setdefault(pred, {}).setdefault(str(chunk), {})[k] = cell
    if cells:
        # each prediction's drop from its shortest to its longest measured chunk
        drops = []
        for pred, by_chunk in cells.items():
            chunks = sorted(by_chunk, key=int)
            if len(chunks) < 2:
                continue
            short, long = by_chunk[chunks[0]], by_chunk[chunks[-1]]
            for k in sorted(set(short) & set(long), key=int):
                drop = _compare(
                    f"{pred} H={chunks[0]}", f"{pred} H={chunks[-1]}", short[k], long[k]
                )
                drop |= {"chunks": [int(chunks[0]), int(chunks[-1])]}
                drops.append({"prediction": pred, "inference_steps": int(k), **drop})
        out["grid"] = cells
        out["chunk_drops"] = drops
        # the paper's claim: the velocity (and noise) head loses more than AML as chunks grow
        by = {(d["prediction"], d["inference_steps"]): d for d in drops}
        contrasts = []
        for (pred, k), d in by.items():
            a = by.get(("action", k))
            if pred == "action" or a is None or a["chunks"] != d["chunks"]:
                continue
            short, long = (str(h) for h in d["chunks"])
            kn = {
                (p, h): (cells[p][h][str(k)]["k"], cells[p][h][str(k)]["n"])
                for p in (pred, "action")
                for h in (short, long)
            }
            contrast = drop_difference_interval(
                (kn[pred, short], kn[pred, long]), (kn["action", short], kn["action", long])
            )
            contrasts.append(
                {
                    "prediction": pred,
                    "inference_steps": k,
                    "chunks": d["chunks"],
                    **difference_record(*contrast),
                }
            )
        out["drop_contrasts"] = contrasts
    return out


def _task_order(task: str) -> int:
    return TASKS_MT10.index(task) if task in TASKS_MT10 else len(TASKS_MT10)


def format_table(summary: dict[str, Any]) -> str:
    rows = summary["rows"]
    tasks = sorted({t for r in rows.values() for t in r["per_task"]}, key=_task_order)
    header = ["row", "inputs", "views", "fuser", "prediction", "seeds", "episodes"]
    header += ["mean [95% CI]", "seed-aware 95% CI", "per seed", "held-out action MSE", *tasks]
    table = []
    for name, r in rows.items():
        views = r.get("view_source", "learned") if r["geometry"] == "g3t" else "-"
        fuser = r.get("fuser", "g3t") if r["geometry"] == "g3t" else "-"
        lo, hi = r["ci95"]
        seeds = ", ".join(f"{p * 100:.1f}" for p in r["per_seed"])
        mse = "-" if r.get("heldout_mse") is None else f"{r['heldout_mse']:.4f}"
        cells = [f"{v['k'] / v['n'] * 100:.0f}%" for v in (r["per_task"][t] for t in tasks)]
        boot = r.get("ci95_seeds")
        boot = "-" if boot is None else f"[{boot[0] * 100:.1f}, {boot[1] * 100:.1f}]"
        mean = f"**{r['rate'] * 100:.1f}%** [{lo * 100:.1f}, {hi * 100:.1f}]"
        table.append([
            name, _INPUTS[r["geometry"]], views, fuser, r["prediction"], len(r["per_seed"]),
            r["n"], mean, boot, seeds, mse, *cells,
        ])  # fmt: skip
    lines = [markdown_table(header, table)]
    comparisons = []
    for c in summary["comparisons"]:
        lo, hi = c["ci95"]
        seeds = c.get("ci95_seeds")
        boot = ["-", "-"] if seeds is None else [
            f"[{seeds[0] * 100:+.1f}, {seeds[1] * 100:+.1f}]",
            "yes" if c["resolved_seeds"] else "no",
        ]  # fmt: skip
        holm_cell = {True: "yes", False: "no"}.get(c.get("resolved_holm"), "-")
        comparisons.append([
            f"{c['a']} - {c['b']}",
            f"{c['difference'] * 100:+.1f} [{lo * 100:+.1f}, {hi * 100:+.1f}]",
            "yes" if c["resolved"] else "no", holm_cell, *boot,
        ])  # fmt: skip
    if comparisons:  # none with a single row
        lines += [
            "",
            f"{summary.get('rows_compared', len(rows))} rows on the same test layouts; "
            f"{len(summary['comparisons'])} comparisons, each also under Holm's rule over all "
            "of them (5%).",
            "",
            markdown_table(
                ["comparison", "difference [95% CI]", "resolved", "Holm", "seed-aware 95% CI",
                 "resolved"],
                comparisons,
            ),
        ]  # fmt: skip
    priors = {
        name: r["priors"] for name, r in rows.items() if any(p is not None for p in r["priors"])
    }
    recorded = {p for ps in priors.values() for p in ps} - {"unrecorded"}
    if recorded:  # which units share frozen priors (a rebuilt work folder re-trains them)
        listed = "; ".join(f"{name}: {', '.join(map(str, p))}" for name, p in priors.items())
        lines += [
            "",
            "Frozen priors (fingerprint per seed, over the frozen modules the row has: a row "
            f"with the depth encoder alone hashes it alone): {listed}.",
        ]
    if "grid" in summary:
        lines += ["", *format_grid(summary)]
    return "\n".join(lines) + "\n"


def format_grid(summary: dict[str, Any]) -> list[str]:
    """The prediction x chunk x steps table (success [95% CI], held-out action MSE) and the
    drop from the shortest to the longest chunk."""
    grid = summary["grid"]
    steps = sorted({k for c in grid.values() for h in c.values() for k in h}, key=int)
    lines = ["| prediction | chunk | " + " | ".join(f"{k} steps" for k in steps) + " |"]
    lines.append("|---|---|" + "---|" * len(steps))
    for pred, by_chunk in grid.items():
        for chunk in sorted(by_chunk, key=int):
            cells = []
            for k in steps:
                c = by_chunk[chunk].get(k)
                if c is None:
                    cells.append("-")
                    continue
                lo, hi = c["ci95"]
                cells.append(
                    f"{c['rate'] * 100:.1f}% [{lo * 100:.0f}, {hi * 100:.0f}], "
                    f"mse {c['heldout_mse']:.3f}"
                )
            lines.append(f"| {pred} | {chunk} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| prediction | steps | chunks | drop (short - long) [95% CI] | resolved |",
        "|---|---|---|---|---|",
    ]
    for d in summary["chunk_drops"]:
        lo, hi = d["ci95"]
        chunks = "{} -> {}".format(*d.get("chunks", CHUNKS[::2]))
        lines.append(
            f"| {d['prediction']} | {d['inference_steps']} | {chunks} | "
            f"{d['difference'] * 100:+.1f} [{lo * 100:+.1f}, {hi * 100:+.1f}] | "
            f"{'yes' if d['resolved'] else 'no'} |"
        )
    if summary.get("drop_contrasts"):
        lines += [
            "",
            "| drop of | minus AML's | steps | chunks | difference [95% CI, MOVER] | resolved |",
            "|---|---|---|---|---|---|",
        ]
        for c in summary["drop_contrasts"]:
            lo, hi = c["ci95"]
            lines.append(
                f"| {c['prediction']} | action | {c['inference_steps']} | {{}} -> {{}} | ".format(
                    *c["chunks"]
                )
                + f"{c['difference'] * 100:+.1f} [{lo * 100:+.1f}, {hi * 100:+.1f}] | "
                f"{'yes' if c['resolved'] else 'no'} |"
            )
    return lines


def plot(doc: dict[str, Any], path: Path) -> None:
    import matplotlib.pyplot as plt

    results = doc["results"]
    rows, grid = results["rows"], results.get("grid")
    # the ladder in its order, then every other row but the grid's own (chunk 8 / 30) cells,
    # which the second panel shows (results.json stores the rows sorted by name)
    ladder = [n for n in LADDER if n in rows]
    ladder += [n for n in rows if n not in LADDER and n not in GRID.values()]
    panels = int(bool(ladder)) + int(bool(grid))
    width = max(6.5, 0.75 * len(ladder))  # room for every row's label
    fig, axes = plt.subplots(1, panels, figsize=(width * panels, 3.8), squeeze=False)
    ax_iter = iter(axes[0])
    if ladder:
        ax = next(ax_iter)
        rates = [rows[n]["rate"] * 100 for n in ladder]
        lo = [(rows[n]["rate"] - rows[n]["ci95"][0]) * 100 for n in ladder]
        hi = [(rows[n]["ci95"][1] - rows[n]["rate"]) * 100 for n in ladder]
        colors = ["tab:blue" if n in LADDER else "tab:gray" for n in ladder]
        ax.bar(ladder, rates, yerr=[lo, hi], capsize=4, color=colors)
        for i, n in enumerate(ladder):
            for p in rows[n]["per_seed"]:
                ax.plot(i, p * 100, "k.", ms=5)
        ax.set_ylabel("MT10 success (%), 95% Wilson")
        ax.set_ylim(0, 100)
        ax.set_title("Ablation ladder (blue) and extra rows (grey); dots: seeds")
        plt.setp(ax.get_xticklabels(), rotation=30, ha="right", fontsize=8)
    if grid:
        ax = next(ax_iter)
        for pred, by_chunk in grid.items():
            for k, style in (("1", ":"), ("4", "-"), ("10", "--")):
                pts = [(int(h), c[k]) for h, c in by_chunk.items() if k in c]
                if not pts:
                    continue
                pts.sort()
                xs = [h for h, _ in pts]
                ys = [c["rate"] * 100 for _, c in pts]
                err = [
                    [(c["rate"] - c["ci95"][0]) * 100 for _, c in pts],
                    [(c["ci95"][1] - c["rate"]) * 100 for _, c in pts],
                ]
                ax.errorbar(
                    xs, ys, yerr=err, ls=style, marker="o", capsize=3, label=f"{pred}, {k} steps"
                )
        ax.set_xlabel("action chunk H")
        ax.set_ylabel("MT10 success (%)")
        ax.set_ylim(0, 100)
        ax.set_title("Prediction target x chunk x denoising steps")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    configs, steps = STUDIES[args.study]
    args.configs = list(configs) if args.configs is None else args.configs
    args.inference_steps = list(steps) if args.inference_steps is None else args.inference_steps
    if args.quick:
        _quick(args)
    started = start(args)
    if min(args.inference_steps) < 1:
        raise ValueError(f"--inference-steps must be >= 1; got {args.inference_steps}")
    if args.first_seed < 0:
        raise ValueError(f"--first-seed must be >= 0; got {args.first_seed}")
    for flag in ("demos", "episodes", "steps", "max_steps", "nproc", "heldout_demos"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1; got {getattr(args, flag)}")
    if args.frozen_from is not None and not (args.frozen_from / "prepared.json").exists():
        raise ValueError(
            f"--frozen-from must be a prepared run (with prepared.json); got {args.frozen_from}"
        )
    protocol = {
        "tasks": list(args.tasks),
        "demos": args.demos,
        "episodes": args.episodes,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "nproc": args.nproc,
        "max_steps": args.max_steps,
        "inference_steps": list(args.inference_steps),
        "heldout_demos": args.heldout_demos,
        "pretrain_seconds": [
            args.encoder_seconds,
            args.autoencoder_seconds,
            args.synthesizer_seconds,
        ],
    }
    if args.pretrain_steps is not None:  # absent otherwise: units stored before stay valid
        protocol["pretrain_steps"] = list(args.pretrain_steps)
    if args.frozen_from is not None:  # likewise
        protocol["frozen_from"] = str(args.frozen_from)
    units: dict[str, list[dict[str, Any]]] = {name: [] for name in args.configs}
    # one (row, seed) at a time, each stored as it finishes; seed-major, so that a study cut
    # short has every row's first seed before any second one
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for name in args.configs:
            config = {**protocol, "row": name, "options": overrides(name, seed)}
            key = f"{name}_seed{seed}"
            if args.report_only:
                stored = stored_unit(args.out, key, config)
                if stored is not None:
                    units[name].append(stored)
                continue
            units[name].append(
                unit(args.out, key, config, lambda n=name, s=seed: run_one(args, n, s))
            )
    units = {name: units[name] for name in CONFIGS if units.get(name)}  # table order
    if not units:
        raise SystemExit(f"no finished (row, seed) unit under {args.out}/units for this protocol")
    summary = summarize(units, grid=args.study == "grid")
    summary["protocol"] = protocol
    return finish(
        "ablation", args, argv, summary, table=format_table(summary), started=started, plot=plot
    )


if __name__ == "__main__":
    main()
