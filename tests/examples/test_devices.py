"""Device plumbing on CPU: --device parsing, DDP backend, per-rank device, autocast, and that a
training step creates no tensor off the trainer's device."""

import importlib

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import examples.train.trainer as train
from examples.devices import (
    autocast,
    available_cores,
    cpu_threads,
    ddp_backend,
    default_device,
    rank_device,
    resolve_device,
    to_device,
)
from examples.train.run_inputs import load_run_inputs
from examples.train.trainer import TrainConfig, Trainer, setup_device

from ._tiny import tiny_run


def _fake_cuda(monkeypatch, count: int) -> list:
    """Pretend this machine has ``count`` CUDA devices; returns the set_device calls."""
    calls = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)
    monkeypatch.setattr(torch.cuda, "set_device", calls.append)
    return calls


# ---------------------------------------------------------------- backend and rank device


@pytest.mark.parametrize(
    ("device", "backend"), [("cpu", "gloo"), ("cuda", "nccl"), ("cuda:3", "nccl")]
)
def test_the_backend_follows_the_device(device, backend):
    assert ddp_backend(device) == backend
    assert ddp_backend(torch.device(device)) == backend


def test_a_device_without_a_backend_is_refused():
    with pytest.raises(ValueError, match="'meta'"):
        ddp_backend("meta")


@pytest.mark.parametrize("local_rank", [0, 1, 3])
def test_each_rank_uses_the_gpu_of_its_local_rank(local_rank):
    env = {"LOCAL_RANK": str(local_rank), "WORLD_SIZE": "4"}
    assert rank_device("cuda", env=env, device_count=4) == torch.device("cuda", local_rank)


def test_the_rank_device_on_cpu_and_in_one_process():
    env = {"LOCAL_RANK": "1", "WORLD_SIZE": "2"}
    assert rank_device("cpu", env=env, device_count=0) == torch.device("cpu")
    assert rank_device("cuda", env={}, device_count=1) == torch.device("cuda", 0)
    assert rank_device("cuda:2", env={}, device_count=3) == torch.device("cuda", 2)


def test_bad_rank_devices_are_refused():
    with pytest.raises(ValueError, match=r"LOCAL_RANK=2.*2 CUDA device"):
        rank_device("cuda", env={"LOCAL_RANK": "2", "WORLD_SIZE": "3"}, device_count=2)
    with pytest.raises(ValueError, match="'cuda:1' names one GPU but WORLD_SIZE is 2"):
        rank_device("cuda:1", env={"LOCAL_RANK": "0", "WORLD_SIZE": "2"}, device_count=2)
    with pytest.raises(ValueError, match="LOCAL_RANK must be an integer; got 'x'"):
        rank_device("cuda", env={"LOCAL_RANK": "x"}, device_count=2)


def test_setup_picks_the_backend_from_the_device_not_the_machine(monkeypatch):
    groups = []
    monkeypatch.setattr(train.dist, "init_process_group", groups.append)
    monkeypatch.setattr(train.dist, "is_initialized", lambda: False)
    set_device = _fake_cuda(monkeypatch, 2)  # a GPU machine, training on CPU
    env = {"LOCAL_RANK": "1", "WORLD_SIZE": "2"}
    assert setup_device("cpu", env=env) == torch.device("cpu")
    assert groups == ["gloo"] and set_device == []
    assert setup_device("cuda", env=env) == torch.device("cuda", 1)
    assert groups == ["gloo", "nccl"] and set_device == [torch.device("cuda", 1)]
    assert setup_device("cuda", env={}) == torch.device("cuda", 0)  # one process: no group
    assert groups == ["gloo", "nccl"]


# ---------------------------------------------------------------- --device


