"""The GPU check on CPU: its refusal without CUDA, and its parity, training, process-group and
report logic run with ``device="cpu"``."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import examples.gpu_check as gc

ROOT = Path(__file__).resolve().parents[2]


def test_without_cuda_the_check_exits_2_with_a_message(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert gc.main(["--out", str(tmp_path)]) == 2
    assert "no CUDA device" in capsys.readouterr().err
    assert not (tmp_path / "gpu_check.json").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal needs a machine without CUDA")
def test_the_script_exits_2_without_cuda(tmp_path):
    env = {**os.environ, "PYTHON": sys.executable}
    out = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_check.sh"), str(tmp_path), "60"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert out.returncode == 2, out.stderr
    assert "no CUDA device" in out.stderr


def test_relative_error():
    ref = torch.tensor([1.0, -2.0, 4.0])
    assert gc.relative_error(ref.clone(), ref) == 0.0
    assert gc.relative_error(ref + torch.tensor([0.0, 0.4, 0.0]), ref) == pytest.approx(0.1)
    with pytest.raises(ValueError, match=r"shape \(3,\); got \(2,\)"):
        gc.relative_error(ref[:2], ref)


def test_parity_on_cpu_is_exact_in_float32_and_close_in_bf16():
    for report in (gc.head_parity(device="cpu"), gc.g3t_parity(device="cpu")):
        modes = {name.split("/")[1] for name in report}
        assert modes == {"float32", "bf16_autocast"}
        for name, entry in report.items():
            if name.endswith("float32"):  # the same arithmetic on the same device
                assert entry["rel_error"] == 0.0, name
            else:  # autocast was in effect, and within the stated tolerance
                assert 0.0 < entry["rel_error"] <= gc.TOLERANCES["bf16_autocast"], name
            assert entry["ok"]
    assert set(gc.head_parity(device="cpu")) >= {"loss/float32", "predict_action/bf16_autocast"}


def test_a_parity_beyond_its_tolerance_fails(monkeypatch):
    monkeypatch.setitem(gc.TOLERANCES, "bf16_autocast", 1e-9)
    report = gc.g3t_parity(device="cpu")
    assert not report["tokens/bf16_autocast"]["ok"] and report["tokens/float32"]["ok"]


def test_the_checks_and_their_report_on_cpu(tmp_path):
    before = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = True
    try:
        report = gc.run_checks(device="cpu", out=tmp_path, nproc=1, benchmarks=False)
        assert torch.backends.cuda.matmul.allow_tf32 is True  # TF32 off only during the checks
    finally:
        torch.backends.cuda.matmul.allow_tf32 = before
    assert json.loads((tmp_path / "gpu_check.json").read_text()) == report
    assert report["ok"] and report["device"] == "cpu"
    train = report["train"]
    assert train["rel_error"] == 0.0 and len(train["losses"]) == 3  # CPU draws on both sides
    assert report["process_group"] == {"backend": "gloo", "ok": True}
    assert "skipped" in report["torchrun"]


def test_one_failed_check_fails_the_report():
    assert gc._all_ok({"a": {"ok": True}, "b": {"c": {"ok": True, "x": 1}}})
    assert not gc._all_ok({"a": {"ok": True}, "b": {"c": {"ok": False}}})


def test_a_missing_benchmark_is_skipped(tmp_path):
    report = gc.benchmark_check(device="cpu", out=tmp_path, modules=("no_such_benchmark",))
    assert (
        report["no_such_benchmark"]["ok"]
        and "does not exist" in (report["no_such_benchmark"]["skipped"])
    )


@pytest.mark.parametrize(("ok", "code"), [(True, 0), (False, 1)])
def test_the_exit_code_follows_the_report(tmp_path, monkeypatch, ok, code):
    calls = []

    def run_checks(**kw):
        calls.append(kw)
        return {"ok": ok}

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 3)
    monkeypatch.setattr(gc, "run_checks", run_checks)
    assert gc.main(["--out", str(tmp_path), "--no-benchmarks"]) == code
    assert calls == [dict(device="cuda:0", out=tmp_path, nproc=3, benchmarks=False)]
