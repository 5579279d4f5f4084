"""Where training and inference run: the device, its DDP backend, each rank's device, autocast.

``--device`` of ``examples.train``, ``examples.eval.metaworld`` and ``examples.pipeline`` goes
through :func:`resolve_device`; under ``torchrun`` each rank trains on :func:`rank_device`
(``cuda:k`` for ``LOCAL_RANK`` k on GPUs) with the backend of :func:`ddp_backend` (nccl on CUDA,
gloo on CPU), both chosen from the device, never from what the machine happens to have.
"""

from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Iterator, Mapping
from contextlib import AbstractContextManager
from typing import Any

import torch

__all__ = [
    "autocast",
    "available_cores",
    "cpu_threads",
    "ddp_backend",
    "default_device",
    "device_arg",
    "rank_device",
    "resolve_device",
    "to_device",
]

_BACKENDS = {"cuda": "nccl", "cpu": "gloo"}


def default_device() -> str:
    """``"cuda"`` when a CUDA device is visible, else ``"cpu"``."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_device(name: str | torch.device | None = None) -> torch.device:
    """The device ``name`` (``cpu``, ``cuda``, ``cuda:N``; ``None``: :func:`default_device`).

    Raises:
        ValueError: a name that is not a device, a type other than cpu/cuda, or a CUDA device
            this machine does not have.
    """
    if name is None:
        name = default_device()
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N'; got {name!r}") from e
    if device.type not in _BACKENDS:
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N'; got {name!r}")
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"device {name!r} is not available: this machine has no CUDA device")
        if device.index is not None and device.index >= count:
            raise ValueError(
                f"device {name!r} is not available: this machine has {count} CUDA device(s)"
            )
    return device


def device_arg(text: str) -> str:
    """``argparse`` type of ``--device``: the validated name, or the error of
    :func:`resolve_device` as the parser's message."""
    try:
        return str(resolve_device(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from e


def ddp_backend(device: torch.device | str) -> str:
    """The ``torch.distributed`` backend for ``device``: ``nccl`` for CUDA, ``gloo`` for CPU."""
    device = torch.device(device)
    if device.type not in _BACKENDS:
        raise ValueError(f"no DDP backend for device type {device.type!r}; expected cpu or cuda")
    return _BACKENDS[device.type]


def _env_int(env: Mapping[str, str], key: str, default: int) -> int:
    value = env.get(key, str(default))
    try:
        return int(value)
    except ValueError as e:
        raise ValueError(f"{key} must be an integer; got {value!r}") from e


def rank_device(
    device: torch.device | str, *, env: Mapping[str, str], device_count: int
) -> torch.device:
    """This process's device: ``cuda:{LOCAL_RANK}`` for CUDA (``LOCAL_RANK`` from ``env``,
    0 without one), ``device`` itself for CPU.

    Args:
        device: the requested device (``cuda`` or ``cuda:N``; ``cuda:N`` only in one process).
        env: the environment (``LOCAL_RANK``, ``WORLD_SIZE`` as torchrun sets them).
        device_count: the CUDA devices of this machine.

    Raises:
        ValueError: an explicit ``cuda:N`` under several processes, or a ``LOCAL_RANK`` beyond
            ``device_count``.
    """
    device = torch.device(device)
    if device.type != "cuda":
        return device
    world = _env_int(env, "WORLD_SIZE", 1)
    local_rank = _env_int(env, "LOCAL_RANK", 0)
    if device.index is not None:
        if world > 1:
            raise ValueError(
                f"device {str(device)!r} names one GPU but WORLD_SIZE is {world}; pass 'cuda' "
                "so that each rank uses cuda:LOCAL_RANK"
            )
        index = device.index
    else:
        index = local_rank
    if not 0 <= index < device_count:
        raise ValueError(
            f"rank device cuda:{index} (LOCAL_RANK={local_rank}) needs more than the "
            f"{device_count} CUDA device(s) of this machine; run at most {device_count} processes"
        )
    return torch.device("cuda", index)


def autocast(device: torch.device | str, *, enabled: bool) -> AbstractContextManager:
    """bfloat16 autocast on ``device``'s type (a no-op when not ``enabled``)."""
    return torch.autocast(
        device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=enabled
    )


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, not the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@contextlib.contextmanager
def cpu_threads(n: int | None = None) -> Iterator[int]:
    """Run the block with ``n`` torch intra-op threads (default: every available core) and
    restore the previous count after it, also on error.

    DDP training is launched with ``OMP_NUM_THREADS=1`` (one thread per process); stages that
    run in a single process before it (pre-training the frozen priors, caching features) would
    otherwise leave the other cores idle.
    """
    n = available_cores() if n is None else n
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"cpu_threads: n must be a positive int; got {n!r}")
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(before)


def to_device(tree: Any, device: torch.device | str) -> Any:
    """``tree`` with every tensor (in nested dicts, lists and tuples) moved to ``device``;
    other values (generators, strings) are left as they are."""
    if isinstance(tree, torch.Tensor):
        return tree.to(device)
    if isinstance(tree, dict):
        return {k: to_device(v, device) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(to_device(v, device) for v in tree)
    return tree
