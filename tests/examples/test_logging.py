"""Optional logging outputs: TensorBoard scalars of a training run, mp4 evaluation videos."""

import csv
import subprocess
import sys
from pathlib import Path

import pytest

from examples.train.run_inputs import load_run_inputs
from examples.train.trainer import (
    TrainConfig,
    Trainer,
    latest_checkpoint,
    main,
    tensorboard_writer_class,
)

from ._tiny import tiny_run

ROOT = Path(__file__).resolve().parents[2]


def _csv_rows(run: Path) -> list[dict[str, float]]:
    with open(run / "metrics.csv") as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _event_scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar series under RUN/tensorboard, read back by TensorBoard's own reader."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    assert list((run / "tensorboard").glob("events.out.tfevents.*")), "no event file written"
    # the whole folder, as TensorBoard shows it: a resumed run's file purges the killed run's
    # events past its checkpoint
    acc = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _assert_events_match_csv(run: Path) -> None:
    rows = _csv_rows(run)
    events = _event_scalars(run)
    assert set(events) == set(rows[0]) - {"step"}
    for tag, got in events.items():
        want = [(int(r["step"]), r[tag]) for r in rows]
        assert [s for s, _ in got] == [s for s, _ in want], tag
        # TensorBoard stores float32
        assert [v for _, v in got] == pytest.approx([v for _, v in want], rel=1e-6, abs=1e-7)


def test_tensorboard_flag_writes_the_csv_scalars(tmp_path):
    pytest.importorskip("tensorboard")
    run = tiny_run(tmp_path / "run")
    args = ["--run-dir", str(run), "--steps", "4", "--batch-size", "4", "--log-every", "2"]
    main([*args, "--checkpoint-every", "4", "--device", "cpu", "--tensorboard"])
    assert [int(r["step"]) for r in _csv_rows(run)] == [2, 4]
    _assert_events_match_csv(run)


def test_without_the_flag_no_tensorboard_folder(tmp_path):
    run = tiny_run(tmp_path / "run")
    policy, data = load_run_inputs(run)
    cfg = TrainConfig(steps=2, batch_size=4, warmup_steps=1, checkpoint_every=2, log_every=1)
    Trainer(policy, data, cfg, run).fit(progress=False)
    assert (run / "metrics.csv").exists() and not (run / "tensorboard").exists()


class _Crash(RuntimeError):
    pass


def test_a_resumed_run_replaces_the_events_logged_after_its_checkpoint(tmp_path):
    pytest.importorskip("tensorboard")
    run = tiny_run(tmp_path / "run")

    def trainer():
        policy, data = load_run_inputs(run)
        cfg = TrainConfig(steps=6, batch_size=4, warmup_steps=2, checkpoint_every=3, log_every=2)
        return Trainer(policy, data, cfg, run, tensorboard=True)

    t = trainer()
    inner = t.train_step

    def crash_at_5():
        if t.step == 5:
            raise _Crash
        return inner()

    t.train_step = crash_at_5
    with pytest.raises(_Crash):  # rows 2 and 4 logged, the checkpoint at step 3
        t.fit(progress=False)
    t._close_tensorboard()
    again = trainer()
    again.load(latest_checkpoint(run))
    again.fit(progress=False)
    assert [int(r["step"]) for r in _csv_rows(run)] == [2, 4, 6]
    _assert_events_match_csv(run)  # step 4 once: the killed run's event was purged


