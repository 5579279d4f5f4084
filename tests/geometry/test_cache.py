"""LatentCache: round trips, staleness, the writer lock, crash recovery, checksums.

Concurrency and crash tests run real writer processes.
"""

from __future__ import annotations

import json
import os
import pickle
import struct
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from geometry.adapters.views import EncodedViews
from geometry.io.cache import CacheLockedError, LatentCache, StaleCacheError
from geometry.io.digest import fingerprint_digest

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def fake_latents(ids):
    """Deterministic per-id latents ``[n, 2, 3]`` (value = the id's number)."""
    return torch.stack([torch.full((2, 3), float(i.removeprefix("s"))) for i in ids])


def shard_paths(folder):
    return sorted(folder.glob("shard-*.safetensors"))


def flip_byte_in_tensor(path, name, offset=1):
    """Flip one byte inside tensor ``name``'s data of a safetensors file."""
    raw = bytearray(path.read_bytes())
    (n,) = struct.unpack("<Q", raw[:8])
    start, end = json.loads(raw[8 : 8 + n])[name]["data_offsets"]
    assert start + offset < end
    raw[8 + n + start + offset] ^= 0xFF
    path.write_bytes(bytes(raw))


def test_cache_round_trip_memory_mapped(tmp_path):
    cache = LatentCache(tmp_path, source={"kind": "test"}, shape=(2, 3), shard_size=3)
    ids = [f"s{i}" for i in range(7)]
    cache.write(ids, fake_latents(ids))
    assert len(shard_paths(tmp_path)) == 3
    again = LatentCache(tmp_path, source={"kind": "test"}, readonly=True)
    assert again.ids == ids and again.shape == (2, 3) and "s6" in again and "s7" not in again
    torch.testing.assert_close(again.get_many(["s5", "s0"]), fake_latents(["s5", "s0"]))
    torch.testing.assert_close(again["s3"], fake_latents(["s3"])[0])
    worker = pickle.loads(pickle.dumps(cache))  # DataLoader workers reopen lazily, as readers
    torch.testing.assert_close(worker["s4"], fake_latents(["s4"])[0])
    with pytest.raises(ValueError, match="read-only"):
        worker.write(["s9"], fake_latents(["s9"]))
    with pytest.raises(KeyError):
        again["s9"]
    with pytest.raises(FileNotFoundError, match="does not exist"):
        LatentCache(tmp_path / "nowhere", source="src", readonly=True)
    with pytest.raises(ValueError, match="needs a writer"):
        LatentCache(tmp_path, source={"kind": "test"}, readonly=True, reset=True)


def test_get_many_of_no_ids_is_empty_and_shaped(tmp_path):
    cache = LatentCache(tmp_path / "a", source="src", shape=(2, 3), dtype=torch.float16)
    out = cache.get_many([])
    assert out.shape == (0, 2, 3) and out.dtype == torch.float16
    cache.write(["s1"], fake_latents(["s1"]))
    assert torch.equal(
        torch.cat([cache.get_many([]), cache.get_many(["s1"])]).float(), fake_latents(["s1"])
    )
    with pytest.raises(ValueError, match="no per-sample shape"):
        LatentCache(tmp_path / "b", source="src").get_many([])
    with pytest.raises(TypeError, match="one string"):
        cache.get_many("s1")


def test_cache_fill_computes_only_missing(tmp_path):
    cache = LatentCache(tmp_path, source="src", shape=(2, 3), shard_size=4, dtype=torch.bfloat16)
    calls = []

    def compute(batch):
        calls.append(list(batch))
        return fake_latents(batch)

    ids = [f"s{i}" for i in range(10)]
    assert cache.fill(ids[:5], compute, batch_size=2) == 5
    assert cache.fill(ids + ids[:3], compute, batch_size=3) == 5
    assert sorted(i for c in calls for i in c) == sorted(ids)  # each id computed exactly once
    assert cache.get("s9").dtype == torch.bfloat16
    torch.testing.assert_close(cache.get_many(ids).float(), fake_latents(ids))
    with pytest.raises(ValueError, match="already in the cache"):
        cache.write(["s1"], fake_latents(["s1"]))
    with pytest.raises(ValueError, match="distinct"):
        cache.write(["s20", "s20"], fake_latents(["s20", "s20"]))
    with pytest.raises(ValueError, match="latents must be"):
        cache.write(["s20"], torch.zeros(1, 3, 2))


