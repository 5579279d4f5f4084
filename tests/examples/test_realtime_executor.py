"""The real-time chunk schedule: alignment of every executed action with the chunk and position
it comes from, the frozen prefix, ACT's blend, sync waiting, threads, and the policy's use."""

import itertools
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from examples.policies.realtime import STRATEGIES, ChunkExecutor

from ._tiny import tiny_batch, tiny_policy

H, S = 8, 3


def _fake(calls):
    """A predictor whose chunk ``[1, H, 2]`` encodes the request step (dim 0: ``100 t + j`` at
    position ``j``) and freezes a prefix as the head does."""

    def predict(batch, prefix, delay, mode):
        calls.append((batch["t"], None if prefix is None else prefix.clone(), delay, mode))
        j = torch.arange(H, dtype=torch.float32)
        chunk = torch.stack([100.0 * batch["t"] + j, torch.full((H,), float(batch["t"]))], -1)
        chunk = chunk[None]
        if prefix is not None and delay:
            chunk[:, :delay] = prefix[:, :delay]
        return chunk

    return predict


def _run(executor, steps):
    out = []
    for t in range(steps):
        batch = {"t": t} if executor.needs_observation else None
        a = executor.step(batch)
        out.append(None if a is None else a[0].clone())
    return out


@given(st.sampled_from(["naive", "guided", "conditioned"]), st.integers(0, S))
@settings(max_examples=30, deadline=None)
def test_every_action_is_its_chunks_position_at_the_elapsed_steps(strategy, delay):
    """After the first chunk, the action at step t comes from the chunk requested at step r,
    position t - r, unless it is a frozen one (the old chunk's); requests are S steps apart."""
    calls = []
    ex = ChunkExecutor(_fake(calls), horizon=H, execute=S, delay=delay, strategy=strategy)
    actions = _run(ex, 40)
    assert actions[:delay] == [None] * delay  # the first chunk: the robot waits
    for t, a in enumerate(actions[delay:], start=delay):
        requested = int(a[1])
        position = int(a[0]) - 100 * requested
        if requested == 0:
            assert position == t - delay
        else:
            assert position == t - requested
            assert delay <= position < S + delay
    requests = [c[0] for c in calls]
    assert requests[0] == 0 and all(b - a == S for a, b in itertools.pairwise(requests[1:]))
    assert ex.switches == [r + delay for r in requests[1:] if r + delay < 40]


@pytest.mark.parametrize("strategy", ["guided", "conditioned"])
def test_prefix_is_the_old_chunks_unexecuted_tail(strategy):
    calls = []
    ex = ChunkExecutor(_fake(calls), horizon=H, execute=S, delay=2, strategy=strategy)
    _run(ex, 20)
    for (_, prefix, delay, mode), (t_old, *_rest) in zip(calls[1:], calls):
        assert mode == strategy and delay == 2 and prefix.shape == (1, H - S, 2)
        # the old chunk's positions S..H-1 (its first frozen ones may themselves be older)
        assert torch.all(prefix[0, 2:, 0] == 100.0 * t_old + torch.arange(S + 2, H))


def test_naive_and_ensemble_request_plain_chunks_and_ensemble_averages_the_overlap():
    calls = []
    ex = ChunkExecutor(_fake(calls), horizon=H, execute=S, delay=0, strategy="ensemble")
    actions = _run(ex, 7)
    assert all(c[1] is None and c[2] == 0 for c in calls)
    w = math.exp(-0.01)
    # step 3: new chunk (t=3) position 0 blended with the old (t=0) position 3
    assert torch.allclose(actions[3][0], torch.tensor((3.0 + w * 300.0) / (1 + w)))
    # step 6 (next request): chunk 6's position 0 with chunk 3's position 3, itself a blend
    older = (6.0 + w * 303.0) / (1 + w)
    assert torch.allclose(actions[6][0], torch.tensor((older + w * 600.0) / (1 + w)))


def test_sync_waits_delay_steps_after_every_observation():
    calls = []
    ex = ChunkExecutor(_fake(calls), horizon=H, execute=S, delay=2, strategy="sync")
    actions = _run(ex, 15)
    waits = [t for t, a in enumerate(actions) if a is None]
    assert waits == [0, 1, 5, 6, 10, 11]  # each cycle: 2 waiting steps, then 3 actions
    assert [c[0] for c in calls] == [0, 5, 10]
    assert int(actions[7][0]) == 500  # the new chunk from its first position
    assert ex.switches == [7, 12]


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_threaded_gives_the_same_actions(strategy):
    seqs = []
    for threaded in (False, True):
        ex = ChunkExecutor(
            _fake([]), horizon=H, execute=S, delay=2, strategy=strategy, threaded=threaded
        )
        seqs.append(_run(ex, 25))
        ex.close()
    for a, b in zip(*seqs):
        assert (a is None and b is None) or torch.equal(a, b)


def test_executor_errors_name_the_argument():
    with pytest.raises(ValueError, match="exceeds the horizon 8"):
        ChunkExecutor(_fake([]), horizon=H, execute=6, delay=3)
    with pytest.raises(ValueError, match="delay 4 exceeds execute 3"):
        ChunkExecutor(_fake([]), horizon=H, execute=S, delay=4)
    with pytest.raises(ValueError, match="strategy must be one of"):
        ChunkExecutor(_fake([]), horizon=H, execute=S, strategy="fast")
    ex = ChunkExecutor(_fake([]), horizon=H, execute=S)
    with pytest.raises(ValueError, match="needs an observation batch"):
        ex.step(None)


def test_policy_delay_zero_naive_is_the_plain_queue():
    policy = tiny_policy().eval()
    batch = tiny_batch(policy, b=1)
    plain, rt = [], []
    for out, configure in ((plain, None), (rt, "naive")):
        policy.configure_realtime(0, configure)
        g = torch.Generator().manual_seed(3)
        for _ in range(2 * policy.cfg.n_action_steps + 1):
            b = {**batch, "generator": g} if policy.needs_observation else None
            out.append(policy.select_action(b))
    for a, b in zip(plain, rt):
        assert torch.equal(a, b)


def test_policy_realtime_modes_freeze_the_old_actions():
    policy = tiny_policy(realtime_max_delay=1).eval()
    batch = tiny_batch(policy, b=1)
    for strategy in ("guided", "conditioned"):
        policy.configure_realtime(1, strategy)
        g = torch.Generator().manual_seed(0)
        for _ in range(3 * policy.cfg.horizon):
            b = {**batch, "generator": g} if policy.needs_observation else None
            a = policy.select_action(b)
            assert a is None or torch.isfinite(a).all()
        assert policy.chunk_switches
    with pytest.raises(ValueError, match="realtime_max_delay >= 2; this one has 1"):
        policy.configure_realtime(2, "conditioned")
    policy.configure_realtime(strategy=None)
    assert policy.chunk_switches == []
