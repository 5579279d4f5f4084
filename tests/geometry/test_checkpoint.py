"""Checkpoints: the hub layout, atomic pair commits, race-free loads, stale temporaries, errors."""

import hashlib
import importlib
import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import ClassVar

import pytest
import torch
from safetensors.torch import save_model
from torch import nn

from fusion import CrossAttentionFusion
from geometry.io import atomic, write_json
from geometry.io.checkpoint import PretrainedMixin
from geometry.io.config import encode_config

ROOT = Path(__file__).resolve().parents[2]


class Marked(PretrainedMixin, nn.Module):
    """Its weights are filled with ``marker``, so a config/weights mix-up is visible."""

    def __init__(self, *, marker: float, size: int = 64) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.full((size,), float(marker)))
        self.register_buffer("steps", torch.arange(3))


def _fusion(seed=0):
    torch.manual_seed(seed)
    return CrossAttentionFusion(8, 6, num_heads=2, out_dim=4)


def _fusion_inputs():
    g = torch.Generator().manual_seed(1)
    return torch.randn(2, 3, 8, generator=g), torch.randn(2, 4, 6, generator=g)


def _run_child(code: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# -- 6. every library model round-trips save -> load -> identical outputs


def _g3t_inputs():
    g = torch.Generator().manual_seed(2)
    return torch.randn(2, 5, 12, generator=g), torch.randn(2, 2, 4, 8, generator=g)


def _build(module: str, name: str, *args, **kwargs):
    """Imported when the test runs, so one model's import error fails only its own case."""
    obj = importlib.import_module(module)
    for part in name.split("."):
        obj = obj[part] if isinstance(obj, dict) else getattr(obj, part)
    return obj(*args, **kwargs)


MODELS = {
    "AMLHead": (
        lambda: _build(
            "aml", "AMLHead", 4, 6, 16, state_dim=5, hidden_dim=32, depth=2, num_heads=4
        ),
        lambda m: m.predict_action(
            torch.randn(2, 5, 16, generator=torch.Generator().manual_seed(3)),
            state=torch.randn(2, 5, generator=torch.Generator().manual_seed(4)),
            noise=torch.randn(2, 6, 4, generator=torch.Generator().manual_seed(5)),
        ),
    ),
    "G3T": (
        lambda: _build("g3t", "G3T", 12, 8, 16, num_heads=4, gate_hidden_dim=24),
        lambda m: m(*_g3t_inputs()).tokens,
    ),
    "ConcatFuser": (
        lambda: _build("g3t.baselines", "BASELINES.concat", 12, 8, 16, num_heads=4),
        lambda m: m(*_g3t_inputs()).tokens,
    ),
    "CrossAttentionFusion": (
        lambda: _build(
            "fusion", "CrossAttentionFusion", 8, 6, num_heads=2, out_dim=4, norm_layer=nn.RMSNorm
        ),
        lambda m: m(*_fusion_inputs()),
    ),
    "QFormerFusion": (
        lambda: _build("fusion", "QFormerFusion", 8, 6, num_queries=4, num_heads=2, depth=1),
        lambda m: m(*_fusion_inputs()),
    ),
    "DPTHead": (
        lambda: _build(
            "geometry",
            "DPTHead",
            16,
            features=8,
            out_channels=(4, 8, 16, 16),
            head_dim=8,
            patch_size=4,
        ),
        lambda m: m(torch.randn(1, 16, 16, generator=torch.Generator().manual_seed(6))),
    ),
}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_library_models_round_trip_with_identical_outputs(name, tmp_path):
    build, run = MODELS[name]
    torch.manual_seed(0)
    model = build().eval()
    with torch.no_grad():  # weights that differ from a fresh init, so loading must happen
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    model.save_pretrained(tmp_path / "ckpt")
    torch.manual_seed(123)
    loaded = type(model).from_pretrained(tmp_path / "ckpt").eval()
    assert loaded.config == model.config or encode_config(loaded.config) == encode_config(
        model.config
    )
    with torch.no_grad():
        assert torch.equal(run(model), run(loaded))


# -- 4. the hub layout, format 2


def test_layout_is_a_flat_config_weights_and_a_model_card(tmp_path):
    model = _fusion()
    model.save_pretrained(tmp_path / "ckpt")
    names = {p.name for p in (tmp_path / "ckpt").iterdir()}
    assert names == {"config.json", "model.safetensors", "README.md"}
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert config["_class_name"] == "CrossAttentionFusion"
    assert config["_format_version"] == 2
    assert "_library_version" in config
    weights = (tmp_path / "ckpt" / "model.safetensors").read_bytes()
    assert config["_weights_sha256"] == hashlib.sha256(weights).hexdigest()
    init = {k: v for k, v in config.items() if not k.startswith("_")}
    assert init == encode_config(model.config)
    card = (tmp_path / "ckpt" / "README.md").read_text()
    assert "CrossAttentionFusion" in card and "from_pretrained" in card
    assert "| semantic_dim | `8` |" in card
    assert (tmp_path / "parent").exists() is False  # nothing else was created
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no temporaries left


def test_resave_keeps_foreign_files_and_replaces_the_pair(tmp_path):
    folder = tmp_path / "ckpt"
    Marked(marker=1.0).save_pretrained(folder)
    (folder / "processor.json").write_text("{}")
    (folder / "extra").mkdir()
    (folder / "extra" / "vocab.txt").write_text("a b")
    (folder / ".model.safetensors.k2j4.tmp").write_bytes(b"partial")  # an older writer's
    Marked(marker=2.0).save_pretrained(folder)
    assert (folder / "processor.json").read_text() == "{}"
    assert (folder / "extra" / "vocab.txt").read_text() == "a b"
    assert not (folder / ".model.safetensors.k2j4.tmp").exists()
    assert torch.all(Marked.from_pretrained(folder).w == 2.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


def test_a_symlinked_folder_is_replaced_behind_its_link(tmp_path):
    real, link = tmp_path / "real", tmp_path / "link"
    Marked(marker=1.0).save_pretrained(real)
    link.symlink_to(real, target_is_directory=True)
    Marked(marker=2.0).save_pretrained(link)
    assert link.is_symlink() and torch.all(Marked.from_pretrained(real).w == 2.0)


def test_the_working_directory_cannot_be_replaced(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="working directory"):
        Marked(marker=1.0).save_pretrained(".")
    Marked(marker=1.0).save_pretrained("sub")  # relative paths below it are fine
    assert torch.all(Marked.from_pretrained("sub").w == 1.0)


def test_format_1_checkpoints_still_load(tmp_path):
    model = _fusion(seed=4)
    save_model(model, str(tmp_path / "model.safetensors"))
    digest = hashlib.sha256((tmp_path / "model.safetensors").read_bytes()).hexdigest()
    old = {
        "class": "CrossAttentionFusion",
        "format_version": 1,
        "config": encode_config(model.config),
        "weights_sha256": digest,
    }
    (tmp_path / "config.json").write_text(json.dumps(old))
    loaded = CrossAttentionFusion.from_pretrained(tmp_path)
    assert torch.equal(loaded(*_fusion_inputs()), model(*_fusion_inputs()))


def test_device_and_dtype_cast_floating_tensors_only(tmp_path):
    Marked(marker=0.5).save_pretrained(tmp_path)
    loaded = Marked.from_pretrained(tmp_path, device="cpu", dtype=torch.float64)
    assert loaded.w.dtype == torch.float64 and torch.all(loaded.w == 0.5)
    assert loaded.steps.dtype == torch.int64 and loaded.steps.tolist() == [0, 1, 2]
    assert loaded.w.device == torch.device("cpu")
    with pytest.raises(TypeError, match="dtype"):
        Marked.from_pretrained(tmp_path, dtype="float64")
    with pytest.raises(ValueError, match="dtype"):
        Marked.from_pretrained(tmp_path, dtype=torch.int32)


def test_overrides_replace_config_values_and_unknown_ones_are_refused(tmp_path):
    Marked(marker=0.5, size=8).save_pretrained(tmp_path)
    assert Marked.from_pretrained(tmp_path, size=8).w.shape == (8,)
    with pytest.raises(TypeError, match="bogus"):
        Marked.from_pretrained(tmp_path, bogus=1)


def _hub_cache(tmp_path, model, *, repo="models--org--name", commit="a" * 40):
    src = tmp_path / "src"
    model.save_pretrained(src)
    storage = tmp_path / "hub" / repo
    (storage / "refs").mkdir(parents=True)
    (storage / "refs" / "main").write_text(commit)
    (storage / "blobs").mkdir()
    snapshot = storage / "snapshots" / commit
    snapshot.mkdir(parents=True)
    for f in src.iterdir():
        blob = hashlib.sha256(f.read_bytes()).hexdigest()
        (storage / "blobs" / blob).write_bytes(f.read_bytes())
        (snapshot / f.name).symlink_to(Path("..", "..", "blobs", blob))
    return tmp_path / "hub"


def test_loads_a_repo_id_from_the_offline_hub_cache(tmp_path, monkeypatch):
    model = _fusion(seed=7)
    cache = _hub_cache(tmp_path, model)
    monkeypatch.chdir(tmp_path)  # "org/name" is not a local folder here
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    loaded = CrossAttentionFusion.from_pretrained("org/name")
    assert torch.equal(loaded(*_fusion_inputs()), model(*_fusion_inputs()))
    again = CrossAttentionFusion.from_pretrained("org/name", revision="a" * 40)
    assert torch.equal(again(*_fusion_inputs()), model(*_fusion_inputs()))
    monkeypatch.delenv("HF_HUB_CACHE")
    explicit = CrossAttentionFusion.from_pretrained("org/name", cache_dir=cache)
    assert torch.equal(explicit(*_fusion_inputs()), model(*_fusion_inputs()))
    with pytest.raises(FileNotFoundError, match="org/missing"):
        CrossAttentionFusion.from_pretrained("org/missing", cache_dir=cache)
    assert list(cache.rglob("*.tmp")) == []


def test_push_to_hub_uploads_the_saved_folder(monkeypatch):
    huggingface_hub = pytest.importorskip("huggingface_hub")
    calls = []

    class FakeApi:
        def __init__(self, token=None, **kw):
            self.token = token

        def create_repo(self, repo_id, **kw):
            calls.append(("create_repo", repo_id, kw))

        def upload_folder(self, *, repo_id, folder_path, **kw):
            files = sorted(p.name for p in Path(folder_path).iterdir())
            loaded = CrossAttentionFusion.from_pretrained(folder_path)
            calls.append(("upload_folder", repo_id, kw, files, loaded, self.token))
            return "commit-info"

    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    model = _fusion(seed=9)
    out = model.push_to_hub("org/name", commit_message="first", private=True, token="t")
    assert out == "commit-info"
    assert calls[0][0] == "create_repo" and calls[0][1] == "org/name"
    assert calls[0][2]["private"] is True
    kind, repo, kw, files, loaded, token = calls[1]
    assert (kind, repo, token) == ("upload_folder", "org/name", "t")
    assert kw["commit_message"] == "first"
    assert files == ["README.md", "config.json", "model.safetensors"]
    assert torch.equal(loaded(*_fusion_inputs()), model(*_fusion_inputs()))


# -- 5. errors that name things


def _saved(tmp_path):
    folder = tmp_path / "ckpt"
    _fusion().save_pretrained(folder)
    return folder, json.loads((folder / "config.json").read_text())


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda c: c.pop("_class_name"), r"config\.json.*_class_name"),
        (lambda c: c.update(_class_name="G3T"), r"config\.json.*'G3T'.*CrossAttentionFusion"),
        (lambda c: c.update(bogus=1), r"config\.json.*'bogus'"),
        (lambda c: c.pop("semantic_dim"), r"config\.json.*'semantic_dim'"),
        (lambda c: c.update(_format_version=99), r"config\.json.*format 99.*newer"),
        (lambda c: c.pop("_weights_sha256"), r"config\.json.*_weights_sha256"),
        (lambda c: c.update(num_heads=5), r"config\.json"),  # the constructor refuses it
    ],
    ids=["no-class", "wrong-class", "unknown-arg", "missing-arg", "newer", "no-hash", "bad-value"],
)
def test_malformed_config_names_the_file_and_the_key(tmp_path, edit, match):
    folder, config = _saved(tmp_path)
    edit(config)
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=match):
        CrossAttentionFusion.from_pretrained(folder)


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", ""])
def test_config_that_is_not_a_json_object_names_the_file(tmp_path, text):
    folder, _ = _saved(tmp_path)
    (folder / "config.json").write_text(text)
    with pytest.raises(ValueError, match=r"config\.json"):
        CrossAttentionFusion.from_pretrained(folder)


