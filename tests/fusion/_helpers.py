"""Shared checks for the fusion tests."""

from __future__ import annotations

import torch


def dtype_error(name: str, dtype: torch.dtype, module_dtype: torch.dtype = torch.float32) -> str:
    """The message of a dtype mismatch at a module boundary, naming the tensor and both dtypes."""
    if not dtype.is_floating_point:
        return rf"{name} must be a floating-point tensor; got dtype {dtype}"
    return rf"{name} has dtype {dtype} but the module computes in {module_dtype}"


def poison(x: torch.Tensor, mask: torch.Tensor | None, value: float) -> torch.Tensor:
    """``x [B, n, C]`` with the tokens where ``mask [B, n]`` is False set to ``value``."""
    if mask is None:
        return x
    return torch.where(mask[..., None], x, torch.full_like(x, value))


def assert_masked_values_unseen(module, semantic, spatial, semantic_mask, spatial_mask):
    """NaN or inf in masked tokens: the same finite output and gradients as zeros there."""

    def run(fill):
        module.zero_grad(set_to_none=True)
        sem = poison(semantic, semantic_mask, fill).requires_grad_()
        spa = poison(spatial, spatial_mask, fill).requires_grad_()
        out = module(sem, spa, semantic_mask=semantic_mask, spatial_mask=spatial_mask)
        out.square().sum().backward()
        params = {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}
        return out, sem.grad, spa.grad, params

    ref, ref_sem, ref_spa, ref_params = run(0.0)
    assert torch.isfinite(ref).all() and ref_params
    for fill in (float("nan"), float("inf"), float("-inf")):
        out, g_sem, g_spa, params = run(fill)
        assert torch.equal(out, ref), fill
        assert torch.equal(g_sem, ref_sem) and torch.equal(g_spa, ref_spa), fill
        assert params.keys() == ref_params.keys()
        for name, grad in params.items():
            assert torch.isfinite(grad).all() and torch.equal(grad, ref_params[name]), (fill, name)
