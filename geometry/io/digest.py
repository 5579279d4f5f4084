"""Content digests: of a JSON-able source description and of modules' weights."""

from __future__ import annotations

import hashlib
import json
from typing import Any

import torch
from torch import nn


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, default=repr))


def fingerprint_digest(source: str | dict[str, Any]) -> str:
    """SHA-256 of a source description (a string or a JSON-able dict), canonicalised."""
    text = json.dumps(_jsonable(source), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def module_digest(module: nn.Module) -> str:
    """SHA-256 over a module's parameters and buffers (names, dtypes, shapes and values)."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def weights_fingerprint(modules: dict[str, nn.Module | None]) -> str | None:
    """A SHA-256 (16 hex digits) over the named modules' state dicts (modules in the given
    order, keys sorted); None when every module is None. It tells whether two results came
    from the same weights (a unit keyed by a checkpoint's path alone would be reused after a
    retraining)."""
    digest, found = hashlib.sha256(), False
    for name, module in modules.items():
        if module is None:
            continue
        found = True
        for key, tensor in sorted(module.state_dict().items()):
            digest.update(f"{name}.{key}".encode())
            flat = tensor.detach().cpu().contiguous().view(-1)
            digest.update(flat.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:16] if found else None
