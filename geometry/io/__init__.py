"""Files: atomic writes, safetensors + JSON checkpoints (Hub layout), content digests, the latent
cache."""

from geometry.io.atomic import (
    atomic_write,
    fsync_dir,
    load_tensors,
    read_json,
    remove_stale_temporaries,
    replace_dir,
    save_tensors,
    sha256_file,
    write_json,
)
from geometry.io.cache import CacheLockedError, LatentCache, StaleCacheError
from geometry.io.checkpoint import PretrainedMixin
from geometry.io.digest import fingerprint_digest, module_digest

__all__ = [
    "CacheLockedError",
    "LatentCache",
    "PretrainedMixin",
    "StaleCacheError",
    "atomic_write",
    "fingerprint_digest",
    "fsync_dir",
    "load_tensors",
    "module_digest",
    "read_json",
    "remove_stale_temporaries",
    "replace_dir",
    "save_tensors",
    "sha256_file",
    "write_json",
]
