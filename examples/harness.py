"""The shape every benchmark and study shares: its flags, its output folder, its resumable units.

A benchmark builds its parser with :func:`parser`, runs, and hands its results to
:func:`finish`, which writes ``<out>/results.json`` with exactly the keys ``command`` (the argv),
``config`` (the parsed arguments), ``environment`` (:func:`environment`), ``results`` and
``seconds``, plus ``table.md`` and ``plot.png``. Studies made of independent configurations
compute each one through :func:`unit`, which stores it under ``<out>/units/`` as it finishes,
so a killed run recomputes only the missing ones.

``seconds`` is this invocation's wall time: a run that resumes from stored units counts only
the units it computed (a report rebuilt from every unit takes seconds). A study's own cost is
in its units, where it records one (e.g. the ablation's ``train_seconds``).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from examples.devices import default_device
from geometry.io.atomic import atomic_write, read_json, write_json

__all__ = [
    "default_device",
    "environment",
    "finish",
    "matmul_gflops",
    "parser",
    "start",
    "synchronize",
    "unit",
]

KEYS = ("command", "config", "environment", "results", "seconds")


def module_of(name: str) -> str:
    """The module of study or benchmark ``name``: ``examples.studies.<name>`` (the paper's
    claims) or ``examples.benchmarks.<name>`` (speed and memory)."""
    import importlib.util

    study = f"examples.studies.{name}"
    return study if importlib.util.find_spec(study) is not None else f"examples.benchmarks.{name}"


def parser(
    name: str,
    doc: str,
    *,
    seeds: int | None = None,
    batch_size: int | list[int] | None = None,
    threads: int | None = None,
    device: bool = False,
) -> argparse.ArgumentParser:
    """The shared flags: ``--out`` (default ``outputs/benchmarks/<name>``), ``--quick``,
    ``--threads``, and, for benchmarks that have them, ``--seeds``, ``--batch-size`` (a list
    when the default is one) and ``--device``.

    Args:
        name: the benchmark's module name.
        doc: the module docstring; its first line is the description.
        seeds: default number of seeds (``0 .. seeds - 1``); ``None``: no ``--seeds``.
        batch_size: default batch size, or a list of sizes to sweep; ``None``: no flag.
        threads: default torch threads; ``None`` keeps torch's.
        device: whether the benchmark runs on ``--device`` (default :func:`default_device`).
    """
    ap = argparse.ArgumentParser(prog=f"python -m {module_of(name)}", description=doc)
    ap.add_argument("--out", type=Path, default=Path("outputs/benchmarks") / name)
    ap.add_argument("--quick", action="store_true", help="the tiny CI version (seconds)")
    ap.add_argument("--threads", type=int, default=threads, help="torch threads")
    if seeds is not None:
        ap.add_argument("--seeds", type=int, default=seeds, help="seeds 0 .. SEEDS-1")
    if isinstance(batch_size, list):
        ap.add_argument("--batch-size", type=int, nargs="+", default=batch_size)
    elif batch_size is not None:
        ap.add_argument("--batch-size", type=int, default=batch_size)
    if device:
        ap.add_argument("--device", default=default_device(), help="cpu or cuda")
    return ap


def start(args: argparse.Namespace) -> float:
    """Check the shared flags, apply ``--threads`` and return the start time (``perf_counter``).

    Raises:
        ValueError: for ``--threads``, ``--seeds`` or a ``--batch-size`` below 1, or a
            ``--device`` that is not ``cpu`` / ``cuda[:i]`` or names a GPU that is not there.
    """
    for flag in ("threads", "seeds", "batch_size"):
        value = getattr(args, flag, None)
        values = value if isinstance(value, list) else [value]
        if value is not None and (not values or min(values) < 1):
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1; got {value}")
    device = getattr(args, "device", None)
    if device is not None:
        try:
            kind = torch.device(device).type
        except RuntimeError:
            kind = None
        if kind not in ("cpu", "cuda"):
            raise ValueError(f"--device must be cpu or cuda[:i]; got {device!r}")
        if kind == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"--device {device} needs a visible GPU; none is (use --device cpu)")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    return time.perf_counter()


def synchronize(device: str | torch.device) -> None:
    """Wait for the device's queued work (a no-op on CPU), so wall-clock times are real."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def matmul_gflops(
    *, size: int, dtype: torch.dtype, device: str | torch.device = "cpu", repeats: int = 3
) -> float:
    """Best-of-``repeats`` rate of a square ``size`` matmul, in GFLOP/s (``2 size^3`` FLOPs)."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=g).to(device=device, dtype=dtype)
    b = torch.randn(size, size, generator=g).to(device=device, dtype=dtype)
    a @ b  # warm-up
    best = float("inf")
    for _ in range(repeats):
        synchronize(device)
        t0 = time.perf_counter()
        a @ b
        synchronize(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * size**3 / best / 1e9


def _processor() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


#: the CPU features that decide which matmul kernels run (``/proc/cpuinfo`` names)
CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16")


def cpu_flags() -> list[str]:
    """Which of :data:`CPU_FLAGS` this CPU has (empty where ``/proc/cpuinfo`` is absent)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [f for f in CPU_FLAGS if f in have]
    except OSError:
        pass
    return []