def test_format_1_without_its_keys_names_them(tmp_path):
    folder, _ = _saved(tmp_path)
    (folder / "config.json").write_text(json.dumps({"class": "CrossAttentionFusion"}))
    with pytest.raises(ValueError, match=r"config\.json.*format_version"):
        CrossAttentionFusion.from_pretrained(folder)


def test_weights_not_matching_the_recorded_hash_name_the_file(tmp_path):
    folder, _ = _saved(tmp_path)
    save_model(_fusion(seed=5), str(folder / "model.safetensors"))  # same shapes, other values
    with pytest.raises(ValueError, match=r"model\.safetensors.*does not match"):
        CrossAttentionFusion.from_pretrained(folder)


def test_weights_of_another_shape_name_the_file(tmp_path):
    folder, config = _saved(tmp_path)
    save_model(
        CrossAttentionFusion(8, 6, num_heads=2, out_dim=5), str(folder / "model.safetensors")
    )
    config["_weights_sha256"] = hashlib.sha256(
        (folder / "model.safetensors").read_bytes()
    ).hexdigest()
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"model\.safetensors"):
        CrossAttentionFusion.from_pretrained(folder)


def test_pickle_weights_are_refused(tmp_path):
    folder, _ = _saved(tmp_path)
    (folder / "model.safetensors").unlink()
    (folder / "pytorch_model.bin").write_bytes(b"\x80\x04not loaded")
    with pytest.raises(ValueError, match=r"pytorch_model\.bin.*pickle"):
        CrossAttentionFusion.from_pretrained(folder)


