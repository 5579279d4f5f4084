"""LeRobotDataset v3 folders: export a collection to one, import one as a collection.

LeRobot's formats without depending on ``lerobot`` (it pins an older torch): parquet through
``pyarrow`` / ``pandas`` and mp4 through the ``ffmpeg`` that ``imageio-ffmpeg`` ships (extra
``lerobot``). A folder written here has LeRobot v3.0's layout::

    meta/info.json                       codebase_version "v3.0", fps, features, path templates
    meta/stats.json                      mean / std / min / max / q01..q99 / count per feature
    meta/tasks.parquet                   the task texts (the index) and their task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: its frame range, its files
    data/chunk-CCC/file-FFF.parquet      one file per episode: state, action, timestamps, indices
    videos/<camera key>/chunk-CCC/file-FFF.mp4  one H.264 file per episode and camera

Glossary: ``T`` frames of an episode, ``S`` state width, ``A`` action width, ``H = W`` side.

* :func:`export_lerobot`: a Meta-World collection (:mod:`examples.envs.metaworld.collect`) -> a v3
  folder with ``observation.images.<view>`` videos, ``observation.state`` (the 39-d
  observation), ``action`` (4-d), ``next.success`` and the instruction as the task text. The
  collection must have an image at every step (``--frame-stride 1``): a LeRobot frame is one
  step with its images, and dropping the steps between images would lose actions. Depth maps
  are not exported (the v3 format has no metric depth); the project's own details (camera rig,
  task names, layout seeds) ride along under ``info.json``'s ``"aml"`` key and the episodes'
  ``aml/*`` columns, which LeRobot ignores.
* :func:`import_lerobot`: any v3 folder -> a collection that :class:`ChunkDataset`, the
  pipeline's ``prepare`` and ``train`` read: any camera names (``cameras`` maps the policy's
  ``main`` and ``wrist`` views to them), any state and action width (``proprio_dim`` leading
  state entries are the proprio). A folder written by :func:`export_lerobot` comes back as the
  Meta-World collection it was (task names, rig, layout seeds), so the policy trained from it
  is evaluated in the simulator; another data set's task texts become its tasks and
  instructions. Imported collections have no depth and no side views: the frozen priors come
  from a prepared run (``prepare(frozen_from=...)``), as the paper's come pre-trained, or the
  policy runs without them (``geometry="none"``).

The images go through H.264 (``crf`` 18 and yuv420p by default, as in LeRobot's own data sets):
an import returns them within a few grey levels on average, not bit for bit (``crf=0`` with
``pix_fmt="yuv444p"``: within the colour conversion's rounding); everything else (state,
action, success, tasks, indices) round-trips exactly.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from examples.datasets.chunks import load_manifest
from examples.datasets.images import letterbox, resize_images
from examples.envs.metaworld.tasks import INSTRUCTIONS, TASKS_MT10
from geometry.io.atomic import (
    read_json,
    replace_dir,
    save_tensors,
    temporary_name,
    write_json,
)

__all__ = [
    "CODEBASE_VERSION",
    "METAWORLD_FPS",
    "export_lerobot",
    "import_lerobot",
    "main",
    "parse_cameras",
    "read_info",
]

CODEBASE_VERSION = "v3.0"
METAWORLD_FPS = 80  # one env step = 5 MuJoCo steps of 2.5 ms
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
COLLECTION_FORMAT = 1  # examples.envs.metaworld.collect's episode-file format


def _modules() -> tuple[Any, Any, Any]:
    try:
        import imageio_ffmpeg
        import pandas as pd
        import pyarrow as pa
        import pyarrow.compute
        import pyarrow.parquet
    except ImportError as err:  # pragma: no cover - the extra is part of the test setup
        raise ImportError(
            f"LeRobot folders need pandas, pyarrow and imageio-ffmpeg ({err.name} is missing): "
            "pip install -e '.[lerobot]'"
        ) from err
    return pa, pd, imageio_ffmpeg


def camera_key(view: str) -> str:
    """The LeRobot feature name of a project view: ``observation.images.<view>``."""
    return f"observation.images.{view}"


# ----------------------------------------------------------------------------------- export


def _write_video(path: Path, frames: np.ndarray, fps: int, crf: int, pix_fmt: str) -> None:
    """``frames uint8 [T, H, W, 3]`` -> an H.264 mp4."""
    _, _, iio = _modules()
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    writer = iio.write_frames(
        str(path),
        (w, h),
        fps=fps,
        codec="libx264",
        pix_fmt_in="rgb24",
        pix_fmt_out=pix_fmt,
        quality=None,
        macro_block_size=1,
        output_params=["-crf", str(crf), "-g", "2"],
        ffmpeg_log_level="error",
    )
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()


#: LeRobot's quantiles in ``stats.json`` (what its quantile normalisation reads)
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def _stats(x: np.ndarray) -> dict[str, Any]:
    """Per-dimension statistics of ``x [N, ...]`` (a scalar feature ``[N]`` gives lists of
    one): mean, std, min, max, LeRobot's quantiles and the count."""
    x = x.reshape(len(x), -1).astype(np.float64)
    out = {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
    }
    out |= {k: np.quantile(x, q, axis=0).tolist() for k, q in QUANTILES.items()}
    return out | {"count": [len(x)]}