def test_resolve_device(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    _fake_cuda(monkeypatch, 0)
    assert default_device() == "cpu" and resolve_device(None) == torch.device("cpu")
    with pytest.raises(ValueError, match=r"'cuda' is not available: .*no CUDA device"):
        resolve_device("cuda")
    _fake_cuda(monkeypatch, 2)
    assert default_device() == "cuda" and resolve_device(None) == torch.device("cuda")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(ValueError, match=r"'cuda:2' is not available: .*2 CUDA device"):
        resolve_device("cuda:2")


@pytest.mark.parametrize("name", ["gpu0", "mps", "meta", ""])
def test_unknown_devices_are_refused(name):
    with pytest.raises(ValueError, match=f"'cpu', 'cuda' or 'cuda:N'; got {name!r}"):
        resolve_device(name)


@pytest.mark.parametrize(
    ("module", "required"),
    [
        ("examples.train.trainer", ["--run-dir", "r"]),
        ("examples.eval.metaworld", ["--policy", "p"]),
        ("examples.pipeline", []),
    ],
)
def test_every_cli_validates_device(module, required, capsys, monkeypatch):
    _fake_cuda(monkeypatch, 0)
    parser = importlib.import_module(module).build_parser()
    assert parser.parse_args([*required, "--device", "cpu"]).device == "cpu"
    assert parser.get_default("device") == "cpu"  # no CUDA here
    for bad, why in (("tpu", "got 'tpu'"), ("cuda", "no CUDA device")):
        with pytest.raises(SystemExit) as e:
            parser.parse_args([*required, "--device", bad])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert "--device" in err and why in err, err


# ---------------------------------------------------------------- autocast and moves


def test_autocast_uses_the_device_type():
    a, b = torch.randn(4, 4), torch.randn(4, 4)
    with autocast(torch.device("cpu"), enabled=True) as ctx:
        assert torch.is_autocast_enabled("cpu") and (a @ b).dtype == torch.bfloat16
    assert ctx.device == "cpu" and ctx.fast_dtype == torch.bfloat16
    with autocast("cpu", enabled=False):
        assert (a @ b).dtype == torch.float32
    assert autocast("cuda:1", enabled=False).device == "cuda"


def test_to_device_moves_every_tensor_and_keeps_the_rest():
    g = torch.Generator()
    tree = {"a": torch.ones(2), "images": {"main": torch.zeros(1, 3)}, "l": [torch.ones(1)]}
    tree |= {"generator": g, "text": ["x"]}
    moved = to_device(tree, "meta")
    assert moved["a"].is_meta and moved["images"]["main"].is_meta and moved["l"][0].is_meta
    assert moved["images"]["main"].shape == (1, 3)
    assert moved["generator"] is g and moved["text"] == ["x"]


# ---------------------------------------------------------------- the training step


def _trainer(run, device="cpu", **kw):
    policy, data = load_run_inputs(run)
    cfg = TrainConfig(steps=4, batch_size=3, warmup_steps=1, checkpoint_every=10, **kw)
    return Trainer(policy, data, cfg, run, device=device)


def test_batches_are_drawn_on_cpu_and_moved_to_the_device(tmp_path):
    run = tiny_run(tmp_path)
    cpu = _trainer(run).draw_batch(2)
    meta_trainer = _trainer(run, device="meta")
    assert all(p.is_meta for p in meta_trainer.policy.parameters())
    meta = meta_trainer.draw_batch(2)
    assert meta["generator"].device == torch.device("cpu")
    flat_cpu = {k: v for k, v in cpu.items() if isinstance(v, torch.Tensor)}
    flat_cpu |= {f"images.{k}": v for k, v in cpu["images"].items()}
    flat_meta = {k: v for k, v in meta.items() if isinstance(v, torch.Tensor)}
    flat_meta |= {f"images.{k}": v for k, v in meta["images"].items()}
    assert flat_cpu.keys() == flat_meta.keys() and "actions" in flat_cpu
    for k, v in flat_meta.items():
        assert v.is_meta and v.shape == flat_cpu[k].shape and v.dtype == flat_cpu[k].dtype, k
    # the same step draws the same batch, and the generator continues where the draws ended
    again = _trainer(run).draw_batch(2)
    assert torch.equal(again["actions"], cpu["actions"])
    assert torch.equal(
        torch.rand(3, generator=again["generator"]), torch.rand(3, generator=cpu["generator"])
    )


class _CreatedDevices(TorchDispatchMode):
    """Records the device type of every tensor an operation returns."""

    def __init__(self):
        super().__init__()
        self.devices: dict[str, str] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for o in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(o, torch.Tensor):
                self.devices.setdefault(o.device.type, str(func))
        return out


@pytest.mark.parametrize("bf16", [False, True])
def test_a_training_step_creates_tensors_on_the_trainer_device_only(tmp_path, bf16):
    """With the default device set to ``meta``, a tensor the step creates without an
    explicit device would land there; every tensor must be on the trainer's device."""
    t = _trainer(tiny_run(tmp_path), ema_decay=0.5, bf16=bf16)
    t.train_step()  # the optimizer's state exists from here on
    rec = _CreatedDevices()
    with torch.device("meta"), rec:
        info = t.train_step()
    assert set(rec.devices) == {"cpu"}, rec.devices
    assert t.step == 2 and torch.isfinite(torch.tensor(info["loss"]))


def test_the_step_autocasts_on_the_trainer_device(tmp_path, monkeypatch):
    calls = []

    def recording(device, *, enabled):
        calls.append((device, enabled))
        return autocast(device, enabled=enabled)

    monkeypatch.setattr(train, "autocast", recording)
    run = tiny_run(tmp_path)
    plain, mixed = _trainer(run), _trainer(run, bf16=True)
    for _ in range(2):  # the head's output layer starts at zero: step 0 cannot tell
        a, b = plain.train_step(), mixed.train_step()
    assert calls == [(plain.device, False), (mixed.device, True)] * 2
    assert a["loss"] != b["loss"]  # bf16 autocast was in effect


@pytest.mark.parametrize("n", [1, 2, 3])
def test_cpu_threads_sets_and_restores_the_thread_count(n):
    before = torch.get_num_threads()
    with cpu_threads(n) as got:
        assert got == n and torch.get_num_threads() == n
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), cpu_threads(n):
        raise RuntimeError("inside")
    assert torch.get_num_threads() == before  # restored on error too
    with cpu_threads() as got:
        assert got == available_cores() == torch.get_num_threads()
    assert torch.get_num_threads() == before


@pytest.mark.parametrize("n", [0, -1, 1.5, True])
def test_cpu_threads_refuses_bad_counts(n):
    with pytest.raises(ValueError, match="cpu_threads: n must be a positive int"), cpu_threads(n):
        pass
