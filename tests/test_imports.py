"""Import hygiene: the packages load no heavy optional dependency, and depend only on geometry.

One subprocess imports torch once, then each target in turn; before each target every module
of this project is dropped from ``sys.modules``, so the target and what it imports execute
afresh and whatever they load is attributed to them.
"""

import json
import subprocess
import sys

HEAVY = (
    "timm",
    "torchvision",
    "transformers",
    "diffusers",
    "matplotlib",
    "mujoco",
    "trimesh",
    "huggingface_hub",
    "pytorch_kinematics",
    "examples",
)
PROJECT = ("aml", "g3t", "fusion", "geometry", "examples")
# what each target may load of this project (besides itself)
ALLOWED = {
    "aml": {"aml", "geometry"},
    "g3t": {"g3t", "geometry"},
    "fusion": {"fusion", "geometry"},
    "geometry": {"geometry"},
    "geometry.sim": {"geometry"},
    "geometry.adapters": {"geometry"},
    "geometry.io": {"geometry"},
    "geometry.depth": {"geometry"},
    "geometry.layers": {"geometry"},
}

_PROBE = """
import importlib, json, sys
import torch
project, heavy = {project!r}, {heavy!r}
out = {{}}
for target in {targets!r}:
    for name in [m for m in sys.modules if m.split(".")[0] in project]:
        del sys.modules[name]
    importlib.import_module(target)
    top = {{m.split(".")[0] for m in sys.modules}}
    out[target] = {{"project": sorted(top & set(project)), "heavy": sorted(top & set(heavy))}}
print(json.dumps(out))
"""


def loaded_by(targets) -> dict:
    """``{target: {"project": [...], "heavy": [...]}}``: top-level names loaded by each."""
    code = _PROBE.format(project=PROJECT, heavy=HEAVY, targets=tuple(targets))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_packages_import_light_and_only_geometry():
    # the last target is a control: the checker must see what a heavy import loads
    found = loaded_by([*ALLOWED, "examples.policies.multiview.encoders"])
    for target, allowed in ALLOWED.items():
        assert found[target]["heavy"] == [], (target, found[target])
        assert set(found[target]["project"]) <= allowed, (target, found[target])
    assert {"timm", "examples"} <= set(found["examples.policies.multiview.encoders"]["heavy"])
    assert {"examples", "geometry"} <= set(found["examples.policies.multiview.encoders"]["project"])
