"""The locked environments: the setups install exactly `requirements/*.txt`, and nothing else.

`scripts/lock.sh` freezes each environment into a lock file; `scripts/setup.sh` and
`scripts/setup_libero.sh` install it with `--no-deps` (`scripts/install_locked.sh`). These tests
check the three links of that chain: every lock line pins one version; every requirement of the
project's and LIBERO's top-level requirements, followed through the installed packages' own
metadata, is named by the lock at a version that satisfies it (so a new dependency that the lock
lacks fails here, not on a fresh machine); each environment that exists holds exactly its lock;
and the setup scripts, run on stand-ins, install nothing but the lock and the project itself.
"""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCKS = {
    "main": ROOT / "requirements" / "main.txt",
    "libero-sim": ROOT / "requirements" / "libero-sim.txt",
    "libero": ROOT / "requirements" / "libero.txt",
    "lerobot": ROOT / "requirements" / "lerobot.txt",
}
PROJECT = "aml-g3t"
# installed editable beside the project in .venv-lerobot, never from a lock
EDITABLE = {PROJECT, "lerobot-policy-aml-g3t"}
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)$")

# Run inside an environment's interpreter: every distribution, its version and requirements.
_DUMP = """
import json, importlib.metadata as m
print(json.dumps({d.metadata["Name"]: [d.version, d.requires or []] for d in m.distributions()}))
"""


def read_lock(path: Path) -> dict[str, str]:
    """``{canonical name: version}`` of a lock file; raises on a line that pins nothing."""
    pins: dict[str, str] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        match = PIN.match(line)
        if match is None:
            raise ValueError(f"{path.name}:{number}: {line!r} is not `name==version`")
        name = canonicalize_name(match[1])
        if name in pins:
            raise ValueError(f"{path.name}:{number}: {name} is pinned twice")
        pins[name] = match[2]
    return pins


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _roots(lock: str) -> list[tuple[Requirement, str | None]]:
    """The top-level requirements the setup resolves for ``lock``, each with the extra (if
    any) that activates it."""
    project = _pyproject()
    if lock == "main":
        roots = [(Requirement(r), None) for r in project["dependencies"]]
        for extra, reqs in project["optional-dependencies"].items():
            roots += [(Requirement(r), extra) for r in reqs]
        return roots

    def read_in(path: Path) -> list[str]:
        lines = []
        for line in path.read_text().splitlines():
            line = line.split("#")[0].strip()
            if line.startswith("-r "):
                lines += read_in(path.parent / line[3:].strip())
            elif line:
                lines.append(line)
        return lines

    reqs = read_in(ROOT / "requirements" / f"{lock}.in")
    if lock in ("libero", "lerobot"):
        reqs += project["dependencies"]  # the setup installs the project (core) too
    if lock == "lerobot":  # and the plugin
        plugin = ROOT / "plugins" / "lerobot_policy_aml_g3t" / "pyproject.toml"
        reqs += tomllib.loads(plugin.read_text())["project"]["dependencies"]
    return [(Requirement(r), None) for r in reqs]


def unlocked(lock: str, pins: dict[str, str], metadata: dict[str, list[str]]) -> list[str]:
    """Every requirement reachable from ``lock``'s roots that ``pins`` does not satisfy.

    ``metadata`` maps a canonical name to its ``Requires-Dist`` lines. A requirement whose
    marker is false (another platform or Python, an extra nobody asked for) is skipped.
    """
    problems: list[str] = []
    seen: set[tuple[str, frozenset]] = set()
    queue = [(req, extra, "the setup") for req, extra in _roots(lock)]
    while queue:
        req, extra, parent = queue.pop()
        if req.marker is not None and not req.marker.evaluate({"extra": extra or ""}):
            continue
        name = canonicalize_name(req.name)
        if name in EDITABLE:
            continue
        version = pins.get(name)
        if version is None:
            problems.append(f"{req} (required by {parent}) is not in the lock")
            continue
        if not req.specifier.contains(Version(version), prereleases=True):
            problems.append(f"{req} (required by {parent}) but the lock pins {name}=={version}")
        key = (name, frozenset(req.extras))
        if key in seen:
            continue
        seen.add(key)
        for line in metadata.get(name, []):
            sub = Requirement(line)
            if sub.marker is None or any(
                sub.marker.evaluate({"extra": e}) for e in ("", *sorted(req.extras))
            ):
                sub.marker = None  # evaluated here, with the extras this package was asked for
                queue.append((sub, None, f"{name}=={version}"))
    return problems


def _environment(python: Path) -> dict[str, tuple[str, list[str]]]:
    done = subprocess.run(
        [str(python), "-c", _DUMP], capture_output=True, text=True, check=True, timeout=120
    )
    return {canonicalize_name(k): (v[0], v[1]) for k, v in json.loads(done.stdout).items()}


def _venv_for(lock: str) -> Path | None:
    """The interpreter of the environment that holds ``lock``, if it exists here."""
    venv = ROOT / {"main": ".venv", "lerobot": ".venv-lerobot"}.get(lock, ".venv-libero")
    python = venv / "bin" / "python"
    if not python.exists():
        return None
    if lock.startswith("libero"):  # .venv-libero holds one of its two locks: its stamp says which
        mode = "full" if lock == "libero" else "--sim-only"
        if not list(venv.glob(f".installed-*-{mode}")):
            return None
    return python


