"""Worker processes that do not outlive the process that started them.

Collection and evaluation run their episodes in ``spawn`` worker processes (no inherited GL
context or thread pool). A pool's ``with`` block terminates its workers when the parent leaves
it normally or by an exception, but not when the parent is killed (``kill``, a job scheduler's
time limit, an out-of-memory kill): the workers then run on, orphaned, and take the cores of
whatever runs next. :func:`spawn_pool` and :func:`spawn_executor` start workers that Linux
terminates (``SIGTERM``) as soon as their parent dies, by any signal; elsewhere they behave as
the standard library's.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import multiprocessing.pool
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent: int) -> None:
    """Worker initializer: have the kernel send this process ``SIGTERM`` when its parent
    exits, and exit now if ``parent`` (the starter's pid) is already gone. No-op off Linux."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


def spawn_pool(processes: int) -> multiprocessing.pool.Pool:
    """A ``spawn`` :class:`multiprocessing.pool.Pool` of ``processes`` workers that die with
    this process."""
    if processes < 1:
        raise ValueError(f"processes must be >= 1; got {processes}")
    ctx = mp.get_context("spawn")
    return ctx.Pool(processes, initializer=die_with_parent, initargs=(os.getpid(),))


def spawn_executor(workers: int) -> ProcessPoolExecutor:
    """A ``spawn`` :class:`~concurrent.futures.ProcessPoolExecutor` of ``workers`` processes
    that die with this process."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    return ProcessPoolExecutor(
        workers,
        mp_context=mp.get_context("spawn"),
        initializer=die_with_parent,
        initargs=(os.getpid(),),
    )