def test_missing_folder_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        CrossAttentionFusion.from_pretrained(tmp_path / "nowhere")


def test_reserved_config_keys_are_refused_on_save(tmp_path):
    model = Marked(marker=1.0)
    model.config["_class_name"] = "X"
    with pytest.raises(ValueError, match="_class_name"):
        model.save_pretrained(tmp_path)


# -- 3. the folder is fsynced after a rename


def test_atomic_write_fsyncs_the_folder_after_the_rename(tmp_path, monkeypatch):
    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    write_json(tmp_path / "x.json", {"a": 1})
    assert synced == [False, True]  # the file, then its folder
    synced.clear()
    Marked(marker=1.0).save_pretrained(tmp_path / "ckpt")
    assert synced[-1] is True and synced.count(True) >= 2  # staged folder, then the parent


# -- 1. concurrent save/load never pairs config A with weights B

RACE_CHILD = r"""
import errno, json, sys, time
import torch
from torch import nn
from geometry.io.checkpoint import PretrainedMixin

class Marked(PretrainedMixin, nn.Module):
    def __init__(self, *, marker: float, size: int = 64) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.full((size,), float(marker)))
        self.register_buffer("steps", torch.arange(3))

folder, who, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
if sys.argv[4] == "0":  # no RENAME_EXCHANGE: the rename-aside fallback
    from geometry.io import atomic

    def unsupported(a, b):
        raise OSError(errno.EINVAL, "no RENAME_EXCHANGE here")

    atomic._exchange = unsupported
stats = {"loads": 0, "mismatch": 0, "errors": []}
start, i = time.monotonic(), 0
while time.monotonic() - start < seconds:
    i += 1
    Marked(marker=who * 100000 + i, size=1 << 16).save_pretrained(folder)
    try:
        m = Marked.from_pretrained(folder)
    except Exception as e:
        stats["errors"].append(repr(e))
        continue
    stats["loads"] += 1
    stats["mismatch"] += int(not bool(torch.all(m.w == float(m.config["marker"]))))
print(json.dumps(stats))
"""


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "aside"])
def test_two_processes_saving_and_loading_one_folder_never_mix_versions(tmp_path, exchange):
    folder = str(tmp_path / "ckpt")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", RACE_CHILD, folder]
    procs = [
        subprocess.Popen(
            [*cmd, str(k), "2.0", str(int(exchange))], env=env, stdout=subprocess.PIPE, text=True
        )
        for k in (1, 2)
    ]
    stats = [json.loads(p.communicate(timeout=120)[0]) for p in procs]
    assert all(p.returncode == 0 for p in procs)
    for s in stats:
        assert s["loads"] > 0
        assert s["errors"] == [] and s["mismatch"] == 0, s
    assert not [p for p in tmp_path.iterdir() if p.name != "ckpt"]  # no temporaries left