def test_cache_detects_a_changed_source(tmp_path):
    with LatentCache(tmp_path, source={"prompts": ["left", "right"]}, shape=(2, 3)) as cache:
        cache.write(["s1"], fake_latents(["s1"]))
    with pytest.raises(StaleCacheError, match="source digest"):
        LatentCache(tmp_path, source={"prompts": ["left", "up"]})
    with pytest.raises(StaleCacheError, match="shape"):
        LatentCache(tmp_path, source={"prompts": ["left", "right"]}, shape=(2, 4))
    with pytest.raises(StaleCacheError, match="dtype"):
        LatentCache(tmp_path, source={"prompts": ["left", "right"]}, dtype=torch.float16)
    fresh = LatentCache(tmp_path, source={"prompts": ["left", "up"]}, reset=True)
    assert len(fresh) == 0 and not shard_paths(tmp_path)


def test_cache_detects_a_foreign_shard(tmp_path):
    with LatentCache(tmp_path / "other", source="other", shape=(2, 3)) as other:
        other.write(["s1"], fake_latents(["s1"]))
    with LatentCache(tmp_path / "mine", source="mine", shape=(2, 3)) as mine:
        mine.write(["s2"], fake_latents(["s2"]))
    shard = shard_paths(tmp_path / "other")[0]
    os.replace(shard, tmp_path / "mine" / "shard-999999-copied.safetensors")
    with pytest.raises(StaleCacheError, match="shard-999999-copied"):
        LatentCache(tmp_path / "mine", source="mine")


def test_cache_with_duplicate_ids_is_stale_and_reset_rebuilds_it(tmp_path):
    for name in ("a", "b"):
        with LatentCache(tmp_path / name, source="src", shape=(2, 3)) as cache:
            cache.write(["s1", f"s{ord(name)}"], fake_latents(["s1", f"s{ord(name)}"]))
    os.replace(shard_paths(tmp_path / "b")[0], tmp_path / "a" / "shard-000001-b.safetensors")
    with pytest.raises(StaleCacheError, match=r"'s1' is in both.*reset=True"):
        LatentCache(tmp_path / "a", source="src")
    with pytest.raises(StaleCacheError, match="'s1' is in both"):
        LatentCache(tmp_path / "a", source="src", readonly=True)
    rebuilt = LatentCache(tmp_path / "a", source="src", reset=True)
    assert len(rebuilt) == 0 and not shard_paths(tmp_path / "a")
    rebuilt.write(["s1"], fake_latents(["s1"]))
    torch.testing.assert_close(rebuilt["s1"], fake_latents(["s1"])[0])


def test_cache_with_a_truncated_shard_is_stale_and_reset_rebuilds_it(tmp_path):
    with LatentCache(tmp_path, source="src", shape=(2, 3), shard_size=2) as cache:
        cache.write(["s1", "s2", "s3"], fake_latents(["s1", "s2", "s3"]))
    shard = shard_paths(tmp_path)[0]
    with open(shard, "r+b") as f:
        f.truncate(shard.stat().st_size - 7)
    with pytest.raises(StaleCacheError, match=rf"{shard.name} is unreadable or truncated"):
        LatentCache(tmp_path, source="src")
    rebuilt = LatentCache(tmp_path, source="src", reset=True)
    assert len(rebuilt) == 0 and not shard_paths(tmp_path)
    assert rebuilt.shape is None  # nothing of the old cache survives, the manifest neither


def test_a_flipped_byte_fails_the_shard_checksum(tmp_path):
    with LatentCache(tmp_path, source="src", shape=(2, 3), shard_size=2) as cache:
        cache.write(["s1", "s2", "s3"], fake_latents(["s1", "s2", "s3"]))
    shard = next(p for p in shard_paths(tmp_path) if "s2" in p.read_bytes().decode("latin-1"))
    flip_byte_in_tensor(shard, "s2")
    reader = LatentCache(tmp_path, source="src", readonly=True)  # opening reads headers only
    torch.testing.assert_close(reader["s3"], fake_latents(["s3"])[0])  # the intact shard
    for sample_id in ("s1", "s2"):  # either id of the damaged shard, every time
        with pytest.raises(StaleCacheError, match=rf"{shard.name} fails its checksum"):
            reader[sample_id]
    with pytest.raises(StaleCacheError, match="checksum"):
        reader.get_many(["s3", "s1"])
    rebuilt = LatentCache(tmp_path, source="src", reset=True)  # verifies every shard at open
    assert len(rebuilt) == 0 and not shard_paths(tmp_path)


