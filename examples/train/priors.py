"""Released priors: the frozen modules of a prepared run as one float16 file with a model card.

A release folder holds

* ``priors.safetensors``: the weights of the frozen modules (``geometry_encoder``,
  ``view_encoder``, ``synthesizer``), or of the pre-trained semantic encoder (``semantic``:
  :mod:`examples.train.semantic_prior`); keys ``<module>.<parameter>``, float16;
* ``priors.json``: each module's constructor config, the file's SHA-256 and size, and the
  card's facts (corpus, steps, held-out figures, the command that rebuilds it);
* ``README.md``: the model card, written from ``priors.json``.

:func:`release_priors` writes one from a policy (a prepared run's ``init_policy``);
:func:`load_priors` loads it into a policy's frozen modules, after checking the file's SHA-256
against ``priors.json`` (and against an expected digest, when the caller pins one) and each
module's config against the policy's: a file that differs is refused by name, before any
weight is read. A prepared run takes a release as its priors with ``frozen_from=RELEASE``
(:func:`examples.pipeline.prepare.prepare`).

The float16 weights are what a user loads, so held-out figures of a release are measured on the
released weights (loaded back into float32 modules), not on the float32 run they came from.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from torch import nn

from geometry.io.atomic import load_tensors, read_json, save_tensors, write_json
from geometry.io.config import encode_config

__all__ = [
    "PRIORS_FILE",
    "PRIORS_JSON",
    "PRIOR_MODULES",
    "RELEASE_MODULES",
    "is_release",
    "load_priors",
    "release_priors",
    "sha256_of",
]

PRIOR_MODULES = ("geometry_encoder", "view_encoder", "synthesizer")
#: every policy module a release may hold: the frozen priors and the semantic encoder
RELEASE_MODULES = (*PRIOR_MODULES, "semantic")
PRIORS_FILE = "priors.safetensors"
PRIORS_JSON = "priors.json"
FORMAT_VERSION = 1
#: the most that the released priors of this project may weigh, all of them together
MAX_RELEASE_BYTES = 50 * 1024 * 1024


def sha256_of(path: Path) -> str:
    """The SHA-256 of the file at ``path``, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def is_release(folder: Path) -> bool:
    """Whether ``folder`` holds released priors (``priors.json``)."""
    return (Path(folder) / PRIORS_JSON).is_file()


def _modules(policy: nn.Module, names: tuple[str, ...] = PRIOR_MODULES) -> dict[str, nn.Module]:
    unknown = [n for n in names if n not in RELEASE_MODULES]
    if unknown:
        raise ValueError(f"names {unknown} are not release modules {RELEASE_MODULES}")
    return {n: m for n in names if (m := getattr(policy, n, None)) is not None}


