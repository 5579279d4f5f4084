"""The test command's control flow (`scripts/test.sh`), run on stand-ins for the tools it calls.

The script is copied into a folder whose `scripts/setup*.sh` and `.venv/bin/*` are small shell
stand-ins, so these tests check its exit status and its background install, not the tools.
"""

import shutil
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _stand_in(path: Path, body: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("#!/usr/bin/env bash\n" + body + "\n")
    path.chmod(0o755)


def _tree(
    tmp_path: Path,
    *,
    setup_fails: bool = False,
    libero_body: str = "exit 0",
    lerobot_body: str = "exit 0",
    check_body: str = 'echo "check $*" >> calls.log',
) -> Path:
    (tmp_path / "scripts").mkdir()
    shutil.copy(ROOT / "scripts" / "test.sh", tmp_path / "scripts" / "test.sh")
    _stand_in(tmp_path / "scripts" / "setup.sh", "exit 3" if setup_fails else "exit 0")
    _stand_in(tmp_path / "scripts" / "setup_libero.sh", libero_body)
    _stand_in(tmp_path / "scripts" / "setup_lerobot.sh", lerobot_body)
    _stand_in(tmp_path / ".venv-lerobot" / "bin" / "python", check_body)
    _stand_in(tmp_path / ".venv" / "bin" / "ruff", "exit 0")
    _stand_in(tmp_path / ".venv" / "bin" / "mkdocs", 'echo "mkdocs $*" >> calls.log')
    _stand_in(tmp_path / ".venv" / "bin" / "python", 'echo "python $*" >> calls.log')
    return tmp_path


def _run(tree: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", "scripts/test.sh", "tests/x.py"],
        cwd=tree,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_a_passing_run_exits_0_after_every_phase(tmp_path):
    tree = _tree(tmp_path)
    done = _run(tree)
    assert done.returncode == 0, done.stderr
    phases = [line.split(":")[0] for line in done.stdout.splitlines() if line.startswith("[test]")]
    assert phases == [
        "[test] setup",
        "[test] lint",
        "[test] tests",
        "[test] lerobot",
        "[test] docs",
    ]
    calls = (tree / "calls.log").read_text().splitlines()
    assert calls[0].startswith("python -m pytest") and calls[0].endswith("tests/x.py")
    assert calls[1] == "check plugins/lerobot_policy_aml_g3t/check_plugin.py"
    # --quiet would hide the warnings that --strict must turn into a failure
    assert calls[2].startswith("mkdocs build --strict") and "--quiet" not in calls[2]
    assert calls[3].startswith("python scripts/docs_check.py")


@pytest.mark.parametrize(
    ("lerobot_body", "check_body", "shown"),
    [
        ('echo "no torch 2.10 wheel"; exit 1', "exit 0", "setup_lerobot.sh failed"),
        ("exit 0", 'echo "policy type aml_g3t unknown"; exit 1', "policy type aml_g3t unknown"),
    ],
)
def test_a_failed_lerobot_install_or_check_fails_the_run(tmp_path, lerobot_body, check_body, shown):
    tree = _tree(tmp_path, lerobot_body=lerobot_body, check_body=check_body)
    done = _run(tree)
    assert done.returncode == 1 and shown in done.stderr
    calls = (tree / "calls.log").read_text().splitlines()
    assert not any(c.startswith("mkdocs") for c in calls)  # the docs did not run after it


def test_a_failed_libero_install_fails_the_run_and_prints_its_log(tmp_path):
    tree = _tree(tmp_path, libero_body='echo "no wheel for mujoco"; exit 1')
    done = _run(tree)
    assert done.returncode == 1
    assert "no wheel for mujoco" in done.stderr
    assert "setup_libero.sh --sim-only failed" in done.stderr
    assert not (tree / "calls.log").exists()  # no tests ran


def test_a_failed_setup_stops_the_background_installs(tmp_path):
    markers = [tmp_path / "libero_still_running", tmp_path / "lerobot_still_running"]
    tree = _tree(
        tmp_path,
        setup_fails=True,
        libero_body=f"sleep 2; touch {markers[0]}",
        lerobot_body=f"sleep 2; touch {markers[1]}",
    )
    started = time.monotonic()
    done = _run(tree)
    assert done.returncode == 3
    assert time.monotonic() - started < 2, "the run waited for a background install"
    time.sleep(3)
    assert not any(m.exists() for m in markers), "a background install outlived the failed setup"


@pytest.mark.parametrize("libero_body", ["exit 0", "sleep 1"])
def test_the_exit_status_does_not_depend_on_when_the_install_ends(tmp_path, libero_body):
    done = _run(_tree(tmp_path, libero_body=libero_body))
    assert done.returncode == 0, done.stderr
