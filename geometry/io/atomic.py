"""Atomic writes of files and folders: build under a temporary name, fsync, rename into place.

A crash never leaves a half-written file under the real name, and every rename is followed by an
fsync of the folder that holds it, so a power loss cannot undo it. Temporaries are named
``.<name>.<pid>.<unix time>.<random>.tmp``. A writer removes its own temporary when it fails;
:func:`remove_stale_temporaries` deletes those older than an hour, by age alone: a writer in
another container (another pid namespace) sharing the folder looks dead to a pid check. Nothing
is pickled: tensors go through safetensors, everything else through JSON.
"""

from __future__ import annotations

import ctypes
import errno
import functools
import hashlib
import json
import os
import re
import secrets
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

#: Temporaries older than this (seconds) are stale, whoever wrote them.
STALE_AFTER = 3600.0

_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.(?P<time>\d+)\.[0-9a-f]{8}\.(?P<kind>tmp|old)$")


def temporary_name(path: str | os.PathLike, *, kind: str = "tmp") -> Path:
    """A fresh sibling name for ``path`` that records this writer's pid and the time."""
    path = Path(path)
    stamp = f"{os.getpid()}.{int(time.time())}.{secrets.token_hex(4)}"
    return path.with_name(f".{path.name}.{stamp}.{kind}")


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a folder, so that the renames and creations inside it survive a power loss.

    A no-op where folders cannot be opened or synced (Windows, some network file systems).
    """
    if not hasattr(os, "O_DIRECTORY"):
        return
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    except OSError as err:
        if err.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
            raise
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def remove_stale_temporaries(
    folder: str | os.PathLike, *, name: str | None = None, max_age: float | None = None
) -> list[Path]:
    """Delete the temporaries in ``folder`` that are older than ``max_age``.

    Age is the only test: a pid that this process cannot see may be a live writer in another
    container sharing the folder, so a pid check alone would delete work in progress.

    Args:
        folder: where to look (not recursive).
        name: only the temporaries of this target name (None: all of them).
        max_age: seconds (from the time in the temporary's name) after which it is stale
            (None: :data:`STALE_AFTER`).

    Returns:
        The paths removed. An aside copy (``.old``) of a target that exists again has been
        superseded and goes at any age; one of a target that no longer exists is the only
        committed copy of it: once stale it is renamed back to the target instead of removed.
    """
    folder = Path(folder)
    max_age = STALE_AFTER if max_age is None else max_age
    removed = []
    now = time.time()
    try:
        entries = list(folder.iterdir())
    except FileNotFoundError:
        return removed
    for entry in entries:
        match = _TEMP.match(entry.name)
        if match is None or (name is not None and match["name"] != name):
            continue
        superseded = match["kind"] == "old" and (folder / match["name"]).exists()
        if not superseded and now - int(match["time"]) <= max_age:
            continue
        if match["kind"] == "old":
            target = folder / match["name"]
            if not target.exists():
                try:
                    os.rename(entry, target)  # restore the last committed copy
                    fsync_dir(folder)
                    continue
                except OSError:
                    continue  # another process restored or recreated it first
        _remove(entry)
        removed.append(entry)
    return removed


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` then atomically rename ``tmp_path`` to ``path``.

    The file is fsynced before the rename and its folder after it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
    try:
        write(str(tmp))
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


@functools.cache
def _renameat2() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    fn = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)  # glibc >= 2.28
    if fn is not None:
        fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn


def _exchange(a: str | os.PathLike, b: str | os.PathLike) -> None:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); OSError if unsupported."""
    renameat2 = _renameat2()
    if renameat2 is None:
        raise OSError(errno.ENOSYS, "renameat2 is not available here")
    rc = renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc != 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code), str(a), None, str(b))


def replace_dir(staged: str | os.PathLike, target: str | os.PathLike) -> Path:
    """Atomically put the complete folder ``staged`` in place of ``target`` (a folder or nothing).

    On Linux the two folders are exchanged in one ``renameat2(RENAME_EXCHANGE)`` and the old one
    is deleted. Elsewhere (or on a file system without it) the old folder is first renamed aside
    to ``.<target>.<pid>.<time>.<random>.old``; a crash before the second rename leaves that
    complete copy, which readers fall back to and :func:`remove_stale_temporaries` restores.
    """
    staged, target = Path(staged), Path(target)
    for _ in range(100):  # a concurrent writer can make target appear or vanish between steps
        if not target.exists():
            try:
                os.rename(staged, target)
            except OSError as err:
                if err.errno in (errno.ENOTEMPTY, errno.EEXIST):
                    continue  # someone committed first: swap with theirs
                raise
            fsync_dir(target.parent)
            return target
        try:
            _exchange(staged, target)
        except FileNotFoundError:
            continue
        except OSError as err:
            if err.errno not in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
                raise
            aside = temporary_name(target, kind="old")
            try:
                os.rename(target, aside)
            except FileNotFoundError:
                continue
            try:
                os.rename(staged, target)
            except OSError as err:
                if err.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise
                _remove(aside)  # another writer committed a newer folder meanwhile: go again
                continue
            fsync_dir(target.parent)
            _remove(aside)
            return target
        fsync_dir(target.parent)
        _remove(staged)  # now the old folder
        return target
    raise OSError(f"could not replace {target}: it keeps changing under concurrent writers")


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=True)
            f.write("\n")

    return atomic_write(path, write)


def read_json(path: str | os.PathLike) -> Any:
    """The JSON value in ``path``; a ``ValueError`` naming the file when it is not JSON."""
    with open(path) as f:
        try:
            return json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path} is not valid JSON: {err}") from None
        except RecursionError:
            raise ValueError(f"{path} is nested too deeply to read as JSON") from None


def save_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata=None) -> Path:
    """Save a flat dict of tensors as safetensors, atomically."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    return atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=metadata))


def load_tensors(path: str | os.PathLike, device: str = "cpu") -> dict[str, torch.Tensor]:
    return load_file(str(path), device=device)


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
