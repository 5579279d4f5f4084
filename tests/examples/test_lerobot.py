"""LeRobotDataset v3 folders: the layout written, exact round trips, foreign data sets, errors,
and the example policy trained end to end from an exported folder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pa = pytest.importorskip("pyarrow")
pd = pytest.importorskip("pandas")
pq = pytest.importorskip("pyarrow.parquet")

from safetensors.numpy import load_file  # noqa: E402

from examples.datasets import lerobot  # noqa: E402
from examples.datasets.chunks import ChunkDataset  # noqa: E402
from examples.datasets.tokenizer import InstructionTokenizer  # noqa: E402
from examples.envs.metaworld.env import MetaWorldCameras  # noqa: E402
from examples.envs.metaworld.tasks import INSTRUCTIONS  # noqa: E402
from examples.policies.multiview.configuration import TINY_POLICY  # noqa: E402
from examples.train.trainer import TrainConfig  # noqa: E402
from geometry.io.atomic import read_json, write_json  # noqa: E402

TASKS = ("drawer-close", "reach")
LOSSLESS = {"crf": 0, "pix_fmt": "yuv444p"}


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    pytest.importorskip("metaworld")
    from examples.envs.metaworld.collect import collect

    root = tmp_path_factory.mktemp("lerobot") / "data"
    collect(TASKS, 1, root, rig=MetaWorldCameras(image_size=32), max_steps=150, progress=False)
    return root


@pytest.fixture(scope="module")
def exported(collection, tmp_path_factory):
    return lerobot.export_lerobot(collection, tmp_path_factory.mktemp("lr") / "ds", **LOSSLESS)


def test_export_writes_the_v3_layout(collection, exported):
    manifest = read_json(collection / "manifest.json")
    lengths = [e["length"] for e in manifest["episodes"]]
    info = lerobot.read_info(exported)
    assert info["codebase_version"] == "v3.0" and info["fps"] == lerobot.METAWORLD_FPS
    assert (info["total_episodes"], info["total_frames"]) == (2, sum(lengths))
    assert info["features"]["observation.images.main"]["shape"] == [32, 32, 3]
    assert info["features"]["action"]["shape"] == [4]
    assert info["features"]["observation.state"]["shape"] == [39]
    # tasks: the index holds the texts, as LeRobot's pandas reader expects
    tasks = pd.read_parquet(exported / "meta" / "tasks.parquet")
    assert list(tasks.index) == [INSTRUCTIONS[t][0] for t in TASKS]
    assert list(tasks["task_index"]) == [0, 1]
    episodes = pd.read_parquet(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert list(episodes["length"]) == lengths
    assert list(episodes["dataset_from_index"]) == [0, lengths[0]]
    assert list(episodes["dataset_to_index"]) == [lengths[0], sum(lengths)]
    for e, row in episodes.iterrows():
        table = pq.read_table(exported / info["data_path"].format(chunk_index=0, file_index=e))
        assert table.num_rows == row["length"]
        index = table.column("index").to_numpy()
        assert np.array_equal(index, np.arange(row["dataset_from_index"], row["dataset_to_index"]))
        stamps = table.column("timestamp").to_numpy()
        np.testing.assert_allclose(stamps, np.arange(row["length"]) / info["fps"], rtol=1e-6)
        video = exported / info["video_path"].format(
            video_key="observation.images.wrist", chunk_index=0, file_index=e
        )
        assert len(lerobot._read_video(video)) == row["length"]
    stats = read_json(exported / "meta" / "stats.json")
    actions = np.concatenate(
        [load_file(str(collection / e["file"]))["action"] for e in manifest["episodes"]]
    )
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-6, atol=1e-9)
    assert np.array(stats["observation.images.main"]["mean"]).shape == (3, 1, 1)


def test_a_round_trip_is_exact_but_for_the_video_coding(collection, exported, tmp_path):
    back = lerobot.import_lerobot(exported, tmp_path / "back")
    before = read_json(collection / "manifest.json")
    assert back["tasks"] == before["tasks"] and back["rig"] == before["rig"]
    assert "instructions" not in back  # Meta-World tasks again, evaluable in the simulator
    keys = ("task", "task_index", "layout_seed", "length", "success", "first_success")
    for a, b in zip(before["episodes"], back["episodes"], strict=True):
        assert {k: a[k] for k in keys} == {k: b[k] for k in keys}
        x, y = load_file(str(collection / a["file"])), load_file(str(tmp_path / "back" / b["file"]))
        for k in ("state", "action", "success", "frame_index"):
            assert np.array_equal(x[k], y[k]), k
        for v in ("main", "wrist"):
            diff = np.abs(x[f"rgb_{v}"].astype(int) - y[f"rgb_{v}"].astype(int))
            assert diff.max() <= 3, v  # lossless H.264: only the RGB <-> YUV rounding
    # the data set class reads both the same (the statistics are shared to compare items)
    ds_a = ChunkDataset(collection, horizon=4, views=("main", "wrist"))
    ds_b = ChunkDataset(tmp_path / "back", horizon=4, views=("main", "wrist"), stats=ds_a.stats)
    assert len(ds_a) == len(ds_b)
    for i in (0, len(ds_a) // 2, len(ds_a) - 1):
        a, b = ds_a[i], ds_b[i]
        for k in ("proprio", "actions", "action_is_pad"):
            assert torch.equal(a[k], b[k]), k
        assert (a["instruction"], a["task_index"]) == (b["instruction"], b["task_index"])


def test_the_default_video_coding_is_lossy_but_close(collection, tmp_path):
    out = lerobot.export_lerobot(collection, tmp_path / "ds")  # crf 18, yuv420p
    assert (
        lerobot.read_info(out)["features"]["observation.images.main"]["info"]["video.pix_fmt"]
        == "yuv420p"
    )
    back = lerobot.import_lerobot(out, tmp_path / "back")
    first = read_json(collection / "manifest.json")["episodes"][0]["file"]
    x = load_file(str(collection / first))["rgb_main"].astype(float)
    y = load_file(str(tmp_path / "back" / back["episodes"][0]["file"]))["rgb_main"].astype(float)
    assert 0 < np.abs(x - y).mean() < 10  # a few grey levels at 32 px, not bit for bit


def _foreign(root, *, episodes=((12, 0), (9, 1)), size=32, state=9, action=7):
    """A v3 folder as another project writes it: other camera names, a 9-d state, 7-d
    actions, free-text tasks, several episodes per data file."""
    rng = np.random.default_rng(0)
    texts = ["stack the red block on the blue one", "open the box"]
    rows, tables, frames = [], [], {"observation.images.front": [], "observation.images.hand": []}
    start = 0
    for e, (n, task) in enumerate(episodes):
        tables.append(
            pa.table(
                {
                    "observation.state": pa.array(rng.normal(size=(n, state)).tolist()),
                    "action": pa.array(rng.uniform(-1, 1, size=(n, action)).tolist()),
                    "timestamp": pa.array(np.arange(n, dtype=np.float32) / 10),
                    "frame_index": pa.array(np.arange(n)[::-1].copy()),  # stored out of order
                    "episode_index": pa.array(np.full(n, e)),
                    "index": pa.array(np.arange(start, start + n)[::-1].copy()),
                    "task_index": pa.array(np.full(n, task)),
                }
            )
        )
        row = {"episode_index": e, "tasks": [texts[task]], "length": n}
        row |= {"data/chunk_index": 0, "data/file_index": 0}
        row |= {"dataset_from_index": start, "dataset_to_index": start + n}
        for key in frames:
            video = rng.integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)
            video = np.repeat(np.repeat(video[:, ::8, ::8], 8, 1), 8, 2)  # flat 8 px blocks
            frames[key].append(video)
            row |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0}
            before = sum(len(f) for f in frames[key][:-1])
            row |= {f"videos/{key}/from_timestamp": before / 10}
            row |= {f"videos/{key}/to_timestamp": (before + n) / 10}
        rows.append(row)
        start += n
    data = root / "data" / "chunk-000" / "file-000.parquet"
    data.parent.mkdir(parents=True)
    pq.write_table(pa.concat_tables(tables), data)
    for key, fs in frames.items():
        path = root / "videos" / key / "chunk-000" / "file-000.mp4"
        lerobot._write_video(path, np.concatenate(fs), 10, 0, "yuv444p")
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pd.DataFrame(rows).to_parquet(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pd.DataFrame({"task_index": [0, 1]}, index=texts).to_parquet(root / "meta" / "tasks.parquet")
    video = {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"]}
    info = {
        "codebase_version": "v3.0",
        "fps": 10,
        "data_path": lerobot.DATA_PATH,
        "video_path": lerobot.VIDEO_PATH,
        "features": {
            "observation.images.front": video,
            "observation.images.hand": video,
            "observation.state": {"dtype": "float32", "shape": [state]},
            "action": {"dtype": "float32", "shape": [action]},
        },
    }
    write_json(root / "meta" / "info.json", info)
    return root, texts, np.concatenate(frames["observation.images.front"])


def test_a_foreign_data_set_with_other_widths_trains_the_policy(tmp_path):
    from examples.pipeline.prepare import prepare
    from examples.pipeline.stages import train_stage
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    src, texts, front = _foreign(tmp_path / "ds")
    cams = {"main": "observation.images.front", "wrist": "observation.images.hand"}
    manifest = lerobot.import_lerobot(src, tmp_path / "data", cameras=cams)
    assert manifest["tasks"] == texts and manifest["proprio_dim"] == 9
    assert [e["task_index"] for e in manifest["episodes"]] == [0, 1]
    assert all(e["success"] for e in manifest["episodes"])  # no success column: demonstrations
    first = load_file(str(tmp_path / "data" / manifest["episodes"][0]["file"]))
    table = pq.read_table(src / "data" / "chunk-000" / "file-000.parquet")
    state = np.array(table.column("observation.state").to_pylist(), dtype=np.float32)[:12]
    assert np.array_equal(first["state"], state[::-1])  # put back in frame order
    images = first["rgb_main"].transpose(0, 2, 3, 1).astype(int)
    assert np.abs(images - front[:12].astype(int)).max() <= 3
    # the second episode starts 1.2 s into the shared video file: only its frames are read
    second = load_file(str(tmp_path / "data" / manifest["episodes"][1]["file"]))["rgb_main"]
    assert np.abs(second.transpose(0, 2, 3, 1).astype(int) - front[12:].astype(int)).max() <= 3
    ds = ChunkDataset(tmp_path / "data", horizon=4, views=("main", "wrist"))
    item = ds[0]
    assert item["actions"].shape == (4, 7) and item["proprio"].shape == (9,)
    assert item["instruction"] == texts[0]
    tokenizer = InstructionTokenizer.for_collection(manifest)
    ids, _ = tokenizer.encode(texts[0])
    assert (ids != InstructionTokenizer.UNK).all()  # every word of the tasks is in the vocab
    tiny = {k: v for k, v in TINY_POLICY.items() if k not in ("vocab_size", "tasks", "horizon")}
    run = prepare(
        tmp_path / "data",
        tmp_path / "run",
        overrides={**tiny, "geometry": "none"},
        horizon=4,
        log=lambda m: None,
    )
    policy = MultiViewVLAPolicy.from_pretrained(run / "init_policy")
    assert (policy.cfg.action_dim, policy.cfg.proprio_dim) == (7, 9)
    ckpt = train_stage(run, TrainConfig(steps=2, batch_size=2), log=lambda m: None)
    assert ckpt.name == "step-0000002"
    with pytest.raises(ValueError, match="pre-training the frozen priors needs"):
        prepare(
            tmp_path / "data", tmp_path / "run_g3t", overrides=tiny, horizon=4, log=lambda m: None
        )


def test_bad_folders_and_arguments_are_named(collection, exported, tmp_path):
    from examples.envs.metaworld.collect import collect

    sparse = tmp_path / "sparse"
    collect(
        ("drawer-close",),
        1,
        sparse,
        rig=MetaWorldCameras(image_size=32),
        frame_stride=2,
        max_steps=10,
        progress=False,
    )
    with pytest.raises(ValueError, match="frame_stride=2"):
        lerobot.export_lerobot(sparse, tmp_path / "x")
    with pytest.raises(ValueError, match="exists"):
        lerobot.export_lerobot(collection, exported)
    with pytest.raises(ValueError, match="views must be"):
        lerobot.export_lerobot(collection, tmp_path / "y", views=("main", "top"))
    old = tmp_path / "old"
    write_json(old / "meta" / "info.json", {"codebase_version": "v2.1"})
    with pytest.raises(ValueError, match=r"v2\.1"):
        lerobot.read_info(old)
    with pytest.raises(FileNotFoundError, match=r"info\.json"):
        lerobot.read_info(tmp_path / "nothing")
    with pytest.raises(ValueError, match=r"observation\.images\.top"):
        lerobot.import_lerobot(
            exported,
            tmp_path / "z",
            cameras={"main": "observation.images.top", "wrist": "observation.images.wrist"},
        )
    with pytest.raises(ValueError, match="'wrist'"):
        lerobot.import_lerobot(
            exported, tmp_path / "z", cameras={"main": "observation.images.main"}
        )
    with pytest.raises(ValueError, match="proprio_dim must be in"):
        lerobot.import_lerobot(exported, tmp_path / "z", proprio_dim=40)
    assert not (tmp_path / "z").exists()  # nothing half-written


def test_the_pipeline_trains_from_an_exported_folder_and_evaluates_it(
    collection, exported, tmp_path
):
    """Meta-World demonstrations -> LeRobot v3 -> the example policy, trained with the frozen
    priors of a prepared run, evaluated in closed loop."""
    from examples.pipeline import main
    from examples.pipeline.prepare import FROZEN
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    tiny = ["--image-size", "32", "--workers", "1", "--nproc", "1", "--device", "cpu"]
    tiny += ["--pretrain-steps", "2", "2", "2", "--steps", "2"]
    tiny += ["--synthesizer-seconds", "0.5", "--batch-size", "2", "--ema", "0.0"]
    from examples.pipeline.prepare import prepare

    donor = prepare(collection, tmp_path / "donor", log=lambda m: None, pretrain_steps=(2, 2, 2))
    run = tmp_path / "run"
    report = main(
        [
            "all",
            "--lerobot",
            str(exported),
            "--data",
            str(tmp_path / "imported"),
            "--run",
            str(run),
            "--frozen-from",
            str(donor),
            "--eval-episodes",
            "1",
            *tiny,
        ]
    )
    assert set(report["per_task"]) == set(TASKS) and report["train_steps"] == 2
    trained = MultiViewVLAPolicy.from_pretrained(run / "policy")
    source = MultiViewVLAPolicy.from_pretrained(donor / "init_policy")
    for name in FROZEN:
        for k, v in getattr(trained, name).state_dict().items():
            assert torch.equal(v, getattr(source, name).state_dict()[k]), (name, k)
    assert json.loads((run / "prepared.json").read_text())["pretraining"]["frozen_from"] == str(
        donor
    )


def test_the_command_line_exports_and_imports(collection, tmp_path):
    out = lerobot.main(["--src", str(collection), "--out", str(tmp_path / "ds"), "--crf", "0"])
    assert lerobot.read_info(out)["features"]["observation.images.main"]["info"]["video.codec"] == (
        "h264"
    )
    cams = [
        "--camera",
        "main=observation.images.main",
        "--camera",
        "wrist=observation.images.wrist",
    ]
    lerobot.main(["import", "--src", str(out), "--out", str(tmp_path / "back"), *cams])
    assert read_json(tmp_path / "back" / "manifest.json")["tasks"] == list(TASKS)
    with pytest.raises(ValueError, match="VIEW=FEATURE"):
        lerobot.parse_cameras(["main:observation.images.main"])


def test_a_run_prepared_from_released_priors_holds_them(collection, tmp_path):
    """prepare(frozen_from=RELEASE): the released float16 weights, no pre-training, recorded."""
    from examples.pipeline.prepare import FROZEN, prepare
    from examples.policies.multiview.modeling import MultiViewVLAPolicy
    from examples.train.priors import release_priors

    donor = prepare(collection, tmp_path / "donor", log=lambda m: None, pretrain_steps=(2, 2, 2))
    source = MultiViewVLAPolicy.from_pretrained(donor / "init_policy")
    card = {"name": "t", "corpus": "c", "steps": {}, "heldout": {}, "command": "x"}
    release = release_priors(source, tmp_path / "release", card=card)
    logs: list[str] = []
    run = prepare(collection, tmp_path / "run", frozen_from=release, log=logs.append)
    assert not any("steps" in line and "depth encoder" in line for line in logs)  # not trained
    policy = MultiViewVLAPolicy.from_pretrained(run / "init_policy")
    for name in FROZEN:
        for k, v in getattr(source, name).state_dict().items():
            want = v.half().to(v.dtype) if v.is_floating_point() else v
            assert torch.equal(getattr(policy, name).state_dict()[k], want), (name, k)
    pretraining = json.loads((run / "prepared.json").read_text())["pretraining"]
    assert (
        pretraining["frozen_from"] == str(release) and len(pretraining["release"]["sha256"]) == 64
    )


def test_stats_carry_quantiles_and_every_numeric_feature(collection, exported):
    """LeRobot's quantile normalisation reads q01..q99; its dataset tools read the episodes'
    stats/* columns; both are the data's exactly."""
    manifest = read_json(collection / "manifest.json")
    arrays = [load_file(str(collection / e["file"])) for e in manifest["episodes"]]
    actions = np.concatenate([a["action"] for a in arrays])
    stats = read_json(exported / "meta" / "stats.json")
    numeric = ("observation.state", "action", "next.success", "timestamp", "frame_index")
    numeric += ("episode_index", "index", "task_index")
    for key in numeric:
        assert set(stats[key]) == {"mean", "std", "min", "max", "q01", "q10", "q50", "q90", "q99",
                                   "count"}, key  # fmt: skip
    np.testing.assert_allclose(stats["action"]["q01"], np.quantile(actions, 0.01, axis=0))
    np.testing.assert_allclose(stats["action"]["q99"], np.quantile(actions, 0.99, axis=0))
    assert stats["index"]["max"] == [len(actions) - 1] and stats["task_index"]["q50"] == [0.0]
    assert np.array(stats["observation.images.main"]["q50"]).shape == (3, 1, 1)
    episodes = pd.read_parquet(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    for e, row in episodes.iterrows():
        np.testing.assert_allclose(
            np.asarray(row["stats/action/mean"]), arrays[e]["action"].mean(0), rtol=1e-6
        )
        assert list(row["stats/episode_index/min"]) == [e]
        assert np.asarray(row["stats/observation.images.wrist/q99"].tolist()).size == 3


def _image_folder(root, *, height=24, width=32, n=6):
    """A v3 folder with image features (PNG bytes in the data file, LeRobot's
    use_videos=False) from a camera that is not square."""
    import io

    from PIL import Image

    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, size=(n, height, width, 3), dtype=np.uint8)

    def png(f):
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="PNG")
        return {"bytes": buf.getvalue(), "path": None}

    table = pa.table(
        {
            "observation.images.top": pa.array([png(f) for f in frames]),
            "observation.images.hand": pa.array([png(f[::-1]) for f in frames]),
            "observation.state": pa.array(rng.normal(size=(n, 3)).tolist()),
            "action": pa.array(rng.uniform(-1, 1, size=(n, 2)).tolist()),
            "frame_index": pa.array(np.arange(n)),
            "episode_index": pa.array(np.zeros(n, dtype=np.int64)),
            "task_index": pa.array(np.zeros(n, dtype=np.int64)),
        }
    )
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet")
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    row = {"episode_index": 0, "tasks": ["lift it"], "length": n}
    row |= {"data/chunk_index": 0, "data/file_index": 0}
    pd.DataFrame([row]).to_parquet(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pd.DataFrame({"task_index": [0]}, index=["lift it"]).to_parquet(root / "meta" / "tasks.parquet")
    image = {"dtype": "image", "shape": [height, width, 3]}
    info = {
        "codebase_version": "v3.0",
        "fps": 10,
        "data_path": lerobot.DATA_PATH,
        "video_path": lerobot.VIDEO_PATH,
        "features": {
            "observation.images.top": image,
            "observation.images.hand": image,
            "observation.state": {"dtype": "float32", "shape": [3]},
            "action": {"dtype": "float32", "shape": [2]},
        },
    }
    write_json(root / "meta" / "info.json", info)
    return root, frames


def test_image_features_and_non_square_cameras_are_read_letterboxed(tmp_path):
    src, frames = _image_folder(tmp_path / "ds")
    cams = {"main": "observation.images.top", "wrist": "observation.images.hand"}
    manifest = lerobot.import_lerobot(src, tmp_path / "data", cameras=cams)
    assert manifest["rig"] == {"image_size": 32}
    assert manifest["source"]["letterboxed"] == {k: [24, 32] for k in cams.values()}
    main = load_file(str(tmp_path / "data" / manifest["episodes"][0]["file"]))["rgb_main"]
    assert main.shape == (6, 3, 32, 32)
    # PNG is lossless: the picture sits exactly in the middle rows, black bars above and below
    assert np.array_equal(main[:, :, 4:28].transpose(0, 2, 3, 1), frames)
    assert not main[:, :, :4].any() and not main[:, :, 28:].any()
    small = lerobot.import_lerobot(src, tmp_path / "small", cameras=cams, image_size=16)
    assert small["rig"] == {"image_size": 16}


def test_damaged_folders_give_one_line_errors(exported, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(exported, broken)
    (broken / "meta" / "info.json").write_text('{"codebase_version": "v3.0", ')
    with pytest.raises(ValueError, match=r"info\.json is not valid JSON"):
        lerobot.read_info(broken)
    shutil.rmtree(broken)
    shutil.copytree(exported, broken)
    video = next((broken / "videos" / "observation.images.wrist").rglob("*.mp4"))
    video.unlink()
    with pytest.raises(FileNotFoundError, match=r"file-000\.mp4: the video file is missing"):
        lerobot.import_lerobot(broken, tmp_path / "z")
    assert not (tmp_path / "z").exists()


def test_a_policy_trained_on_renamed_cameras_reads_them_again(tmp_path):
    """The camera mapping of the import travels with the policy: LeRobot batches keyed by the
    data set's own features work in forward and select_action; missing ones are named."""
    from examples.pipeline.prepare import prepare
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    src, _, _ = _foreign(tmp_path / "ds")
    cams = {"main": "observation.images.front", "wrist": "observation.images.hand"}
    lerobot.import_lerobot(src, tmp_path / "data", cameras=cams)
    tiny = {k: v for k, v in TINY_POLICY.items() if k not in ("vocab_size", "tasks", "horizon")}
    run = prepare(
        tmp_path / "data",
        tmp_path / "run",
        overrides={**tiny, "geometry": "none"},
        horizon=4,
        log=lambda m: None,
    )
    policy = MultiViewVLAPolicy.from_pretrained(run / "init_policy").eval()
    assert policy.cfg.cameras == cams
    g = torch.Generator().manual_seed(0)
    image = lambda: torch.randint(0, 256, (2, 3, 40, 32), generator=g, dtype=torch.uint8)
    batch = {
        "observation.images.front": image(),
        "observation.images.hand": image(),
        "observation.state": torch.randn(2, 9),
        "task": ["open the box", "open the box"],
    }
    assert policy.select_action(batch).shape == (2, 7)  # non-square: letterboxed
    loss, _ = policy({**batch, "action": torch.rand(2, 4, 7)})
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match=r"no 'observation\.images\.hand', the camera of the view"):
        policy.reset()
        policy.select_action({k: v for k, v in batch.items() if k != "observation.images.hand"})
    with pytest.raises(ValueError, match="delta_timestamps"):
        policy({**batch, "action": torch.rand(2, 7)})
