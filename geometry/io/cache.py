"""A disk cache of latents per sample id, in safetensors shards read back memory-mapped.

Each shard is committed by an atomic rename and the shards are the index; the cache is
fingerprinted by its source, shape and dtype, so a cache written for another source raises
:class:`StaleCacheError` unless opened with ``reset=True``.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from geometry.io.atomic import read_json, save_tensors, write_json
from geometry.io.digest import _jsonable, fingerprint_digest
from geometry.layers.shapes import check_shape


class StaleCacheError(ValueError):
    """The cache on disk was written for another source, shape or dtype."""


_DTYPES = {str(d).removeprefix("torch."): d for d in (torch.float32, torch.float16, torch.bfloat16)}


class LatentCache:
    """Latents per sample id in safetensors shards, read back memory-mapped.

    Layout of ``directory``: ``manifest.json`` (the source fingerprint and its digest, the
    per-sample shape and dtype) and shards ``shard-<n>-<uid>.safetensors``, each holding up to
    ``shard_size`` samples under their ids, with the source digest, shape, dtype and the ordered
    ids in its metadata.

    Crash safety: a shard is written to a temporary file, fsynced and renamed into place, so the
    rename is the only commit point and no index file can disagree with the shards (the shards
    *are* the index). A crash mid-write leaves only a temporary file, removed when the cache is
    next opened; the samples of that shard are simply missing and :meth:`fill` recomputes them,
    so nothing committed is lost and nothing is stored twice. One writer at a time.

    Staleness: opening a cache whose manifest (or any shard) records another source digest,
    shape or dtype raises :class:`StaleCacheError`, unless ``reset=True`` deletes the cache's
    files and starts afresh.

    Args:
        directory: the cache folder (created if missing).
        source: what produced the latents: a string or a JSON-able dict, e.g. a view source's
            ``fingerprint()``.
        shape: per-sample shape, e.g. ``(V, M, Cz)``; None takes it from the manifest or the
            first write.
        dtype: storage dtype (float32, float16 or bfloat16).
        shard_size: samples per shard.
        reset: on a stale cache, delete it instead of raising.
    """

    MANIFEST = "manifest.json"
    FORMAT_VERSION = 1

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        source: str | dict[str, Any],
        shape: Sequence[int] | None = None,
        dtype: torch.dtype = torch.float32,
        shard_size: int = 256,
        reset: bool = False,
    ) -> None:
        if dtype not in _DTYPES.values():
            raise ValueError(f"dtype must be one of {list(_DTYPES)}; got {dtype}")
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1; got {shard_size}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.source = _jsonable(source)
        self.digest = fingerprint_digest(source)
        self.dtype = dtype
        self.shape = None if shape is None else tuple(int(s) for s in shape)
        self.shard_size = shard_size
        self._handles: dict[str, Any] = {}
        self._index: dict[str, str] = {}
        self._order: list[str] = []
        for tmp in self.directory.glob(".*.tmp"):
            tmp.unlink()  # a crashed writer's partial file: never committed
        try:
            self._open()
        except StaleCacheError:
            if not reset:
                raise
            self.clear()
            self._open()

    # -- opening

    def _manifest(self) -> dict[str, Any]:
        return dict(
            format_version=self.FORMAT_VERSION,
            source=self.source,
            source_digest=self.digest,
            shape=None if self.shape is None else list(self.shape),
            dtype=str(self.dtype).removeprefix("torch."),
        )

    def _stale(self, where: str, what: str, recorded: Any, given: Any) -> StaleCacheError:
        return StaleCacheError(
            f"latent cache {self.directory} is stale: {where} records {what} {recorded!r}, "
            f"this run has {given!r}. Delete the folder or pass reset=True to recompute."
        )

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
            manifest = read_json(manifest_path)
            recorded_shape = manifest["shape"]
            self._check(self.MANIFEST, manifest["source_digest"], recorded_shape, manifest["dtype"])
            if self.shape is None and recorded_shape is not None:
                self.shape = tuple(recorded_shape)
        self._index, self._order = {}, []
        for path in self._shard_paths():
            for sample_id in self._scan(path):
                if sample_id in self._index:
                    raise ValueError(
                        f"latent cache {self.directory}: id {sample_id!r} is in both "
                        f"{self._index[sample_id]} and {path.name} (two writers at once?)"
                    )
                self._index[sample_id] = path.name
                self._order.append(sample_id)
        if not manifest_path.exists() or (recorded_shape is None and self.shape is not None):
            write_json(manifest_path, self._manifest())

    def _shard_paths(self) -> list[Path]:
        return sorted(self.directory.glob("shard-*.safetensors"))

    def _scan(self, path: Path) -> list[str]:
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
        except Exception as err:
            raise ValueError(f"latent cache shard {path} is unreadable: {err}") from err
        shape = json.loads(meta.get("shape", "null"))
        self._check(path.name, meta.get("source_digest", ""), shape, meta.get("dtype", ""))
        if self.shape is None and shape is not None:
            self.shape = tuple(shape)
        return json.loads(meta["ids"])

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
        if shard not in self._handles:
            from safetensors import safe_open

            self._handles[shard] = safe_open(str(self.directory / shard), framework="pt")
        return self._handles[shard]

    def get(self, sample_id: str) -> Tensor:
        """One sample's latents ``[*shape]``, read from its memory-mapped shard."""
        if sample_id not in self._index:
            raise KeyError(f"{sample_id!r} is not in the latent cache {self.directory}")
        return self._handle(self._index[sample_id]).get_tensor(sample_id)

    __getitem__ = get

    def get_many(self, ids: Sequence[str]) -> Tensor:
        """Stacked latents ``[n, *shape]``."""
        return torch.stack([self.get(i) for i in ids])

    # -- writing

    def write(self, ids: Sequence[str], latents: Tensor) -> None:
        """Store ``latents [n, *shape]`` under new, distinct ``ids``; each shard atomically."""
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
        metadata = dict(
            source_digest=self.digest,
            shape=json.dumps(list(self.shape or ())),
            dtype=str(self.dtype).removeprefix("torch."),
            ids=json.dumps(ids),
        )
        tensors = {i: latents[k].clone() for k, i in enumerate(ids)}
        save_tensors(self.directory / name, tensors, metadata=metadata)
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
        """Delete this cache's shards and manifest (only files it owns)."""
        self.close()
        for path in self._shard_paths():
            path.unlink()
        (self.directory / self.MANIFEST).unlink(missing_ok=True)
        self._index, self._order = {}, []

    def close(self) -> None:
        """Drop the open shard handles (they are reopened lazily)."""
        self._handles.clear()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_handles"] = {}  # safetensors handles do not pickle (DataLoader workers)
        return state
