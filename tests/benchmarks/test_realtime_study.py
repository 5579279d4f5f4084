"""The real-time chunking study: its tiny CI version, the plan of cells, and the goal's rule."""

import pytest

from examples.studies import realtime
from tests.benchmarks._schema import check_document

from ..examples._tiny import tiny_policy


def test_quick_run(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(realtime.main(argv), tmp_path, "realtime", argv)
    cells = results["summary"]["cells"]
    assert set(cells) == {
        "tiny:plain@0", "tiny:ensemble@0", "tiny:guided@0", "tiny:sync@2", "tiny:naive@2",
        "tiny:ensemble@2", "tiny:guided@2", "tiny_rtc:plain@0", "tiny_rtc:conditioned@2",
    }  # fmt: skip
    # 2 tasks x 1 layout; an untrained policy records no trained states (None: unknown)
    assert all(c["episodes"] == 2 and c["trained_states_evaluated"] is None for c in cells.values())
    costs = results["costs"]["tiny_rtc"]
    assert set(costs["seconds"]) == set(costs["head_seconds"]) == {"plain", "guided", "conditioned"}


def test_plan_runs_the_plain_policy_once_and_conditioned_only_where_trained():
    plain, trained = tiny_policy(), tiny_policy(realtime_max_delay=2)
    strategies = list(realtime.STRATEGIES)
    assert realtime.plan(plain, strategies, [0, 2]) == [
        ("plain", 0), ("ensemble", 0), ("guided", 0),
        ("sync", 2), ("naive", 2), ("ensemble", 2), ("guided", 2),
    ]  # fmt: skip
    assert realtime.plan(trained, strategies, [0, 2, 4]) == [("plain", 0), ("conditioned", 2)]


def _unit(successes, jumps):
    return {
        "tasks": {"reach": {"successes": successes, "steps": [1] * len(successes),
                            "boundary_jumps": jumps, "inner_jumps": [0.1] * len(jumps)}},
        "split": "test", "trained_states_evaluated": 0,
    }  # fmt: skip


def test_goal_is_decided_by_its_rule():
    n = 400
    units = {
        "aml": {
            "plain@0": _unit([1] * 300 + [0] * 100, [0.2] * n),
            "naive@4": _unit([1] * 290 + [0] * 110, [0.8] * n),
            "guided@4": _unit([1] * 298 + [0] * 102, [0.3] * n),
        },
        "rtc": {
            "plain@0": _unit([1] * 300 + [0] * 100, [0.2] * n),
            "conditioned@4": _unit([1] * 200 + [0] * 200, [0.1] * n),
        },
    }
    summary = realtime.summarize(units, None)
    costs = {
        "aml": {"head_ratio_to_plain": {"plain": 1.0, "guided": 1.8}},
        "rtc": {"head_ratio_to_plain": {"plain": 1.0, "guided": 1.9, "conditioned": 1.05}},
    }
    goal = realtime.goal(summary, costs)
    # guided: -0.5 points, interval [-6.6, +5.6]: not excluded beyond 5 points
    assert goal["guided"]["keeps_d0_success"] is False
    assert goal["guided"]["halves_naive_jump"] is True and goal["guided"]["cost_within"] is True
    # conditioned: 25 points lower than its own d = 0 and than the plain policy's: fails;
    # halves the naive jump (0.1 vs 0.8): yes
    vs = goal["conditioned"].pop("vs_plain_policy_d0")
    assert vs["policy"] == "aml" and vs["difference"] == pytest.approx(-0.25)
    assert goal["conditioned"] == {
        "keeps_d0_success": False, "keeps_plain_policy_d0_success": False, "cost_ratio": 1.05,
        "cost_timed_on": "rtc", "cost_within": True, "halves_naive_jump": True, "met": False,
    }  # fmt: skip
    # a policy trained for the delay that keeps its own d = 0 but not the plain policy's
    units["rtc"]["plain@0"] = _unit([1] * 160 + [0] * 240, [0.2] * n)
    kept = realtime.goal(realtime.summarize(units, None), costs)["conditioned"]
    assert kept["keeps_d0_success"] is True and kept["keeps_plain_policy_d0_success"] is False
    assert kept["met"] is False
    assert summary["cells"]["aml:guided@4"]["difference_from_d0"]["difference"] == pytest.approx(
        -0.005
    )
    # a recorded policy (no costs of its own): its sampler's cost is timed on a measured one
    guided = realtime.goal(summary, {"rtc": costs["rtc"]})["guided"]
    assert guided["cost_ratio"] == 1.9 and guided["cost_timed_on"] == "rtc"


def test_recorded_units_are_read_back_by_name(tmp_path):
    """--recorded NAME: the cells of a policy whose folder is gone, from its stored units."""
    from geometry.io.atomic import write_json

    units = tmp_path / "units"
    units.mkdir()
    for strategy, delay in (("plain", 0), ("naive", 4)):
        config = {"policy": "/gone/policy", "strategy": strategy, "delay": delay, "episodes": 1}
        write_json(
            units / f"aml_{strategy}_d{delay}.json", {"config": config, "result": _unit([1], [0.5])}
        )
    write_json(
        units / "aml_rtc_plain_d0.json", {"config": {"strategy": "plain", "delay": 0}, "result": {}}
    )
    found = realtime.recorded_units(tmp_path, "aml")
    assert set(found) == {"plain@0", "naive@4"}  # not aml_rtc's
    with pytest.raises(ValueError, match="--recorded other: no units"):
        realtime.recorded_units(tmp_path, "other")
