import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from examples.benchmarks import g3t_speed
from g3t import G3T
from tests.benchmarks._schema import check_document


@pytest.mark.parametrize("num_views", [2, 3])
def test_analytic_flops_match_the_flop_counter(num_views):
    """The benchmark's FLOP count equals torch's counter on the reference attention path."""
    b, n, m, cv, cz, c = 2, 5, 4, 24, 8, 16
    model = G3T(cv, cz, c, num_heads=4, num_views=num_views, block=dict(fused_attn=False))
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


def test_quick_run(tmp_path, capsys):
    argv = ["--quick", "--out", str(tmp_path), "--device", "cpu"]
    results = check_document(g3t_speed.main(argv), tmp_path, "g3t_speed", argv)
    assert {"shapes", "matmul", "memory_method", "rows", "profile", "load_average"} <= set(results)
    mm = results["matmul"]
    assert mm["float32_gflops"] > 0 and mm["bfloat16_gflops"] > 0
    assert len(mm["samples_gflops"]["float32"]) == 2 * 2 + 1  # per config + end
    assert mm["float32_gflops"] == max(mm["samples_gflops"]["float32"])
    rows = results["rows"]
    assert len(rows) == 1 * 2 * 2 * 2  # dims x batch sizes x dtypes x modes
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
    s = results["shapes"]
    for row in rows:
        assert fields <= set(row)
        assert row["time_ms_best"] > 0 and row["peak_memory_mb"] > 0
        assert 0 < row["fraction_of_matmul"] <= row["fraction_of_nearby_matmul"]
        flops = g3t_speed.g3t_flops(
            batch=row["batch"],
            num_vggt=s["N"],
            num_latent=s["M"],
            num_views=s["V"],
            vggt_dim=s["vggt_dim"],
            latent_dim=s["latent_dim"],
            dim=row["dim"],
        )
        fwd = sum(flops["forward"].values())
        expected = fwd if row["mode"] == "forward" else fwd + sum(flops["backward"].values())
        assert row["gflop"] == pytest.approx(expected / 1e9, rel=1e-12)
    by_mode = {(r["batch"], r["dtype"], r["mode"]): r for r in rows}
    for batch in (1, 2):
        for dtype in ("float32", "bfloat16"):
            fwd, both = by_mode[batch, dtype, "forward"], by_mode[batch, dtype, "forward_backward"]
            assert both["gflop"] > 2 * fwd["gflop"]
            assert both["peak_memory_mb"] > fwd["peak_memory_mb"]  # activations kept for backward
    assert {"float32", "bfloat16"} <= set(results["profile"])
    assert "of matmul rate" in capsys.readouterr().out