# -- 2. a save killed at the worst point leaves the old or the new checkpoint, and no litter

KILL_CHILD = r"""
import errno, os, signal, sys
import torch
from torch import nn
from geometry.io import atomic
from geometry.io.checkpoint import PretrainedMixin

class Marked(PretrainedMixin, nn.Module):
    def __init__(self, *, marker: float, size: int = 64) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.full((size,), float(marker)))
        self.register_buffer("steps", torch.arange(3))

folder, when, k, exchange = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
calls = [0]

def killing(fn):
    def wrapped(*args, **kwargs):
        calls[0] += 1
        if calls[0] == k and when == "before":
            os.kill(os.getpid(), signal.SIGKILL)
        out = fn(*args, **kwargs)
        if calls[0] == k and when == "after":
            os.kill(os.getpid(), signal.SIGKILL)
        return out
    return wrapped

os.rename, os.replace = killing(os.rename), killing(os.replace)
if hasattr(atomic, "_exchange"):
    if exchange:
        atomic._exchange = killing(atomic._exchange)
    else:
        def unsupported(a, b):
            raise OSError(errno.EINVAL, "no RENAME_EXCHANGE here")
        atomic._exchange = unsupported
Marked(marker=2.0).save_pretrained(folder)
print("finished")
"""


@pytest.mark.parametrize(
    "when, k, exchange",
    [("before", 1, True), ("after", 1, True), ("after", 1, False), ("after", 2, False)],
    ids=["staged", "exchanged", "aside", "renamed"],
)
def test_a_killed_save_leaves_an_intact_checkpoint_and_stale_temporaries_go(
    tmp_path, when, k, exchange, monkeypatch
):
    folder = tmp_path / "ckpt"
    Marked(marker=1.0).save_pretrained(folder)
    out = _run_child(KILL_CHILD, str(folder), when, str(k), "1" if exchange else "0")
    assert out.returncode == -9, (out.stdout, out.stderr)
    loaded = Marked.from_pretrained(folder)
    assert float(loaded.config["marker"]) in (1.0, 2.0)
    assert torch.all(loaded.w == float(loaded.config["marker"]))
    # the dead writer's temporaries go once stale by age (here: at once); a pid check alone
    # never removes them (a live writer in another pid namespace looks dead)
    monkeypatch.setattr(atomic, "STALE_AFTER", -1.0)
    Marked(marker=3.0).save_pretrained(folder)
    assert torch.all(Marked.from_pretrained(folder).w == 3.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    assert not [p for p in folder.rglob("*") if p.name.endswith((".tmp", ".old"))]


def test_only_stale_temporaries_are_removed(tmp_path):
    folder = tmp_path / "ckpt"
    now = int(time.time())
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], stdout=subprocess.PIPE
    )
    dead_pid = int(dead.stdout)
    live = tmp_path / f".ckpt.{os.getpid()}.{now}.0123abcd.tmp"
    old = tmp_path / f".ckpt.{os.getpid()}.{now - 7200}.0123abce.tmp"
    gone = tmp_path / f".ckpt.{dead_pid}.{now}.0123abcf.tmp"
    for p in (live, old, gone):
        p.mkdir()
        (p / "config.json").write_text("{}")
    file_live = tmp_path / f".other.json.{os.getpid()}.{now}.0123abd0.tmp"
    file_live.write_text("partial")
    Marked(marker=1.0).save_pretrained(folder)
    # `gone`'s pid is dead here, but it may be a live writer in another container: it stays
    assert live.exists() and file_live.exists() and gone.exists()
    assert not old.exists()
    atomic.remove_stale_temporaries(tmp_path)
    assert live.exists() and file_live.exists() and gone.exists()
    atomic.remove_stale_temporaries(tmp_path, max_age=-1.0)
    assert not live.exists() and not file_live.exists() and not gone.exists()