def test_missing_tensorboard_is_named(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # import tensorboard -> ImportError
    with pytest.raises(ImportError, match="--tensorboard needs the tensorboard package"):
        tensorboard_writer_class()
    with pytest.raises(ImportError, match="pip install tensorboard"):
        main(["--run-dir", str(tmp_path / "absent"), "--device", "cpu", "--tensorboard"])


def test_importing_the_scripts_loads_no_tensorboard_or_imageio():
    code = (
        "import sys, aml, examples.train.trainer, examples.eval.metaworld; "
        "bad = [m for m in ('tensorboard', 'imageio', 'imageio_ffmpeg') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def _known_frames(n: int = 10, h: int = 48, w: int = 64) -> list:
    """Flat frames whose colour changes from frame to frame, easy on a lossy codec."""
    import numpy as np

    return [
        np.broadcast_to(np.array([20 * k, 255 - 20 * k, 128], dtype=np.uint8), (h, w, 3)).copy()
        for k in range(n)
    ]


def _read_video(path: Path):
    import imageio.v2 as imageio
    import numpy as np

    reader = imageio.get_reader(path, format="FFMPEG")
    try:
        # len(reader) is inf for ffmpeg streams, so list(reader) would not do
        return np.stack([f for f in reader]), reader.get_meta_data()["fps"]
    finally:
        reader.close()


def test_mp4_round_trip_keeps_frames_shape_and_colours(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    import numpy as np

    from examples.eval.metaworld import FRAME_SECONDS, write_mp4

    frames = _known_frames()
    path = write_mp4(tmp_path / "videos" / "task.mp4", frames)
    assert path == tmp_path / "videos" / "task.mp4" and list(path.parent.iterdir()) == [path]
    got, fps = _read_video(path)
    assert got.shape == (10, 48, 64, 3) and got.dtype == np.uint8
    assert fps == pytest.approx(1 / FRAME_SECONDS)
    err = np.abs(got.astype(int) - np.stack(frames).astype(int))
    assert err.mean() < 4 and err.max() < 24  # lossy, but each frame keeps its colour
    # frame k is told apart from its neighbours (order kept)
    means = got.reshape(10, -1, 3).mean(1)
    assert np.all(np.diff(means[:, 0]) > 10) and np.all(np.diff(means[:, 1]) < -10)


def test_mp4_of_odd_sized_frames_pads_one_edge_row_and_column(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    from examples.eval.metaworld import write_mp4

    got, _ = _read_video(write_mp4(tmp_path / "odd.mp4", _known_frames(3, 45, 63)))
    assert got.shape == (3, 46, 64, 3)


def test_mp4_and_gif_hold_the_same_frames(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    import imageio.v2 as imageio
    import numpy as np

    from examples.eval.metaworld import _clip_frames, _write_gif, write_mp4

    frames = _known_frames(9)
    _write_gif(tmp_path / "t.gif", frames, success=True)
    write_mp4(tmp_path / "t.mp4", _clip_frames(frames, success=True))
    gif = np.stack(imageio.mimread(tmp_path / "t.gif"))[..., :3]
    mp4, _ = _read_video(tmp_path / "t.mp4")
    assert len(mp4) == 5 + 3  # every second frame, then the success border three times
    # the GIF writer merges the three identical last frames into one longer frame
    assert len(gif) == 6
    # lossy: the 3-pixel border loses most to 4:2:0 chroma subsampling
    assert np.abs(gif.astype(int) - mp4[:6].astype(int)).mean() < 12
    assert np.abs(mp4[5:].astype(int) - gif[-1].astype(int)).mean() < 12
    assert mp4[-1, 24, 0].tolist() == pytest.approx([0, 200, 0], abs=30)  # the green border


def test_bad_frames_and_a_missing_plugin_are_named(tmp_path, monkeypatch):
    import numpy as np

    from examples.eval.metaworld import main, write_mp4

    with pytest.raises(ValueError, match="at least one"):
        write_mp4(tmp_path / "x.mp4", [])
    bad = [np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4, 3), np.float32)]
    with pytest.raises(ValueError, match=r"frame 1 is \(4, 4, 3\) float32"):
        write_mp4(tmp_path / "x.mp4", bad)
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    with pytest.raises(ImportError, match="pip install imageio-ffmpeg"):
        write_mp4(tmp_path / "x.mp4", _known_frames(2))
    with pytest.raises(ImportError, match="imageio-ffmpeg"):
        main(["--policy", str(tmp_path / "absent"), "--mp4", "--device", "cpu"])


def test_evaluate_writes_an_mp4_beside_each_gif(tmp_path):
    import importlib.util

    if importlib.util.find_spec("metaworld") is None:  # importing it here would pick MuJoCo's GL
        pytest.skip("needs metaworld (the sim extra)")
    pytest.importorskip("imageio_ffmpeg")
    import imageio.v2 as imageio

    from examples.datasets.chunks import Normalizer
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.envs.metaworld.env import MetaWorldCameras
    from examples.eval.metaworld import evaluate

    from ._tiny import tiny_policy

    tokenizer = InstructionTokenizer()
    policy = tiny_policy(vocab_size=tokenizer.vocab_size).eval()
    stats = {k: {"q01": [-1.0] * 4, "q99": [1.0] * 4} for k in ("action", "proprio")}
    task = policy.cfg.tasks[0]
    evaluate(
        policy,
        (task,),
        episodes=1,
        rig=MetaWorldCameras(image_size=32),
        normalizer=Normalizer(stats, clip=False),
        tokenizer=tokenizer,
        max_steps=6,
        out=tmp_path,
        videos=True,
        log=lambda msg: None,
    )
    gif = imageio.mimread(tmp_path / "gifs" / f"{task}.gif")
    mp4, _ = _read_video(tmp_path / "videos" / f"{task}.mp4")
    assert len(mp4) == 3  # every second of 6 frames (no success in 6 steps)
    assert len(gif) <= len(mp4) and mp4.shape[1:3] == gif[0].shape[:2]
