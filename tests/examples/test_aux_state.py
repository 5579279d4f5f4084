"""The auxiliary privileged-state loss (PolicyConfig.aux_state_dims): off by default, its
loss term exactly weighted, its targets standardised and restored, carried by the training set,
and refused with a clear error where its inputs are missing."""

from __future__ import annotations

import pytest
import torch

from examples.policies.multiview.configuration import OBJECT_GOAL_DIMS
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.train.features import TrainingSet
from examples.train.run_inputs import load_training_set, save_training_set
from examples.train.trainer import TrainConfig, Trainer

from ._tiny import tiny_batch, tiny_policy, tiny_training_set

S = 39  # Meta-World's state width
STATS = {"state": {"mean": [0.1 * i for i in range(S)], "std": [1.0 + 0.05 * i for i in range(S)]}}


def _aux_policy(**kw) -> MultiViewVLAPolicy:
    return tiny_policy(**{"aux_state_dims": OBJECT_GOAL_DIMS, "stats": STATS, **kw})


def _batch(policy, b=3, seed=0):
    batch = tiny_batch(policy, b, seed=seed)
    batch["state"] = torch.randn(b, S, generator=torch.Generator().manual_seed(seed + 7))
    return batch


def test_off_by_default_no_probe_and_the_head_loss_unchanged():
    plain = tiny_policy()
    assert plain.aux_head is None and plain.cfg.aux_state_dims == ()
    assert not any(k.startswith("aux_head") for k in plain.state_dict())
    batch = _batch(plain)
    batch["generator"] = torch.Generator().manual_seed(3)
    loss, info = plain(batch)  # a state in the batch is ignored without the option
    assert "aux_state_mse" not in info and info["loss"] == pytest.approx(float(loss.detach()))


def test_the_total_loss_is_the_head_loss_plus_the_weighted_state_error():
    losses, infos = [], []
    for weight in (0.25, 1.0):  # same seed: the same parameters; only the weight differs
        policy = _aux_policy(aux_weight=weight)
        batch = _batch(policy)
        batch["generator"] = torch.Generator().manual_seed(3)
        loss, info = policy(batch)
        losses.append(float(loss.detach()))
        infos.append(info)
    mse = infos[0]["aux_state_mse"]
    assert mse == pytest.approx(infos[1]["aux_state_mse"]) and mse > 0
    assert losses[1] - losses[0] == pytest.approx(0.75 * mse, rel=1e-5)
    assert infos[0]["action_mse"] == pytest.approx(infos[1]["action_mse"])
    assert infos[0]["loss"] == pytest.approx(losses[0])


def test_the_state_error_is_measured_on_standardised_dims():
    policy = _aux_policy()
    batch = _batch(policy)
    state = batch["state"]
    with torch.no_grad():
        context, mask = policy._context(batch)
        pred = policy.aux_head(context, mask)
    dims = list(OBJECT_GOAL_DIMS)
    mean = torch.tensor(STATS["state"]["mean"])[dims]
    std = torch.tensor(STATS["state"]["std"])[dims]
    expected = ((pred - (state[:, dims] - mean) / std) ** 2).mean()
    batch["generator"] = torch.Generator().manual_seed(3)
    _, info = policy(batch)
    assert info["aux_state_mse"] == pytest.approx(float(expected), rel=1e-5)


def test_predict_state_returns_the_state_units():
    policy = _aux_policy()
    last = policy.aux_head.mlp[-1]
    with torch.no_grad():  # a probe that outputs 0 and then 1 standard deviation
        last.weight.zero_()
        last.bias.zero_()
    batch = _batch(policy)
    dims = list(OBJECT_GOAL_DIMS)
    mean = torch.tensor(STATS["state"]["mean"])[dims]
    std = torch.tensor(STATS["state"]["std"])[dims]
    torch.testing.assert_close(policy.predict_state(batch), mean.expand(3, -1))
    with torch.no_grad():
        last.bias.fill_(1.0)
    torch.testing.assert_close(policy.predict_state(batch), (mean + std).expand(3, -1))
    with pytest.raises(ValueError, match="aux_state_dims"):
        tiny_policy().predict_state(batch)


def test_the_state_loss_trains_the_probe_and_the_shared_encoder():
    policy = _aux_policy()
    batch = _batch(policy)
    context, mask = policy._context(batch)
    target = policy._standardise_state(batch["state"], 3)
    torch.nn.functional.mse_loss(policy.aux_head(context, mask), target).backward()
    for name in ("aux_head", "semantic", "fusion", "g3t"):
        grads = [p.grad for p in getattr(policy, name).parameters() if p.requires_grad]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), name
    assert all(p.grad is None for p in policy.head.parameters())