@pytest.mark.parametrize("lock", sorted(LOCKS))
def test_every_lock_line_pins_one_version(lock):
    pins = read_lock(LOCKS[lock])
    assert len(pins) > 10
    assert PROJECT not in pins, "the project is installed editable, not from the lock"
    for tool in ("pip", "setuptools"):
        assert tool in pins, f"{LOCKS[lock].name} must pin {tool} (the setup installs it first)"


def test_the_lock_reader_refuses_what_pins_nothing(tmp_path):
    for line in ("numpy>=1.26", "numpy", "numpy @ file:///tmp/numpy.whl", "numpy==1.0 ; x"):
        path = tmp_path / "lock.txt"
        path.write_text(f"# header\npip==26.0\n{line}\n")
        with pytest.raises(ValueError, match=":3: "):
            read_lock(path)
    path.write_text("Numpy==1.0\nnumpy==2.0\n")
    with pytest.raises(ValueError, match="pinned twice"):
        read_lock(path)


@pytest.mark.parametrize("lock", sorted(LOCKS))
def test_every_requirement_is_named_by_the_lock(lock):
    python = _venv_for(lock)
    if python is None:
        pytest.skip(f"the environment of {LOCKS[lock].name} is not installed here")
    env = _environment(python)
    problems = unlocked(lock, read_lock(LOCKS[lock]), {k: v[1] for k, v in env.items()})
    assert not problems, "\n".join(problems)


def test_a_requirement_the_lock_lacks_is_found(monkeypatch):
    """The walk above catches a new dependency, a missing transitive one and a bad version."""
    pins = {"torch": "2.14.1", "einops": "0.8.1", "filelock": "3.0"}
    metadata = {"torch": ["filelock", "sympy>=1.13", 'nvidia-x ; platform_system == "Nope"']}
    fake = {"dependencies": ["torch>=2.4", "einops>=0.9"], "optional-dependencies": {}}
    monkeypatch.setattr(sys.modules[__name__], "_pyproject", lambda: fake)
    problems = unlocked("main", pins, metadata)
    assert any(p.startswith("einops>=0.9") and "pins einops==0.8.1" in p for p in problems)
    assert any(p.startswith("sympy>=1.13 (required by torch==2.14.1)") for p in problems)
    assert not any("nvidia" in p or "filelock" in p for p in problems)
    assert len(problems) == 2


@pytest.mark.parametrize("lock", sorted(LOCKS))
def test_the_environment_holds_exactly_its_lock(lock):
    python = _venv_for(lock)
    if python is None:
        pytest.skip(f"the environment of {LOCKS[lock].name} is not installed here")
    installed = {k: v[0] for k, v in _environment(python).items() if k not in EDITABLE}
    pins = read_lock(LOCKS[lock])
    assert {k: v for k, v in installed.items() if pins.get(k) != v} == {}
    assert sorted(set(pins) - set(installed)) == []


def _stand_in(path: Path, body: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("#!/usr/bin/env bash\n" + body + "\n")
    path.chmod(0o755)


def _pip_calls(tmp_path: Path, script: str, *args: str, venv: str) -> list[str]:
    """Run ``script`` on a copy of the scripts with a stand-in interpreter; its pip calls."""
    shutil.copytree(ROOT / "scripts", tmp_path / "scripts")
    shutil.copytree(ROOT / "requirements", tmp_path / "requirements")
    shutil.copytree(ROOT / "plugins", tmp_path / "plugins")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    # `pip freeze` reports one package the lock does not name, which the setup must remove.
    _stand_in(
        tmp_path / venv / "bin" / "python",
        f'echo "$*" >> {tmp_path}/calls.log\n'
        'if [ "$1 $2 $3" = "-m pip freeze" ]; then echo "leftover==1.0"; fi',
    )
    done = subprocess.run(
        ["bash", f"scripts/{script}", *args], cwd=tmp_path, capture_output=True, text=True,
        timeout=60, env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return (tmp_path / "calls.log").read_text().splitlines()


@pytest.mark.parametrize(
    ("script", "args", "venv", "lock"),
    [
        ("setup.sh", (), ".venv", "main.txt"),
        ("setup_libero.sh", ("--sim-only",), ".venv-libero", "libero-sim.txt"),
        ("setup_libero.sh", (), ".venv-libero", "libero.txt"),
        ("setup_lerobot.sh", (), ".venv-lerobot", "lerobot.txt"),
    ],
)
def test_the_setup_installs_only_the_lock_and_the_project(tmp_path, script, args, venv, lock):
    calls = _pip_calls(tmp_path, script, *args, venv=venv)
    installs = [c for c in calls if c.startswith("-m pip install")]
    pin = next(line for line in (ROOT / "requirements" / lock).read_text().splitlines()
               if line.startswith("pip=="))  # fmt: skip
    assert installs[0] == f"-m pip install -q {pin}"
    locked = [c for c in installs[1:] if f"-r requirements/{lock}" in c]
    assert len(locked) == 1 and "--no-deps" in locked[0].split()
    rest = [c for c in installs[1:] if c not in locked]
    project = "-m pip install -q --no-deps --no-build-isolation -e ."
    if script == "setup_lerobot.sh":  # the project and its LeRobot plugin
        project += " -e plugins/lerobot_policy_aml_g3t"
    assert all(c == project for c in rest), rest
    assert len(rest) == (0 if args == ("--sim-only",) else 1)
    assert "-m pip uninstall -q -y leftover" in calls
    assert calls.index("-m pip check") > calls.index(installs[-1])