def test_a_cache_of_another_format_is_stale(tmp_path):
    with LatentCache(tmp_path, source="src", shape=(2, 3)) as cache:
        cache.write(["s1"], fake_latents(["s1"]))
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    (tmp_path / "manifest.json").write_text(json.dumps({**manifest, "format_version": 1}))
    with pytest.raises(StaleCacheError, match="format version 1"):
        LatentCache(tmp_path, source="src")
    assert len(LatentCache(tmp_path, source="src", reset=True)) == 0


def test_an_intact_cache_survives_reset(tmp_path):
    with LatentCache(tmp_path, source="src", shape=(2, 3)) as cache:
        cache.write(["s1", "s2"], fake_latents(["s1", "s2"]))
    again = LatentCache(tmp_path, source="src", reset=True)
    assert again.ids == ["s1", "s2"]
    torch.testing.assert_close(again.get_many(["s2"]), fake_latents(["s2"]))


def test_cache_detects_changed_vae_weights(tmp_path, tiny_vae, vae_factory):
    views = torch.rand(2, 1, 3, 32, 32)
    source = EncodedViews(tiny_vae)
    cache = LatentCache(tmp_path, source=source.fingerprint(), shape=(1, 4, 64))
    cache.fill(["a", "b"], lambda ids: source(views[[ord(i) - 97 for i in ids]]))
    torch.testing.assert_close(cache.get_many(["a", "b"]), source(views))
    cache.close()
    retrained = EncodedViews(vae_factory(seed=1))
    assert fingerprint_digest(retrained.fingerprint()) != cache.digest
    with pytest.raises(StaleCacheError):
        LatentCache(tmp_path, source=retrained.fingerprint())


def test_cache_survives_an_exception_mid_fill(tmp_path):
    ids = [f"s{i}" for i in range(10)]

    def flaky(batch):
        if "s6" in batch:
            raise RuntimeError("worker died")
        return fake_latents(batch)

    cache = LatentCache(tmp_path, source="src", shape=(2, 3), shard_size=4)
    with pytest.raises(RuntimeError):
        cache.fill(ids, flaky, batch_size=2)
    cache.close()
    resumed = LatentCache(tmp_path, source="src")
    assert resumed.ids == ids[:4]  # the committed shard; s4, s5 were only buffered
    assert resumed.fill(ids, fake_latents, batch_size=2) == 6
    assert sorted(resumed.ids) == sorted(ids) and len(resumed.ids) == 10
    torch.testing.assert_close(resumed.get_many(ids), fake_latents(ids))


def test_one_writer_at_a_time_in_one_process(tmp_path):
    writer = LatentCache(tmp_path, source="src", shape=(2, 3))
    with pytest.raises(CacheLockedError, match=rf"{tmp_path}.*pid {os.getpid()}"):
        LatentCache(tmp_path, source="src")
    writer.close()  # releases the lock; a later write takes it again and sees others' shards
    with LatentCache(tmp_path, source="src") as other:
        other.write(["s1"], fake_latents(["s1"]))
    writer.write(["s2"], fake_latents(["s2"]))
    assert writer.ids == ["s1", "s2"]
    with pytest.raises(CacheLockedError):
        LatentCache(tmp_path, source="src")
    writer.clear()  # clearing keeps the lock: no other writer slips in between
    assert len(writer) == 0 and not shard_paths(tmp_path)
    with pytest.raises(CacheLockedError):
        LatentCache(tmp_path, source="src")


CRASH_SCRIPT = textwrap.dedent(
    """
    import os, sys, torch
    import geometry.io.cache as cache_module
    from geometry.io.cache import LatentCache

    real_save, calls = cache_module.save_file, []

    def crash_on_second_shard(tensors, path, metadata=None):
        calls.append(path)
        real_save(tensors, path, metadata=metadata)
        if len(calls) == 2:  # half the bytes reach the disk, then the process dies
            with open(path, "r+b") as f:
                f.truncate(os.path.getsize(path) // 2)
            os._exit(17)

    cache_module.save_file = crash_on_second_shard
    cache = LatentCache(sys.argv[1], source="src", shape=(2, 3), shard_size=4)
    ids = [f"s{i}" for i in range(10)]
    compute = lambda b: torch.stack([torch.full((2, 3), float(i[1:])) for i in b])
    cache.fill(ids, compute, batch_size=2)
    """
)


