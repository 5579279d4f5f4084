"""The Hugging Face Hub side of checkpoints: repo ids resolved to folders, uploads, model cards.

``huggingface_hub`` is imported only inside these functions, so ``import geometry`` never loads
it. Offline (``HF_HUB_OFFLINE=1``) a repo id resolves from the local hub cache; the environment
is read at call time, not when the hub client was first imported.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

#: A Hub repo id: ``name`` or ``namespace/name``.
_REPO_ID = re.compile(r"[A-Za-z0-9][\w.-]*(/[A-Za-z0-9][\w.-]*)?")


def looks_like_repo_id(name: str) -> bool:
    """True if ``name`` has the form of a Hub repo id (``org/name``), not of a file path."""
    return bool(_REPO_ID.fullmatch(name)) and ".." not in name and not name.endswith(".")


def _hub():
    try:
        import huggingface_hub
    except ImportError as err:  # pragma: no cover - installed with timm
        raise ImportError(
            "loading or pushing a Hub repo id needs huggingface_hub: pip install huggingface_hub"
        ) from err
    return huggingface_hub


def _env_true(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in {"1", "true", "yes", "on"}


def snapshot_folder(
    repo_id: str,
    *,
    filenames: list[str],
    revision: str | None = None,
    cache_dir: str | os.PathLike | None = None,
    local_files_only: bool | None = None,
) -> Path:
    """The local snapshot folder of ``repo_id`` holding ``filenames`` (downloaded if allowed).

    Args:
        repo_id: ``org/name`` on the Hub.
        filenames: the files the snapshot must hold (nothing else is downloaded).
        revision: a branch, tag or commit hash (None: ``main``).
        cache_dir: the hub cache (None: ``HF_HUB_CACHE`` or the hub client's default).
        local_files_only: only the local cache (None: ``HF_HUB_OFFLINE``).

    Raises:
        FileNotFoundError: naming the repo id, when it cannot be resolved.
    """
    hub = _hub()
    if local_files_only is None:
        local_files_only = (
            _env_true("HF_HUB_OFFLINE")
            or _env_true("TRANSFORMERS_OFFLINE")
            or bool(hub.constants.HF_HUB_OFFLINE)
        )
    if cache_dir is None:
        cache_dir = os.environ.get("HF_HUB_CACHE") or None
    try:
        folder = hub.snapshot_download(
            repo_id,
            revision=revision,
            cache_dir=cache_dir,
            local_files_only=local_files_only,
            allow_patterns=filenames,
            library_name="aml-g3t",
        )
    except (OSError, ValueError) as err:
        where = "in the local hub cache (offline)" if local_files_only else "on the Hub"
        raise FileNotFoundError(
            f"{repo_id!r} is not a local folder, and no checkpoint of that repo id was found "
            f"{where} (revision {revision or 'main'}): {err}"
        ) from err
    return Path(folder)


def push_folder(
    folder: str | os.PathLike,
    repo_id: str,
    *,
    commit_message: str = "Upload model",
    private: bool | None = None,
    token: str | None = None,
    revision: str | None = None,
    create_pr: bool = False,
) -> Any:
    """Create ``repo_id`` if needed and upload ``folder`` to it; returns the commit info."""
    api = _hub().HfApi(token=token)
    api.create_repo(repo_id, private=private, exist_ok=True)
    return api.upload_folder(
        repo_id=repo_id,
        folder_path=str(folder),
        commit_message=commit_message,
        revision=revision,
        create_pr=create_pr,
    )


def model_card(
    cls: type, config: dict[str, Any], *, library: str, version: str, weights_sha256: str
) -> str:
    """A ``README.md`` for a checkpoint: what it is, its configuration, how to load it."""
    rows = "\n".join(
        f"| {name} | `{json.dumps(value).replace('|', '&#124;')}` |"
        for name, value in config.items()
    )
    return f"""---
library_name: {library}
tags:
- {library}
- pytorch
- robotics
---

# {cls.__name__}

A `{cls.__module__}.{cls.__qualname__}` checkpoint written by {library} {version}:
`config.json` holds its constructor arguments (plus `_`-prefixed metadata) and
`model.safetensors` its weights (SHA-256 `{weights_sha256}`).

## Configuration

| argument | value |
| --- | --- |
{rows}

## How to load

```python
from {cls.__module__} import {cls.__qualname__}

model = {cls.__qualname__}.from_pretrained("path/to/this/folder")  # or a Hub repo id
```
"""