def test_a_saved_policy_keeps_its_probe(tmp_path):
    policy = _aux_policy(aux_weight=0.5)
    policy.save_pretrained(tmp_path / "p")
    back = MultiViewVLAPolicy.from_pretrained(tmp_path / "p")
    assert back.cfg.aux_state_dims == OBJECT_GOAL_DIMS and back.cfg.aux_weight == 0.5
    batch = _batch(policy)
    torch.testing.assert_close(back.predict_state(batch), policy.predict_state(batch))


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"aux_state_dims": (4, 4)}, "distinct"),
        ({"aux_state_dims": (-1,)}, "non-negative"),
        ({"aux_state_dims": (1.5,)}, "non-negative"),
        ({"aux_state_dims": (39,)}, "39-d state"),
        ({"aux_state_dims": (4,), "aux_weight": 0.0}, "aux_weight must be > 0"),
        ({"aux_state_dims": (4,), "stats": {}}, r"needs stats\['state'\]"),
    ],
)
def test_bad_options_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        tiny_policy(**{"stats": STATS, **kw})


def test_a_batch_without_or_with_a_wrong_state_is_refused():
    policy = _aux_policy()
    batch = tiny_batch(policy)
    with pytest.raises(ValueError, match="needs 'state'"):
        policy(batch)
    batch["state"] = torch.zeros(3, 4)
    with pytest.raises(ValueError, match=r"batch\['state'\]"):
        policy(batch)
    batch["state"] = torch.zeros(2, S)
    with pytest.raises(ValueError, match=r"batch\['state'\]"):
        policy(batch)


def _with_state(policy, frames=24):
    ts = tiny_training_set(policy, frames)
    g = torch.Generator().manual_seed(5)
    ts.state = torch.randn(frames, S, generator=g)
    return ts


def test_the_training_set_carries_the_state_through_a_batch_and_a_file(tmp_path):
    policy = _aux_policy()
    ts = _with_state(policy)
    idx = torch.tensor([3, 0, 7])
    batch = ts.batch(idx, torch.Generator().manual_seed(0))
    torch.testing.assert_close(batch["state"], ts.state[idx])
    save_training_set(tmp_path / "t.safetensors", ts)
    back = load_training_set(tmp_path / "t.safetensors")
    assert torch.equal(back.state, ts.state)
    plain = tiny_training_set(policy)
    assert plain.state is None and "state" not in plain.batch(idx, torch.Generator())
    with pytest.raises(ValueError, match="state: expected"):
        TrainingSet(**{**vars(plain), "state": torch.zeros(5, S)})


def test_a_trainer_logs_the_state_error_and_lowers_it(tmp_path):
    policy = _aux_policy()
    cfg = TrainConfig(
        steps=60, batch_size=8, lr=2e-3, semantic_lr=2e-3, warmup_steps=2, log_every=20
    )
    t = Trainer(policy, _with_state(policy), cfg, tmp_path)
    t.fit(progress=False)
    errors = [r["aux_state_mse"] for r in t.history]
    assert len(errors) == 3 and errors[-1] < errors[0], errors


def _tiny_collection(root, frames=6, size=32, tasks=("reach",)):
    """A collection of one episode per task of ``tasks``; returns the episodes in order."""
    from safetensors.torch import save_file

    from geometry.io.atomic import write_json

    g = torch.Generator().manual_seed(11)
    steps = 2 * frames
    (root / "episodes").mkdir(parents=True)
    episodes, entries = [], []
    for i, task in enumerate(tasks):
        episode = {
            "frame_index": torch.arange(0, steps, 2),
            "action": torch.rand(steps, 4, generator=g) * 2 - 1,
            "state": torch.rand(steps, S, generator=g) + i,  # each task its own region
            "success": torch.zeros(steps, dtype=torch.bool),
            **{
                f"rgb_{v}": torch.randint(0, 256, (frames, 3, size, size), generator=g).to(
                    torch.uint8
                )
                for v in ("main", "left", "right", "wrist")
            },
        }
        name = f"episodes/{task}_0000.safetensors"
        save_file(episode, str(root / name))
        entry = {"file": name, "task": task, "task_index": i}
        entries.append({**entry, "success": True, "length": steps, "num_frames": frames})
        episodes.append(episode)
    write_json(
        root / "manifest.json",
        {
            "episodes": entries,
            "rig": {"image_size": size},
            "tasks": list(tasks),
            "views": ["main", "left", "right", "wrist"],
        },
    )
    return episodes[0] if len(tasks) == 1 else episodes


def _collection_policy(data) -> MultiViewVLAPolicy:
    """A tiny probe policy with unit action statistics and the collection's tokenizer."""
    from examples.datasets.chunks import load_manifest
    from examples.datasets.tokenizer import InstructionTokenizer

    tokenizer = InstructionTokenizer.for_collection(load_manifest(data))
    return _aux_policy(
        stats={
            "state": STATS["state"],
            "action": {"q01": [-1.0] * 4, "q99": [1.0] * 4},
            "proprio": {"q01": [0.0] * 4, "q99": [1.0] * 4},
        },
        tokenizer=tokenizer.to_config(),
        vocab_size=tokenizer.vocab_size,
    )