def test_cache_survives_a_crash_mid_write(tmp_path):
    script = tmp_path / "crash.py"
    script.write_text(CRASH_SCRIPT)
    folder = tmp_path / "cache"
    result = subprocess.run([sys.executable, str(script), str(folder)], env=ENV, timeout=120)
    assert result.returncode == 17
    leftovers = list(folder.glob(".*.tmp"))
    assert len(leftovers) == 1  # the torn temporary file of shard 2, never renamed
    assert leftovers[0].name.endswith(".tmp") and ".safetensors." in leftovers[0].name
    reader = LatentCache(folder, source="src", readonly=True)
    assert reader.ids == [f"s{i}" for i in range(4)] and list(folder.glob(".*.tmp"))
    (folder / ".notes.tmp").write_text("not the cache's")
    cache = LatentCache(folder, source="src")  # the writer removes the dead writer's temp
    assert [p.name for p in folder.glob(".*.tmp")] == [".notes.tmp"]  # and only that
    ids = [f"s{i}" for i in range(10)]
    assert cache.ids == ids[:4]
    assert cache.missing(ids) == ids[4:]
    assert cache.fill(ids, fake_latents, batch_size=2) == 6
    cache.close()
    reopened = LatentCache(folder, source="src", readonly=True)
    assert sorted(reopened.ids) == sorted(ids) and len(reopened) == 10
    torch.testing.assert_close(reopened.get_many(ids), fake_latents(ids))


BLOCKED_WRITER = textwrap.dedent(
    """
    import sys, time, torch
    from pathlib import Path
    import geometry.io.cache as cache_module
    from geometry.io.cache import LatentCache

    real_save, calls = cache_module.save_file, []

    def hang_in_second_shard(tensors, path, metadata=None):
        calls.append(path)
        real_save(tensors, path, metadata=metadata)
        if len(calls) == 2:  # the shard is on disk under its temporary name, not committed
            Path(sys.argv[2]).write_text("in flight")
            time.sleep(600)

    cache_module.save_file = hang_in_second_shard
    cache = LatentCache(sys.argv[1], source="src", shape=(2, 3), shard_size=2)
    ids = [f"s{i}" for i in range(4)]
    cache.write(ids, torch.stack([torch.full((2, 3), float(i[1:])) for i in ids]))
    """
)


def test_a_live_writers_temporary_shard_survives_readers_and_other_writers(tmp_path):
    script, folder, ready = tmp_path / "writer.py", tmp_path / "cache", tmp_path / "ready"
    script.write_text(BLOCKED_WRITER)
    writer = subprocess.Popen([sys.executable, str(script), str(folder), str(ready)], env=ENV)
    try:
        for _ in range(1200):
            if ready.exists() or writer.poll() is not None:
                break
            time.sleep(0.05)
        assert ready.exists(), f"the writer did not start (exit code {writer.poll()})"
        (temp,) = folder.glob(".*.tmp")
        assert temp.name.endswith(f".{writer.pid}.tmp")
        reader = LatentCache(folder, source="src", readonly=True)
        assert reader.ids == ["s0", "s1"]  # the committed shard only
        torch.testing.assert_close(reader.get_many(["s1"]), fake_latents(["s1"]))
        with pytest.raises(CacheLockedError, match=rf"{folder}.*pid {writer.pid}"):
            LatentCache(folder, source="src")
        with pytest.raises(CacheLockedError):
            LatentCache(folder, source="other", reset=True)  # reset cannot wipe a live writer
        assert temp.exists() and len(shard_paths(folder)) == 1
    finally:
        writer.kill()
        writer.wait(timeout=30)
    cache = LatentCache(folder, source="src")  # the writer is dead: its temp is stale
    assert not temp.exists() and cache.ids == ["s0", "s1"]
    assert cache.fill(["s2", "s3"], fake_latents) == 2
    torch.testing.assert_close(cache.get_many(["s0", "s3"]), fake_latents(["s0", "s3"]))
