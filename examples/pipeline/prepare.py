"""The prepare stage: normalisation statistics, tokenizer, frozen encoders, feature cache.

From the demonstrations in ``DATA`` it writes the run inputs that training reads
(:mod:`examples.train.run_inputs`): ``RUN/init_policy`` with the pre-trained, frozen encoders,
``RUN/training_set.safetensors`` with every frame's tensors and cached features, and last
``RUN/prepared.json``, whose presence marks the stage done. Until then ``RUN/pretrain_state``
holds the frozen priors' training loops at their last saved step, so a prepare that was killed
resumes the pre-training where it stopped (with step budgets, to the same weights).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from examples.datasets.chunks import ChunkDataset, compute_stats
from examples.datasets.splits import episode_state
from examples.datasets.tokenizer import InstructionTokenizer
from examples.envs.metaworld.tasks import VIEWS
from examples.policies.multiview.configuration import PolicyConfig
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.policies.multiview.synthesizer import encode_side_views
from examples.train.features import build_training_set, resize_images
from examples.train.pretrain import (
    evaluate_synthesizer,
    train_autoencoder,
    train_depth_encoder,
    train_synthesizer,
)
from examples.train.priors import is_release, load_priors
from examples.train.run_inputs import save_training_set
from geometry.io.atomic import read_json, write_json
from geometry.io.digest import weights_fingerprint

__all__ = ["copy_frozen_encoders", "prepare", "pretrain_frozen_encoders"]


def _log(msg: str) -> None:
    print(msg, flush=True)


def prepare(
    data: Path,
    run: Path,
    *,
    overrides: dict[str, Any] | None = None,
    horizon: int = 16,
    encoder_seconds: float = 90.0,
    autoencoder_seconds: float = 60.0,
    synthesizer_seconds: float = 120.0,
    pretrain_steps: tuple[int, int, int] | None = None,
    frozen_from: Path | None = None,
    semantic_from: Path | None = None,
    brightness_levels: Sequence[float] = (),
    log: Callable[[str], None] = _log,
) -> Path:
    """Write the run inputs of ``run`` from the demonstrations in ``data`` (skipped when
    ``RUN/prepared.json`` exists); returns ``run``.

    Args:
        data: a collection folder (``manifest.json`` and episodes).
        run: the run folder.
        overrides: :class:`~examples.policies.multiview.configuration.PolicyConfig` fields
            (geometry, prediction, ...).
        horizon: the action chunk ``H``.
        encoder_seconds: the depth encoder's pre-training budget.
        autoencoder_seconds: the image autoencoder's.
        synthesizer_seconds: the view synthesiser's.
        pretrain_steps: step budgets ``(depth encoder, autoencoder, synthesiser)`` instead of
            the wall-clock ones: the frozen priors are then the same on every rebuild of the
            run (same data, seed and thread count), however loaded the machine is. ``None``:
            the seconds bind.
        frozen_from: a release of priors (:mod:`examples.train.priors`, checked against its
            SHA-256), or a prepared run whose frozen encoders this run copies instead of
            pre-training its own (the budgets are then unused), so that runs which differ in
            their trained parts share the same frozen priors. It must hold every frozen module
            this run's configuration needs, of the same shapes.
        semantic_from: a release of a pre-trained semantic encoder
            (:mod:`examples.train.semantic_prior`, checked against its SHA-256 and its config
            against the policy's) that the policy starts from instead of its seeded
            initialisation; it is then fine-tuned, or kept fixed with the override
            ``freeze_semantic=True``. ``None``: trained from scratch.
        brightness_levels: factors besides 1 at which the frozen features are cached as well
            (:func:`examples.train.features.build_training_set`), for training with
            :attr:`examples.train.trainer.TrainConfig.prior_brightness`.
        log: progress lines.

    Raises:
        ValueError: ``run`` is prepared already with other ``brightness_levels``, other
            policy options (``overrides``), other pre-training budgets, another
            ``frozen_from`` or another ``semantic_from``, naming each.
    """
    run.mkdir(parents=True, exist_ok=True)
    budgets = dict(
        encoder_seconds=encoder_seconds,
        autoencoder_seconds=autoencoder_seconds,
        synthesizer_seconds=synthesizer_seconds,
        pretrain_steps=pretrain_steps,
    )
    if check_prepared(
        run,
        overrides=overrides or {},
        frozen_from=frozen_from,
        semantic_from=semantic_from,
        brightness_levels=brightness_levels,
        **budgets,
    ):
        log(f"[prepare] {run} already prepared")
        return run
    manifest = read_json(data / "manifest.json")
    # behaviour cloning learns from the expert's successful demonstrations only
    good = [i for i, e in enumerate(manifest["episodes"]) if e["success"]]
    log(f"[prepare] {len(good)} of {len(manifest['episodes'])} demos succeeded; training on those")
    if not good:
        raise ValueError(
            f"{data}: none of its {len(manifest['episodes'])} demonstrations succeeded; "
            "behaviour cloning trains on successful ones only"
        )
    options = dict(overrides or {})
    oracle = tuple(options.get("oracle_state_dims", ()))  # an oracle reads them as proprio
    stats = compute_stats(data, episodes=good, oracle_dims=oracle)
    tokenizer = InstructionTokenizer.for_collection(manifest)
    # the action and proprio widths are the data's (Meta-World: 4 and 4)
    history = bool(options.get("proprio_history", False))
    options.setdefault("action_dim", len(stats["action"]["q01"]))
    options.setdefault("proprio_dim", len(stats["proprio"]["q01"]) * (1 + history))
    cfg = PolicyConfig(
        horizon=horizon,
        tasks=tuple(manifest["tasks"]),
        trained_states=trained_states([manifest["episodes"][i] for i in good]),
        stats=stats,
        tokenizer=tokenizer.to_config(),
        vocab_size=tokenizer.vocab_size,
        rig=manifest["rig"],
        # a LeRobot import: the features its views came from, so the policy reads them again
        cameras=dict(manifest.get("source", {}).get("cameras", {})),
        **options,
    )
    policy = MultiViewVLAPolicy(**asdict(cfg))
    pretrain = frozen_from is None and bool(policy.frozen_modules())
    stored = tuple(manifest.get("views", VIEWS))
    # pre-training the depth encoder reads the main view's depth; the autoencoder the side views
    needs_depth = pretrain and policy.geometry_encoder is not None
    pretrain_views = {"main", "left", "right"} if policy.view_encoder is not None else {"main"}
    needed = set(cfg.image_views) | (pretrain_views if pretrain else set())
    for name in policy.feature_names:  # the views the cached frozen features read
        needed |= set(policy.feature_source(name)[1])
    has_depth = manifest.get("depth", True)  # Meta-World collections store depth_main
    if not needed <= set(stored) or (needs_depth and not has_depth):
        lacks = sorted(needed - set(stored)) + ([] if has_depth or not needs_depth else ["depth"])
        raise ValueError(
            f"{data}: the collection has views {list(stored)} (depth: {has_depth}), this run "
            f"needs {lacks} as well: pre-training the frozen priors needs the main view's depth "
            "and the side views; take released priors or a prepared run's (--frozen-from DIR, "
            "frozen_from=) or train without the geometry branch (--geometry none, "
            "geometry='none')"
        )
    ds = ChunkDataset(
        data,
        horizon=horizon,
        views=tuple(v for v in VIEWS if v in needed),
        include_depth=needs_depth,
        stats=stats,
        proprio_history=cfg.proprio_history,
        oracle_dims=cfg.oracle_state_dims,
        episodes=good,
        clip=False,  # q01/q99 clipping would cut real end-effector positions
    )
    t0 = time.perf_counter()
    pretraining: dict[str, Any] = {"frozen_from": str(frozen_from)}
    if frozen_from is not None and is_release(Path(frozen_from)):
        release = load_priors(policy, Path(frozen_from))
        pretraining["release"] = {"sha256": release["sha256"], "card": release["card"]}
        log(f"[prepare] priors loaded from the release {frozen_from} (SHA-256 {release['sha256']})")
    elif frozen_from is not None:
        copy_frozen_encoders(policy, Path(frozen_from), log=log)
        # the donor's budgets, so that this run can itself be checked as a donor
        donor_summary = Path(frozen_from) / "prepared.json"
        if donor_summary.exists():
            budgets = read_json(donor_summary).get("pretraining", {}).get("budgets")
            pretraining["budgets"] = budgets
    else:
        seconds = (encoder_seconds, autoencoder_seconds, synthesizer_seconds)
        items = [ds[i] for i in range(len(ds))]
        pretraining = {"budgets": pretrain_budget_record(seconds, pretrain_steps)}
        pretraining |= pretrain_frozen_encoders(
            policy,
            items,
            seconds=seconds,
            steps=pretrain_steps,
            state_dir=run / PRETRAIN_STATE,
            log=log,
        )
    pretraining["semantic_from"] = str(semantic_from)
    if semantic_from is not None:
        release = load_priors(
            policy, Path(semantic_from), names=("semantic",), freeze=cfg.freeze_semantic
        )
        pretraining["semantic_release"] = {"sha256": release["sha256"], "card": release["card"]}
        how = "kept fixed" if cfg.freeze_semantic else "fine-tuned"
        log(
            f"[prepare] semantic encoder loaded from the release {semantic_from} (SHA-256 "
            f"{release['sha256']}), {how} in training"
        )
    log("[prepare] caching frozen features")
    ts = build_training_set(
        ds, policy, tokenizer, cache_dir=run / "cache", brightness_levels=brightness_levels, log=log
    )
    save_training_set(run / "training_set.safetensors", ts)
    policy.save_pretrained(run / "init_policy")
    summary = {"frames": len(ts), "seconds": time.perf_counter() - t0, "pretraining": pretraining}
    summary["priors_fingerprint"] = priors_fingerprint(policy)
    summary["brightness_levels"] = list(ts.brightness_levels)
    summary["config"] = asdict(cfg) | {"stats": "...", "tokenizer": "..."}
    write_json(run / "prepared.json", summary)  # last: the stage is done
    shutil.rmtree(run / PRETRAIN_STATE, ignore_errors=True)  # the priors are in init_policy
    return run


def trained_states(entries: Sequence[dict[str, Any]]) -> dict[str, list[str]]:
    """The states (:func:`examples.datasets.splits.episode_state`) the demonstrations ``entries``
    start
    from, per task; empty when an entry names none (data imported from elsewhere)."""
    states: dict[str, list[str]] = {}
    try:
        for entry in entries:
            states.setdefault(entry["task"], []).append(episode_state(entry))
    except (KeyError, ValueError):
        return {}
    return {task: sorted(set(names)) for task, names in states.items()}


def check_prepared(
    run: Path,
    *,
    overrides: dict[str, Any],
    encoder_seconds: float,
    autoencoder_seconds: float,
    synthesizer_seconds: float,
    pretrain_steps: Sequence[int] | None,
    frozen_from: Path | None,
    brightness_levels: Sequence[float],
    semantic_from: Path | None = None,
) -> bool:
    """Whether ``run`` is prepared already (False: not yet) with exactly these settings (the
    arguments of :func:`prepare`).

    Raises:
        ValueError: ``run`` is prepared with other settings, naming each (:func:`reuse_conflicts`,
            and the ``brightness_levels``).
    """
    if not (run / "prepared.json").exists():
        return False
    summary = read_json(run / "prepared.json")
    have = summary.get("brightness_levels", [])
    if [float(f) for f in have] != [float(f) for f in brightness_levels]:
        raise ValueError(
            f"{run} is prepared with brightness_levels {have}; asked for "
            f"{list(brightness_levels)}: use another run folder"
        )
    seconds = (encoder_seconds, autoencoder_seconds, synthesizer_seconds)
    budgets = None if frozen_from is not None else pretrain_budget_record(seconds, pretrain_steps)
    conflicts = reuse_conflicts(summary, overrides, budgets, frozen_from, semantic_from)
    if conflicts:
        raise ValueError(
            f"{run} is prepared already with other settings: {'; '.join(conflicts)}; "
            "use another run folder (or the run's settings)"
        )
    return True


def _as_json(value: Any) -> Any:
    return json.loads(json.dumps(value))


def reuse_conflicts(
    summary: dict[str, Any],
    overrides: dict[str, Any],
    budgets: dict[str, Any] | None,
    frozen_from: Path | None,
    semantic_from: Path | None = None,
) -> list[str]:
    """How a request differs from the prepared run whose ``prepared.json`` is ``summary``:
    each policy option of ``overrides`` the run was prepared otherwise, the priors' budgets
    (``budgets``, :func:`pretrain_budget_record`; None: the priors are copied), their donor
    and the semantic encoder's release.
    A field that ``summary`` does not record (a run prepared by an older version) is not
    compared."""
    stored = summary.get("config", {})
    problems = [
        f"{key}={value!r} (the run's is {stored[key]!r})"
        for key, value in sorted(overrides.items())
        if key in stored and _as_json(stored[key]) != _as_json(value)
    ]
    pretraining = summary.get("pretraining", {})
    donor = pretraining.get("frozen_from", "None")
    if "frozen_from" in pretraining and donor != str(frozen_from):
        problems.append(f"frozen_from={str(frozen_from)!r} (the run's is {donor!r})")
    elif budgets is not None and pretraining.get("budgets") not in (None, budgets):
        problems.append(f"pre-training budgets {budgets} (the run's are {pretraining['budgets']})")
    semantic = pretraining.get("semantic_from", "None")
    if "semantic_from" in pretraining and semantic != str(semantic_from):
        problems.append(f"semantic_from={str(semantic_from)!r} (the run's is {semantic!r})")
    return problems


FROZEN = ("geometry_encoder", "view_encoder", "synthesizer")


def priors_fingerprint(policy: MultiViewVLAPolicy) -> str | None:
    """The fingerprint of the frozen pre-trained modules' weights (None: the policy has none):
    two runs share their priors exactly when their fingerprints are equal."""
    return weights_fingerprint({name: getattr(policy, name) for name in FROZEN})


#: the pre-training loops' resumable state inside a run folder, until the run is prepared
PRETRAIN_STATE = "pretrain_state"


#: The main job's step budgets of its frozen priors (depth encoder, autoencoder, synthesiser):
#: the step counts its wall-clock budgets (90, 60, 120 s) reached in one rebuild, made exact, so
#: that two runs of the main job train the same priors whatever the machine's load.
MAIN_JOB_PRETRAIN_STEPS = (200, 80, 800)


def add_pretrain_arguments(
    ap: argparse.ArgumentParser, *, default_steps: tuple[int, int, int] | None = None
) -> None:
    """The frozen priors' budget flags (``--encoder-seconds``, ``--autoencoder-seconds``,
    ``--synthesizer-seconds``, ``--pretrain-steps``; with ``default_steps`` also
    ``--wall-clock-priors``), shared by the pipeline and the studies."""
    add = ap.add_argument
    add("--encoder-seconds", type=float, default=90.0, help="depth encoder pre-training")
    add("--autoencoder-seconds", type=float, default=60.0, help="autoencoder pre-training")
    add("--synthesizer-seconds", type=float, default=120.0, help="view synthesiser pre-training")
    add(
        "--pretrain-steps",
        type=int,
        nargs=3,
        default=default_steps,
        metavar=("ENCODER", "AUTOENCODER", "SYNTHESIZER"),
        help="step budgets of the three frozen priors instead of the seconds: a rebuilt run "
        "then holds the same priors whatever the machine's load; None: the seconds bind",
    )
    if default_steps is not None:
        add(
            "--wall-clock-priors",
            action="store_true",
            help="pre-train the priors for the seconds budgets instead of --pretrain-steps "
            "(not reproducible: the steps then depend on the machine's speed)",
        )


def check_pretrain_arguments(args: argparse.Namespace) -> None:
    """Refuse budgets that cannot train (a ``ValueError`` naming the flag)."""
    for flag in ("encoder_seconds", "autoencoder_seconds", "synthesizer_seconds"):
        value = getattr(args, flag)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"--{flag.replace('_', '-')} must be a positive number; got {value}")
    if args.pretrain_steps is not None and min(args.pretrain_steps) < 1:
        raise ValueError(f"--pretrain-steps must each be >= 1; got {args.pretrain_steps}")


def pretrain_budget_record(
    seconds: Sequence[float], steps: Sequence[int] | None
) -> dict[str, list[float] | list[int] | None]:
    """What ``prepared.json`` records of the priors' budgets: ``{"seconds", "steps"}`` (the
    seconds are moot when steps are given), so that a reused run can be checked against a
    request."""
    if steps is not None:
        return {"seconds": None, "steps": [int(k) for k in steps]}
    return {"seconds": [float(x) for x in seconds], "steps": None}


def pretrain_budgets(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of :func:`prepare` that :func:`add_pretrain_arguments` parsed."""
    wall_clock = getattr(args, "wall_clock_priors", False)
    steps = None if args.pretrain_steps is None or wall_clock else tuple(args.pretrain_steps)
    return {
        "encoder_seconds": args.encoder_seconds,
        "autoencoder_seconds": args.autoencoder_seconds,
        "synthesizer_seconds": args.synthesizer_seconds,
        "pretrain_steps": steps,
    }


