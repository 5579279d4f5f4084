"""Training: exact resume after a kill, checkpoints, schedule, and a 2-process DDP run."""

import csv
import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from examples.train.checkpoint import CHECKPOINT_FILES, verify_checkpoint
from examples.train.run_inputs import load_run_inputs
from examples.train.schedule import cosine_with_warmup
from examples.train.trainer import TrainConfig, Trainer, latest_checkpoint

from ._tiny import tiny_run

ROOT = Path(__file__).resolve().parents[2]


def _trainer(run, **kw):
    policy, data = load_run_inputs(run)
    cfg = TrainConfig(steps=6, batch_size=4, warmup_steps=2, checkpoint_every=3, log_every=2, **kw)
    return Trainer(policy, data, cfg, run)


@pytest.mark.parametrize("ema", [0.0, 0.9])
def test_resume_continues_exactly(tmp_path, ema):
    run_a = tiny_run(tmp_path / "a")
    a = _trainer(run_a, ema_decay=ema)
    a.fit(progress=False)

    run_b = tiny_run(tmp_path / "b")
    b = _trainer(run_b, ema_decay=ema)
    b.fit(stop_after=3, progress=False)  # "killed" after step 3 (a checkpoint was written)
    assert latest_checkpoint(run_b).name == "step-0000003"
    c = _trainer(run_b, ema_decay=ema)  # a fresh process
    c.load(latest_checkpoint(run_b))
    assert c.step == 3
    c.fit(progress=False)

    sa, sc = a.policy.state_dict(), c.policy.state_dict()
    assert sa.keys() == sc.keys()
    for k in sa:
        assert torch.equal(sa[k], sc[k]), k
    for k in a.ema:
        assert torch.equal(a.ema[k], c.ema[k]), k
    assert [r["loss"] for r in a.history] == [r["loss"] for r in c.history]
    assert (run_b / "metrics.csv").exists() and (run_b / "loss.png").exists()
    # only the newest checkpoints are kept
    assert len(list((run_b / "checkpoints").glob("step-*"))) <= 2


def test_training_reduces_the_loss(tmp_path):
    run = tiny_run(tmp_path)
    policy, data = load_run_inputs(run)
    cfg = TrainConfig(
        steps=200,
        batch_size=8,
        lr=2e-3,
        semantic_lr=2e-3,
        warmup_steps=5,
        checkpoint_every=1000,
        log_every=20,
        image_shift=0,
    )
    t = Trainer(policy, data, cfg, run)
    t.fit(progress=False)
    first, last = t.history[0]["action_mse"], t.history[-1]["action_mse"]
    assert last < 0.6 * first, [r["action_mse"] for r in t.history]


def test_cosine_schedule_shape():
    m = [cosine_with_warmup(s, warmup=10, total=110) for s in range(110)]
    assert m[0] == pytest.approx(0.1) and m[9] == pytest.approx(1.0)
    assert m[10] == pytest.approx(1.0) and m[60] == pytest.approx(0.5, abs=1e-6)
    assert all(x >= y for x, y in itertools.pairwise(m[10:]))


def test_bad_train_config():
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="image_brightness must lie in"):
        TrainConfig(image_brightness=1.0)
    with pytest.raises(ValueError, match="exclude each other"):
        TrainConfig(image_brightness=0.2, prior_brightness=True)


def test_the_brightness_flag_reaches_the_saved_training_config(tmp_path):
    from examples.train import trainer as train
    from examples.train.trainer import STATE_JSON

    run = tiny_run(tmp_path)
    train.main(
        ["--run-dir", str(run), "--steps", "2", "--image-brightness", "0.3", "--device", "cpu"]
    )
    saved = json.loads((latest_checkpoint(run) / STATE_JSON).read_text())["config"]
    assert saved["image_brightness"] == 0.3 and saved["image_shift"] == 4
    assert saved["prior_brightness"] is False


