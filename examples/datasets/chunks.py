"""Training data from a collection: normalisation statistics, action-chunk items, instructions.

Glossary: ``T`` steps in an episode, ``L`` the action horizon (chunk length), ``H = W`` image
side, ``D`` the action / proprio width (4 on Meta-World; twice the proprio with history),
``B`` batch, ``S`` tokens.

* :func:`compute_stats` gives per-dimension q01 / q99 (and mean, std, min, max) of the recorded
  actions and of the proprio ``state[:, :4]``; :class:`Normalizer` maps ``[q01, q99]`` affinely
  to ``[-1, 1]``.
* :class:`ChunkDataset` has one item per frame that has images. Its action chunk starts at that
  frame's step t: ``actions[i] = action[t + i]``, the last action repeated past the episode end
  with ``action_is_pad`` True there. The chunk's first action is the one the expert took at
  the state the images show.

Storage choice: the small per-step arrays (state, action, frame_index) of every episode are read
into RAM at construction, normalised once; the images stay on disk and are read per item from
memory-mapped safetensors (``safe_open(...).get_slice(name)[j]``), so a data set far larger
than RAM samples at random without a warm-up and DataLoader workers share the OS page cache.
Handles are opened lazily per process and are not pickled.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from torch.utils.data import Dataset

from examples.envs.metaworld.tasks import INSTRUCTIONS, PROPRIO_DIM, TASKS_MT10, VIEWS
from geometry.io.atomic import read_json, write_json

__all__ = [
    "STATS_NAME",
    "ChunkDataset",
    "Normalizer",
    "compute_stats",
    "episode_split",
    "load_manifest",
    "load_stats",
    "proprio_width",
    "save_stats",
    "step_state",
    "task_instructions",
]

MANIFEST_NAME = "manifest.json"  # written by examples.envs.metaworld.collect
STATS_NAME = "stats.json"
STATS_VERSION = 1
_EPS = 1e-6


def load_manifest(root: str | os.PathLike | dict[str, Any]) -> dict[str, Any]:
    """The manifest of a collection: from its folder, its ``manifest.json``, or a dict as is."""
    if isinstance(root, dict):
        return root
    path = Path(root)
    if path.is_dir():
        path = path / MANIFEST_NAME
    if not path.exists():
        raise FileNotFoundError(
            f"no {MANIFEST_NAME} at {path}; run examples.envs.metaworld.collect"
        )
    return read_json(path)


def proprio_width(manifest: dict[str, Any]) -> int:
    """The proprio width of one step: ``state[:, :P]`` with ``P = manifest["proprio_dim"]``
    (a collection imported from another format) or Meta-World's 4 (xyz and gripper)."""
    width = int(manifest.get("proprio_dim", PROPRIO_DIM))
    if width < 1:
        raise ValueError(f"manifest proprio_dim must be >= 1; got {width}")
    return width


def _episode_ids(manifest: dict[str, Any], episodes: Sequence[int] | None) -> list[int]:
    n = len(manifest["episodes"])
    ids = list(range(n)) if episodes is None else [int(i) for i in episodes]
    bad = [i for i in ids if not 0 <= i < n]
    if bad:
        raise ValueError(f"episode indices {bad[:5]} out of range for {n} manifest episodes")
    if not ids:
        raise ValueError("no episodes selected")
    return ids


def _summary(x: np.ndarray) -> dict[str, list[float]]:
    x = x.astype(np.float64)
    q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
    return {
        "q01": q01.tolist(),
        "q99": q99.tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
    }


def step_state(state: Any, width: int, oracle_dims: Sequence[int] = ()) -> Any:
    """One step's proprio from the privileged ``state [T, S]``: ``state[:, :width]`` followed by
    ``state[:, oracle_dims]`` (:attr:`examples.policies.multiview.configuration.PolicyConfig.
    oracle_state_dims`, an oracle; none by default)."""
    bad = [i for i in oracle_dims if not 0 <= i < state.shape[-1]]
    if bad:
        raise ValueError(f"oracle_dims must index the {state.shape[-1]}-d state; got {bad}")
    if not len(oracle_dims):
        return state[:, :width]
    parts = [state[:, :width], state[:, list(oracle_dims)]]
    if isinstance(state, np.ndarray):
        return np.concatenate(parts, axis=-1)
    return torch.cat(parts, dim=-1)


