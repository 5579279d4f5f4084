"""Checkpoints in the Hub layout: ``config.json``, ``model.safetensors`` and a ``README.md`` card.

Commit: the files are written into a fresh sibling folder that then replaces the target in one
atomic step (:func:`~geometry.io.atomic.replace_dir`), so a crash leaves the old or the new pair.
Load: both files are read through one handle on the folder and the weights are loaded from the
very bytes whose SHA-256 is checked against the config, so a concurrent save cannot mix versions.

``config.json`` is a flat dict of the constructor's arguments (captured by
:class:`~geometry.io.config.ConfigMixin`) plus ``_``-prefixed metadata. Nothing is pickled.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import inspect
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors.torch import load as load_safetensors
from safetensors.torch import save_model
from torch import nn

from geometry.io import hub
from geometry.io.atomic import (
    _TEMP,
    fsync_dir,
    remove_stale_temporaries,
    replace_dir,
    temporary_name,
)
from geometry.io.config import ConfigMixin, decode_config, encode_config

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
CARD_NAME = "README.md"
FORMAT_VERSION = 2
LIBRARY = "aml-g3t"
#: Weight files that would need unpickling: refused, never opened.
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")
_READ_ATTEMPTS = 8

M = TypeVar("M", bound="PretrainedMixin")


def _library_version() -> str:
    try:
        return importlib.metadata.version(LIBRARY)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _write_synced(path: Path, text: str) -> None:
    with open(path, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _sync_and_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb+") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
        os.fsync(f.fileno())
    return h.hexdigest()


def _carry_over(old: Path, new: Path) -> None:
    """Hard-link (or copy) the files of ``old`` that are not the checkpoint's into ``new``."""
    try:
        entries = list(old.iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return  # nothing saved yet, or a concurrent writer is swapping it right now
    for entry in entries:
        if entry.name in (CONFIG_NAME, WEIGHTS_NAME, CARD_NAME) or _TEMP.match(entry.name):
            continue
        if entry.name.startswith(".") and entry.name.endswith(".tmp"):
            continue  # an older writer's partial file
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.copytree(entry, new / entry.name, symlinks=True, copy_function=_link_or_copy)
            else:
                _link_or_copy(entry, new / entry.name)
        except FileNotFoundError:
            continue  # the old folder was replaced while we read it


def _link_or_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    try:
        os.link(src, dst, follow_symlinks=False)
    except OSError:
        shutil.copy2(src, dst, follow_symlinks=False)


def _latest_aside(folder: Path) -> Path | None:
    """The newest ``.old`` copy of ``folder`` that a writer killed mid-swap left, if any."""
    asides = []
    for entry in folder.parent.glob(f".{folder.name}.*.old"):
        match = _TEMP.match(entry.name)
        if match and match["name"] == folder.name and entry.is_dir():
            asides.append((int(match["time"]), entry.name, entry))
    return max(asides)[2] if asides else None


def _read_at(dir_fd: int, name: str) -> bytes:
    fd = os.open(name, os.O_RDONLY, dir_fd=dir_fd)
    with os.fdopen(fd, "rb") as f:
        return f.read()


def _read_pair(folder: Path) -> tuple[bytes, bytes]:
    """``config.json`` and ``model.safetensors`` read through one handle on the folder.

    A folder is never changed in place, only replaced, so the handle pins one version of both.
    """
    try:
        dir_fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except FileNotFoundError:
        aside = _latest_aside(folder)
        if aside is None:
            raise
        dir_fd = os.open(aside, os.O_RDONLY | os.O_DIRECTORY)
    try:
        config = _read_at(dir_fd, CONFIG_NAME)
        try:
            weights = _read_at(dir_fd, WEIGHTS_NAME)
        except FileNotFoundError:
            pickles = [n for n in os.listdir(dir_fd) if n.endswith(PICKLE_SUFFIXES)]
            if pickles:
                raise ValueError(
                    f"{folder} holds {pickles[0]} but no {WEIGHTS_NAME}: pickle weights are "
                    "never loaded (unpickling runs code); convert them to safetensors"
                ) from None
            raise
    finally:
        os.close(dir_fd)
    return config, weights


def _parse(raw: bytes, where: str, cls: type) -> tuple[dict[str, Any], str]:
    """``(init arguments as saved, recorded weights SHA-256)`` from a format 1 or 2
    ``config.json``; nothing is decoded yet (:func:`_decode_arguments`, after the keys are
    checked against the class's signature)."""
    try:
        meta = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{where} is not valid JSON: {err}") from None
    except RecursionError:
        raise ValueError(f"{where} is nested too deeply to be a checkpoint config") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{where} must hold a JSON object; got a {type(meta).__name__}")

    def need(key: str, kind: type) -> Any:
        if key not in meta:
            raise ValueError(f"{where} has no {key!r} key (not a checkpoint of {LIBRARY}?)")
        if not isinstance(meta[key], kind) or isinstance(meta[key], bool):
            raise ValueError(
                f"{where}: {key!r} must be a {kind.__name__}; got {meta[key]!r} "
                f"({type(meta[key]).__name__})"
            )
        return meta[key]

    if "_format_version" in meta:
        version_key, class_key, hash_key = "_format_version", "_class_name", "_weights_sha256"
    elif "class" in meta or "format_version" in meta:
        version_key, class_key, hash_key = "format_version", "class", "weights_sha256"
    else:
        raise ValueError(f"{where} has no '_class_name' key (not a checkpoint of {LIBRARY}?)")
    version = need(version_key, int)
    if version > FORMAT_VERSION:
        raise ValueError(
            f"{where} is checkpoint format {version}, newer than the format {FORMAT_VERSION} "
            f"this version of {LIBRARY} reads; upgrade {LIBRARY} to load it"
        )
    if version < 1 or (version == 1) != (version_key == "format_version"):
        raise ValueError(f"{where}: {version_key!r} = {version} is not a known checkpoint format")
    name = need(class_key, str)
    if name != cls.__name__:
        raise ValueError(
            f"{where}: {class_key!r} is {name!r}, but {cls.__name__}.from_pretrained was called; "
            f"load it with {name}.from_pretrained"
        )
    digest = need(hash_key, str)
    if version == 1:
        init = need("config", dict)
    else:
        init = {k: v for k, v in meta.items() if not k.startswith("_")}
    return init, digest


def _decode_arguments(init: dict[str, Any], where: str) -> dict[str, Any]:
    decoded = {}
    for key, value in init.items():
        try:
            decoded[key] = decode_config({key: value})[key]
        except ValueError as err:
            raise ValueError(f"{where}: init argument {key!r} cannot be decoded: {err}") from None
        except RecursionError:
            raise ValueError(f"{where}: init argument {key!r} is nested too deeply") from None
    return decoded


def _check_arguments(cls: type, init: dict[str, Any], overrides: dict[str, Any], where: str):
    params = list(inspect.signature(cls.__init__).parameters.values())[1:]
    named = {
        p.name: p
        for p in params
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    }
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        for key in overrides:
            if key not in named:
                raise TypeError(
                    f"{cls.__name__}.from_pretrained got an unexpected keyword argument {key!r}; "
                    f"{cls.__name__} takes {sorted(named)}"
                )
        for key in init:
            if key not in named:
                raise ValueError(
                    f"{where}: unknown init argument {key!r} for {cls.__name__} "
                    f"(it takes {sorted(named)})"
                )
    for key, p in named.items():
        if p.default is inspect.Parameter.empty and key not in init and key not in overrides:
            raise ValueError(
                f"{where}: missing the required init argument {key!r} of {cls.__name__}"
            )


def _aliases(tensor: torch.Tensor, other: torch.Tensor) -> bool:
    return (
        tensor.untyped_storage().data_ptr() == other.untyped_storage().data_ptr()
        and tensor.storage_offset() == other.storage_offset()
        and tensor.shape == other.shape
        and tensor.stride() == other.stride()
    )


#: safetensors dtype names and what they hold (F: floating, I: integer, B: bool).
_DTYPE_KIND = {"BOOL": "B", "U8": "I", "I8": "I", "I16": "I", "I32": "I", "I64": "I",
               "U16": "I", "U32": "I", "U64": "I", "F8_E4M3": "F", "F8_E5M2": "F",
               "F16": "F", "BF16": "F", "F32": "F", "F64": "F"}  # fmt: skip


def _kind(dtype: torch.dtype) -> str:
    return "B" if dtype is torch.bool else "F" if dtype.is_floating_point else "I"


def _weights_header(data: bytes, where: str) -> dict[str, tuple[tuple[int, ...], str]]:
    """``{name: (shape, safetensors dtype)}`` from a safetensors file's header, unread tensors."""
    try:
        size = int.from_bytes(data[:8], "little")
        if len(data) < 8 or size > len(data) - 8:
            raise ValueError("the header is cut short")
        header = json.loads(data[8 : 8 + size])
        entries = {
            k: (tuple(int(n) for n in v["shape"]), str(v["dtype"]))
            for k, v in header.items()
            if k != "__metadata__"
        }
    except (ValueError, TypeError, KeyError, AttributeError, RecursionError) as err:
        raise ValueError(f"{where} is not a readable safetensors file: {err}") from None
    return entries


def _fit_problems(module: nn.Module, header: dict[str, tuple[tuple[int, ...], str]]) -> list[str]:
    """Why weights with ``header`` do not fit ``module`` (empty when they do)."""
    own = module.state_dict()
    name = type(module).__name__
    unexpected = [k for k in header if k not in own]
    missing = [k for k in own if k not in header]
    # safetensors stores a tensor shared by several names once: the other names are aliases
    missing = [k for k in missing if not any(_aliases(own[k], own[j]) for j in header if j in own)]
    if missing or unexpected:
        return [f"does not fit {name}: missing {missing[:5]}, unexpected {unexpected[:5]}"]
    problems = []
    for key, (shape, dtype) in header.items():
        if shape != tuple(own[key].shape):
            problems.append(f"{key!r} is {shape}, {name} expects {tuple(own[key].shape)}")
        elif _DTYPE_KIND.get(dtype) != _kind(own[key].dtype):
            problems.append(f"{key!r} is {dtype}, {name} expects {own[key].dtype}")
    return problems


def _check_header_before_building(
    cls: type, init: dict[str, Any], header: dict[str, tuple[tuple[int, ...], str]], where: str
) -> None:
    """Refuse weights that cannot fit before the module is allocated: the module is built on
    the meta device first (no memory), so a small file whose config asks for a huge model is
    refused by name, not after gigabytes were allocated."""
    try:
        with torch.device("meta"):
            probe = cls(**init)
    except Exception:  # a constructor that cannot run on meta is built for real
        return
    problems = _fit_problems(probe, header)
    if problems:
        raise ValueError(f"{where}: {problems[0]}")


def _load_weights(module: nn.Module, data: bytes, where: str) -> None:
    """Load safetensors ``data`` into ``module`` strictly: names, shapes and kinds of dtype
    (floating, integer, bool) must all fit, and floating weights must be finite."""
    problems = _fit_problems(module, _weights_header(data, where))
    if problems:
        raise ValueError(f"{where}: {problems[0]}")
    try:
        tensors = load_safetensors(data)
    except Exception as err:  # safetensors raises its own error type
        raise ValueError(f"{where} is not a readable safetensors file: {err}") from None
    for key, tensor in tensors.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise ValueError(f"{where}: {key!r} holds {bad} non-finite value(s) (NaN or inf)")
    module.load_state_dict(tensors, strict=False)


def _check_dtype(dtype: Any) -> None:
    if dtype is None:
        return
    if not isinstance(dtype, torch.dtype):
        raise TypeError(f"dtype must be a torch.dtype; got {dtype!r} ({type(dtype).__name__})")
    if not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating dtype (it casts floating tensors); got {dtype}")


class PretrainedMixin(ConfigMixin):
    """``save_pretrained`` / ``from_pretrained`` / ``push_to_hub`` for modules; the config is
    captured by :class:`~geometry.io.config.ConfigMixin` from the constructor's arguments."""

    def _hub_config(self) -> dict[str, Any]:
        config = encode_config(self.config)
        reserved = [k for k in config if k.startswith("_")]
        if reserved:
            raise ValueError(
                f"{type(self).__name__}.config key {reserved[0]!r} starts with '_', which "
                "checkpoint metadata reserves; rename the constructor argument"
            )
        return config

    @classmethod
    def _upgrade_config(cls, config: dict[str, Any], *, where: str) -> dict[str, Any]:
        """Translate a config saved by an older version into today's arguments (a subclass
        that renamed or retired options overrides this; see ``retire_options``)."""
        return config

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write ``config.json``, ``model.safetensors`` and ``README.md`` into ``directory``.

        The three replace the previous checkpoint there in one atomic step; other files in the
        folder are carried over (hard-linked) into the new version.

        Returns:
            The folder.
        """
        if not isinstance(self, nn.Module):
            raise TypeError(f"PretrainedMixin needs an nn.Module; got {type(self).__name__}")
        target = Path(directory).absolute()
        if target.is_symlink():
            target = target.resolve()  # replace the folder it points to, keep the link
        if target.is_file():  # one stat: a concurrent swap can hide a folder for a moment
            raise ValueError(f"save_pretrained needs a folder; {target} is a file")
        if Path.cwd().resolve().is_relative_to(target.resolve()):
            raise ValueError(
                f"save_pretrained replaces {target} as a whole, so it cannot be the working "
                "directory or hold it; save into a sub-folder"
            )
        init = self._hub_config()
        target.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(target.parent, name=target.name)
        staged = temporary_name(target)
        staged.mkdir()
        try:
            save_model(self, str(staged / WEIGHTS_NAME), metadata={"format": "pt"})
            digest = _sync_and_hash(staged / WEIGHTS_NAME)
            version = _library_version()
            meta = {
                "_class_name": type(self).__name__,
                "_format_version": FORMAT_VERSION,
                "_weights_sha256": digest,
                "_library_name": LIBRARY,
                "_library_version": version,
            }
            _write_synced(staged / CONFIG_NAME, json.dumps({**meta, **init}, indent=2) + "\n")
            card = hub.model_card(
                type(self), init, library=LIBRARY, version=version, weights_sha256=digest
            )
            _write_synced(staged / CARD_NAME, card)
            _carry_over(target, staged)
            fsync_dir(staged)
            replace_dir(staged, target)
        except BaseException:
            shutil.rmtree(staged, ignore_errors=True)
            raise
        return Path(directory)

    @classmethod
    def from_pretrained(
        cls: type[M],
        name_or_path: str | os.PathLike,
        *,
        device: str | torch.device | None = None,
        dtype: torch.dtype | None = None,
        revision: str | None = None,
        cache_dir: str | os.PathLike | None = None,
        local_files_only: bool | None = None,
        **overrides: Any,
    ) -> M:
        """Rebuild from ``config.json`` (with ``overrides``) and load the weights strictly.

        Args:
            name_or_path: a folder written by :meth:`save_pretrained`, or a Hub repo id
                (``org/name``) resolved through ``huggingface_hub``.
            device: where to put the module (None: the CPU).
            dtype: cast the floating parameters and buffers to it (None: as constructed).
            revision: Hub branch, tag or commit (repo ids only).
            cache_dir: the hub cache (repo ids only; None: ``HF_HUB_CACHE``).
            local_files_only: repo ids from the local hub cache only (None: ``HF_HUB_OFFLINE``).
            **overrides: constructor arguments that replace the saved ones.

        Raises:
            ValueError: a malformed config (naming the file and the key), weights that do not
                match the config's recorded SHA-256 or the module, or pickle weights.
            FileNotFoundError: no such folder and no such Hub repo.
        """
        _check_dtype(dtype)
        folder = Path(name_or_path)
        local = folder.is_dir() or _latest_aside(folder) is not None
        if local:
            try:
                remove_stale_temporaries(folder.parent, name=folder.name)
            except OSError:
                pass  # a read-only location: nothing to tidy
        elif isinstance(name_or_path, str) and hub.looks_like_repo_id(name_or_path):
            folder = hub.snapshot_folder(
                name_or_path,
                filenames=[CONFIG_NAME, WEIGHTS_NAME],
                revision=revision,
                cache_dir=cache_dir,
                local_files_only=local_files_only,
            )
        else:
            raise FileNotFoundError(f"no checkpoint folder at {folder}")
        config_path, weights_path = folder / CONFIG_NAME, folder / WEIGHTS_NAME
        for attempt in range(_READ_ATTEMPTS):
            try:
                raw_config, raw_weights = _read_pair(folder)
            except FileNotFoundError as err:
                error: Exception = FileNotFoundError(
                    f"{folder} is not a complete checkpoint: {err.filename or err} is missing"
                )
            else:
                init, recorded = _parse(raw_config, str(config_path), cls)
                if hashlib.sha256(raw_weights).hexdigest() == recorded:
                    break
                error = ValueError(
                    f"{weights_path} does not match the weights SHA-256 recorded in "
                    f"{config_path} (changed or torn by a writer outside this library?); "
                    "re-save the checkpoint"
                )
            time.sleep(0.01 * (attempt + 1))  # a concurrent writer: read the next version
        else:
            raise error
        init = cls._upgrade_config(init, where=str(config_path))
        _check_arguments(cls, init, overrides, str(config_path))
        init = _decode_arguments(init, str(config_path))
        header = _weights_header(raw_weights, str(weights_path))
        _check_header_before_building(cls, {**init, **overrides}, header, str(weights_path))
        try:
            module = cls(**{**init, **overrides})
        except (TypeError, ValueError) as err:
            raise ValueError(f"{config_path}: cannot build {cls.__name__} from it: {err}") from err
        _load_weights(module, raw_weights, str(weights_path))
        if device is not None or dtype is not None:
            module.to(**{k: v for k, v in (("device", device), ("dtype", dtype)) if v is not None})
        return module

    def push_to_hub(
        self,
        repo_id: str,
        *,
        commit_message: str = "Upload model",
        private: bool | None = None,
        token: str | None = None,
        revision: str | None = None,
        create_pr: bool = False,
    ) -> Any:
        """Save to a temporary folder and upload it to the Hub repo ``repo_id`` (created if
        needed) with ``huggingface_hub.HfApi().upload_folder``; returns its commit info."""
        with tempfile.TemporaryDirectory() as tmp:
            folder = self.save_pretrained(Path(tmp) / "checkpoint")
            return hub.push_folder(
                folder,
                repo_id,
                commit_message=commit_message,
                private=private,
                token=token,
                revision=revision,
                create_pr=create_pr,
            )
