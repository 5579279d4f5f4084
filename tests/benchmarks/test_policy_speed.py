import pytest
import torch

from examples.benchmarks import policy_speed as ps
from examples.datasets.tokenizer import InstructionTokenizer
from examples.pipeline.cli import build_parser
from examples.policies.multiview.configuration import PolicyConfig
from tests.benchmarks._schema import check_document


def test_policy_is_the_main_jobs():
    """The benchmarked config is what the pipeline prepares with its default flags."""
    flags = build_parser().parse_args([])
    cfg = ps.policy_config()
    assert cfg["geometry"] == flags.geometry and cfg["prediction"] == flags.prediction
    assert cfg["view_source"] == flags.view_source
    assert cfg["vocab_size"] == InstructionTokenizer().vocab_size
    assert cfg["tasks"] == tuple(flags.tasks) and cfg["horizon"] == 16
    assert cfg["image_size"] == PolicyConfig().image_size
    assert ps.build_parser().parse_args([]).batch_size == flags.batch_size


@pytest.fixture(scope="module")
def tiny():
    policy = ps.random_policy(ps.policy_config(quick=True))
    return policy, ps.synthetic_training_set(policy, frames=8)


def test_stages_compose_to_the_policys_chunk(tiny):
    """The timed stage split computes exactly what predict_action_chunk does."""
    policy, _ = tiny
    policy.eval()
    obs = ps.observation(policy, batch=1)
    noise = torch.randn(1, policy.cfg.horizon, policy.cfg.action_dim)
    times, chunk = ps.chunk_stages(policy, obs, noise=noise)
    torch.testing.assert_close(chunk, policy.predict_action_chunk(obs, noise=noise))
    steps = [k for k in times if k.startswith("step_")]
    assert len(steps) == policy.head.num_inference_steps  # one hook call per denoising step
    assert set(times) == {*ps.STAGES, *steps, "total"}
    assert chunk.abs().max() > 0  # random weights: the zero-initialised head moved off zero


def test_quick_run(tmp_path):
    argv = ["--quick", "--memory", "--out", str(tmp_path), "--threads", "1"]
    results = check_document(ps.main(argv), tmp_path, "policy_speed", argv)
    train, num = results["train"], results["numerics"]
    assert set(train) == {"float32", "bf16", "bf16_math"}  # --quick drops the compiled paths
    batch = results["setup"]["batch_size"]
    for row in train.values():
        assert row["samples_per_s"] == pytest.approx(batch / row["step_s"])
        assert row["steps_per_s"] == pytest.approx(1 / row["step_s"])
    assert train["float32"]["speedup"] == 1.0
    # float32 against itself is exact; autocast really runs in bf16 (a difference), but close
    assert num["float32"]["loss_abs_diff"] == 0 and num["float32"]["chunk_max_abs_diff"] == 0
    for path in ("bf16", "bf16_math"):
        assert 0 < num[path]["loss_abs_diff"] < 0.5
        assert 0 < num[path]["chunk_max_abs_diff"] < 0.5
    assert set(results["chunk"]) == {"float32", "bf16"}
    assert all(v > 0 for v in results["chunk"]["float32"].values())
    assert all(m["step_peak_mib"] > 0 for m in results["memory"].values())
    assert "| float32 |" in (tmp_path / "table.md").read_text()


def test_ddp_counts_every_rank():
    cfg = ps.policy_config(quick=True)
    row = ps.ddp_speed(cfg, world=2, batch_size=2, repeats=1, warmup=1, frames=8, bf16=False)
    assert row["world"] == 2 and row["step_s"] > 0
    assert row["samples_per_s"] == pytest.approx(2 * 2 / row["step_s"])
