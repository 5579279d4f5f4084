"""Import cost: seconds and modules of ``import torch``, then of each package on top of it.

Every measurement runs in a fresh interpreter (``sys.executable -c ...``): it counts
``sys.modules``, times ``import torch``, counts again, then times ``import <package>`` and counts
again, so a package's cost is what it adds to a process that already holds torch (every user of
these packages does). Medians over ``--runs`` interpreters per package; torch's row pools the
interpreters of every package.

Run: ``python -m examples.benchmarks.import_time [--quick] [--out DIR] [--runs N]``.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

from examples.harness import finish, parser, start
from examples.tables import markdown_table

PACKAGES = ("aml", "g3t", "fusion", "geometry")

_PROBE = """
import json, sys, time
n_start = len(sys.modules)
t0 = time.perf_counter()
import torch
t1 = time.perf_counter()
n_torch = len(sys.modules)
{package_import}
t2 = time.perf_counter()
print(json.dumps({{"torch_s": t1 - t0, "package_s": t2 - t1, "start_modules": n_start,
                  "torch_modules": n_torch, "modules": len(sys.modules)}}))
"""


def measure(package: str) -> dict[str, float]:
    """One fresh interpreter: ``torch_s``, ``package_s`` (on top of torch), and the number of
    modules at the start (``start_modules``), after torch (``torch_modules``) and at the end
    (``modules``)."""
    if not package.isidentifier():
        raise ValueError(f"package must be a top-level module name; got {package!r}")
    code = _PROBE.format(package_import=f"import {package}")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False, timeout=300
    )
    if out.returncode != 0:
        raise RuntimeError(f"import {package} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(runs: int, packages: tuple[str, ...] = PACKAGES) -> list[dict[str, Any]]:
    """Rows for ``torch`` alone and each package on top of torch (medians of ``runs``)."""
    if runs < 1:
        raise ValueError(f"runs must be >= 1; got {runs}")
    if not packages:
        raise ValueError("packages must name at least one package; got none")
    samples = {package: [measure(package) for _ in range(runs)] for package in packages}
    pooled = [r for runs_of in samples.values() for r in runs_of]
    rows = [
        {
            "import": "torch",
            "seconds": statistics.median(r["torch_s"] for r in pooled),
            "seconds_runs": [r["torch_s"] for r in pooled],
            "modules": statistics.median(r["torch_modules"] - r["start_modules"] for r in pooled),
            "modules_total": statistics.median(r["torch_modules"] for r in pooled),
        }
    ]
    for package, runs_of in samples.items():
        rows.append(
            {
                "import": package,
                "on_top_of": "torch",
                "seconds": statistics.median(r["package_s"] for r in runs_of),
                "seconds_runs": [r["package_s"] for r in runs_of],
                "modules": statistics.median(r["modules"] - r["torch_modules"] for r in runs_of),
                "modules_total": statistics.median(r["modules"] for r in runs_of),
            }
        )
    return rows


def format_table(rows: list[dict[str, Any]], runs: int) -> str:
    cells = [
        [
            f"`import {r['import']}`" + (" after torch" if "on_top_of" in r else ""),
            f"{r['seconds']:.3f}",
            f"{r['modules']:.0f}",
        ]
        for r in rows
    ]
    header = ["import", f"seconds (median of {runs} per package)", "modules added"]
    return markdown_table(header, cells) + "\n"


def plot(doc: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    rows = doc["results"]["rows"]
    fig, ax = plt.subplots(figsize=(6, 2.5))
    ax.barh([r["import"] for r in rows], [r["seconds"] for r in rows], color="C0")
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("seconds (torch alone; the packages on top of torch)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; returns the document written to ``<out>/results.json``."""
    ap = parser("import_time", __doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="fresh interpreters per package")
    ap.add_argument("--packages", nargs="+", default=list(PACKAGES))
    args = ap.parse_args(argv)
    if args.quick:
        args.runs, args.packages = 1, ["aml"]
    t0 = start(args)
    rows = run(args.runs, tuple(args.packages))
    table = format_table(rows, args.runs)
    return finish("import_time", args, argv, {"rows": rows}, table=table, started=t0, plot=plot)


if __name__ == "__main__":
    main()