def test_a_writer_whose_pid_is_invisible_keeps_its_staging_folder(tmp_path):
    """Another container's writer: its pid names no process here, its save must still land."""
    folder = tmp_path / "ckpt"
    Marked(marker=1.0).save_pretrained(folder)
    staged = atomic.temporary_name(folder)
    staged = staged.with_name(staged.name.replace(f".{os.getpid()}.", ".999999999.", 1))
    staged.mkdir()
    Marked(marker=2.0).save_pretrained(staged)  # the other writer staging its checkpoint
    for _ in range(3):  # loaders and writers here tidy the folder meanwhile
        Marked.from_pretrained(folder)
        Marked(marker=3.0).save_pretrained(folder)
    assert staged.exists()
    atomic.replace_dir(staged, folder)  # the other writer commits
    assert torch.all(Marked.from_pretrained(folder).w == 2.0)


def test_a_lost_target_is_recovered_from_the_aside_copy(tmp_path):
    folder = tmp_path / "ckpt"
    Marked(marker=1.0).save_pretrained(folder)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], stdout=subprocess.PIPE
    )
    aside = tmp_path / f".ckpt.{int(dead.stdout)}.{int(time.time())}.0123abcd.old"
    folder.rename(aside)  # what a writer killed between the two fallback renames leaves
    assert torch.all(Marked.from_pretrained(folder).w == 1.0)
    Marked(marker=2.0).save_pretrained(folder)
    assert torch.all(Marked.from_pretrained(folder).w == 2.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


# -- a config or weights file crafted or broken by someone else


class Counted(PretrainedMixin, nn.Module):
    """Records on which device each construction allocated its weight."""

    built: ClassVar[list[str]] = []

    def __init__(self, *, size: int = 8) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.zeros(size))
        Counted.built.append(self.w.device.type)