def copy_frozen_encoders(
    policy: MultiViewVLAPolicy, donor_run: Path, *, log: Callable[[str], None] = _log
) -> None:
    """Load ``policy``'s frozen modules from the prepared run ``donor_run`` (its
    ``init_policy``), and freeze them.

    Raises:
        ValueError: if the donor lacks a module ``policy`` needs, or holds it with another
            configuration.
    """
    donor = MultiViewVLAPolicy.from_pretrained(donor_run / "init_policy")
    for name in FROZEN:
        mine, theirs = getattr(policy, name), getattr(donor, name)
        if mine is None:
            continue
        if theirs is None:
            raise ValueError(f"frozen_from={donor_run} has no {name}; this run needs one")
        if mine.config != theirs.config:
            raise ValueError(
                f"frozen_from={donor_run}: its {name} config {theirs.config} differs from this "
                f"run's {mine.config}"
            )
        mine.load_state_dict(theirs.state_dict())
        log(f"[prepare] {name} copied from {donor_run}")
    for enc in policy.frozen_modules():
        enc.requires_grad_(False)


def pretrain_frozen_encoders(
    policy: MultiViewVLAPolicy,
    items: list[dict[str, Any]],
    *,
    seconds: tuple[float, float, float],
    steps: tuple[int, int, int] | None = None,
    state_dir: Path | None = None,
    log: Callable[[str], None] = _log,
) -> dict[str, Any]:
    """Pre-train the policy's depth encoder (on main-view depth), image autoencoder (on main
    and side views) and view synthesiser (main view -> side latents), then freeze them.

    Args:
        policy: the policy whose frozen parts are trained in place.
        items: dataset items with ``images`` (``main``, ``left``, ``right``) and ``depth``.
        seconds: the budgets of the depth encoder, the autoencoder and the synthesiser.
        steps: step budgets in the same order; when given they replace ``seconds`` (which
            are then unbounded), so the result does not depend on the machine's speed.
        state_dir: where each module's training loop keeps its resumable state
            (``STATE_DIR/<module>``, :func:`examples.train.pretrain.fit_with_budget`), so that a
            killed pre-training continues from its last saved step; ``None`` keeps nothing.
        log: progress lines.

    Returns:
        ``{module: its training summary}`` (steps, final loss, seconds) for each module
        trained.

    Raises:
        ValueError: if ``steps`` is not three positive integers.
    """
    if steps is not None:
        if len(steps) != 3 or any(int(k) != k or k < 1 for k in steps):
            raise ValueError(f"steps must be three positive integers; got {steps!r}")
        seconds = (math.inf, math.inf, math.inf)
        budgets = dict(zip(("encoder", "autoencoder", "synthesizer"), map(int, steps)))
    else:
        budgets = {}
    encoder_seconds, autoencoder_seconds, synthesizer_seconds = seconds
    done: dict[str, Any] = {}
    size = policy.cfg.image_size
    main = resize_images(torch.stack([it["images"]["main"] for it in items]), size)
    if policy.geometry_encoder is not None:
        depth = torch.stack([it["depth"] for it in items]).float()
        depth = F.interpolate(depth, size=(size, size), mode="nearest")
        log(
            f"[prepare] depth encoder (VGGT stand-in): {len(main)} frames, "
            f"{_budget(budgets, 'encoder', encoder_seconds)}"
        )
        info = train_depth_encoder(
            policy.geometry_encoder,
            main,
            depth,
            seconds=encoder_seconds,
            log=log,
            resume=_state(state_dir, "geometry_encoder"),
            **_steps(budgets, "encoder"),
        )
        done["geometry_encoder"] = info
        log(f"[prepare]   {info}")
    if policy.view_encoder is not None:
        side = [
            resize_images(torch.stack([it["images"][v] for it in items]), size)
            for v in ("left", "right")
        ]
        imgs = torch.cat([main, *side])
        log(
            f"[prepare] autoencoder (VAE stand-in): {len(imgs)} images, "
            f"{_budget(budgets, 'autoencoder', autoencoder_seconds)}"
        )
        info = train_autoencoder(
            policy.view_encoder,
            imgs,
            seconds=autoencoder_seconds,
            log=log,
            resume=_state(state_dir, "view_encoder"),
            **_steps(budgets, "autoencoder"),
        )
        done["view_encoder"] = info
        log(f"[prepare]   {info}")
    if policy.synthesizer is not None:
        targets = encode_side_views(policy.view_encoder, side)
        log(
            f"[prepare] view synthesiser (main -> side latents): "
            f"{_budget(budgets, 'synthesizer', synthesizer_seconds)}"
        )
        info = train_synthesizer(
            policy.synthesizer,
            main,
            targets,
            seconds=synthesizer_seconds,
            log=log,
            resume=_state(state_dir, "synthesizer"),
            **_steps(budgets, "synthesizer"),
        )
        ev = evaluate_synthesizer(
            policy.synthesizer, main, targets, autoencoder=policy.view_encoder
        )
        done["synthesizer"] = {**info, "training_frame_mse": ev["mse"]}
        log(
            f"[prepare]   {info}; training-frame MSE {ev['mse']:.4f} "
            f"(mean latent {ev['mse_mean_baseline']:.4f}, copy main {ev['mse_copy_baseline']:.4f})"
        )
    for enc in policy.frozen_modules():
        enc.requires_grad_(False)
    return done


def _state(state_dir: Path | None, name: str) -> Path | None:
    return None if state_dir is None else state_dir / name


def _budget(budgets: dict[str, int], name: str, seconds: float) -> str:
    return f"{budgets[name]} steps" if name in budgets else f"{seconds:.0f} s"


def _steps(budgets: dict[str, int], name: str) -> dict[str, int]:
    return {"max_steps": budgets[name]} if name in budgets else {}