def compute_stats(
    manifest_dir: str | os.PathLike,
    *,
    episodes: Sequence[int] | None = None,
    oracle_dims: Sequence[int] = (),
) -> dict[str, Any]:
    """Per-dimension statistics of ``action [A]``, proprio ``state[:, :P]`` (then
    ``state[:, oracle_dims]``, :func:`step_state`) and the whole
    privileged ``state [S]`` over all steps (Meta-World: ``A = P = 4``, ``S = 39``; ``P`` is
    :func:`proprio_width`). The ``state`` entry standardises the targets of
    :attr:`examples.policies.multiview.configuration.PolicyConfig.aux_state_dims`.

    Args:
        manifest_dir: the collection folder.
        episodes: manifest episode indices to use (e.g. the training split); default all.
        oracle_dims: state indices appended to the proprio (an oracle; none by default).

    Returns:
        ``{"action": {"q01", "q99", "mean", "std", "min", "max": [A] lists}, "proprio": {...},
        "state": {...}, "num_steps", "num_episodes", "format_version"}`` (JSON-able).
    """
    root = Path(manifest_dir)
    manifest = load_manifest(root)
    actions, states = [], []
    width = proprio_width(manifest)
    for i in _episode_ids(manifest, episodes):
        with safe_open(str(root / manifest["episodes"][i]["file"]), framework="np") as f:
            actions.append(f.get_tensor("action"))
            states.append(f.get_tensor("state"))
    action, state = np.concatenate(actions), np.concatenate(states)
    return {
        "format_version": STATS_VERSION,
        "action": _summary(action),
        "proprio": _summary(step_state(state, width, oracle_dims)),
        "state": _summary(state),
        "num_steps": len(action),
        "num_episodes": len(actions),
    }


