"""`import aml` (and the other packages) must stay light: no simulator, HF or scene libraries."""

import subprocess
import sys

HEAVY = ("transformers", "diffusers", "mujoco", "trimesh", "matplotlib", "pytorch_kinematics")


def test_importing_the_packages_loads_no_heavy_dependency():
    code = (
        "import sys, aml, fusion, geometry; "
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