def environment(*, device: str = "cpu", matmul_size: int = 1024) -> dict[str, Any]:
    """Versions, threads, the CPU and its features, the device and its measured fp32 and bf16
    matmul rates (GFLOP/s)."""
    env: dict[str, Any] = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "processor": _processor(),
        "cpu_flags": cpu_flags(),
        "threads": torch.get_num_threads(),
        "device": str(device),
        "matmul_size": matmul_size,
        "matmul_gflops": {
            name: matmul_gflops(size=matmul_size, dtype=getattr(torch, name), device=device)
            for name in ("float32", "bfloat16")
        },
    }
    if torch.device(device).type == "cuda":
        env["device_name"] = torch.cuda.get_device_name(device)
    if hasattr(os, "getloadavg"):
        env["load_average"] = list(os.getloadavg())
    return env


def _jsonable(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def unit(out: Path, key: str, config: dict[str, Any], compute: Callable[[], dict]) -> dict:
    """One resumable configuration: ``<out>/units/<key>.json`` if it holds a result for the same
    ``config``, else ``compute()``, stored atomically before it is returned.

    Raises:
        ValueError: if ``key`` is not a plain file name.
    """
    if not key or Path(key).name != key or key.startswith("."):
        raise ValueError(f"unit key must be a plain file name; got {key!r}")
    path = Path(out) / "units" / f"{key}.json"
    config = _jsonable(config)
    if path.exists():
        stored = read_json(path)
        if stored.get("config") == config:
            return stored["result"]
    result = _jsonable(compute())
    write_json(path, {"config": config, "result": result})
    return result


def finish(
    name: str,
    args: argparse.Namespace,
    argv: list[str] | None,
    results: dict[str, Any],
    *,
    table: str,
    started: float,
    plot: Callable[[dict[str, Any], Path], None] | None = None,
    matmul_size: int | None = None,
) -> dict[str, Any]:
    """Print ``table``, write ``results.json``, ``table.md`` and ``plot.png`` under ``args.out``.

    Args:
        name: the benchmark's module name.
        args: the parsed arguments (``out``, ``quick``, optionally ``device``).
        argv: the arguments ``main`` was called with (``None``: ``sys.argv[1:]``).
        results: the benchmark's results (JSON-serialisable).
        table: the Markdown table.
        started: ``time.perf_counter()`` at the start of the run.
        plot: ``(document, path) -> None`` drawing ``plot.png``; called with matplotlib
            importable, skipped (with a note) when it is not installed.
        matmul_size: the environment's matmul size (default 1024, 256 with ``--quick``).

    Returns:
        The document written to ``results.json``.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    device = getattr(args, "device", "cpu")
    size = matmul_size or (256 if args.quick else 1024)
    seconds = time.perf_counter() - started  # the run itself, not the environment's matmuls
    doc = {
        "command": ["python", "-m", module_of(name), *argv],
        "config": _jsonable(vars(args)),
        "environment": environment(device=device, matmul_size=size),
        "results": _jsonable(results),
        "seconds": seconds,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(table)
    write_json(out / "results.json", doc)
    text = table if table.endswith("\n") else table + "\n"
    atomic_write(out / "table.md", lambda tmp: Path(tmp).write_text(text))
    written = ["results.json", "table.md"]
    if plot is not None:
        try:
            import matplotlib
        except ImportError:
            print("matplotlib not installed (the 'plot' extra): no plot.png", file=sys.stderr)
        else:
            matplotlib.use("Agg")
            plot(doc, out / "plot.png")
            written.append("plot.png")
    print(f"wrote {out}/: {', '.join(written)}")
    return read_json(out / "results.json")
