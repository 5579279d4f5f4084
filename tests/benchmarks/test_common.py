"""The shared benchmark shape: flags, the results file and resumable units."""

import json
import sys

import pytest

from examples import harness as common


def test_parser_shares_flag_names_and_the_output_folder():
    ap = common.parser("demo", "doc", seeds=3, batch_size=[1, 8], device=True)
    args = ap.parse_args([])
    assert str(args.out) == "outputs/benchmarks/demo"
    assert (args.seeds, args.batch_size, args.threads, args.quick) == (3, [1, 8], None, False)
    assert args.device == common.default_device()
    assert (
        common.parser("demo", "doc", batch_size=4).parse_args(["--batch-size", "2"]).batch_size == 2
    )
    plain = common.parser("demo", "doc").parse_args([])
    assert not hasattr(plain, "seeds") and not hasattr(plain, "device")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--threads", "0"], "--threads must be >= 1; got 0"),
        (["--seeds", "0"], "--seeds must be >= 1; got 0"),
        (["--batch-size", "1", "0"], r"--batch-size must be >= 1; got \[1, 0\]"),
        (["--device", "tpu"], "--device must be cpu or cuda"),
    ],
)
def test_start_rejects_bad_shared_flags(argv, message):
    ap = common.parser("demo", "doc", seeds=1, batch_size=[1], device=True)
    with pytest.raises(ValueError, match=message):
        common.start(ap.parse_args(argv))


def test_start_rejects_cuda_without_a_gpu(monkeypatch):
    monkeypatch.setattr(common.torch.cuda, "is_available", lambda: False)
    args = common.parser("demo", "doc", device=True).parse_args(["--device", "cuda"])
    with pytest.raises(ValueError, match="--device cuda needs a visible GPU"):
        common.start(args)


def test_unit_computes_once_and_recomputes_when_its_config_changes(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"value": len(calls)}

    assert common.unit(tmp_path, "a", {"x": 1}, compute) == {"value": 1}
    assert common.unit(tmp_path, "a", {"x": 1}, compute) == {"value": 1}  # stored
    assert len(calls) == 1
    assert common.unit(tmp_path, "a", {"x": 2}, compute) == {"value": 2}  # stale: recomputed
    assert common.unit(tmp_path, "b", {"x": 2}, compute) == {"value": 3}  # another unit
    stored = json.loads((tmp_path / "units" / "a.json").read_text())
    assert stored == {"config": {"x": 2}, "result": {"value": 2}}


@pytest.mark.parametrize("key", ["", "../a", "a/b", ".hidden"])
def test_unit_rejects_keys_that_are_not_file_names(tmp_path, key):
    with pytest.raises(ValueError, match="unit key must be a plain file name"):
        common.unit(tmp_path, key, {}, dict)


def test_finish_writes_exactly_the_shared_keys(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # no matplotlib: no plot, no error
    args = common.parser("demo", "doc").parse_args(["--quick", "--out", str(tmp_path)])
    t0 = common.start(args)
    doc = common.finish(
        "demo", args, ["--quick"], {"r": (1, 2)}, table="| a |", started=t0, plot=print
    )
    assert set(doc) == {"command", "config", "environment", "results", "seconds"}
    assert doc == json.loads((tmp_path / "results.json").read_text())
    assert doc["command"] == ["python", "-m", "examples.benchmarks.demo", "--quick"]
    assert doc["results"] == {"r": [1, 2]} and doc["config"]["out"] == str(tmp_path)
    assert (tmp_path / "table.md").read_text() == "| a |\n"
    assert not (tmp_path / "plot.png").exists()


def test_matmul_rate_is_positive_and_finite():
    import torch

    rate = common.matmul_gflops(size=64, dtype=torch.float32, repeats=2)
    assert 0 < rate < float("inf")


def test_a_studys_command_names_its_own_module():
    assert common.module_of("ablation") == "examples.studies.ablation"
    assert common.module_of("g3t_speed") == "examples.benchmarks.g3t_speed"
