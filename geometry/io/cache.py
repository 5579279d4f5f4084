"""A disk cache of latents per sample id, in safetensors shards read back memory-mapped.

Each shard is committed by an atomic rename and the shards are the index. One writer at a time
holds an ``flock`` on the folder's lock file; readers take no lock. Every shard carries a
checksum, verified on its first read, and the cache is fingerprinted by its source, shape and
dtype, so a cache written for another source or damaged on disk raises :class:`StaleCacheError`
unless opened with ``reset=True``.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file
from torch import Tensor

from geometry.io.atomic import _pid_alive, read_json, write_json
from geometry.io.digest import _jsonable, fingerprint_digest
from geometry.layers.shapes import check_shape

__all__ = ["CacheLockedError", "LatentCache", "StaleCacheError"]


class StaleCacheError(ValueError):
    """The cache on disk cannot be used as is: written for another source, shape, dtype or
    format, or damaged (unreadable or truncated shard, duplicate ids, checksum mismatch)."""


class CacheLockedError(RuntimeError):
    """Another live process (or another open writer) holds the cache's writer lock."""


_DTYPES = {str(d).removeprefix("torch."): d for d in (torch.float32, torch.float16, torch.bfloat16)}
# a shard's temporary file: ".<shard name>.<writer pid>.tmp"
_SHARD_TMP = re.compile(r"^\.(shard-[^/]+\.safetensors)\.(\d+)\.tmp$")