def save_stats(stats: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``stats`` as JSON (atomically)."""
    return write_json(path, stats)


def load_stats(path: str | os.PathLike) -> dict[str, Any]:
    """Read statistics written by :func:`save_stats` (a folder means its ``stats.json``)."""
    path = Path(path)
    return read_json(path / STATS_NAME if path.is_dir() else path)


class Normalizer:
    """Affine maps of ``[q01, q99]`` to ``[-1, 1]`` per dimension, for actions and proprio.

    ``normalize_*`` clips its output to ``[-1, 1]`` when ``clip`` (the default): the 1% of values
    beyond each quantile saturate rather than stretch the range. ``unnormalize_action`` does not
    clip its input (the env clips executed actions to [-1, 1] anyway). For values inside
    ``[q01, q99]`` the round trip returns the input up to float rounding (the arithmetic runs in
    float64). A dimension with ``q99 - q01 < 1e-6`` (constant in the data) uses a half-range of
    1e-6 around its centre, so the constant itself maps to 0 and nothing divides by zero.

    Args:
        stats: as returned by :func:`compute_stats`.
        clip: clip normalised values to ``[-1, 1]``.

    All methods take ``[..., D]`` torch tensors or numpy arrays and return the same type and
    dtype: actions ``[..., A]`` and proprio ``[..., P]`` or, with history, ``[..., 2P]`` (two
    stacked copies), ``A`` and ``P`` the widths of the statistics (Meta-World: 4 and 4).
    """

    def __init__(self, stats: dict[str, Any], *, clip: bool = True) -> None:
        self.stats = stats
        self.clip = clip
        self._affine = {}
        for key in ("action", "proprio"):
            lo = torch.tensor(stats[key]["q01"], dtype=torch.float64)
            hi = torch.tensor(stats[key]["q99"], dtype=torch.float64)
            if lo.ndim != 1 or len(lo) < 1 or hi.shape != lo.shape:
                raise ValueError(
                    f"stats[{key!r}] q01 and q99 must be equal-length non-empty lists; got "
                    f"{tuple(lo.shape)} and {tuple(hi.shape)}"
                )
            self._affine[key] = ((lo + hi) / 2, ((hi - lo) / 2).clamp_min(_EPS))

    def _apply(self, x: Any, key: str, inverse: bool) -> Any:
        is_numpy = isinstance(x, np.ndarray)
        t = torch.from_numpy(x) if is_numpy else x
        center, half = self._affine[key]
        d = t.shape[-1] if t.ndim else 0
        width = len(center)
        allowed = (width,) if key == "action" else (width, 2 * width)
        if d not in allowed:
            dims = " or ".join(f"[..., {a}]" for a in allowed)
            raise ValueError(f"{key} must be {dims}; got {tuple(t.shape)}")
        reps = d // width
        center, half = center.repeat(reps).to(t.device), half.repeat(reps).to(t.device)
        y = t.to(torch.float64)
        if inverse:
            y = y * half + center
        else:
            y = (y - center) / half
            if self.clip:
                y = y.clamp(-1.0, 1.0)
        y = y.to(t.dtype if t.is_floating_point() else torch.float32)
        return y.numpy() if is_numpy else y

    def normalize_action(self, a: Any) -> Any:
        """``a: [..., A]`` raw actions -> normalised (clipped to [-1, 1] when ``clip``)."""
        return self._apply(a, "action", inverse=False)

    def unnormalize_action(self, a: Any) -> Any:
        """``a: [..., A]`` normalised actions -> raw (not clipped)."""
        return self._apply(a, "action", inverse=True)

    def normalize_proprio(self, p: Any) -> Any:
        """``p: [..., P | 2P]`` raw proprio -> normalised (clipped to [-1, 1] when ``clip``)."""
        return self._apply(p, "proprio", inverse=False)

    def unnormalize_proprio(self, p: Any) -> Any:
        """``p: [..., P | 2P]`` normalised proprio -> raw."""
        return self._apply(p, "proprio", inverse=True)


class ChunkDataset(Dataset):
    """Items of observation frames with the action chunk that follows; see the module docstring.

    Args:
        root: the collection folder (with ``manifest.json``).
        horizon: L, actions per chunk (>= 1).
        views: image views to return, a subset of ``("main", "left", "right", "wrist")``.
        include_depth: also return the main view's metric depth.
        proprio_history: proprio ``[8]`` = current and previous step's ``state[:4]`` (the first
            step repeats itself); else ``[4]``.
        stats: normalisation statistics; default ``root/stats.json`` if present, else computed
            over the selected episodes.
        episodes: manifest episode indices to use (see :func:`episode_split`); default all.
        image_size: resize images (bilinear, antialiased, back to uint8) and depth (nearest, so
            no foreground/background mixing) to this side; default the stored size.
        clip: clip normalised actions and proprio to ``[-1, 1]`` (see :class:`Normalizer`).
        oracle_dims: state indices appended to each step's proprio (:func:`step_state`: an
            oracle outside the paper's setting; none by default).

    Each item is a dict: ``images: {view: uint8 [3, H, W]}``, ``depth: float32 [1, H, W]`` (if
    requested), ``proprio: float32 [P | 2P]`` normalised, ``actions: float32 [L, A]``
    normalised, ``action_is_pad: bool [L]``, ``task_index: int`` (the manifest's; Meta-World:
    into ``TASKS_MT10``), ``instruction: str`` (the episode's own text when the manifest
    records one, else phrasing ``index % 3`` of the task), ``episode: int`` (manifest index),
    ``frame: int`` (step t), ``state: float32 [S]`` (Meta-World: the privileged 39-d
    observation; analysis only).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        horizon: int = 16,
        views: Sequence[str] = VIEWS,
        include_depth: bool = False,
        proprio_history: bool = False,
        stats: dict[str, Any] | None = None,
        episodes: Sequence[int] | None = None,
        image_size: int | None = None,
        clip: bool = True,
        oracle_dims: Sequence[int] = (),
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1; got {horizon}")
        views = tuple(views)
        unknown = [v for v in views if v not in VIEWS]
        if unknown or len(set(views)) != len(views):
            raise ValueError(f"views must be distinct names from {VIEWS}; got {views}")
        if image_size is not None and image_size < 8:
            raise ValueError(f"image_size must be >= 8 or None; got {image_size}")
        self.root = Path(root)
        self.manifest = load_manifest(self.root)
        self.episode_ids = _episode_ids(self.manifest, episodes)
        self.horizon = horizon
        self.views = views
        self.include_depth = include_depth
        self.proprio_history = proprio_history
        self.image_size = image_size
        self.stored_size = int(self.manifest["rig"]["image_size"])
        self.proprio_width = proprio_width(self.manifest)
        self.tasks, self.instructions = task_instructions(self.manifest)
        if stats is None:
            path = self.root / STATS_NAME
            stats = (
                load_stats(path)
                if path.exists() and not len(oracle_dims)  # stored stats: obs[:P] only
                else compute_stats(self.root, episodes=self.episode_ids, oracle_dims=oracle_dims)
            )
        want = self.proprio_width + len(oracle_dims)
        if len(stats["proprio"]["q01"]) != want:
            raise ValueError(
                f"stats['proprio'] has {len(stats['proprio']['q01'])} dims; the proprio has "
                f"{want} ({self.proprio_width} + {len(oracle_dims)} oracle_dims)"
            )
        self.stats = stats
        self.normalizer = Normalizer(stats, clip=clip)

        self._files: list[Path] = []
        self._entries: list[dict[str, Any]] = []
        self._state: list[torch.Tensor] = []  # [T, 39] raw
        self._actions: list[torch.Tensor] = []  # [T, 4] normalised
        self._proprio: list[torch.Tensor] = []  # [T, 4 | 8] normalised
        self._frames: list[torch.Tensor] = []  # [T'] step of each image frame
        item_episode, item_frame = [], []
        for k, i in enumerate(self.episode_ids):
            entry = self.manifest["episodes"][i]
            path = self.root / entry["file"]
            with safe_open(str(path), framework="pt") as f:
                state = f.get_tensor("state")
                action = f.get_tensor("action")
                frames = f.get_tensor("frame_index")
            prop = step_state(state, self.proprio_width, oracle_dims)
            if proprio_history:
                prev = torch.cat([prop[:1], prop[:-1]])
                prop = torch.cat([prop, prev], dim=-1)
            self._files.append(path)
            self._entries.append(entry)
            self._state.append(state)
            self._actions.append(self.normalizer.normalize_action(action))
            self._proprio.append(self.normalizer.normalize_proprio(prop))
            self._frames.append(frames)
            item_episode.append(torch.full((len(frames),), k, dtype=torch.int64))
            item_frame.append(torch.arange(len(frames)))
        self._item_episode = torch.cat(item_episode)
        self._item_frame = torch.cat(item_frame)
        self._steps = torch.arange(horizon)
        self._handles: dict[int, Any] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self._item_episode)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_handles"] = {}
        return state

    def _handle(self, k: int) -> Any:
        if self._pid != os.getpid():  # forked into a DataLoader worker: reopen there
            self._handles, self._pid = {}, os.getpid()
        h = self._handles.get(k)
        if h is None:
            h = self._handles[k] = safe_open(str(self._files[k]), framework="pt")
        return h

    def _resize(self, x: torch.Tensor, mode: str) -> torch.Tensor:
        size = self.image_size
        if size is None or size == x.shape[-1]:
            return x
        if mode == "nearest":
            return F.interpolate(x[None], size=(size, size), mode="nearest-exact")[0]
        y = F.interpolate(x[None].float(), size=(size, size), mode="bilinear", antialias=True)
        return y[0].round().clamp(0, 255).to(torch.uint8)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        index = index % len(self)
        k = int(self._item_episode[index])
        j = int(self._item_frame[index])
        t = int(self._frames[k][j])
        actions = self._actions[k]
        steps = t + self._steps
        is_pad = steps >= len(actions)
        entry = self._entries[k]
        f = self._handle(k)
        item: dict[str, Any] = {
            "images": {v: self._resize(f.get_slice(f"rgb_{v}")[j], "bilinear") for v in self.views},
        }
        if self.include_depth:
            depth = f.get_slice("depth_main")[j : j + 1].to(torch.float32)
            item["depth"] = self._resize(depth, "nearest")
        phrasings = self.instructions[entry["task"]]
        item.update(
            proprio=self._proprio[k][t],
            actions=actions[steps.clamp_max(len(actions) - 1)],
            action_is_pad=is_pad,
            task_index=int(entry["task_index"]),
            instruction=phrasings[index % len(phrasings)],
            episode=self.episode_ids[k],
            frame=t,
            state=self._state[k][t],
        )
        return item


