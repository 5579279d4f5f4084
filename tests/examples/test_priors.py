"""Released priors: float16 round trip, the SHA-256 and config checks, the model card."""

import json
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from examples.train.priors import (
    PRIOR_MODULES,
    PRIORS_FILE,
    PRIORS_JSON,
    is_release,
    load_priors,
    release_priors,
    sha256_of,
)

from ._tiny import tiny_policy

CARD = {
    "name": "tiny priors",
    "corpus": "none: random weights",
    "steps": {"geometry_encoder": 0, "view_encoder": 0, "synthesizer": 0},
    "heldout": {"depth abs_rel": "n/a"},
    "command": "python -c pass",
}


def _release(tmp_path, seed=1):
    return release_priors(tiny_policy(seed=seed), tmp_path / "release", card=CARD)


def test_a_release_loads_back_as_its_float16_weights(tmp_path):
    source = tiny_policy(seed=1)
    out = release_priors(source, tmp_path / "release", card=CARD)
    assert is_release(out) and not is_release(tmp_path)
    target = tiny_policy(seed=2)
    meta = load_priors(target, out)
    assert meta["sha256"] == sha256_of(out / PRIORS_FILE) and meta["dtype"] == "float16"
    for name in PRIOR_MODULES:
        theirs, mine = getattr(source, name).state_dict(), getattr(target, name).state_dict()
        for key, value in theirs.items():
            want = value.to(torch.float16).to(value.dtype) if value.is_floating_point() else value
            assert torch.equal(mine[key], want), (name, key)
        assert not any(p.requires_grad for p in getattr(target, name).parameters())
    # the other parts are the target's own
    fresh = tiny_policy(seed=2).head.state_dict()
    assert all(torch.equal(v, fresh[k]) for k, v in target.head.state_dict().items())
    card = (out / "README.md").read_text()
    assert "tiny priors" in card and meta["sha256"] in card and "python -c pass" in card


def test_a_changed_file_is_refused_by_name(tmp_path):
    out = _release(tmp_path)
    data = bytearray((out / PRIORS_FILE).read_bytes())
    data[-1] ^= 0xFF
    (out / PRIORS_FILE).write_bytes(bytes(data))
    with pytest.raises(
        ValueError, match=r"priors\.safetensors: SHA-256 .* differs from priors\.json"
    ):
        load_priors(tiny_policy(), out)


def test_a_pinned_digest_must_match(tmp_path):
    out = _release(tmp_path)
    digest = json.loads((out / PRIORS_JSON).read_text())["sha256"]
    load_priors(tiny_policy(), out, sha256=digest)
    with pytest.raises(ValueError, match="the expected digest"):
        load_priors(tiny_policy(), out, sha256="0" * 64)


def test_a_module_of_another_config_or_a_missing_one_is_refused(tmp_path):
    out = _release(tmp_path)
    other = tiny_policy(geometry_encoder={"dim": 48, "depth": 1, "num_heads": 2})
    with pytest.raises(ValueError, match="its geometry_encoder config"):
        load_priors(other, out)
    meta = json.loads((out / PRIORS_JSON).read_text())
    del meta["modules"]["synthesizer"]
    (out / PRIORS_JSON).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="holds no synthesizer"):
        load_priors(tiny_policy(), out)


def test_a_release_states_its_facts(tmp_path):
    with pytest.raises(ValueError, match=r"card lacks \['command'\]"):
        release_priors(
            tiny_policy(), tmp_path / "r", card={k: v for k, v in CARD.items() if k != "command"}
        )
    with pytest.raises(ValueError, match="has none of the modules"):
        release_priors(torch.nn.Linear(2, 2), tmp_path / "r", card=CARD)


def test_the_command_line_releases_a_policy_folders_priors(tmp_path, capsys):
    from examples.train.priors import main

    tiny_policy(seed=3).save_pretrained(tmp_path / "run" / "init_policy")
    (tmp_path / "card.json").write_text(json.dumps(CARD))
    card = ["--card", str(tmp_path / "card.json")]
    out = main(["--source", str(tmp_path / "run"), "--out", str(tmp_path / "rel"), *card])
    assert "SHA-256" in capsys.readouterr().out and is_release(out)
    load_priors(tiny_policy(), out)
    (tmp_path / "card.json").write_text(json.dumps({"name": "x"}))
    with pytest.raises(SystemExit):
        main(
            [
                "--source",
                str(tmp_path / "run"),
                "--out",
                str(tmp_path / "rel2"),
                "--card",
                str(tmp_path / "card.json"),
            ]
        )
    assert "card lacks" in capsys.readouterr().err


RELEASES = Path(__file__).resolve().parents[2] / "releases"
COMMITTED = sorted(p.name for p in RELEASES.iterdir() if is_release(p))


def test_the_committed_releases_fit_the_weight_budget():
    """Every committed release together stays within the 50 MB the project allows."""
    assert COMMITTED, "no release under releases/"
    total = sum((RELEASES / n / PRIORS_FILE).stat().st_size for n in COMMITTED)
    assert total <= 50 * 1024 * 1024, total


@pytest.mark.parametrize("name", COMMITTED)
def test_a_committed_release_loads_into_the_main_jobs_policy(name):
    """A release under releases/ (what scripts/main.sh passes): its file is the one its card
    states, its corpus holds the tasks it is for only on train-split layouts, and every module
    loads into the default policy (with the release's semantic stem) as the file holds it."""
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.policies.multiview.configuration import PolicyConfig
    from examples.policies.multiview.modeling import MultiViewVLAPolicy
    from geometry.io.atomic import load_tensors, read_json

    folder = RELEASES / name
    meta = read_json(folder / PRIORS_JSON)
    assert sha256_of(folder / meta["file"]) == meta["sha256"]
    assert meta["bytes"] == (folder / meta["file"]).stat().st_size and meta["dtype"] == "float16"
    assert {"name", "corpus", "steps", "heldout", "command"} <= set(meta["card"])
    # a corpus may hold the tasks the release is for only on train-split layouts
    if set(meta["card"]["for_tasks"]) & set(meta["card"].get("corpus_tasks", [])):
        assert meta["card"].get("corpus_split") == "train", name
    assert (folder / "README.md").is_file()
    names = tuple(meta["modules"])
    stem = meta["modules"].get("semantic", {}).get("config", {}).get("stem", "patch")
    vocab = InstructionTokenizer().vocab_size  # what prepare gives a Meta-World policy
    cfg = PolicyConfig(semantic_stem=stem, vocab_size=vocab)
    policy = MultiViewVLAPolicy(**asdict(cfg))
    load_priors(policy, folder, names=names)
    tensors = load_tensors(folder / meta["file"])
    for module in names:
        for key, value in getattr(policy, module).state_dict().items():
            assert torch.equal(value, tensors[f"{module}.{key}"].to(value.dtype)), (module, key)
            assert value.dtype == torch.float32 or not value.is_floating_point()
        assert all(not p.requires_grad for p in getattr(policy, module).parameters())
