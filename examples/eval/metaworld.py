"""Closed-loop evaluation of a trained policy on Meta-World layouts never seen in training.

``python -m examples.eval.metaworld --policy DIR --episodes 10 [--tasks ...] [--out DIR] [--device
D]`` runs ``episodes`` rollouts per task on layout seeds ``eval_seed_offset + k`` (training uses
seeds from 0, evaluation from 100000 by default), counts an episode as a success when
``info['success']`` is reached within ``max_steps``, and writes a per-task table (Markdown), JSON
and a GIF of the first rollout of each task (with ``--mp4`` also an mp4 of the same frames,
``videos/TASK.mp4``, through imageio's ffmpeg plugin ``imageio-ffmpeg``).

The policy sees what it was trained on: the rendered views (main, wrist, and the side views
whose latents feed G3T), the instruction and the proprioception ``obs[:4]``; never the
object or goal positions. The policy runs on its own device (``--device``); observations
are moved there and actions come back to the CPU for the simulator.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from examples.datasets.chunks import Normalizer
from examples.datasets.splits import (
    METAWORLD_OFFSETS,
    TrainedStateError,
    check_untrained,
    layout_split,
)
from examples.datasets.tokenizer import InstructionTokenizer
from examples.devices import default_device, device_arg, to_device
from examples.envs.metaworld.env import MetaWorldCameras, MetaWorldEnv, make_env, proprio
from examples.envs.metaworld.perturb import Perturbation
from examples.envs.metaworld.tasks import INSTRUCTIONS
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.tables import markdown_table
from examples.train.features import resize_images
from examples.workers import spawn_executor
from geometry.io.atomic import write_json
from geometry.io.digest import module_digest

__all__ = ["build_parser", "evaluate", "heldout_action_error", "main", "rollout"]

EVAL_SEED_OFFSET = METAWORLD_OFFSETS["test"]  # the test split (examples.datasets.splits)


def obs_batch(
    policy: MultiViewVLAPolicy,
    views: dict[str, np.ndarray],
    state: np.ndarray,
    normalizer: Normalizer,
    ids: torch.Tensor,
    mask: torch.Tensor,
    text: str,
) -> dict[str, Any]:
    size = policy.cfg.image_size
    images = {
        k: resize_images(torch.from_numpy(np.ascontiguousarray(v)).permute(2, 0, 1)[None], size)
        for k, v in views.items()
        if k != "depth"
    }
    q = normalizer.normalize_proprio(torch.as_tensor(state, dtype=torch.float32))[None]
    return {
        "images": images,
        "proprio": q,
        "instruction_ids": ids,
        "instruction_mask": mask,
        "instruction": [text],
    }


@torch.no_grad()
def rollout(
    policy: MultiViewVLAPolicy,
    task: str,
    layout_seed: int,
    *,
    rig: MetaWorldCameras,
    normalizer: Normalizer,
    tokenizer: InstructionTokenizer,
    phrasing: int = 0,
    max_steps: int = 500,
    record: bool = False,
    seed: int = 0,
    env: MetaWorldEnv | None = None,
    perturbation: Perturbation | None = None,
    realtime: Realtime | None = None,
) -> dict[str, Any]:
    """One episode; returns success, steps, inference count, the final ``obs[:4]``, the
    largest arm-action jumps at and between chunk boundaries and (if ``record``) frames.

    The policy's sampling noise comes from a CPU generator seeded with ``seed`` (the global
    RNG is left alone; the noise is drawn on CPU and moved, so it does not depend on the
    device). Observations go to the device of the policy's parameters. Only the views the
    policy reads (:attr:`MultiViewVLAPolicy.required_views`) are rendered.

    ``env``: an open env of ``task`` with ``rig`` to reuse (an episode depends on its layout
    seed alone, not on the env's history); None makes one and closes it after the episode.

    ``perturbation``: an evaluation-time change (:mod:`examples.envs.metaworld.perturb`): the
    simulator side is applied around the episode and undone after it, image noise is added to
    what the policy sees (and to the recorded frames), an instruction paraphrase replaces the
    training phrasing.

    ``realtime``: simulated inference latency (:class:`Realtime`): the environment advances
    ``delay`` steps while a chunk is inferred, with the old chunk's actions or, for the
    ``"sync"`` strategy, holding still (zero arm motion, the gripper as last commanded).
    """
    if env is not None and (env.task != task or env.rig != rig):
        raise ValueError(
            f"env must be an env of task {task!r} with the rig {rig}; got {env.task!r}, {env.rig}"
        )
    device = next(policy.parameters()).device
    generator = torch.Generator().manual_seed(seed)
    own_env = env is None
    env = make_env(task, rig=rig) if own_env else env
    pert = perturbation if perturbation is not None else Perturbation("camera", 0)  # none
    phrase = pert.instruction(task, phrasing)
    ids, mask = tokenizer.encode([phrase], policy.cfg.max_text_len)
    if realtime is None:
        policy.configure_realtime(strategy=None)
    else:
        policy.configure_realtime(realtime.delay, realtime.strategy)
    policy.reset()
    history = policy.cfg.proprio_history
    wanted = policy.required_views
    frames, success, calls, steps = [], False, 0, 0
    actions: list[np.ndarray] = []
    chunk_starts: list[int] = []  # plain queue: the steps where a chunk's first action ran
    try:
        with pert.applied(env):  # undone after the episode, also on an error
            obs = env.reset(layout_seed)
            prev = obs
            for _ in range(max_steps):
                steps += 1
                # render only when the policy will look (a new chunk) or for the GIF
                batch = None
                if policy.needs_observation or record:
                    views = pert.images(env.render_views(wanted), step=steps - 1)
                    if record:
                        frames.append(views["main"])
                    if policy.needs_observation:
                        calls += 1
                        state = proprio(
                            obs, prev if history else None, policy.cfg.oracle_state_dims
                        )
                        batch = obs_batch(policy, views, state, normalizer, ids, mask, phrase)
                        batch = to_device(batch, device)
                        batch["generator"] = generator
                if batch is not None and realtime is None and steps > 1:
                    chunk_starts.append(steps - 1)
                action = policy.select_action(batch)
                if action is None:  # the robot waits for the chunk (realtime "sync")
                    action = hold_action(actions[-1] if actions else None)
                else:
                    action = normalizer.unnormalize_action(action[0].cpu()).clamp(-1, 1).numpy()
                actions.append(action)
                prev = obs
                step = env.step(action)
                obs = step.obs
                if step.success:
                    success = True
                    break
                if step.done:
                    break
    finally:
        if own_env:
            env.close()
    boundaries = chunk_starts if realtime is None else policy.chunk_switches
    return {
        "success": success,
        "steps": steps,
        "inferences": calls,
        "final_state": [float(x) for x in obs[:4]],  # end-effector xyz and gripper at the end
        **action_jumps(np.asarray(actions), boundaries),
        "frames": frames,
    }


@dataclass(frozen=True)
class Realtime:
    """Simulated inference latency of an evaluation: ``delay`` control steps per chunk, acted
    through with ``strategy`` (:data:`examples.policies.realtime.STRATEGIES`)."""

    delay: int
    strategy: str


#: Meta-World's action is (dx, dy, dz, gripper): the arm's dims are the first three
ARM_DIMS = 3


def hold_action(previous: np.ndarray | None) -> np.ndarray:
    """A waiting robot's action: no arm motion, the gripper as last commanded (open, -1,
    before any command)."""
    out = np.zeros(ARM_DIMS + 1, dtype=np.float32)
    out[ARM_DIMS] = -1.0 if previous is None else previous[ARM_DIMS]
    return out


def action_jumps(actions: np.ndarray, boundaries: list[int]) -> dict[str, float]:
    """The largest arm-action jump ``||a_t - a_{t-1}||`` at the steps ``boundaries`` (a new
    chunk's first action) and at every other step of the episode (0 where there is none).

    The actions are what the robot executed, waiting steps included: with a simulated delay
    the episode starts with ``delay`` waiting steps (no arm motion), so the step to the first
    action counts among the other steps, and a ``"sync"`` robot's waits make each boundary a
    jump from rest."""
    if len(actions) < 2:
        return {"boundary_jump": 0.0, "inner_jump": 0.0}
    jumps = np.linalg.norm(np.diff(actions[:, :ARM_DIMS], axis=0), axis=1)  # jumps[t-1]: a_t
    at = np.zeros(len(jumps), dtype=bool)
    at[[t - 1 for t in boundaries if 1 <= t < len(actions)]] = True
    return {
        "boundary_jump": float(jumps[at].max()) if at.any() else 0.0,
        "inner_jump": float(jumps[~at].max()) if (~at).any() else 0.0,
    }


def _run_episodes(
    policy: MultiViewVLAPolicy,
    jobs: list[tuple[str, int]],
    *,
    rig: MetaWorldCameras,
    normalizer: Normalizer,
    tokenizer: InstructionTokenizer,
    seed_offset: int,
    max_steps: int,
    out: Path | None,
    gifs: bool,
    videos: bool,
    perturbation: Perturbation | None = None,
    realtime: Realtime | None = None,
) -> list[dict[str, Any]]:
    """Episodes ``(task, k)`` in order, one env per task; episode 0 of a task is recorded.
    Episode ``k`` draws its perturbation's random quantities with seed ``k``."""
    policy.eval()
    results: list[dict[str, Any]] = []
    env: MetaWorldEnv | None = None
    try:
        for task, k in jobs:
            if env is None or env.task != task:
                if env is not None:
                    env.close()
                env = make_env(task, rig=rig)
            r = rollout(
                policy,
                task,
                seed_offset + k,
                rig=rig,
                normalizer=normalizer,
                tokenizer=tokenizer,
                phrasing=k,
                max_steps=max_steps,
                record=(gifs or videos) and out is not None and k == 0,
                seed=k,
                env=env,
                perturbation=None if perturbation is None else replace(perturbation, seed=k),
                realtime=realtime,
            )
            if r["frames"] and gifs:
                _write_gif(out / "gifs" / f"{task}.gif", r["frames"], r["success"])
            if r["frames"] and videos:
                write_mp4(out / "videos" / f"{task}.mp4", _clip_frames(r["frames"], r["success"]))
            results.append({"task": task, "k": k, **{a: b for a, b in r.items() if a != "frames"}})
    finally:
        if env is not None:
            env.close()
    return results


def _worker_episodes(
    policy_config: dict[str, Any],
    state: dict[str, torch.Tensor],
    device: str,
    jobs: list[tuple[str, int]],
    kwargs: dict[str, Any],
) -> list[dict[str, Any]]:
    """A worker process's share of :func:`evaluate`: the policy rebuilt from its config and
    weights, one torch thread."""
    torch.set_num_threads(1)
    policy = MultiViewVLAPolicy(**policy_config)
    policy.load_state_dict(state)
    policy.to(device)
    return _run_episodes(policy, jobs, **kwargs)


def evaluate(
    policy: MultiViewVLAPolicy,
    tasks: tuple[str, ...],
    *,
    episodes: int,
    rig: MetaWorldCameras,
    normalizer: Normalizer,
    tokenizer: InstructionTokenizer,
    seed_offset: int = EVAL_SEED_OFFSET,
    max_steps: int = 500,
    out: Path | None = None,
    gifs: bool = True,
    videos: bool = False,
    workers: int = 1,
    perturbation: Perturbation | None = None,
    realtime: Realtime | None = None,
    allow_trained_states: bool = False,
    log=print,
) -> dict[str, Any]:
    """Success rate per task over ``episodes`` unseen layouts; writes table/JSON/GIFs (and
    with ``videos`` mp4s of the same frames) to ``out``.

    Layouts are seeds ``seed_offset + k`` (default: the test split,
    :mod:`examples.datasets.splits`).
    The report records their ``split`` and ``trained_states_evaluated``, how many of them a
    demonstration of the policy started from; above 0 the evaluation is refused
    (:class:`examples.datasets.splits.TrainedStateError`) unless ``allow_trained_states``.

    ``workers > 1`` shares the episodes among that many processes (spawned, one torch thread
    each, the policy rebuilt from its config and weights); every episode depends on its task,
    layout seed and index alone, so the report is the same for any number of workers.

    ``perturbation``: an evaluation-time change of every episode (see :func:`rollout`), its
    random quantities drawn per episode from the episode index; None evaluates unperturbed.

    ``realtime``: simulated inference latency (:func:`rollout`); None: the robot waits for
    every chunk at no cost (the plain protocol).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1; got {episodes}")
    evaluated = {t: [f"layout:{seed_offset + k}" for k in range(episodes)] for t in tasks}
    trained = check_untrained(
        policy.cfg.trained_states, evaluated, allow=allow_trained_states
    )  # before any episode runs
    policy.eval()
    t0 = time.perf_counter()
    jobs = [(task, k) for task in tasks for k in range(episodes)]
    kwargs = dict(
        rig=rig,
        normalizer=normalizer,
        tokenizer=tokenizer,
        seed_offset=seed_offset,
        max_steps=max_steps,
        out=out,
        gifs=gifs,
        videos=videos,
        perturbation=perturbation,
        realtime=realtime,
    )
    workers = min(workers, len(jobs))
    if workers == 1:
        results = _run_episodes(policy, jobs, **kwargs)
    else:
        device = str(next(policy.parameters()).device)
        state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
        shares = [jobs[i::workers] for i in range(workers)]  # interleaved: balanced by task
        with spawn_executor(workers) as pool:  # spawn: no inherited GL context or thread pool
            futures = [
                pool.submit(_worker_episodes, policy.config, state, device, share, kwargs)
                for share in shares
            ]
            results = [r for f in futures for r in f.result()]
        order = {job: i for i, job in enumerate(jobs)}
        results.sort(key=lambda r: order[(r["task"], r["k"])])
    per_task: dict[str, dict[str, Any]] = {}
    for task in tasks:
        rs = [r for r in results if r["task"] == task]
        rate = sum(r["success"] for r in rs) / len(rs)
        per_task[task] = {
            "success_rate": rate,
            "episodes": len(rs),
            "mean_steps": float(np.mean([r["steps"] for r in rs])),
            "layout_seeds": [seed_offset + r["k"] for r in rs],
            "successes": [bool(r["success"]) for r in rs],
            "steps": [int(r["steps"]) for r in rs],
            "final_states": [r["final_state"] for r in rs],
            "boundary_jumps": [r["boundary_jump"] for r in rs],
            "inner_jumps": [r["inner_jump"] for r in rs],
        }
        log(f"  {task:24s} {rate * 100:5.1f}%  ({sum(r['success'] for r in rs)}/{len(rs)})")
    mean = float(np.mean([v["success_rate"] for v in per_task.values()]))
    report = {
        "tasks": per_task,
        "mean_success_rate": mean,
        "seconds": time.perf_counter() - t0,
        "episodes_per_task": episodes,
        "seed_offset": seed_offset,
        "split": layout_split(seed_offset)
        if layout_split(seed_offset) == layout_split(seed_offset + episodes - 1)
        else "mixed",
        "trained_states_evaluated": trained,
        "max_steps": max_steps,
        "workers": workers,
        "num_inference_steps": policy.cfg.num_inference_steps,
        # an oracle's privileged inputs (PolicyConfig.oracle_state_dims); [] in the paper's setting
        "oracle_state_dims": list(policy.cfg.oracle_state_dims),
        "perturbation": None
        if perturbation is None
        else {"family": perturbation.family, "severity": perturbation.severity},
        "realtime": None if realtime is None else asdict(realtime),
        "policy_digest": module_digest(policy),  # which weights were evaluated
    }
    table = format_table(report)
    log(table)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "eval.json", report)
        (out / "eval_table.md").write_text(table)
    return report


def evaluate_trained(
    policy: MultiViewVLAPolicy, tasks: tuple[str, ...] | None = None, **kwargs: Any
) -> dict[str, Any]:
    """:func:`evaluate` with what the policy was trained with: its camera rig, normaliser and
    tokenizer (its config), on its own tasks unless ``tasks`` names others; ``kwargs`` go to
    :func:`evaluate` (``episodes`` at least)."""
    cfg = policy.cfg
    return evaluate(
        policy,
        tuple(tasks or cfg.tasks),
        rig=MetaWorldCameras.from_dict(cfg.rig),
        normalizer=Normalizer(cfg.stats, clip=False),
        tokenizer=InstructionTokenizer.from_config(cfg.tokenizer),
        **kwargs,
    )


@torch.no_grad()
def heldout_action_error(
    policy: MultiViewVLAPolicy,
    data: Path,
    *,
    cache_dir: Path,
    batch_size: int = 64,
    seed: int = 0,
    log=print,
) -> dict[str, float]:
    """The policy's action-chunk error on demonstrations it was not trained on.

    Every observation frame of the collection ``data`` is given to
    :meth:`~MultiViewVLAPolicy.predict_action_chunk` (no image augmentation, instruction
    phrasing 0, sampling noise from a CPU generator seeded with ``seed``), and the predicted
    chunk is compared with the expert's next ``horizon`` actions over the steps that exist
    (``action_is_pad`` is false), in the policy's normalised action units.

    Returns:
        ``{"mse": mean squared error per action entry, "first_action_mse": the same on the
        chunk's first action only, "frames": frames}``; for a policy trained with
        ``aux_state_dims`` also ``"state"``: its probe's estimate against the simulator's
        state, ``{"dims", "abs_error": [K] mean absolute errors (the state's units),
        "distance": mean Euclidean error of each consecutive (x, y, z) triple of dims}`` (on
        Meta-World's :data:`~examples.policies.multiview.configuration.OBJECT_GOAL_DIMS`: the
        object's and the goal's position error in metres), and ``"per_task"``: for each task, its
        frames, the same ``distance`` and ``blind_distance``, the error of the best constant guess
        for that task (the mean of its held-out truth), so a task the probe cannot see shows up even
        when the mean over all tasks is small).
    """
    from examples.datasets.chunks import ChunkDataset
    from examples.train.features import build_training_set

    cfg = policy.cfg
    policy.eval()
    ds = ChunkDataset(
        data,
        horizon=cfg.horizon,
        stats=cfg.stats,
        proprio_history=cfg.proprio_history,
        oracle_dims=cfg.oracle_state_dims,
        clip=False,
    )
    tokenizer = InstructionTokenizer.from_config(cfg.tokenizer)
    ts = build_training_set(ds, policy, tokenizer, cache_dir=cache_dir, log=log)
    g = torch.Generator().manual_seed(seed)
    sq = first = count = first_count = 0.0
    probe = policy.aux_head is not None and ts.state is not None
    state_err, state_truth = [], []
    for start in range(0, len(ts), batch_size):
        idx = torch.arange(start, min(start + batch_size, len(ts)))
        batch = ts.batch(idx, torch.Generator().manual_seed(0), shift=0)
        task = ts.task_index[idx]
        batch["instruction_ids"] = ts.instruction_ids[task, 0]
        batch["instruction_mask"] = ts.instruction_mask[task, 0]
        if ts.instruction_text is not None:
            batch["instruction"] = [ts.instruction_text[t][0] for t in task.tolist()]
        noise = torch.randn(len(idx), cfg.horizon, cfg.action_dim, generator=g)
        pred = policy.predict_action_chunk(batch, noise=noise)
        valid = (~batch["action_is_pad"]).unsqueeze(-1).float()
        err = (pred - batch["actions"]).pow(2) * valid
        sq += float(err.sum())
        count += float(valid.sum()) * cfg.action_dim
        first += float(err[:, 0].sum())
        first_count += float(valid[:, 0].sum()) * cfg.action_dim
        if probe:
            truth = batch["state"][:, list(cfg.aux_state_dims)]
            state_err.append(policy.predict_state(batch) - truth)
            state_truth.append(truth)
    out = {"mse": sq / count, "first_action_mse": first / first_count, "frames": len(ts)}
    if probe:
        err = torch.cat(state_err).double()
        truth = torch.cat(state_truth).double()
        out["state"] = {
            "dims": list(cfg.aux_state_dims),
            "abs_error": err.abs().mean(0).tolist(),
            "distance": _triple_distance(err).tolist(),
            "per_task": _probe_per_task(err, truth, ts.task_index, ds.tasks),
        }
    return out


def _triple_distance(err: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean norm of each consecutive (x, y, z) triple of the columns of ``err``."""
    k = err.shape[1]
    return err[:, : k - k % 3].reshape(len(err), -1, 3).norm(dim=-1).mean(0)


def _probe_per_task(
    err: torch.Tensor, truth: torch.Tensor, task_index: torch.Tensor, tasks: list[str]
) -> dict[str, dict[str, Any]]:
    """The probe's error split by task, beside a blind reference.

    ``blind_distance`` is the error of the best constant guess for the task (the mean of its
    held-out truth): a probe whose ``distance`` is near it does not read the position from
    what it sees, however small the mean over all tasks is.
    """
    out = {}
    for t in sorted(set(task_index.tolist())):
        rows = task_index == t
        tr = truth[rows]
        out[tasks[t]] = {
            "frames": int(rows.sum()),
            "distance": _triple_distance(err[rows]).tolist(),
            "blind_distance": _triple_distance(tr - tr.mean(0)).tolist(),
        }
    return out


def format_table(report: dict[str, Any]) -> str:
    rows = [
        [task, f"{r['success_rate'] * 100:.0f}%", r["episodes"], f"{r['mean_steps']:.0f}"]
        for task, r in report["tasks"].items()
    ]
    rows.append(["**mean**", f"**{report['mean_success_rate'] * 100:.1f}%**", "", ""])
    return markdown_table(["task", "success", "episodes", "mean steps"], rows) + "\n"


FRAME_SECONDS = 0.08  # per frame of a GIF or mp4 (every second environment step)


def _clip_frames(frames: list[np.ndarray], success: bool) -> list[np.ndarray]:
    """The frames of a rollout's GIF or video: every second one, and on success the last one
    three more times with a green border."""
    frames = frames[::2]
    if success:  # a green border on the last frame marks success
        last = frames[-1].copy()
        last[:3], last[-3:], last[:, :3], last[:, -3:] = (
            (0, 200, 0),
            (0, 200, 0),
            (0, 200, 0),
            (0, 200, 0),
        )
        frames = [*frames, last, last, last]
    return frames


def _write_gif(path: Path, frames: list[np.ndarray], success: bool) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, _clip_frames(frames, success), duration=FRAME_SECONDS, loop=0)


def _imageio_ffmpeg():
    try:
        import imageio_ffmpeg
    except ImportError as err:
        raise ImportError(
            "mp4 videos need the imageio-ffmpeg package: pip install imageio-ffmpeg "
            "(or the project's sim extra)"
        ) from err
    return imageio_ffmpeg


def write_mp4(path: Path, frames: list[np.ndarray], *, fps: float = 1 / FRAME_SECONDS) -> Path:
    """Write ``frames`` as an H.264 mp4 (yuv420p, which any player shows).

    Args:
        path: the ``.mp4`` file; its folder is created.
        frames: ``[H, W, 3]`` uint8 RGB frames, all of one shape. An odd ``H`` or ``W`` is
            padded by one repeated edge row or column (yuv420p needs even sizes).
        fps: frames per second.

    Raises:
        ValueError: no frames, frames that are not ``[H, W, 3]`` uint8 or differ in shape.
        ImportError: ``imageio-ffmpeg`` is not installed.
    """
    if not frames:
        raise ValueError("frames must hold at least one [H, W, 3] uint8 frame; got none")
    first = np.asarray(frames[0])
    for i, f in enumerate(frames):
        f = np.asarray(f)
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3 or f.shape != first.shape:
            raise ValueError(
                f"frames must be [H, W, 3] uint8 of one shape {first.shape}; "
                f"frame {i} is {f.shape} {f.dtype}"
            )
    _imageio_ffmpeg()
    import imageio.v2 as imageio

    h, w = first.shape[:2]
    pad = ((0, h % 2), (0, w % 2), (0, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.mp4")
    writer = imageio.get_writer(
        tmp,
        format="FFMPEG",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        macro_block_size=2,
    )
    try:
        for f in frames:
            writer.append_data(np.pad(np.asarray(f), pad, mode="edge"))
    finally:
        writer.close()
    tmp.replace(path)
    return path


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m examples.eval.metaworld",
        description="Closed-loop evaluation on unseen layouts.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--policy", type=Path, required=True, help="folder from save_pretrained")
    ap.add_argument("--tasks", nargs="+", default=None, help="tasks (None: the policy's tasks)")
    ap.add_argument("--episodes", type=int, default=10, help="unseen layouts per task")
    ap.add_argument("--max-steps", type=int, default=500, help="environment steps per episode")
    ap.add_argument(
        "--split",
        default="test",
        choices=tuple(METAWORLD_OFFSETS),
        help="the layouts' split (examples.datasets.splits): test for reported figures, "
        "validation for "
        "choices",
    )
    ap.add_argument(
        "--seed-offset",
        type=int,
        default=None,
        help="layout seed of episode 0 (None: the first of --split)",
    )
    ap.add_argument(
        "--allow-trained-states",
        action="store_true",
        help="evaluate even on layouts the policy's demonstrations started from (a figure "
        "that must be reported as such; its report counts them in trained_states_evaluated)",
    )
    ap.add_argument(
        "--out", type=Path, default=None, help="report folder (None: next to the policy, eval/)"
    )
    ap.add_argument("--no-gif", action="store_true", help="skip the rollout GIFs")
    ap.add_argument(
        "--mp4", action="store_true", help="also write mp4 videos of the same frames (ffmpeg)"
    )
    ap.add_argument(
        "--device", type=device_arg, default=default_device(), help="cpu, cuda or cuda:N"
    )
    ap.add_argument(
        "--workers", type=int, default=1, help="evaluation processes (one torch thread each)"
    )
    ap.add_argument(
        "--heldout",
        type=Path,
        default=None,
        help="a collection of demonstrations: report the policy's action-chunk error on it "
        "(and its state probe's error per task) instead of rolling out; writes heldout.json",
    )
    return ap


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.seed_offset is None:
        args.seed_offset = METAWORLD_OFFSETS[args.split]
    if args.mp4:
        _imageio_ffmpeg()  # fail before any rollout when the plugin is missing
    policy = MultiViewVLAPolicy.from_pretrained(args.policy).eval().to(args.device)
    cfg = policy.cfg
    out = args.out or args.policy.parent / "eval"
    if args.heldout is not None:
        if not (Path(args.heldout) / "manifest.json").exists():
            raise FileNotFoundError(f"--heldout: no manifest.json in {args.heldout}")
        error = heldout_action_error(policy, args.heldout, cache_dir=out / "heldout_cache")
        error = {"policy": str(args.policy), "data": str(args.heldout), **error}
        write_json(out / "heldout.json", error)
        print(json.dumps({k: error[k] for k in ("mse", "first_action_mse", "frames")}))
        return error
    tasks = tuple(args.tasks or cfg.tasks)
    unknown = [t for t in tasks if t not in INSTRUCTIONS]
    if unknown:
        raise ValueError(f"unknown tasks {unknown}; valid: {sorted(INSTRUCTIONS)}")
    try:
        report = evaluate_trained(
            policy,
            tasks,
            episodes=args.episodes,
            seed_offset=args.seed_offset,
            max_steps=args.max_steps,
            out=out,
            gifs=not args.no_gif,
            videos=args.mp4,
            workers=args.workers,
            allow_trained_states=args.allow_trained_states,
        )
    except TrainedStateError as err:
        parser.error(str(err))
    print(json.dumps({"mean_success_rate": report["mean_success_rate"]}))
    return report


if __name__ == "__main__":
    main()
