import json

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from examples.benchmarks import g3t_speed
from g3t import G3T


@pytest.mark.parametrize("num_views", [2, 3])
def test_analytic_flops_match_the_flop_counter(num_views):
    """The benchmark's FLOP count equals torch's counter on the reference attention path."""
    b, n, m, cv, cz, c = 2, 5, 4, 24, 8, 16
    model = G3T(cv, cz, c, num_heads=4, num_views=num_views, fused_attn=False)
    vggt, views = torch.randn(b, n, cv), torch.randn(b, num_views, m, cz)
    flops = g3t_speed.g3t_flops(
        batch=b, num_vggt=n, num_latent=m, num_views=num_views, vggt_dim=cv, latent_dim=cz, dim=c
    )
    fwd, bwd = sum(flops["forward"].values()), sum(flops["backward"].values())
    with FlopCounterMode(display=False) as counter:
        model(vggt, views)
    assert counter.get_total_flops() == fwd
    with FlopCounterMode(display=False) as counter:
        model(vggt, views).tokens.sum().backward()
    assert counter.get_total_flops() == fwd + bwd


def test_quick_run_writes_json_and_plot(tmp_path, capsys):
    result = g3t_speed.main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["quick"] is True and saved == json.loads(json.dumps(result))
    assert {"command", "machine", "shapes", "matmul", "memory_method", "rows", "profile"} <= set(
        saved
    )
    assert saved["matmul"]["float32_gflops"] > 0 and saved["matmul"]["bfloat16_gflops"] > 0
    assert len(saved["matmul"]["samples_gflops"]["float32"]) == 2 * 2 + 1  # per config + end
    rows = saved["rows"]
    assert len(rows) == 1 * 2 * 2 * 2  # dims x batches x dtypes x modes
    fields = {
        "dim",
        "batch",
        "dtype",
        "mode",
        "gflop",
        "time_ms_median",
        "time_ms_best",
        "gflops_best",
        "fraction_of_matmul",
        "fraction_of_nearby_matmul",
        "repeats",
        "peak_memory_mb",
        "parameters",
    }
    for row in rows:
        assert fields <= set(row)
        assert row["time_ms_best"] > 0 and row["gflop"] > 0 and row["peak_memory_mb"] > 0
        assert 0 < row["fraction_of_matmul"] <= row["fraction_of_nearby_matmul"]
    by_mode = {(r["batch"], r["dtype"], r["mode"]): r for r in rows}
    for batch in (1, 2):
        for dtype in ("float32", "bfloat16"):
            fwd, both = by_mode[batch, dtype, "forward"], by_mode[batch, dtype, "forward_backward"]
            assert both["gflop"] > 2 * fwd["gflop"]
            assert both["peak_memory_mb"] > fwd["peak_memory_mb"]  # activations kept for backward
    assert {"float32", "bfloat16"} <= set(saved["profile"])
    assert (tmp_path / "g3t_speed.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "of matmul rate" in capsys.readouterr().out
