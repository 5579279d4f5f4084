"""Optional logging outputs: TensorBoard scalars of a training run, mp4 evaluation videos."""

import csv
import subprocess
import sys
from pathlib import Path

import pytest

from examples.run_inputs import load_run_inputs
from examples.train import TrainConfig, Trainer, latest_checkpoint, main, tensorboard_writer_class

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
        "import sys, aml, examples.train, examples.evaluate; "
        "bad = [m for m in ('tensorboard', 'imageio', 'imageio_ffmpeg') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
