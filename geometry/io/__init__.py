"""Files: atomic writes, safetensors + JSON checkpoints, content digests, the latent cache."""

from geometry.io.atomic import (
    atomic_write,
    load_tensors,
    read_json,
    save_tensors,
    sha256_file,
    write_json,
)
from geometry.io.cache import LatentCache, StaleCacheError
from geometry.io.checkpoint import PretrainedMixin
from geometry.io.digest import fingerprint_digest, module_digest

__all__ = [
    "LatentCache",
    "PretrainedMixin",
    "StaleCacheError",
    "atomic_write",
    "fingerprint_digest",
    "load_tensors",
    "module_digest",
    "read_json",
    "save_tensors",
    "sha256_file",
    "write_json",
]
