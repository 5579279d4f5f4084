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


# The example's layers: data sets and policies run without a simulator, a study or a trainer.
SIMULATORS = ("mujoco", "metaworld", "gymnasium", "robosuite", "libero")
#: what of ``examples`` each layer may load (prefixes); Meta-World's task catalogue is data only
EXAMPLE_LAYERS = {
    "examples.datasets": ("examples.datasets", "examples.workers", "examples.envs.metaworld.tasks"),
    "examples.policies": (
        "examples.policies",
        "examples.datasets",
        "examples.workers",
        "examples.envs.metaworld.tasks",
    ),
}
_LAYER_PROBE = """
import importlib, json, pkgutil, sys
import torch
out = {{}}
for layer in {layers!r}:
    package = importlib.import_module(layer)
    names = [layer] + [m.name for m in pkgutil.walk_packages(package.__path__, layer + ".")]
    for target in names:
        for name in [m for m in sys.modules if m.split(".")[0] in {project!r}]:
            del sys.modules[name]
        importlib.import_module(target)
        out[target] = sorted(
            m for m in sys.modules
            if m.startswith("examples.") or m.split(".")[0] in {simulators!r}
        )
print(json.dumps(out))
"""


def test_datasets_and_policies_import_no_simulator_study_or_trainer():
    code = _LAYER_PROBE.format(layers=tuple(EXAMPLE_LAYERS), project=PROJECT, simulators=SIMULATORS)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    found = json.loads(out.stdout.strip().splitlines()[-1])
    assert "examples.policies.multiview.semantic_hf" in found  # every module was probed
    for target, modules in found.items():
        allowed = EXAMPLE_LAYERS[
            next(layer for layer in EXAMPLE_LAYERS if target.startswith(layer))
        ]
        packages = {"examples.envs", "examples.envs.metaworld"}  # docstrings only
        bad = [m for m in modules if not m.startswith("examples.")]
        bad += [m for m in modules if m.startswith("examples.") and not m.startswith(allowed)]
        bad = [m for m in bad if m not in packages]
        assert bad == [], (target, bad)


def _private_imports_across_folders(root) -> list[str]:
    """``from examples.X import _name`` where the importer lives in another folder than X."""
    import ast

    found = []
    for path in sorted(root.rglob("*.py")):
        importer = path.relative_to(root.parent).with_suffix("")
        for node in ast.walk(ast.parse(path.read_text())):
            if not (
                isinstance(node, ast.ImportFrom) and (node.module or "").startswith("examples")
            ):
                continue
            source = node.module.split(".")
            folder = (
                source[:-1]
                if (root.parent / "/".join(source)).with_suffix(".py").exists()
                else source
            )
            for alias in node.names:
                if alias.name.startswith("_") and list(importer.parts[:-1]) != folder:
                    found.append(f"{importer}: {node.module}.{alias.name}")
    return found


def test_nothing_imports_a_private_name_across_folders(tmp_path):
    from pathlib import Path

    examples = Path(__file__).resolve().parents[1] / "examples"
    assert _private_imports_across_folders(examples) == []
    # the checker sees one when there is one
    (tmp_path / "examples" / "a").mkdir(parents=True)
    (tmp_path / "examples" / "b.py").write_text("_x = 1\n")
    (tmp_path / "examples" / "a" / "c.py").write_text("from examples.b import _x\n")
    assert _private_imports_across_folders(tmp_path / "examples") == ["examples/a/c: examples.b._x"]