def test_prior_brightness_trains_on_a_set_with_levels_and_refuses_one_without(tmp_path):
    from dataclasses import replace

    from examples.train import trainer as train
    from examples.train.run_inputs import load_training_set, save_training_set
    from examples.train.trainer import STATE_JSON

    run = tiny_run(tmp_path / "plain")
    args = ["--steps", "2", "--prior-brightness", "--device", "cpu"]
    with pytest.raises(ValueError, match="caches no brightness levels"):
        train.main(["--run-dir", str(run), *args])
    data = load_training_set(run / "training_set.safetensors")
    lit = {k: torch.stack([getattr(data, k)] * 2) for k in ("vggt_tokens", "view_latents")}
    save_training_set(
        run / "training_set.safetensors",
        replace(data, brightness_levels=(0.5, 1.5), lit_features=lit),
    )
    train.main(["--run-dir", str(run), *args])
    state = json.loads((latest_checkpoint(run) / STATE_JSON).read_text())
    assert state["config"]["prior_brightness"] is True and state["step"] == 2


def test_two_process_ddp_run(tmp_path):
    run = tiny_run(tmp_path)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--standalone",
        "-m",
        "examples.train",
        "--run-dir",
        str(run),
        "--steps",
        "4",
        "--batch-size",
        "4",
        "--checkpoint-every",
        "2",
        "--device",
        "cpu",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 4 and summary["device"] == "cpu"
    assert latest_checkpoint(run).name == "step-0000004"


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("name", CHECKPOINT_FILES)
def test_a_corrupted_checkpoint_is_refused_and_skipped(tmp_path, name):
    run = tiny_run(tmp_path)
    a = _trainer(run, ema_decay=0.9)
    a.fit(progress=False)  # checkpoints at steps 3 and 6
    newest = run / "checkpoints" / "step-0000006"
    verify_checkpoint(newest)
    _flip_byte(newest / name)
    with pytest.raises(ValueError, match=name.split("/")[-1]):
        verify_checkpoint(newest)
    with pytest.raises(ValueError, match=name.split("/")[-1]):
        _trainer(run, ema_decay=0.9).load(newest)
    logs: list[str] = []
    assert latest_checkpoint(run, log=logs.append).name == "step-0000003"
    assert len(logs) == 1 and "step-0000006" in logs[0] and name.split("/")[-1] in logs[0]

    # resuming from the fallback reproduces the uninterrupted run, and replaces the bad one
    b = _trainer(run, ema_decay=0.9)
    b.load(latest_checkpoint(run, log=logs.append))
    b.fit(progress=False)
    for k, v in a.policy.state_dict().items():
        assert torch.equal(v, b.policy.state_dict()[k]), k
    verify_checkpoint(newest)


def test_without_an_intact_checkpoint_there_is_none(tmp_path):
    run = tiny_run(tmp_path)
    _trainer(run).fit(stop_after=3, progress=False)
    _flip_byte(run / "checkpoints" / "step-0000003" / "train_state.safetensors")
    logs: list[str] = []
    assert latest_checkpoint(run, log=logs.append) is None
    assert logs and "train_state.safetensors" in logs[0]


def test_loading_run_inputs_leaves_the_global_rng_alone(tmp_path):
    run = tiny_run(tmp_path)
    torch.manual_seed(1234)
    before = torch.random.get_rng_state()
    p1, _ = load_run_inputs(run)
    assert torch.equal(torch.random.get_rng_state(), before)
    torch.manual_seed(99)  # the loaded weights do not depend on the global seed either
    p2, _ = load_run_inputs(run)
    for k, v in p1.state_dict().items():
        assert torch.equal(v, p2.state_dict()[k]), k


class _Crash(RuntimeError):
    pass


def _crash_after(trainer: Trainer, step: int) -> None:
    inner = trainer.train_step

    def train_step():
        if trainer.step == step:
            raise _Crash
        return inner()

    trainer.train_step = train_step


def _csv_steps(run: Path) -> list[int]:
    with open(run / "metrics.csv") as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


