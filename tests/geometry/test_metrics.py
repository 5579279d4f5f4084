import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from geometry.depth.metrics import METRICS, align_depth, depth_metrics


def reference(pred, gt, mask, *, min_depth, max_depth, alignment, space, min_valid, lam=1.0):
    """float64 NumPy version of the documented formulas, written independently."""
    hi = np.inf if max_depth is None else max_depth
    rows = []
    for p, g, m in zip(pred, gt, mask):
        p = np.nan_to_num(p.astype(np.float64), nan=min_depth, posinf=max_depth)
        g = g.astype(np.float64)
        with np.errstate(invalid="ignore"):
            v = m & np.isfinite(g) & (g >= min_depth) & (g <= hi)
        need = max(min_valid, 2 if alignment == "scale_shift" else 1)
        if v.sum() < need:
            continue
        p, g = np.maximum(p[v], min_depth), g[v]
        if alignment != "none":
            x, y = (p, g) if space == "depth" else (1 / p, 1 / g)
            if alignment == "median":
                x = x * np.median(y) / np.median(x)
            else:
                a = np.stack([x, np.ones_like(x)], axis=1)
                (s, t), *_ = np.linalg.lstsq(a, y, rcond=None)
                x = s * x + t
            if space == "disparity":
                x = 1 / np.maximum(x, 1 / max_depth if max_depth else 1e-6)
            p = x
        p = np.clip(np.nan_to_num(p, nan=min_depth), min_depth, hi)
        d = np.log(p) - np.log(g)
        ratio = np.maximum(p / g, g / p)
        rows.append(
            {
                "abs_rel": np.mean(np.abs(p - g) / g),
                "sq_rel": np.mean((p - g) ** 2 / g),
                "rmse": np.sqrt(np.mean((p - g) ** 2)),
                "rmse_log": np.sqrt(np.mean(d**2)),
                "log10": np.mean(np.abs(np.log10(p) - np.log10(g))),
                "silog": 100 * np.sqrt(max(np.mean(d**2) - lam * np.mean(d) ** 2, 0.0)),
                "delta1": np.mean(ratio < 1.25),
                "delta2": np.mean(ratio < 1.25**2),
                "delta3": np.mean(ratio < 1.25**3),
            }
        )
    out = {k: float(np.mean([r[k] for r in rows])) if rows else math.nan for k in METRICS}
    return out, len(rows)


@given(
    seed=st.integers(0, 10_000),
    b=st.integers(1, 4),
    h=st.integers(1, 6),
    w=st.integers(1, 6),
    alignment=st.sampled_from(["none", "median", "scale_shift"]),
    space=st.sampled_from(["depth", "disparity"]),
    max_depth=st.sampled_from([None, 4.0]),
    min_valid=st.integers(1, 6),
    use_mask=st.booleans(),
    channel_axis=st.booleans(),
)
def test_matches_a_float64_numpy_reference(
    seed, b, h, w, alignment, space, max_depth, min_valid, use_mask, channel_axis
):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.0, 5.0, size=(b, h, w)).astype(np.float32)
    gt[rng.random((b, h, w)) < 0.1] = np.nan  # invalid ground truth is skipped
    pred = (gt * rng.uniform(0.5, 2.0, size=(b, h, w)) + rng.normal(0, 0.3, (b, h, w))).astype(
        np.float32
    )
    pred[rng.random((b, h, w)) < 0.05] = -1.0  # clamped to min_depth
    mask = rng.random((b, h, w)) < 0.8 if use_mask else np.ones((b, h, w), dtype=bool)
    ref, n = reference(
        pred,
        gt,
        mask,
        min_depth=1e-3,
        max_depth=max_depth,
        alignment=alignment,
        space=space,
        min_valid=min_valid,
    )
    args = [torch.from_numpy(pred), torch.from_numpy(gt)]
    m_t = torch.from_numpy(mask) if use_mask else None
    if channel_axis:
        args = [a[:, None] for a in args]
        m_t = None if m_t is None else m_t[:, None]
    got = depth_metrics(
        *args,
        valid_mask=m_t,
        max_depth=max_depth,
        alignment=alignment,
        space=space,
        min_valid_pixels=min_valid,
    )
    assert got["num_images"] == n and got["num_skipped"] == b - n
    for k in METRICS:
        if math.isnan(ref[k]):
            assert math.isnan(got[k]), k
        else:
            assert got[k] == pytest.approx(ref[k], rel=1e-6, abs=1e-9), k


def _gt(b=3, h=8, w=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, h, w, generator=g) * 4 + 0.5


def test_perfect_prediction():
    gt = _gt()
    m = depth_metrics(gt.clone(), gt)
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "silog"):
        assert m[k] == pytest.approx(0.0, abs=1e-12), k
    assert m["delta1"] == m["delta2"] == m["delta3"] == 1.0
    assert m["num_images"] == 3 and m["num_skipped"] == 0


