"""The LIBERO example in the real simulator, run in LIBERO's own environment.

LIBERO pins MuJoCo 2.3.7 and numpy 1.26, so it lives in ``.venv-libero``
(``bash scripts/setup_libero.sh --sim-only``, which ``scripts/test.sh`` runs); this test drives
that interpreter and is skipped where the environment was not made.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PYTHON = ROOT / os.environ.get("LIBERO_VENV", ".venv-libero") / "bin" / "python"


@pytest.mark.skipif(not PYTHON.exists(), reason="no LIBERO environment (scripts/setup_libero.sh)")
@pytest.mark.parametrize(
    ("suite", "task", "start", "text"),
    [
        # the milk carton (task 7): the tallest object, grasped near its top, from a fresh
        # placement (where demonstrations start: examples.datasets.splits)
        ("libero_object", 7, ["--placement", "3"], "pick up the milk"),
        # a bowl beside the cabinet and the stove: fixtures, which LIBERO moves at every reset
        ("libero_spatial", 0, ["--init", "1"], "pick up the black bowl between the plate and"),
    ],
)
def test_the_expert_places_an_object_and_the_views_render(tmp_path, suite, task, start, text):
    out = tmp_path / "smoke.json"
    cmd = [str(PYTHON), "-m", "examples.envs.libero.smoke", "--suite", suite]
    cmd += ["--task", str(task), *start, "--frame-stride", "20"]
    env = {**os.environ, "MUJOCO_GL": "egl", "LIBERO_CONFIG_PATH": str(tmp_path / "cfg")}
    (tmp_path / "cfg").mkdir()
    done = subprocess.run([*cmd, "--out", str(out)], cwd=ROOT, env=env, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()[-3000:] + done.stdout.decode()[-2000:]
    report = json.loads(out.read_text())
    assert report["success"] and report["task"].startswith(text)
    assert report["reset_reproducible"] and report["env_protocol"]
    assert report["start"] == f"{start[0].removeprefix('--')}:{start[1]}"
    # the placed object moved, and not every other object with it (evaluate's failure kinds)
    assert report["goal"][0][1] in report["moved"], report["moved"]
    assert len(report["moved"]) < len(report["objects"]) / 2, report["moved"]
    phases = [p.split(":")[0] for p in report["phases"]]
    assert phases[:8] == [
        "settle",
        "above",
        "descend",
        "close",
        "lift",
        "carry",
        "lower",
        "release",
    ]
    shapes = report["image_shapes"]
    assert shapes == {v: [128, 128, 3] for v in ("main", "wrist", "left", "right")} | {
        "depth": [128, 128]
    }
    d = report["decimation"]
    assert d["meshes_simplified"] > 0 and d["faces_after"] < d["faces_before"] / 3
    print(json.dumps(report), file=sys.stderr)


@pytest.mark.skipif(not PYTHON.exists(), reason="no LIBERO environment (scripts/setup_libero.sh)")
def test_a_narrower_rim_opening_clears_the_drawer_wall_and_settings_must_match_to_resume(tmp_path):
    # LIBERO-Spatial task 4, init 0: the bowl nearly fills the drawer. With the hand fully
    # open the outer finger lands on the drawer's wall and the expert fails; opened to 6.5 cm
    # it reaches the rim. Recorded without images: a measurement of the expert.
    if subprocess.run([str(PYTHON), "-c", "import torch"], capture_output=True).returncode:
        pytest.skip("collect needs the full LIBERO environment (torch); this one is --sim-only")
    cmd = [
        str(PYTHON),
        "-m",
        "examples.envs.libero.collect",
        "--suite",
        "libero_spatial",
        "--quiet",
    ]
    cmd += ["--tasks", "4", "--episodes", "1", "--no-images", "--states", "init", "--out"]
    out = tmp_path / "rim"
    env = {**os.environ, "MUJOCO_GL": "egl", "LIBERO_CONFIG_PATH": str(tmp_path / "cfg")}
    (tmp_path / "cfg").mkdir()
    rim = ["--expert", "rim_opening=0.065", "--summary", str(tmp_path / "summary")]
    done = subprocess.run([*cmd, str(out), *rim], cwd=ROOT, env=env, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()[-3000:]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["views"] == [] and manifest["depth"] is False
    assert manifest["expert"] == {"rim_opening": 0.065} and manifest["images"] is False
    (episode,) = manifest["episodes"]
    assert episode["success"] and episode["num_frames"] == 0, episode["phases"]
    summary = json.loads((tmp_path / "summary" / "expert.json").read_text())
    assert summary["successes"] == 1 and summary["expert"] == {"rim_opening": 0.065}
    # the same init state with the hand fully open fails (a fresh folder) ...
    done = subprocess.run([*cmd, str(tmp_path / "open")], cwd=ROOT, env=env, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()[-3000:]
    (episode,) = json.loads((tmp_path / "open" / "manifest.json").read_text())["episodes"]
    assert not episode["success"] and "descend:81" in episode["phases"]
    # ... and a collection resumes only with the expert it was made with
    done = subprocess.run([*cmd, str(out)], cwd=ROOT, env=env, capture_output=True)
    assert done.returncode != 0 and b"collected with expert={'rim_opening': 0.065}" in done.stderr