def _shard_digest(meta: dict[str, str], tensors: Callable[[str], Tensor]) -> str:
    """SHA-256 over a shard's metadata (digest, shape, dtype, ids) and its tensors' bytes."""
    h = hashlib.sha256()
    for key in ("source_digest", "shape", "dtype", "ids"):
        h.update(f"{key}={meta[key]};".encode())
    for sample_id in json.loads(meta["ids"]):
        t = tensors(sample_id).contiguous().reshape(-1)
        h.update(t.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class LatentCache:
    """Latents per sample id in safetensors shards, read back memory-mapped.

    Layout of ``directory``: ``manifest.json`` (the source fingerprint and its digest, the
    per-sample shape and dtype, the format version), ``writer.lock`` and shards
    ``shard-<n>-<uid>.safetensors``, each holding up to ``shard_size`` samples under their ids,
    with the source digest, shape, dtype, the ordered ids and a SHA-256 over all of these and
    the tensor bytes in its metadata.

    Writers and readers: a writer (the default) holds an exclusive ``flock`` on ``writer.lock``
    from construction until :meth:`close` (a later :meth:`write` takes it again); a second
    writer raises :class:`CacheLockedError` naming the folder and the holder's pid. Readers
    (``readonly=True``, and every unpickled copy, e.g. in DataLoader workers) take no lock and
    see the shards committed when they opened.

    Crash safety: a shard is written to ``.<shard>.<pid>.tmp``, fsynced and renamed into place,
    so the rename is the only commit point and no index file can disagree with the shards (the
    shards *are* the index). A crash mid-write leaves only that temporary file; the next writer,
    holding the lock, removes the temporaries whose writer process is gone. The samples of that
    shard are simply missing and :meth:`fill` recomputes them.

    Integrity: each shard's checksum is verified on its first read in this process (so reads
    stay memory-mapped and each shard is hashed once per open); ``reset=True`` verifies all
    shards at open.

    Staleness: a manifest or shard recording another source digest, shape, dtype or format, an
    unreadable or truncated shard, an id in two shards or a checksum mismatch raises
    :class:`StaleCacheError`; a writer opened with ``reset=True`` deletes the cache's files
    and starts afresh instead.

    Args:
        directory: the cache folder (created by a writer if missing).
        source: what produced the latents: a string or a JSON-able dict, e.g. a view source's
            ``fingerprint()``.
        shape: per-sample shape, e.g. ``(V, M, Cz)``; None takes it from the manifest or the
            first write.
        dtype: storage dtype (float32, float16 or bfloat16).
        shard_size: samples per shard.
        reset: on a stale or damaged cache, delete it instead of raising (writers only).
        readonly: open as a reader: no lock, no cleanup, no writes.
    """

    MANIFEST = "manifest.json"
    LOCK = "writer.lock"
    FORMAT_VERSION = 2

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        source: str | dict[str, Any],
        shape: Sequence[int] | None = None,
        dtype: torch.dtype = torch.float32,
        shard_size: int = 256,
        reset: bool = False,
        readonly: bool = False,
    ) -> None:
        if dtype not in _DTYPES.values():
            raise ValueError(f"dtype must be one of {list(_DTYPES)}; got {dtype}")
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1; got {shard_size}")
        if readonly and reset:
            raise ValueError("reset=True deletes files and needs a writer; drop readonly=True")
        self.directory = Path(directory)
        self.source = _jsonable(source)
        self.digest = fingerprint_digest(source)
        self.dtype = dtype
        self.shape = None if shape is None else tuple(int(s) for s in shape)
        self.shard_size = shard_size
        self.readonly = readonly
        self._handles: dict[str, Any] = {}
        self._verified: set[str] = set()
        self._shards: dict[str, dict[str, str]] = {}  # shard name -> its metadata
        self._index: dict[str, str] = {}
        self._order: list[str] = []
        self._lock_fd: int | None = None
        self._lock_pid = 0
        if readonly:
            if not self.directory.is_dir():
                raise FileNotFoundError(f"latent cache {self.directory} does not exist")
            self._open()
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        self._acquire()
        try:
            self._remove_stale_temporaries()
            try:
                self._open()
                if reset:
                    for name in self._shards:
                        self._handle(name)
            except StaleCacheError:
                if not reset:
                    raise
                self.clear()
                self.shape = None if shape is None else tuple(int(s) for s in shape)
                self._open()
        except BaseException:
            self._release()
            raise

    # -- the writer lock

    def _acquire(self) -> None:
        if self._lock_fd is not None:
            return
        path = self.directory / self.LOCK
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise CacheLockedError(
                f"latent cache {self.directory} already has a writer (pid {holder}, lock "
                f"{path}); one writer at a time: close it first, or open this one with "
                "readonly=True"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd, self._lock_pid = fd, os.getpid()

    def _release(self) -> None:
        fd, self._lock_fd = self._lock_fd, None
        if fd is None:
            return
        if os.getpid() == self._lock_pid:  # a forked child must not unlock its parent's lock
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

    def _remove_stale_temporaries(self) -> None:
        """With the lock held: drop temporaries of dead writers (and of unlocked manifests)."""
        for tmp in self.directory.glob(".*.tmp"):
            match = _SHARD_TMP.match(tmp.name)
            if match:
                pid = int(match.group(2))
                if pid != os.getpid() and _pid_alive(pid):
                    continue  # pid reused, or a writer that does not lock: leave it
            elif not tmp.name.startswith((f".{self.MANIFEST}.", ".shard-")):
                continue  # not ours (a ".shard-" temporary without a pid is format 1's)
            tmp.unlink(missing_ok=True)

    # -- opening

    def _manifest(self) -> dict[str, Any]:
        return dict(
            format_version=self.FORMAT_VERSION,
            source=self.source,
            source_digest=self.digest,
            shape=None if self.shape is None else list(self.shape),
            dtype=str(self.dtype).removeprefix("torch."),
        )

    def _error(self, problem: str) -> StaleCacheError:
        return StaleCacheError(
            f"latent cache {self.directory}: {problem}. Open it with reset=True to delete it "
            "and rebuild it."
        )

    def _stale(self, where: str, what: str, recorded: Any, given: Any) -> StaleCacheError:
        return self._error(f"{where} records {what} {recorded!r}, this run has {given!r}")

    def _check(self, where: str, digest: str, shape: Any, dtype: str) -> None:
        if digest != self.digest:
            raise self._stale(where, "source digest", digest, self.digest)
        mine = str(self.dtype).removeprefix("torch.")
        if dtype != mine:
            raise self._stale(where, "dtype", dtype, mine)
        if shape is not None and self.shape is not None and tuple(shape) != self.shape:
            raise self._stale(where, "shape", tuple(shape), self.shape)

    def _open(self) -> None:
        manifest_path = self.directory / self.MANIFEST
        recorded_shape = None
        if manifest_path.exists():
            try:
                manifest = read_json(manifest_path)
                version = manifest.get("format_version")
                recorded_shape = manifest["shape"]
                digest, dtype = manifest["source_digest"], manifest["dtype"]
            except (ValueError, KeyError, TypeError, AttributeError) as err:
                raise self._error(f"{self.MANIFEST} is unreadable ({err!r})") from err
            if version != self.FORMAT_VERSION:
                raise self._stale(self.MANIFEST, "format version", version, self.FORMAT_VERSION)
            self._check(self.MANIFEST, digest, recorded_shape, dtype)
            if self.shape is None and recorded_shape is not None:
                self.shape = tuple(recorded_shape)
        self._handles, self._verified = {}, set()
        self._shards, self._index, self._order = {}, {}, []
        for path in self._shard_paths():
            meta = self._scan(path)
            for sample_id in json.loads(meta["ids"]):
                if sample_id in self._index:
                    raise self._error(
                        f"id {sample_id!r} is in both {self._index[sample_id]} and {path.name}"
                    )
                self._index[sample_id] = path.name
                self._order.append(sample_id)
            self._shards[path.name] = meta
        if self.readonly:
            return
        if not manifest_path.exists() or (recorded_shape is None and self.shape is not None):
            write_json(manifest_path, self._manifest())

    def _shard_paths(self) -> list[Path]:
        return sorted(self.directory.glob("shard-*.safetensors"))

    def _scan(self, path: Path) -> dict[str, str]:
        """Read and check one shard's header (not its data)."""
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = dict(f.metadata() or {})
                names = set(f.keys())
            ids = json.loads(meta["ids"])
            shape = json.loads(meta["shape"])
            if "sha256" not in meta:
                raise KeyError("sha256")
        except Exception as err:
            raise self._error(f"shard {path.name} is unreadable or truncated ({err})") from err
        self._check(path.name, meta.get("source_digest", ""), shape, meta.get("dtype", ""))
        if set(ids) != names or len(ids) != len(names):
            raise self._error(f"shard {path.name} lists other ids than the tensors it holds")
        if self.shape is None:
            self.shape = tuple(shape)
        return meta

    # -- queries

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, sample_id: object) -> bool:
        return sample_id in self._index

    @property
    def ids(self) -> list[str]:
        """Stored ids in write order."""
        return list(self._order)

    def missing(self, ids: Sequence[str]) -> list[str]:
        """The ids not stored yet, in order, each once."""
        seen: set[str] = set()
        out = []
        for sample_id in ids:
            if sample_id not in self._index and sample_id not in seen:
                seen.add(sample_id)
                out.append(sample_id)
        return out

    def _handle(self, shard: str) -> Any:
        """The shard's open handle; its checksum is verified on the first call."""
        if shard not in self._handles:
            from safetensors import safe_open

            try:
                self._handles[shard] = safe_open(str(self.directory / shard), framework="pt")
            except Exception as err:
                raise self._error(f"shard {shard} is unreadable ({err})") from err
        handle = self._handles[shard]
        if shard not in self._verified:
            meta = self._shards[shard]
            if _shard_digest(meta, handle.get_tensor) != meta["sha256"]:
                del self._handles[shard]
                raise self._error(f"shard {shard} fails its checksum (its bytes changed on disk)")
            self._verified.add(shard)
        return handle

    def get(self, sample_id: str) -> Tensor:
        """One sample's latents ``[*shape]``, read from its memory-mapped shard.

        Raises:
            KeyError: for an id not in the cache.
            StaleCacheError: when the shard fails its checksum (checked on its first read).
        """
        if sample_id not in self._index:
            raise KeyError(f"{sample_id!r} is not in the latent cache {self.directory}")
        return self._handle(self._index[sample_id]).get_tensor(sample_id)

    __getitem__ = get

    def get_many(self, ids: Sequence[str]) -> Tensor:
        """Stacked latents ``[n, *shape]``; ``[0, *shape]`` for no ids."""
        if isinstance(ids, str):
            raise TypeError(f"ids must be a sequence of ids, not one string; got {ids!r}")
        ids = list(ids)
        if not ids:
            if self.shape is None:
                raise ValueError(
                    f"latent cache {self.directory} has no per-sample shape yet (nothing "
                    "written and none given), so get_many([]) has no shape"
                )
            return torch.empty((0, *self.shape), dtype=self.dtype)
        return torch.stack([self.get(i) for i in ids])

    # -- writing

    def write(self, ids: Sequence[str], latents: Tensor) -> None:
        """Store ``latents [n, *shape]`` under new, distinct ``ids``; each shard atomically."""
        if self.readonly:
            raise ValueError(f"latent cache {self.directory} is open read-only")
        if self._lock_fd is None:  # after close(): take the lock again, see others' shards
            self._acquire()
            self._open()
        ids = list(ids)
        if any(not isinstance(i, str) or not i or i == "__metadata__" for i in ids):
            raise ValueError("ids must be non-empty strings (and not '__metadata__')")
        if len(set(ids)) != len(ids):
            raise ValueError("ids must be distinct")
        present = [i for i in ids if i in self._index]
        if present:
            raise ValueError(f"ids already in the cache: {present[:5]}; use missing() first")
        if self.shape is None:
            self.shape = tuple(latents.shape[1:])
            write_json(self.directory / self.MANIFEST, self._manifest())
        check_shape("latents", latents, (len(ids), *self.shape))
        latents = latents.detach().to("cpu", self.dtype)
        for start in range(0, len(ids), self.shard_size):
            chunk = ids[start : start + self.shard_size]
            self._write_shard(chunk, latents[start : start + len(chunk)])

    def _write_shard(self, ids: list[str], latents: Tensor) -> None:
        number = len(self._shard_paths())
        name = f"shard-{number:06d}-{uuid.uuid4().hex[:8]}.safetensors"
        meta = dict(
            source_digest=self.digest,
            shape=json.dumps(list(self.shape or ())),
            dtype=str(self.dtype).removeprefix("torch."),
            ids=json.dumps(ids),
        )
        tensors = {i: latents[k].clone().contiguous() for k, i in enumerate(ids)}
        meta["sha256"] = _shard_digest(meta, tensors.__getitem__)
        path, tmp = self.directory / name, self.directory / f".{name}.{os.getpid()}.tmp"
        try:
            save_file(tensors, str(tmp), metadata=meta)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, path)  # the commit point
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self._shards[name] = meta
        self._verified.add(name)  # written by this process from these very tensors
        for sample_id in ids:
            self._index[sample_id] = name
            self._order.append(sample_id)

    def fill(
        self,
        ids: Sequence[str],
        compute: Callable[[list[str]], Tensor],
        *,
        batch_size: int = 8,
    ) -> int:
        """Compute and store the missing ``ids``; returns how many were computed.

        ``compute(batch_ids)`` returns their latents ``[len(batch_ids), *shape]``. Results are
        buffered and committed a shard (``shard_size`` samples) at a time; after a crash, a
        new :meth:`fill` recomputes only what was not committed.
        """
        todo = self.missing(ids)
        buffer_ids: list[str] = []
        buffer: list[Tensor] = []
        for start in range(0, len(todo), batch_size):
            batch = todo[start : start + batch_size]
            out = compute(batch)
            check_shape("compute(ids)", out, (len(batch), *(self.shape or out.shape[1:])))
            buffer_ids += batch
            buffer.append(out.detach().cpu())
            if len(buffer_ids) >= self.shard_size:
                stacked = torch.cat(buffer)
                cut = len(buffer_ids) - len(buffer_ids) % self.shard_size
                self.write(buffer_ids[:cut], stacked[:cut])
                buffer_ids, buffer = buffer_ids[cut:], [stacked[cut:]]
        if buffer_ids:
            self.write(buffer_ids, torch.cat(buffer))
        return len(todo)

    def clear(self) -> None:
        """Delete this cache's shards and manifest (only files it owns), under the lock."""
        if self.readonly:
            raise ValueError(f"latent cache {self.directory} is open read-only")
        held = self._lock_fd is not None
        self._acquire()
        self._handles.clear()
        for path in self._shard_paths():
            path.unlink()
        (self.directory / self.MANIFEST).unlink(missing_ok=True)
        self._shards, self._index, self._order, self._verified = {}, {}, [], set()
        if not held:
            self._release()

    def close(self) -> None:
        """Drop the open shard handles (reopened lazily) and release the writer lock."""
        self._handles.clear()
        self._release()

    def __enter__(self) -> LatentCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_lock_fd", None) is not None:
            self._release()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_handles"] = {}  # safetensors handles do not pickle (DataLoader workers)
        state["_lock_fd"], state["readonly"] = None, True  # a copy is a reader
        return state
