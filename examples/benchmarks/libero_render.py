"""The LIBERO renderer: decimated render-only model against the simulator's full meshes.

For a task's init state (after the expert's settling steps), renders the four views and the
main depth with :class:`examples.envs.libero.render.LiberoRenderer` at the decimation budget and
with every mesh kept, and reports the milliseconds per frame (four views + depth, and main +
wrist alone), the faces drawn and the mean absolute pixel difference per view (grey levels of
255) and depth difference (mm). Runs in the LIBERO environment (``.venv-libero``).

Run: ``.venv-libero/bin/python -m examples.benchmarks.libero_render --out
docs/results/libero_render``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from examples.harness import finish, parser, start
from examples.tables import markdown_table

VIEWS = ("main", "wrist", "left", "right")


def build_parser():
    ap = parser("libero_render", __doc__)
    ap.add_argument("--tasks", nargs="+", default=["libero_object:0", "libero_spatial:0"])
    ap.add_argument("--frames", type=int, default=20, help="timed frames per renderer")
    ap.add_argument("--max-faces", type=int, default=1500)
    ap.add_argument("--image-size", type=int, default=128)
    return ap


def _time(renderer: Any, views: tuple[str, ...], frames: int) -> float:
    renderer.render(views)  # warm-up: uploads the meshes
    t0 = time.perf_counter()
    for _ in range(frames):
        renderer.render(views)
    return 1e3 * (time.perf_counter() - t0) / frames


def measure(spec: str, frames: int, rig: Any) -> tuple[dict[str, Any], np.ndarray]:
    from examples.envs.libero.env import LiberoEnv
    from examples.envs.libero.render import LiberoCameras, LiberoRenderer

    suite, task = spec.split(":")
    env = LiberoEnv(suite, int(task))
    env.reset(0)
    for _ in range(10):  # the expert's settling steps
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    row: dict[str, Any] = {"task": f"{suite}:{task}", "instruction": env.instruction}
    images = {}
    for name, budget in (("fast", rig.max_faces), ("full", 10**12)):
        t0 = time.perf_counter()
        r = LiberoRenderer(env, LiberoCameras(image_size=rig.image_size, max_faces=budget))
        row[f"{name}_build_s"] = time.perf_counter() - t0
        row[f"{name}_faces"] = r.decimation["faces_after"]
        row[f"{name}_ms_all"] = _time(r, (*VIEWS, "depth"), frames)
        row[f"{name}_ms_main_wrist"] = _time(r, ("main", "wrist"), frames)
        images[name] = r.render((*VIEWS, "depth"))
        r.close()
    for v in VIEWS:
        diff = images["fast"][v].astype(np.float64) - images["full"][v].astype(np.float64)
        row[f"diff_{v}"] = float(np.abs(diff).mean())
    depth = np.abs(images["fast"]["depth"] - images["full"]["depth"])
    row["diff_depth_mm"] = 1e3 * float(depth.mean())
    row["speedup_all"] = row["full_ms_all"] / row["fast_ms_all"]
    env.close()
    strip = np.concatenate(
        [np.concatenate([images[k][v] for v in VIEWS], 1) for k in ("fast", "full")], 0
    )
    return row, strip


def format_table(rows: list[dict[str, Any]]) -> str:
    header = ["task", "faces (fast / full)", "4 views + depth, ms (fast / full)", "speed-up"]
    header += ["main + wrist, ms (fast / full)", "pixel diff main / wrist / left / right"]
    header += ["depth diff"]
    cells = [
        [
            r["task"],
            f"{r['fast_faces']:,} / {r['full_faces']:,}",
            f"{r['fast_ms_all']:.1f} / {r['full_ms_all']:.1f}",
            f"{r['speedup_all']:.1f}x",
            f"{r['fast_ms_main_wrist']:.1f} / {r['full_ms_main_wrist']:.1f}",
            " / ".join(f"{r[f'diff_{v}']:.1f}" for v in VIEWS),
            f"{r['diff_depth_mm']:.1f} mm",
        ]
        for r in rows
    ]
    return markdown_table(header, cells) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from examples.envs.libero.render import LiberoCameras

    args = build_parser().parse_args(argv)
    if args.quick:
        args.tasks, args.frames = args.tasks[:1], 2
    started = start(args)
    rig = LiberoCameras(image_size=args.image_size, max_faces=args.max_faces)
    rows, strips = [], []
    for spec in args.tasks:
        row, strip = measure(spec, args.frames, rig)
        rows.append(row)
        strips.append(strip)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from PIL import Image

    Image.fromarray(np.concatenate(strips, 0)).save(out / "views.png")

    def plot(doc: dict[str, Any], path: Path) -> None:
        import matplotlib.pyplot as plt

        rs = doc["results"]["rows"]
        x = np.arange(len(rs))
        fig, ax = plt.subplots(figsize=(6, 3.2))
        ax.bar(x - 0.2, [r["fast_ms_all"] for r in rs], 0.4, label="decimated")
        ax.bar(x + 0.2, [r["full_ms_all"] for r in rs], 0.4, label="full meshes")
        ax.set_xticks(x, [r["task"] for r in rs])
        ax.set_ylabel("ms per frame (4 views + depth)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)

    return finish(
        "libero_render",
        args,
        argv,
        {"rows": rows, "rig": rig.to_dict()},
        table=format_table(rows),
        started=started,
        plot=plot,
    )


if __name__ == "__main__":
    main()
