"""One trainer at a time in a run folder: an exclusive lock on ``RUN/.lock`` that names its holder.

The lock is an ``flock`` on the file, so it is released by the kernel when the holder exits,
however it exits (a kill leaves no stale lock). While held, the file names the holder (pid, host,
start time, command line), and a second trainer on the same folder is refused with that name.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from types import TracebackType

__all__ = ["RunInUseError", "RunLock"]

LOCK_NAME = ".lock"


class RunInUseError(RuntimeError):
    """Another process holds the run folder's lock."""


class RunLock:
    """``with RunLock(run):`` holds ``run``'s lock for the block.

    Raises:
        RunInUseError: another process holds it, naming that process.
    """

    def __init__(self, run: str | os.PathLike) -> None:
        self.path = Path(run) / LOCK_NAME
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read(fd)
            os.close(fd)
            raise RunInUseError(
                f"{self.path.parent} is in use by another trainer ({holder}); wait for it to "
                "finish or stop it, or use another --run-dir"
            ) from None
        holder = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%d %H:%M:%S %z"),
            "command": " ".join(sys.argv),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
        self._fd = fd
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.ftruncate(fd, 0)  # the holder's name goes with the hold
            os.close(fd)  # releases the flock


def _read(fd: int) -> str:
    try:
        holder = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return (
            f"pid {holder['pid']} on {holder['host']} since {holder['since']}: {holder['command']}"
        )
    except (ValueError, KeyError, TypeError):
        return "a process that has not named itself yet"