def _image_stats(frames: np.ndarray) -> dict[str, Any]:
    """Per-channel statistics in [0, 1] of ``frames uint8 [T, H, W, 3]``, each shaped
    ``[3, 1, 1]`` as LeRobot's are; ``count`` is the number of frames."""
    stats = _stats(frames.reshape(-1, 3) / 255.0)
    out = {k: [[[float(c)]] for c in v] for k, v in stats.items() if k != "count"}
    return out | {"count": [len(frames)]}


def _frame_stats(columns: Mapping[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    """Statistics of each numeric per-frame column (state, action, success, timestamps,
    indices): LeRobot normalises from them and its dataset tools recompute them."""
    return {k: _stats(np.asarray(v, dtype=np.float64)) for k, v in columns.items()}


def _vector(pa: Any, rows: np.ndarray) -> Any:
    width = rows.shape[1]
    values = pa.array(rows.astype(np.float32).reshape(-1), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(values, width)


def export_lerobot(
    collection: str | os.PathLike,
    out: str | os.PathLike,
    *,
    views: Sequence[str] = ("main", "wrist"),
    fps: int = METAWORLD_FPS,
    crf: int = 18,
    pix_fmt: str = "yuv420p",
    overwrite: bool = False,
) -> Path:
    """Write the Meta-World collection ``collection`` as a LeRobotDataset v3 folder ``out``.

    Args:
        collection: a folder written by :func:`examples.envs.metaworld.collect.collect` with
            ``frame_stride=1``.
        out: the folder to write (built aside and moved into place when complete).
        views: the cameras to export, a subset of the collection's ``views``.
        fps: frames per second recorded in the metadata and the videos (Meta-World: 80).
        crf: H.264 constant rate factor (0 lossless, 18 visually lossless, 23 ffmpeg's default).
        pix_fmt: ``"yuv420p"`` (LeRobot's, half-resolution colour: small images lose colour
            edges) or ``"yuv444p"`` (full-resolution colour; with ``crf=0`` the images come back
            within the RGB -> YUV rounding).
        overwrite: replace an existing ``out``.

    Returns:
        ``out``.

    Raises:
        ValueError: if the collection keeps images only every k > 1 steps, lacks a view, or
            ``out`` exists without ``overwrite``.
    """
    pa, pd, _ = _modules()
    import pyarrow.parquet as pq

    root, out = Path(collection), Path(out)
    manifest = load_manifest(root)
    stride = int(manifest.get("frame_stride", 1))
    if stride != 1:
        raise ValueError(
            f"collection {root} keeps an image every {stride} steps (frame_stride={stride}); a "
            "LeRobot frame is one step with its images: collect with --frame-stride 1"
        )
    missing = [v for v in views if v not in manifest.get("views", ())]
    if missing or not views:
        raise ValueError(
            f"views must be a non-empty subset of {manifest.get('views')}; got {views}"
        )
    if fps < 1 or not 0 <= crf <= 51:
        raise ValueError(f"fps must be >= 1 and crf in [0, 51]; got fps={fps}, crf={crf}")
    if pix_fmt not in ("yuv420p", "yuv444p"):
        raise ValueError(f"pix_fmt must be 'yuv420p' or 'yuv444p'; got {pix_fmt!r}")
    if out.exists() and not overwrite:
        raise ValueError(f"out {out} exists; pass overwrite=True to replace it")
    if not manifest["episodes"]:
        raise ValueError(f"collection {root} has no episodes")
    texts = [INSTRUCTIONS[t][0] for t in manifest["tasks"]]  # one text per task
    stage = temporary_name(out)
    stage.mkdir(parents=True)
    try:
        rows, columns_all, frames_all = [], [], {v: [] for v in views}
        start = 0
        size = None
        for e, entry in enumerate(manifest["episodes"]):
            from safetensors.numpy import load_file

            arrays = load_file(str(root / entry["file"]))
            state, action = arrays["state"], arrays["action"]
            success, frame_index = arrays["success"], arrays["frame_index"]
            n = len(action)
            if not np.array_equal(frame_index, np.arange(n)):
                raise ValueError(f"{entry['file']}: an image at every step is needed")
            chunk, file = divmod(e, CHUNKS_SIZE)
            task_index = manifest["tasks"].index(entry["task"])
            table = pa.table(
                {
                    "observation.state": _vector(pa, state),
                    "action": _vector(pa, action),
                    "next.success": pa.array(success.astype(bool)),
                    "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps),
                    "frame_index": pa.array(np.arange(n, dtype=np.int64)),
                    "episode_index": pa.array(np.full(n, e, dtype=np.int64)),
                    "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
                    "task_index": pa.array(np.full(n, task_index, dtype=np.int64)),
                }
            )
            path = stage / DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path)
            columns = {
                "observation.state": state,
                "action": action,
                "next.success": success.astype(bool),
                "timestamp": np.arange(n, dtype=np.float32) / fps,
                "frame_index": np.arange(n),
                "episode_index": np.full(n, e),
                "index": np.arange(start, start + n),
                "task_index": np.full(n, task_index),
            }
            columns_all.append(columns)
            episode_stats = _frame_stats(columns)
            row = {
                "episode_index": e,
                "tasks": [texts[task_index]],
                "length": n,
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": start,
                "dataset_to_index": start + n,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
                "aml/task": entry["task"],
                "aml/layout_seed": int(entry.get("layout_seed", -1)),
                "aml/success": bool(entry["success"]),
            }
            for v in views:
                video = arrays[f"rgb_{v}"].transpose(0, 2, 3, 1)  # [T, H, W, 3]
                size = video.shape[1:3]
                key = camera_key(v)
                _write_video(
                    stage / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file),
                    video,
                    fps,
                    crf,
                    pix_fmt,
                )
                row |= {
                    f"videos/{key}/chunk_index": chunk,
                    f"videos/{key}/file_index": file,
                    f"videos/{key}/from_timestamp": 0.0,
                    f"videos/{key}/to_timestamp": n / fps,
                }
                sample = video[:: max(1, n // 16)]  # a sample of frames for the statistics
                frames_all[v].append(sample)
                episode_stats[key] = _image_stats(sample)
            # LeRobot's per-episode statistics, one column per feature and statistic
            row |= {
                f"stats/{feature}/{name}": value
                for feature, stats in episode_stats.items()
                for name, value in stats.items()
            }
            rows.append(row)
            start += n
        episodes = pd.DataFrame(rows)
        (stage / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
        episodes.to_parquet(stage / EPISODES_PATH, index=False)
        tasks = pd.DataFrame({"task_index": range(len(texts))}, index=texts)
        tasks.to_parquet(stage / "meta" / "tasks.parquet")
        stats = _frame_stats({k: np.concatenate([c[k] for c in columns_all]) for k in columns})
        stats |= {camera_key(v): _image_stats(np.concatenate(f)) for v, f in frames_all.items()}
        state_dim = len(stats["observation.state"]["mean"])
        action_dim = len(stats["action"]["mean"])
        write_json(stage / "meta" / "stats.json", stats)
        h, w = size
        video_info = {
            "video.height": h,
            "video.width": w,
            "video.codec": "h264",
            "video.pix_fmt": pix_fmt,
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
        }
        scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}
        features = {
            camera_key(v): {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": video_info,
            }
            for v in views
        }
        features |= {
            "observation.state": {
                "dtype": "float32",
                "shape": [state_dim],
                "names": [f"obs_{i}" for i in range(state_dim)],
            },
            "action": {
                "dtype": "float32",
                "shape": [action_dim],
                "names": ["x", "y", "z", "grip"],
            },
            "next.success": scalar("bool"),
            "timestamp": scalar("float32"),
            "frame_index": scalar("int64"),
            "episode_index": scalar("int64"),
            "index": scalar("int64"),
            "task_index": scalar("int64"),
        }
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": "sawyer",
            "total_episodes": len(rows),
            "total_frames": start,
            "total_tasks": len(texts),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": fps,
            "splits": {"train": f"0:{len(rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": features,
            "aml": {
                "source": "examples.envs.metaworld.collect",
                "rig": manifest["rig"],
                "tasks": list(manifest["tasks"]),
                "views": list(views),
                "proprio_dim": 4,
            },
        }
        write_json(stage / "meta" / "info.json", info)
        replace_dir(stage, out)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    return out


# ----------------------------------------------------------------------------------- import


def read_info(root: str | os.PathLike) -> dict[str, Any]:
    """``meta/info.json`` of a LeRobot folder, checked to be format v3.

    Raises:
        FileNotFoundError: if there is none.
        ValueError: if it is not valid JSON or its ``codebase_version`` is not v3.x.
    """
    path = Path(root) / "meta" / "info.json"
    if not path.exists():
        raise FileNotFoundError(f"{root}: no meta/info.json (not a LeRobot data set folder)")
    try:
        info = read_json(path)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({err}); the data set is damaged") from None
    if not isinstance(info, dict):
        raise ValueError(f"{path} must hold a JSON object; got {type(info).__name__}")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise ValueError(
            f"{root}: codebase_version {version!r}; only LeRobotDataset v3 folders are read "
            "(convert v2.x ones with LeRobot's convert_dataset_v21_to_v30 first)"
        )
    return info


def _read_video(path: Path, start: float = 0.0, count: int | None = None, fps: float = 1.0):
    """``count`` frames (default all) of an mp4 from time ``start`` (seconds), ``uint8
    [N, H, W, 3]``. Only that range is decoded: ffmpeg seeks to the key frame before it and
    drops frames until ``start - 0.25 / fps`` (frame-accurate for frames ``1 / fps`` apart)."""
    _, _, iio = _modules()
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: the video file is missing")
    seek = max(0.0, start - 0.25 / fps)
    params = ["-ss", f"{seek:.6f}"] if seek > 0 else None
    reader = iio.read_frames(str(path), pix_fmt="rgb24", input_params=params)
    meta = reader.__next__()
    w, h = meta["size"]
    frames = []
    for f in reader:
        frames.append(np.frombuffer(f, dtype=np.uint8).reshape(h, w, 3))
        if count is not None and len(frames) == count:
            break
    reader.close()
    return np.stack(frames) if frames else np.zeros((0, h, w, 3), np.uint8)


def _decode_images(cells: list[Any], key: str, root: Path) -> np.ndarray:
    """An image feature's cells (``{"bytes": ..., "path": ...}``, as LeRobot and HF datasets
    store them) -> ``uint8 [N, H, W, 3]``."""
    import io

    from PIL import Image

    frames = []
    for i, cell in enumerate(cells):
        data = cell.get("bytes") if isinstance(cell, dict) else None
        if data is None and isinstance(cell, dict) and cell.get("path"):
            data = (root / cell["path"]).read_bytes()
        if data is None:
            raise ValueError(f"{key}: frame {i} holds no image bytes nor path; got {cell!r:.80}")
        with Image.open(io.BytesIO(data)) as img:
            frames.append(np.asarray(img.convert("RGB")))
    return np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8)


def _column(table: Any, name: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if hasattr(col, "flatten") and hasattr(col.type, "value_type"):  # list of numbers
        values = col.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False)


def import_lerobot(
    root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    cameras: Mapping[str, str] | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    proprio_dim: int | None = None,
    image_size: int | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Read the LeRobot v3 folder ``root`` into a collection at ``out``; returns its manifest.

    Args:
        root: a LeRobotDataset v3 folder (local).
        out: the collection folder to write (built aside, moved into place when complete).
        cameras: ``{view: LeRobot feature}`` for the views ``main`` and ``wrist``, e.g.
            ``{"main": "observation.images.front", "wrist": "observation.images.hand"}``;
            default: those the folder's ``"aml"`` record names, else
            ``observation.images.main`` / ``.wrist``.
        state_key: the state feature (the proprio is its first ``proprio_dim`` entries).
        action_key: the action feature.
        proprio_dim: leading state entries the policy sees; default the ``"aml"`` record's,
            else the whole state.
        image_size: resize every camera to this square size (default: keep it). A camera
            that is not square (LeRobot's are mostly 640 x 480) is letterboxed to a square
            first, centred on black, as the policy does with a raw observation.
        overwrite: replace an existing ``out``.

    Cameras are video features (mp4 files) or image features (PNG/JPEG bytes in the data
    files, LeRobot's ``use_videos=False``).

    Raises:
        ValueError: on a missing or malformed feature (named), cameras of different sizes
            (without ``image_size``), frames out of order, or ``out`` existing without
            ``overwrite``.
        FileNotFoundError: a video file the episodes table names is missing.
    """
    pa, pd, _ = _modules()
    import pyarrow.parquet as pq

    root, out = Path(root), Path(out)
    info = read_info(root)
    ours = info.get("aml", {})
    feats = info.get("features", {})
    cameras = dict(cameras or {v: camera_key(v) for v in ours.get("views", ("main", "wrist"))})
    for view in ("main", "wrist"):
        if view not in cameras:
            raise ValueError(f"cameras must map the view {view!r} to a feature; got {cameras}")
    images = [k for k, f in feats.items() if f.get("dtype") in ("video", "image")]
    for view, key in cameras.items():
        if key not in images:
            raise ValueError(
                f"cameras[{view!r}] = {key!r} is not a camera (video or image feature) of "
                f"{root}; its cameras: {images or 'none'}"
            )
    for key in (state_key, action_key):
        if feats.get(key, {}).get("dtype") not in ("float32", "float64"):
            raise ValueError(
                f"{key!r} must be a float feature of {root}; features: {sorted(feats)}"
            )
    width = int(feats[state_key]["shape"][0])
    proprio_dim = int(proprio_dim or ours.get("proprio_dim") or width)
    if not 1 <= proprio_dim <= width:
        raise ValueError(
            f"proprio_dim must be in [1, {width}] (the state width); got {proprio_dim}"
        )
    if image_size is not None and image_size < 1:
        raise ValueError(f"image_size must be >= 1 (or None: keep the cameras'); got {image_size}")
    if out.exists() and not overwrite:
        raise ValueError(f"out {out} exists; pass overwrite=True to replace it")
    fps = float(info["fps"])
    tasks_df = pd.read_parquet(root / "meta" / "tasks.parquet")
    texts = {int(i): str(t) for t, i in zip(tasks_df.index, tasks_df["task_index"], strict=True)}
    episodes = pd.concat(
        [pd.read_parquet(p) for p in sorted((root / "meta" / "episodes").rglob("*.parquet"))]
    ).sort_values("episode_index")
    metaworld = ours.get("source") == "examples.envs.metaworld.collect"
    names = list(ours["tasks"]) if metaworld else [texts[i] for i in sorted(texts)]
    stage = temporary_name(out)
    stage.mkdir(parents=True)
    try:
        entries, size, original = [], None, {}
        data_files: dict[tuple[int, int], Any] = {}
        for ep in episodes.to_dict("records"):
            e = int(ep["episode_index"])
            where = (int(ep["data/chunk_index"]), int(ep["data/file_index"]))
            if where not in data_files:
                data_files[where] = pq.read_table(
                    root / info["data_path"].format(chunk_index=where[0], file_index=where[1])
                )
            table = data_files[where]
            rows = table.filter(pa.compute.equal(table.column("episode_index"), e))
            frame = _column(rows, "frame_index").astype(np.int64)
            order = np.argsort(frame, kind="stable")
            if not np.array_equal(frame[order], np.arange(len(frame))):
                raise ValueError(f"{root}: episode {e} frames are not 0..{len(frame) - 1}")
            state = _column(rows, state_key).astype(np.float32)[order]
            action = _column(rows, action_key).astype(np.float32)[order]
            n = len(frame)
            has_success = "next.success" in rows.column_names
            success = (
                _column(rows, "next.success").astype(bool).reshape(-1)[order]
                if has_success
                else np.zeros(n, dtype=bool)
            )
            task_ids = _column(rows, "task_index").astype(np.int64).reshape(-1)[order]
            if len(set(task_ids.tolist())) != 1:
                raise ValueError(f"{root}: episode {e} changes task mid-episode; not supported")
            tensors = {
                "state": torch.from_numpy(state),
                "action": torch.from_numpy(action),
                "success": torch.from_numpy(success),
                "frame_index": torch.arange(n),
            }
            for view, key in cameras.items():
                if feats[key]["dtype"] == "image":  # stored in the data file (use_videos=False)
                    video = _decode_images(rows.column(key).to_pylist(), key, root)[order]
                    where_from = f"{key} of episode {e}"
                else:
                    path = root / info["video_path"].format(
                        video_key=key,
                        chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                        file_index=int(ep[f"videos/{key}/file_index"]),
                    )
                    first = float(ep[f"videos/{key}/from_timestamp"])
                    video = _read_video(path, first, n, fps)
                    where_from = str(path)
                if len(video) != n:
                    raise ValueError(f"{where_from}: {len(video)} frames for {n} steps")
                shot = torch.from_numpy(video.transpose(0, 3, 1, 2).copy())
                if shot.shape[2] != shot.shape[3]:
                    original[key] = list(shot.shape[2:])
                shot = letterbox(shot)  # a non-square camera keeps its aspect ratio
                if image_size is not None:
                    shot = resize_images(shot, image_size)
                if size is not None and shot.shape[2] != size:
                    raise ValueError(
                        f"{key}: images of {shot.shape[2]} px (square), the other camera's "
                        f"{size} px; pass image_size to bring them to one size"
                    )
                size = shot.shape[2]
                tensors[f"rgb_{view}"] = shot
            task = names[int(task_ids[0])] if metaworld else texts[int(task_ids[0])]
            file = f"episodes/{e:06d}.safetensors"
            entry = {
                "task": task,
                "task_index": TASKS_MT10.index(task) if metaworld else names.index(task),
                "layout_seed": int(ep.get("aml/layout_seed", -1)),
                "length": n,
                "num_frames": n,
                "success": bool(ep["aml/success"])
                if metaworld
                else bool(success.any() or not has_success),
                "first_success": int(np.argmax(success)) if success.any() else None,
                "file": file,
            }
            metadata = {"format_version": str(COLLECTION_FORMAT), "entry": json.dumps(entry)}
            save_tensors(stage / file, tensors, metadata=metadata)
            entries.append(entry)
        rig = dict(ours["rig"]) if metaworld else {"image_size": int(size)}
        manifest: dict[str, Any] = {
            "format_version": COLLECTION_FORMAT,
            "rig": rig,
            "frame_stride": 1,
            "tasks": names,
            "views": list(cameras),
            "depth": False,
            "proprio_dim": proprio_dim,
            "source": {
                "lerobot": str(root),
                "fps": fps,
                "cameras": cameras,
                "letterboxed": original,  # the cameras that were not square, their [H, W]
            },
            "episodes": entries,
        }
        if not metaworld:
            manifest["instructions"] = {t: [t] for t in names}
        write_json(stage / "manifest.json", manifest)
        replace_dir(stage, out)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    return manifest


# -------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m examples.datasets.lerobot",
        description="Export a collection as a LeRobotDataset v3 folder, or import one.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add = ap.add_argument
    add("direction", nargs="?", default="export", choices=("export", "import"), help="what to do")
    add("--src", type=Path, required=True, help="the collection (export) or v3 folder (import)")
    add("--out", type=Path, required=True, help="the folder to write")
    add("--views", nargs="+", default=["main", "wrist"], help="export: the cameras to write")
    add("--fps", type=int, default=METAWORLD_FPS, help="export: frames per second")
    add("--crf", type=int, default=18, help="export: H.264 quality (0 lossless)")
    add("--pix-fmt", default="yuv420p", choices=("yuv420p", "yuv444p"), help="export: chroma")
    add(
        "--camera",
        action="append",
        default=[],
        metavar="VIEW=FEATURE",
        help="import: the feature of the view main or wrist (repeat)",
    )
    add("--proprio-dim", type=int, default=None, help="import: leading state entries kept")
    add(
        "--image-size",
        type=int,
        default=None,
        help="import: resize every camera to this square size (non-square ones are letterboxed)",
    )
    add("--overwrite", action="store_true", help="replace an existing --out")
    return ap


def parse_cameras(texts: Sequence[str]) -> dict[str, str] | None:
    """``["main=observation.images.front", ...]`` -> ``{"main": ...}`` (None when empty)."""
    cameras = {}
    for text in texts:
        view, sep, feature = text.partition("=")
        if not sep or not view or not feature:
            raise ValueError(
                f"a camera must be VIEW=FEATURE (main=observation.images.front); got {text!r}"
            )
        cameras[view] = feature
    return cameras or None


def main(argv: Sequence[str] | None = None) -> Path:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return _run(args)
    except (ValueError, FileNotFoundError) as err:
        ap.error(str(err))  # one line, exit status 2


def _run(args: argparse.Namespace) -> Path:
    if args.direction == "export":
        out = export_lerobot(
            args.src,
            args.out,
            views=args.views,
            fps=args.fps,
            crf=args.crf,
            pix_fmt=args.pix_fmt,
            overwrite=args.overwrite,
        )
    else:
        manifest = import_lerobot(
            args.src,
            args.out,
            cameras=parse_cameras(args.camera),
            proprio_dim=args.proprio_dim,
            image_size=args.image_size,
            overwrite=args.overwrite,
        )
        out = args.out
        print(f"{len(manifest['episodes'])} episodes, tasks {manifest['tasks']}")
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