def task_instructions(
    manifest: dict[str, Any],
) -> tuple[tuple[str, ...], dict[str, Sequence[str]]]:
    """The tasks that ``task_index`` indexes and each task's phrasings: a collection's own
    (``manifest["instructions"]``, written by an import such as :mod:`examples.datasets.lerobot`) or
    Meta-World's (``TASKS_MT10``, ``INSTRUCTIONS``)."""
    if "instructions" not in manifest:
        return TASKS_MT10, INSTRUCTIONS
    tasks, instructions = tuple(manifest["tasks"]), manifest["instructions"]
    missing = [t for t in tasks if not instructions.get(t)]
    if missing:
        raise ValueError(f"manifest instructions has no phrasing for tasks {missing[:5]}")
    return tasks, {t: tuple(instructions[t]) for t in tasks}


def episode_split(
    manifest: str | os.PathLike | dict[str, Any], val_fraction: float, seed: int = 0
) -> tuple[list[int], list[int]]:
    """Split manifest episode indices into ``(train, val)``, stratified by task.

    Per task, ``round(val_fraction * n)`` episodes go to val (at least one when
    ``val_fraction > 0`` and the task has two or more, and never all of them), drawn with
    ``numpy.random.default_rng(seed)``. Both lists are sorted.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1); got {val_fraction}")
    manifest = load_manifest(manifest)
    rng = np.random.default_rng(seed)
    by_task: dict[str, list[int]] = {}
    for i, e in enumerate(manifest["episodes"]):
        by_task.setdefault(e["task"], []).append(i)
    train, val = [], []
    listed = list(manifest.get("tasks", ()))

    def order(task: str) -> tuple[int, int]:  # MT10's order, then the collection's (imported)
        if task in TASKS_MT10:
            return (0, TASKS_MT10.index(task))
        return (1, listed.index(task) if task in listed else len(listed))

    for task in sorted(by_task, key=order):
        ids = by_task[task]
        n_val = round(val_fraction * len(ids))
        if val_fraction > 0 and len(ids) >= 2:
            n_val = max(n_val, 1)
        n_val = min(n_val, len(ids) - 1)
        perm = rng.permutation(len(ids))
        val += [ids[p] for p in perm[:n_val]]
        train += [ids[p] for p in perm[n_val:]]
    return sorted(train), sorted(val)