def test_the_heldout_error_reports_the_probe_in_metres(tmp_path):
    from examples.datasets.chunks import load_manifest
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.eval.metaworld import heldout_action_error

    episode = _tiny_collection(tmp_path / "data")
    tokenizer = InstructionTokenizer.for_collection(load_manifest(tmp_path / "data"))
    data = {
        "stats": {
            "state": STATS["state"],
            "action": {"q01": [-1.0] * 4, "q99": [1.0] * 4},
            "proprio": {"q01": [0.0] * 4, "q99": [1.0] * 4},
        },
        "tokenizer": tokenizer.to_config(),
        "vocab_size": tokenizer.vocab_size,
    }
    policy = _aux_policy(**data)
    last = policy.aux_head.mlp[-1]
    with torch.no_grad():  # the probe answers the stats' mean whatever it sees
        last.weight.zero_()
        last.bias.zero_()
    out = heldout_action_error(
        policy, tmp_path / "data", cache_dir=tmp_path / "cache", log=lambda m: None
    )
    dims = list(OBJECT_GOAL_DIMS)
    truth = episode["state"][episode["frame_index"]][:, dims].double()
    err = torch.tensor(STATS["state"]["mean"], dtype=torch.float64)[dims] - truth
    assert out["frames"] == 6 and out["state"]["dims"] == dims
    assert out["state"]["abs_error"] == pytest.approx(err.abs().mean(0).tolist(), rel=1e-5)
    dist = err.reshape(6, 2, 3).norm(dim=-1).mean(0)
    assert out["state"]["distance"] == pytest.approx(dist.tolist(), rel=1e-5)
    # one task: its split equals the total; the blind reference is the spread about its mean
    reach = out["state"]["per_task"]["reach"]
    assert list(out["state"]["per_task"]) == ["reach"] and reach["frames"] == 6
    assert reach["distance"] == pytest.approx(dist.tolist(), rel=1e-5)
    spread = (truth - truth.mean(0)).reshape(6, 2, 3).norm(dim=-1).mean(0)
    assert reach["blind_distance"] == pytest.approx(spread.tolist(), rel=1e-5)
    assert "state" not in heldout_action_error(
        tiny_policy(**data),
        tmp_path / "data",
        cache_dir=tmp_path / "cache2",
        log=lambda m: None,
    )


def test_the_probe_error_is_split_by_task_beside_a_blind_guess(tmp_path):
    """Two tasks whose states lie in different regions: the split must use each task's own
    frames (a mix-up of the task index would average the two), and a probe that answers one
    constant has an error at or above each task's blind reference."""
    from examples.eval.metaworld import heldout_action_error

    episodes = _tiny_collection(tmp_path / "data", tasks=("reach", "push"))
    policy = _collection_policy(tmp_path / "data")
    last = policy.aux_head.mlp[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
    out = heldout_action_error(
        policy, tmp_path / "data", cache_dir=tmp_path / "cache", log=lambda m: None
    )
    dims = list(OBJECT_GOAL_DIMS)
    guess = torch.tensor(STATS["state"]["mean"], dtype=torch.float64)[dims]
    per_task = out["state"]["per_task"]
    assert sorted(per_task) == ["push", "reach"]
    for task, episode in zip(("reach", "push"), episodes):
        truth = episode["state"][episode["frame_index"]][:, dims].double()
        dist = (guess - truth).reshape(6, 2, 3).norm(dim=-1).mean(0)
        blind = (truth - truth.mean(0)).reshape(6, 2, 3).norm(dim=-1).mean(0)
        assert per_task[task]["frames"] == 6
        assert per_task[task]["distance"] == pytest.approx(dist.tolist(), rel=1e-5)
        assert per_task[task]["blind_distance"] == pytest.approx(blind.tolist(), rel=1e-5)
        assert all(d >= b for d, b in zip(per_task[task]["distance"], blind.tolist()))
    # the pooled distance is the frame-weighted mean of the two tasks' distances
    pooled = [
        (a + b) / 2 for a, b in zip(per_task["reach"]["distance"], per_task["push"]["distance"])
    ]
    assert out["state"]["distance"] == pytest.approx(pooled, rel=1e-5)


def test_the_evaluate_command_reports_the_heldout_error(tmp_path):
    """``python -m examples.eval.metaworld --heldout DATA`` writes what heldout_action_error
    returns."""
    import json

    from examples.eval import metaworld as evaluate

    _tiny_collection(tmp_path / "data")
    policy = _collection_policy(tmp_path / "data")
    policy.save_pretrained(tmp_path / "policy")
    argv = ["--policy", str(tmp_path / "policy"), "--heldout", str(tmp_path / "data")]
    out = evaluate.main([*argv, "--out", str(tmp_path / "report")])
    saved = json.loads((tmp_path / "report" / "heldout.json").read_text())
    assert saved == json.loads(json.dumps(out))
    direct = evaluate.heldout_action_error(
        policy, tmp_path / "data", cache_dir=tmp_path / "cache", log=lambda m: None
    )
    assert saved["mse"] == pytest.approx(direct["mse"], rel=1e-6)
    assert saved["state"]["per_task"]["reach"]["frames"] == 6
    with pytest.raises(FileNotFoundError, match=r"--heldout: no manifest\.json"):
        evaluate.main([*argv[:2], "--heldout", str(tmp_path), "--out", str(tmp_path / "r2")])
