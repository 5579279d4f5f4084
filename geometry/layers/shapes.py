"""Shape checks at module boundaries.

Every public layer in this distribution validates its inputs with :func:`check_shape`, so a
wrongly shaped tensor fails with a message that names the argument, the expected and the actual
shape instead of being silently broadcast.

A spec is a tuple whose entries are an ``int`` (that exact size), a ``str`` (a symbolic size that
must agree everywhere it appears in one call, e.g. ``"B"``) or ``None`` (any size).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["check_finite", "check_floating", "check_mask", "check_shape"]

Spec = Sequence[int | str | None]


def _fmt_spec(spec: Spec) -> str:
    return "[" + ", ".join("*" if s is None else str(s) for s in spec) + "]"


def check_shape(
    name: str, x: object, spec: Spec, dims: dict[str, int] | None = None
) -> dict[str, int]:
    """Check ``x`` against ``spec`` and bind its symbolic sizes into ``dims``.

    Args:
        name: the argument's name, used in the error message.
        x: the value to check; must be a ``torch.Tensor``.
        spec: expected shape, e.g. ``("B", "H", 7)``.
        dims: symbolic sizes bound so far (updated in place and returned).

    Returns:
        ``dims`` with the symbols of ``spec`` bound.

    Raises:
        ValueError: when the rank or a size differs, naming ``name``, the expected and the
            actual shape.
    """
    dims = {} if dims is None else dims
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {_fmt_spec(spec)}; got {type(x)}")
    shape = tuple(x.shape)
    bound = {k: v for k, v in dims.items()}
    ok = len(shape) == len(spec)
    if ok:
        for size, s in zip(shape, spec):
            if s is None:
                continue
            if isinstance(s, int):
                ok = size == s
            elif s in bound:
                ok = size == bound[s]
            else:
                bound[s] = size
            if not ok:
                break
    if not ok:
        known = ", ".join(f"{k}={v}" for k, v in dims.items() if k in spec)
        extra = f" with {known}" if known else ""
        raise ValueError(f"{name} must be {_fmt_spec(spec)}{extra}; got {shape}")
    dims.update(bound)
    return dims


def check_mask(name: str, mask: object, spec: Spec, dims: dict[str, int]) -> None:
    """Check a boolean mask (True = valid) against ``spec``."""
    check_shape(name, mask, spec, dims)
    assert isinstance(mask, torch.Tensor)
    if mask.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor (True = valid); got dtype {mask.dtype}")


def check_floating(name: str, x: object, *, like: torch.Tensor | torch.dtype | None = None) -> None:
    """Check that ``x`` is a floating-point tensor, of ``like``'s dtype when given.

    Args:
        name: the argument's name, used in the error message.
        x: the value to check.
        like: a tensor (e.g. a module's weight) or dtype that ``x`` must match. The match is
            not required under autocast on ``x``'s device, which casts for the module.

    Raises:
        TypeError: when ``x`` is not a tensor, not floating point, or of another dtype than
            ``like``, naming ``name`` and both dtypes.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a floating-point torch.Tensor; got {type(x)}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor; got dtype {x.dtype}")
    want = like.dtype if isinstance(like, torch.Tensor) else like
    # autocast casts float32/16/bf16 inputs for the module but leaves float64 alone
    cast = torch.is_autocast_enabled(x.device.type) and x.dtype != torch.float64
    if want is None or x.dtype == want or cast:
        return
    raise TypeError(
        f"{name} has dtype {x.dtype} but the module computes in {want}; cast it first "
        f"(x.to({want})) or run under torch.autocast"
    )


def check_finite(**tensors: torch.Tensor | None) -> None:
    """Raise ``ValueError`` naming every tensor that holds an inf or NaN.

    Args:
        tensors: the arguments to check, by name; ``None`` entries are skipped.

    The tensors must share one device. They are reduced there and read back together, so the
    check costs one device-to-host sync whatever their number. Meta tensors carry no values
    and pass, as do traces under ``torch.compile`` (no graph break for a check).

    Raises:
        ValueError: ``"actions has 3 non-finite entries of 112 (2 NaN, 1 inf); first at
            index (0, 4, 1)"``, one such part per offending tensor.
    """
    named = {
        k: x
        for k, x in tensors.items()
        if x is not None and x.numel() > 0 and x.device.type != "meta"
    }
    if not named or torch.compiler.is_compiling():
        return
    flags = torch.stack([x.isfinite().all() for x in named.values()])  # one device
    if bool(flags.all()):
        return
    parts = []
    for (name, x), ok in zip(named.items(), flags.tolist(), strict=True):
        if ok:
            continue
        x = x.detach()
        bad = ~x.isfinite()
        first = tuple(int(i) for i in bad.nonzero()[0].tolist())
        n_nan, n_bad = int(x.isnan().sum()), int(bad.sum())
        parts.append(
            f"{name} has {n_bad} non-finite entries of {x.numel()} ({n_nan} NaN, "
            f"{n_bad - n_nan} inf); first at index {first}"
        )
    raise ValueError("; ".join(parts) + " (clean or mask them before the call)")
