"""Checkpoints as safetensors weights plus a JSON config, written atomically.

Each file is written to a temporary name in the same folder, flushed, fsynced and renamed over
the target, so a crash never leaves a half-written file under the real name. The JSON config
records the SHA-256 of the weights file, so a weights/config pair torn by a crash between the
two renames is detected on load instead of silently mixing versions. Nothing is pickled.

:class:`PretrainedMixin` gives a module ``save_pretrained(dir)`` and ``from_pretrained(dir)``
from its ``config`` (a JSON-able dict of constructor keyword arguments).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors.torch import load_file, load_model, save_file, save_model
from torch import nn

__all__ = [
    "PretrainedMixin",
    "atomic_write",
    "load_tensors",
    "read_json",
    "save_tensors",
    "sha256_file",
    "write_json",
]

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
FORMAT_VERSION = 1

M = TypeVar("M", bound="PretrainedMixin")


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` then atomically rename ``tmp_path`` to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=True)
            f.write("\n")

    return atomic_write(path, write)


def read_json(path: str | os.PathLike) -> Any:
    with open(path) as f:
        return json.load(f)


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


class PretrainedMixin:
    """``save_pretrained`` / ``from_pretrained`` for modules that keep their init kwargs.

    A subclass sets ``self.config`` to a JSON-able dict of its constructor's keyword arguments
    (positional ones included, by name), so ``type(self)(**self.config)`` rebuilds it.
    """

    config: dict[str, Any]

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write ``model.safetensors`` and ``config.json`` into ``directory``."""
        assert isinstance(self, nn.Module)
        directory = Path(directory)
        weights = atomic_write(directory / WEIGHTS_NAME, lambda tmp: save_model(self, tmp))
        meta = {
            "class": type(self).__name__,
            "format_version": FORMAT_VERSION,
            "config": self.config,
            "weights_sha256": sha256_file(weights),
        }
        write_json(directory / CONFIG_NAME, meta)
        return directory

    @classmethod
    def from_pretrained(
        cls: type[M], directory: str | os.PathLike, *, device: str = "cpu", **overrides: Any
    ) -> M:
        """Rebuild from ``config.json`` (with ``overrides``) and load the weights strictly."""
        directory = Path(directory)
        meta = read_json(directory / CONFIG_NAME)
        if meta.get("class") != cls.__name__:
            raise ValueError(
                f"{directory} holds a {meta.get('class')!r} checkpoint, not {cls.__name__!r}"
            )
        weights = directory / WEIGHTS_NAME
        if sha256_file(weights) != meta["weights_sha256"]:
            raise ValueError(
                f"{weights} does not match the weights recorded in {CONFIG_NAME} "
                "(a save was interrupted?); re-save the checkpoint"
            )
        module = cls(**{**meta["config"], **overrides})
        assert isinstance(module, nn.Module)
        load_model(module, str(weights), strict=True, device=device)
        return module