def release_priors(
    policy: nn.Module,
    out: Path,
    *,
    card: dict[str, Any],
    names: tuple[str, ...] = PRIOR_MODULES,
) -> Path:
    """Write the modules ``names`` of ``policy`` (by default its frozen priors) to the
    release folder ``out`` (created); returns ``out``.

    Args:
        policy: a policy (or any module) with at least one of ``names`` as an attribute.
        out: the release folder.
        card: the model card's facts, JSON values: ``name``, ``corpus`` (how the frames were
            made), ``steps`` (per module), ``heldout`` (figures on frames the corpus never
            held), ``command`` (what rebuilds it), and anything else worth stating.

    Raises:
        names: which of :data:`RELEASE_MODULES` to write.

    Raises:
        ValueError: ``policy`` has none of the modules, ``card`` lacks a required fact, or the
            file would exceed :data:`MAX_RELEASE_BYTES`.
    """
    modules = _modules(policy, names)
    if not modules:
        raise ValueError(f"policy has none of the modules {names}")
    missing = [k for k in ("name", "corpus", "steps", "heldout", "command") if k not in card]
    if missing:
        raise ValueError(
            f"card lacks {missing}: a release states its corpus, steps, figures, command"
        )
    tensors = {
        f"{name}.{key}": value.detach().to(
            torch.float16 if value.is_floating_point() else value.dtype
        )
        for name, module in modules.items()
        for key, value in module.state_dict().items()
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_tensors(out / PRIORS_FILE, tensors, metadata={"format_version": str(FORMAT_VERSION)})
    size = (out / PRIORS_FILE).stat().st_size
    if size > MAX_RELEASE_BYTES:
        (out / PRIORS_FILE).unlink()
        raise ValueError(f"{out / PRIORS_FILE}: {size} bytes, above {MAX_RELEASE_BYTES}")
    meta = {
        "format_version": FORMAT_VERSION,
        "file": PRIORS_FILE,
        "sha256": sha256_of(out / PRIORS_FILE),
        "bytes": size,
        "dtype": "float16",
        "modules": {n: {"config": encode_config(m.config)} for n, m in modules.items()},
        "parameters": {n: sum(p.numel() for p in m.parameters()) for n, m in modules.items()},
        "card": card,
    }
    write_json(out / PRIORS_JSON, meta)
    (out / "README.md").write_text(model_card(meta))
    return out


def model_card(meta: dict[str, Any]) -> str:
    """The model card of a release, from its ``priors.json``."""
    card = meta["card"]
    lines = [f"# {card['name']}", "", card.get("summary", ""), ""]
    lines += ["| module | parameters | pre-training steps |", "|---|---|---|"]
    for name in meta["modules"]:
        steps = card["steps"].get(name, "-") if isinstance(card["steps"], dict) else "-"
        lines.append(f"| {name} | {meta['parameters'][name]:,} | {steps} |")
    lines += ["", "## Corpus", "", str(card["corpus"]), "", "## Held-out figures", ""]
    heldout = card["heldout"]
    for key, value in heldout.items() if isinstance(heldout, dict) else [("", heldout)]:
        lines.append(f"- {key}: {value}" if key else f"- {value}")
    lines += ["", "## Rebuild", "", "```bash", str(card["command"]), "```", ""]
    lines += [
        f"`{meta['file']}`: {meta['bytes']:,} bytes, {meta['dtype']}, SHA-256 `{meta['sha256']}`."
    ]
    return "\n".join(lines) + "\n"


def load_priors(
    policy: nn.Module,
    folder: Path,
    *,
    sha256: str | None = None,
    names: tuple[str, ...] | None = None,
    freeze: bool = True,
) -> dict[str, Any]:
    """Load the release in ``folder`` into ``policy``'s modules ``names`` (by default its frozen
    priors) and, with ``freeze``, freeze them; returns its ``priors.json``.

    Raises:
        ValueError: the file's SHA-256 differs from ``priors.json``'s (or from ``sha256``), the
            policy lacks a named module, the release lacks a module the policy needs, or holds
            one with another config; each names the file or the module.
    """
    folder = Path(folder)
    meta = read_json(folder / PRIORS_JSON)
    path = folder / meta.get("file", PRIORS_FILE)
    digest = sha256_of(path)
    for want, source in ((meta.get("sha256"), PRIORS_JSON), (sha256, "the expected digest")):
        if want is not None and digest != want:
            raise ValueError(
                f"{path}: SHA-256 {digest} differs from {source}'s {want}; the file is not the "
                "released one (rebuild it with the command of its model card)"
            )
    modules = _modules(policy, PRIOR_MODULES if names is None else tuple(names))
    absent = [n for n in names or () if n not in modules]
    if absent:
        raise ValueError(f"the policy has no {absent[0]} to load from {folder}")
    for name, module in modules.items():
        if name not in meta["modules"]:
            raise ValueError(f"{folder} holds no {name}; this policy needs one")
        have = meta["modules"][name]["config"]
        mine = encode_config(module.config)
        if have != mine:
            diff = {
                k: {"release": have.get(k), "policy": mine.get(k)}
                for k in sorted(set(have) | set(mine))
                if have.get(k) != mine.get(k)
            }
            raise ValueError(f"{folder}: its {name} config differs from this policy's: {diff}")
    tensors = load_tensors(path)
    for name, module in modules.items():
        own = module.state_dict()
        prefix = f"{name}."
        state = {k.removeprefix(prefix): v for k, v in tensors.items() if k.startswith(prefix)}
        if set(state) != set(own):
            raise ValueError(
                f"{path}: {name} holds keys {sorted(set(state) ^ set(own))[:5]} that this "
                "policy's module does not, or lacks them"
            )
        module.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()})
        if freeze:
            module.requires_grad_(False).eval()
    return meta


def build_parser():
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m examples.train.priors",
        description="Release the frozen priors of a prepared run (or a policy folder) as float16 "
        "safetensors with a model card.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument(
        "--source",
        type=Path,
        required=True,
        help="a prepared run (its init_policy) or a policy folder (required)",
    )
    ap.add_argument("--out", type=Path, required=True, help="the release folder (required)")
    ap.add_argument(
        "--card",
        type=Path,
        required=True,
        help="a JSON file of the model card's facts: name, corpus, steps, heldout, command "
        "(required)",
    )
    return ap


def main(argv: list[str] | None = None) -> Path:
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    ap = build_parser()
    args = ap.parse_args(argv)
    source = args.source / "init_policy" if (args.source / "init_policy").is_dir() else args.source
    try:
        card = read_json(args.card)
        out = release_priors(MultiViewVLAPolicy.from_pretrained(source), args.out, card=card)
    except (ValueError, FileNotFoundError) as err:
        ap.error(str(err))
    meta = read_json(out / PRIORS_JSON)
    print(f"released {out / PRIORS_FILE}: {meta['bytes']:,} bytes, SHA-256 {meta['sha256']}")
    return out


if __name__ == "__main__":
    main()