def test_twice_the_depth():
    gt = _gt()
    m = depth_metrics(2 * gt, gt)
    assert m["abs_rel"] == pytest.approx(1.0)
    assert m["sq_rel"] == pytest.approx(gt.double().mean().item())  # mean((2g - g)^2 / g)
    assert m["rmse_log"] == pytest.approx(math.log(2))
    assert m["log10"] == pytest.approx(math.log10(2))
    assert m["silog"] == pytest.approx(0.0, abs=1e-5)  # a global scale is invisible to silog
    assert m["delta1"] == m["delta2"] == m["delta3"] == 0.0  # 2 > 1.25^3
    aligned = depth_metrics(2 * gt, gt, alignment="median")
    assert aligned["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert aligned["delta1"] == 1.0
    assert aligned.alignment == "median"
    assert aligned.to_json()["alignment"] == "median" and "median" in repr(aligned)


def test_silog_convention():
    """``100 * sqrt(var(d))`` with lambda = 1; ``silog_lambda`` changes it."""
    gt = _gt(b=1)
    noise = torch.randn(gt.shape, generator=torch.Generator().manual_seed(1)) * 0.1
    pred = gt * noise.exp()
    d = (pred.double().log() - gt.double().log()).flatten()
    var = (d**2).mean() - d.mean() ** 2
    assert depth_metrics(pred, gt)["silog"] == pytest.approx(100 * var.sqrt().item())
    half = (d**2).mean() - 0.5 * d.mean() ** 2
    got = depth_metrics(pred, gt, silog_lambda=0.5)["silog"]
    assert got == pytest.approx(100 * half.sqrt().item())


@pytest.mark.parametrize("space", ["depth", "disparity"])
def test_scale_shift_recovers_an_affine_distortion(space):
    gt = _gt()
    if space == "depth":
        pred = 0.3 * gt + 1.7
    else:
        pred = 1 / (2.5 / gt + 0.2)  # affine in inverse depth
    assert depth_metrics(pred, gt)["abs_rel"] > 0.1
    m = depth_metrics(pred, gt, alignment="scale_shift", space=space)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-5)
    assert m["delta1"] == 1.0 and m.space == space
    # median scaling alone cannot undo a shift
    assert depth_metrics(pred, gt, alignment="median")["abs_rel"] > 1e-3


def test_per_image_then_mean():
    gt = torch.ones(2, 4, 4)
    pred = torch.ones(2, 4, 4)
    pred[0, 0, 0] = 3.0  # one bad pixel in image 0 only
    m = depth_metrics(pred, gt)
    assert m["rmse"] == pytest.approx((math.sqrt(4 / 16) + 0.0) / 2)
    assert m["delta1"] == pytest.approx((15 / 16 + 1) / 2)


def test_validity_range_mask_and_skipping():
    gt = _gt(b=3)
    pred = gt.clone()
    pred[0] = 100.0  # image 0 is wrong everywhere ...
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[0] = False  # ... but masked out: skipped
    m = depth_metrics(pred, gt, valid_mask=mask)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert m["num_images"] == 2 and m["num_skipped"] == 1
    # ground truth beyond max_depth is invalid; predictions are capped at max_depth
    gt2 = torch.full((1, 2, 2), 2.0)
    gt2[0, 0, 0] = 50.0
    pred2 = torch.full((1, 2, 2), 2.0)
    pred2[0, 1, 1] = float("inf")
    m = depth_metrics(pred2, gt2, max_depth=10.0)
    assert m["abs_rel"] == pytest.approx((8.0 / 2.0) / 3)
    # too few valid pixels: skipped and counted, all skipped gives NaN
    m = depth_metrics(pred, gt, min_valid_pixels=gt[0].numel() + 1)
    assert m["num_skipped"] == 3 and math.isnan(m["abs_rel"])
    # non-positive predictions are clamped to min_depth: every metric stays finite
    m = depth_metrics(torch.zeros_like(gt) - 1, gt, min_depth=0.1)
    assert all(math.isfinite(m[k]) for k in METRICS)
    assert m["abs_rel"] == pytest.approx(((gt.double() - 0.1) / gt.double()).mean().item())


def test_bad_inputs_raise():
    gt = _gt()
    with pytest.raises(ValueError, match="gt"):
        depth_metrics(gt, gt[:, :-1])
    with pytest.raises(ValueError, match="valid_mask"):
        depth_metrics(gt, gt, valid_mask=torch.ones_like(gt))  # not bool
    with pytest.raises(ValueError, match="pred"):
        depth_metrics(gt[0], gt)
    with pytest.raises(ValueError, match="alignment"):
        depth_metrics(gt, gt, alignment="mean")
    with pytest.raises(ValueError, match="space"):
        depth_metrics(gt, gt, space="log")
    with pytest.raises(ValueError, match="max_depth"):
        depth_metrics(gt, gt, max_depth=0.0)


def test_disparity_alignment_floors_at_max_depth():
    """A fitted disparity <= 0 (beyond infinity) becomes max_depth, not a negative depth."""
    pred = torch.tensor([10.0, 1.0, 0.5, 0.4], dtype=torch.float64)  # disparity .1, 1, 2, 2.5
    gt = 1 / torch.tensor([0.86, 0.5, 0.02, 0.01], dtype=torch.float64)
    x = 1 / pred
    a = torch.stack([x, torch.ones_like(x)], dim=-1)
    s, t = torch.linalg.lstsq(a, (1 / gt)[:, None]).solution[:, 0]
    fitted = s * x + t
    assert fitted[-1] < 0  # the line crosses zero before the last point
    out = align_depth(pred, gt, alignment="scale_shift", space="disparity", max_depth=10.0)
    assert out[-1] == pytest.approx(10.0)
    torch.testing.assert_close(out[:2], 1 / fitted[:2])
    m = depth_metrics(
        pred[None, None],
        gt[None, None],
        alignment="scale_shift",
        space="disparity",
        max_depth=100.0,
    )
    assert all(math.isfinite(m[k]) for k in METRICS)