def _rewrite_config(folder: Path, **changes) -> None:
    path = folder / "config.json"
    config = json.loads(path.read_text())
    config.update(changes)
    path.write_text(json.dumps(config))


def _rewrite_weights(folder: Path, tensors: dict[str, torch.Tensor]) -> None:
    from safetensors.torch import save_file

    save_file(tensors, str(folder / "model.safetensors"))
    digest = hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()
    _rewrite_config(folder, _weights_sha256=digest)


def test_a_config_that_asks_for_a_huge_model_is_refused_before_allocating_it(tmp_path):
    Counted(size=8).save_pretrained(tmp_path / "ckpt")
    _rewrite_config(tmp_path / "ckpt", size=10**11)  # 400 GB of float32
    Counted.built.clear()
    with pytest.raises(ValueError, match=r"'w' is \(8,\), Counted expects \(100000000000,\)"):
        Counted.from_pretrained(tmp_path / "ckpt")
    assert Counted.built == ["meta"]  # only the free probe was built
    _rewrite_config(tmp_path / "ckpt", size=8)
    Counted.built.clear()
    Counted.from_pretrained(tmp_path / "ckpt")
    assert Counted.built == ["meta", "cpu"]


@pytest.mark.parametrize(
    ("w", "steps", "problem"),
    [
        (torch.ones(64, dtype=torch.bool), torch.arange(3), r"'w' is BOOL, Marked expects"),
        (torch.ones(64, dtype=torch.int32), torch.arange(3), r"'w' is I32, Marked expects"),
        (torch.ones(64), torch.arange(3).float(), r"'steps' is F32, Marked expects torch.int64"),
        (torch.full((64,), float("nan")), torch.arange(3), r"'w' holds 64 non-finite"),
        (torch.ones(64).index_fill(0, torch.tensor([3]), float("inf")), torch.arange(3),
         r"'w' holds 1 non-finite"),
    ],
)  # fmt: skip
def test_weights_of_the_wrong_kind_or_not_finite_are_refused(tmp_path, w, steps, problem):
    Marked(marker=1.0).save_pretrained(tmp_path / "ckpt")
    _rewrite_weights(tmp_path / "ckpt", {"w": w, "steps": steps})
    with pytest.raises(ValueError, match=problem):
        Marked.from_pretrained(tmp_path / "ckpt")


def test_float16_weights_load_into_a_float32_module(tmp_path):
    """Released weights are float16: another floating dtype is a legal cast, not an error."""
    Marked(marker=1.0).save_pretrained(tmp_path / "ckpt")
    _rewrite_weights(
        tmp_path / "ckpt", {"w": torch.full((64,), 0.5).half(), "steps": torch.arange(3)}
    )
    loaded = Marked.from_pretrained(tmp_path / "ckpt")
    assert loaded.w.dtype == torch.float32 and torch.all(loaded.w == 0.5)


@pytest.mark.parametrize("text", ["[" * 200_000 + "]" * 200_000, '{"a": ' * 200_000])
def test_a_deeply_nested_config_is_a_value_error_naming_the_file(tmp_path, text):
    Marked(marker=1.0).save_pretrained(tmp_path / "ckpt")
    (tmp_path / "ckpt" / "config.json").write_text(text)
    with pytest.raises(ValueError, match=r"config\.json is (nested too deeply|not valid JSON)"):
        Marked.from_pretrained(tmp_path / "ckpt")


def test_read_json_names_the_file_it_cannot_read(tmp_path):
    path = tmp_path / "state.json"
    path.write_text("not json")
    with pytest.raises(ValueError, match=r"state\.json is not valid JSON"):
        atomic.read_json(path)
