"""Checkpoints as safetensors weights plus a JSON config.

The JSON config records the SHA-256 of the weights file, so a weights/config pair torn by a crash
between two renames is detected on load instead of silently mixing versions. Nothing is pickled.

:class:`PretrainedMixin` gives a module ``save_pretrained(dir)`` and ``from_pretrained(dir)``
from its ``config`` (a JSON-able dict of constructor keyword arguments).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, TypeVar

from safetensors.torch import load_model, save_model
from torch import nn

from geometry.io.atomic import atomic_write, read_json, sha256_file, write_json
from geometry.io.config import ConfigMixin, decode_config, encode_config

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
FORMAT_VERSION = 1

M = TypeVar("M", bound="PretrainedMixin")


class PretrainedMixin(ConfigMixin):
    """``save_pretrained`` / ``from_pretrained`` for modules; the config is captured by
    :class:`~geometry.io.config.ConfigMixin` from the constructor's arguments."""

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write ``model.safetensors`` and ``config.json`` into ``directory``."""
        assert isinstance(self, nn.Module)
        directory = Path(directory)
        weights = atomic_write(directory / WEIGHTS_NAME, lambda tmp: save_model(self, tmp))
        meta = {
            "class": type(self).__name__,
            "format_version": FORMAT_VERSION,
            "config": encode_config(self.config),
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
        module = cls(**{**decode_config(meta["config"]), **overrides})
        assert isinstance(module, nn.Module)
        load_model(module, str(weights), strict=True, device=device)
        return module
