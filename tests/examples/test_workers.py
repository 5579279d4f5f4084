"""Worker pools: the workers die with the process that started them, however it dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from examples.workers import spawn_executor, spawn_pool

ROOT = Path(__file__).resolve().parents[2]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")  # a zombie has exited; only its reaping is left


# A parent that starts two workers, keeps them busy, prints their pids and waits to be killed.
PARENT = """
import os, sys, time
from examples.workers import spawn_executor, spawn_pool

def pid(_):
    time.sleep(0.2)  # long enough that both workers take a share
    return os.getpid()

if __name__ == "__main__":
    if sys.argv[1] == "pool":
        pool = spawn_pool(2)
        pids = set(pool.map(pid, range(8), chunksize=1))
    else:
        pool = spawn_executor(2)
        pids = set(pool.map(pid, range(8)))
    busy = [pool.apply_async(time.sleep, (600,)) for _ in range(2)] if sys.argv[1] == "pool" else [
        pool.submit(time.sleep, 600) for _ in range(2)
    ]
    time.sleep(1.0)  # both workers are inside a long task, not waiting on the queue
    print(" ".join(map(str, sorted(pids))), flush=True)
    time.sleep(600)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize("kind", ["pool", "executor"])
def test_workers_die_when_their_parent_is_killed(kind, tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, str(script), kind], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert pids and all(_alive(p) for p in pids), pids
        proc.send_signal(signal.SIGKILL)  # no cleanup runs in the parent
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in pids), f"orphaned workers {pids}"
    finally:
        proc.kill()


def test_pool_sizes_are_checked():
    with pytest.raises(ValueError, match="processes must be >= 1; got 0"):
        spawn_pool(0)
    with pytest.raises(ValueError, match="workers must be >= 1; got 0"):
        spawn_executor(0)