def test_metrics_are_written_as_they_are_logged(tmp_path):
    run = tiny_run(tmp_path)
    t = _trainer(run)
    _crash_after(t, 5)  # dies before step 6: rows 2 and 4 logged, a checkpoint at step 3
    with pytest.raises(_Crash):
        t.fit(progress=False)
    assert _csv_steps(run) == [2, 4]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows == t.history
    assert (run / "loss.png").exists()  # refreshed at the checkpoint

    # the resumed run drops the rows logged after its checkpoint, then appends exactly
    reference = _trainer(tiny_run(tmp_path / "ref"))
    reference.fit(progress=False)
    again = _trainer(run)
    again.load(latest_checkpoint(run))
    assert _csv_steps(run) == [2]
    again.fit(progress=False)
    assert (run / "metrics.csv").read_text() == (tmp_path / "ref" / "metrics.csv").read_text()
    assert (run / "metrics.jsonl").read_text() == (tmp_path / "ref" / "metrics.jsonl").read_text()
    assert again.history == reference.history


def test_resume_refuses_a_checkpoint_of_other_ema_settings(tmp_path):
    run = tiny_run(tmp_path)
    _trainer(run, ema_decay=0.9).fit(stop_after=3, progress=False)
    with pytest.raises(ValueError, match="EMA"):
        _trainer(run).load(latest_checkpoint(run))


def test_foreign_folders_beside_the_checkpoints_are_ignored(tmp_path):
    run = tiny_run(tmp_path)
    _trainer(run).fit(stop_after=3, progress=False)
    (run / "checkpoints" / "step-notes").mkdir()
    (run / "checkpoints" / ".step-0000009.tmp").mkdir()  # a save that was killed
    assert latest_checkpoint(run).name == "step-0000003"


def test_adamw_is_fused_on_cpu_even_resuming_a_checkpoint_of_the_loop(tmp_path, monkeypatch):
    import examples.train.trainer as train

    run = tiny_run(tmp_path)
    assert all(g["fused"] for g in _trainer(run).opt.param_groups)
    loop = {"fused": None, "foreach": False}
    with monkeypatch.context() as m:  # a run trained with torch's loop (e.g. an older one)
        m.setattr(train, "adamw_implementation", lambda device: loop)
        a = _trainer(run)
        assert not any(g["fused"] for g in a.opt.param_groups)
        a.fit(stop_after=3, progress=False)
    b = _trainer(run)
    b.load(latest_checkpoint(run))
    assert all(g["fused"] and not g["foreach"] for g in b.opt.param_groups)
    sa, sb = a.opt.state_dict()["state"], b.opt.state_dict()["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        for k in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(sa[i][k], sb[i][k]), (i, k)
    b.fit(progress=False)  # the fused update continues from the loop's moments
    assert b.step == 6 and all(torch.isfinite(p).all() for p in b.policy.parameters())


def test_a_resumed_run_records_its_whole_training_time(tmp_path, monkeypatch):
    run = tiny_run(tmp_path)
    _trainer(run).fit(stop_after=3, progress=False)
    first = json.loads((run / "checkpoints" / "step-0000003" / "train_state.json").read_text())
    assert first["seconds"] > 0
    resumed = _trainer(run)
    resumed.load(latest_checkpoint(run))
    assert resumed.seconds == first["seconds"]
    call = resumed.fit(progress=False)["seconds"]
    last = json.loads((run / "checkpoints" / "step-0000006" / "train_state.json").read_text())
    # the first call's time plus the part of this call before its last checkpoint
    assert first["seconds"] < last["seconds"] <= first["seconds"] + call
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["seconds"] == last["seconds"]

    # a checkpoint from before the time was recorded: the total is unknown, not this call's part
    import examples.train.trainer as train_module

    real = train_module.read_checkpoint

    def without_seconds(ckpt):
        data = real(ckpt)
        data.state.pop("seconds")
        return data

    monkeypatch.setattr(train_module, "read_checkpoint", without_seconds)
    old = _trainer(run)
    old.load(run / "checkpoints" / "step-0000003")
    assert old.seconds is None
    old.fit(progress=False)
    assert json.loads((run / "train_summary.json").read_text())["seconds"] is None


# -- the CLI: one trainer per run folder, no silent loss, no silent change of settings


def _cli(run: Path, *flags: str) -> dict:
    from examples.train.trainer import main

    base = ["--run-dir", str(run), "--batch-size", "4", "--log-every", "2", "--device", "cpu"]
    return main([*base, *flags])


def _refused(capsys, run: Path, *flags: str) -> str:
    with pytest.raises(SystemExit) as exit_:
        _cli(run, *flags)
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in "\n".join(err)
    return err[-1]  # argparse's one line: "prog: error: ..."


def test_a_rerun_without_resume_is_refused_and_loses_nothing(tmp_path, capsys):
    run = tiny_run(tmp_path)
    _cli(run, "--steps", "8", "--checkpoint-every", "4")
    kept = sorted(p.name for p in (run / "checkpoints").iterdir())
    rows = (run / "metrics.csv").read_text()
    err = _refused(capsys, run, "--steps", "8", "--checkpoint-every", "2", "--stop-after", "2")
    assert "holds 2 checkpoint(s) of an earlier run" in err and "--overwrite" in err
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == kept
    assert (run / "metrics.csv").read_text() == rows
    _cli(run, "--steps", "8", "--checkpoint-every", "2", "--stop-after", "2", "--overwrite")
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-0000002"]
    assert [r["step"] for r in csv.DictReader((run / "metrics.csv").open())] == ["2"]


def test_a_second_trainer_on_a_held_run_folder_is_refused_by_name(tmp_path, capsys):
    from examples.train.run_lock import RunLock

    run = tiny_run(tmp_path)
    with RunLock(run):  # another trainer holds the folder
        err = _refused(capsys, run, "--steps", "4")
        assert f"is in use by another trainer (pid {os.getpid()} on " in err
    assert not (run / "checkpoints").exists()
    _cli(run, "--steps", "4")  # released: the folder is free again
    assert (run / ".lock").read_text() == ""  # the holder's name went with the hold


def test_two_trainers_started_together_one_trains_the_other_is_refused(tmp_path):
    run = tiny_run(tmp_path)
    cmd = [sys.executable, "-m", "examples.train", "--run-dir", str(run), "--steps", "30"]
    cmd += ["--batch-size", "4", "--checkpoint-every", "10", "--device", "cpu"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    assert sorted(code for code, _ in results) == [0, 2], results
    refused = next(err for code, err in results if code == 2)
    assert "is in use by another trainer" in refused
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").open()]
    assert steps == sorted(set(steps)) and steps[-1] == 30


def test_resume_refuses_flags_that_differ_from_the_run(tmp_path, capsys):
    run = tiny_run(tmp_path)
    _cli(run, "--steps", "6", "--checkpoint-every", "2", "--stop-after", "2")
    err = _refused(capsys, run, "--resume", "--seed", "5", "--ema", "0.5")
    assert "--seed 5 (the run's is 0)" in err and "--ema 0.5 (the run's is 0.0)" in err
    _cli(run, "--resume", "--steps", "6", "--seed", "0")  # the run's own values are fine
    assert latest_checkpoint(run).name == "step-0000006"


def test_resume_refuses_a_policy_configured_otherwise_than_the_checkpoint(tmp_path, capsys):
    run = tiny_run(tmp_path)
    _cli(run, "--steps", "6", "--checkpoint-every", "2", "--stop-after", "2")
    config = run / "init_policy" / "config.json"
    saved = json.loads(config.read_text())
    config.write_text(json.dumps({**saved, "prediction": "velocity"}))
    err = _refused(capsys, run, "--resume")
    assert "fields ['prediction']" in err and "step-0000002" in err
    assert latest_checkpoint(run).name == "step-0000002"


@pytest.mark.parametrize(
    ("flags", "problem"),
    [
        (("--steps", "-1"), "steps must be an integer >= 1; got -1"),
        (("--batch-size", "0"), "batch_size must be an integer >= 1; got 0"),
        (("--ema", "nan"), "ema_decay must lie in [0, 1); got nan"),
        (("--lr", "inf"), "lr must be a finite number > 0.0; got inf"),
        (("--minutes", "-5"), "--minutes must be a positive number of minutes; got -5.0"),
        (("--resume", "--overwrite"), "pass one"),
    ],
)
def test_bad_flags_are_one_line_errors_before_any_work(
    tmp_path, capsys, monkeypatch, flags, problem
):
    import examples.train.trainer as train

    monkeypatch.setattr(train, "load_run_inputs", lambda run: pytest.fail("work started"))
    assert problem in _refused(capsys, tmp_path, *flags)


def test_a_failed_checkpoint_write_leaves_no_partial_copy(tmp_path, monkeypatch):
    import examples.train.checkpoint as checkpoint

    run = tiny_run(tmp_path)
    trainer = _trainer(run)

    def full_disk(path, tensors):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(checkpoint, "save_tensors", full_disk)
    with pytest.raises(OSError, match="No space"):
        trainer.save()
    assert list((run / "checkpoints").iterdir()) == []


def test_the_flags_defaults_are_the_train_configs():
    from dataclasses import asdict

    from examples.pipeline.cli import build_parser as pipeline_parser
    from examples.train.trainer import _FLAG_FIELDS, build_parser

    defaults, args = asdict(TrainConfig()), build_parser().parse_args(["--run-dir", "r"])
    assert {name: getattr(args, dest) for dest, name in _FLAG_FIELDS.items()} == {
        name: defaults[name] for name in _FLAG_FIELDS.values()
    }
    pipe = pipeline_parser().parse_args([])
    assert (pipe.steps, pipe.batch_size, pipe.ema, pipe.seed, pipe.image_brightness) == (
        defaults["steps"],
        defaults["batch_size"],
        defaults["ema_decay"],
        defaults["seed"],
        defaults["image_brightness"],
    )


def test_a_config_file_is_the_new_runs_configuration_and_is_checked(tmp_path, capsys):
    from dataclasses import asdict

    from examples.train import trainer as train
    from examples.train.trainer import STATE_JSON

    run = tiny_run(tmp_path)
    want = TrainConfig(steps=2, batch_size=3, warmup_steps=1, lr=1e-4, seed=5)
    config = tmp_path / "train_config.json"
    config.write_text(json.dumps(asdict(want)))
    train.main(["--run-dir", str(run), "--config", str(config), "--device", "cpu"])
    saved = json.loads((latest_checkpoint(run) / STATE_JSON).read_text())["config"]
    assert saved == asdict(want)  # every field, those without a flag too
    # resuming with the same file is the same run; a changed field is refused by name
    train.main(["--run-dir", str(run), "--config", str(config), "--resume", "--device", "cpu"])
    config.write_text(json.dumps(asdict(want) | {"warmup_steps": 2}))
    with pytest.raises(SystemExit):
        train.main(["--run-dir", str(run), "--config", str(config), "--resume", "--device", "cpu"])
    assert "--config warmup_steps=2 (the run's is 1)" in capsys.readouterr().err
    # a flag that disagrees with the file, and a field TrainConfig does not have
    config.write_text(json.dumps(asdict(want)))
    with pytest.raises(SystemExit):
        train.main(["--run-dir", str(tmp_path / "x"), "--config", str(config), "--steps", "9"])
    assert "--steps 9 disagrees with --config" in capsys.readouterr().err
    config.write_text(json.dumps({"steps": 2, "stepz": 3}))
    with pytest.raises(SystemExit):
        train.main(["--run-dir", str(tmp_path / "x"), "--config", str(config)])
    assert "unknown TrainConfig fields ['stepz']" in capsys.readouterr().err
