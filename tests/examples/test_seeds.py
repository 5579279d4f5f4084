"""Pooling one configuration's evaluations over training seeds."""

from __future__ import annotations

import json

import pytest

from examples.studies.seeds import main, pool
from examples.studies.stats import wilson_interval


def _report(wins: dict[str, list[bool]], *, split: str = "test", offset: int = 100_000) -> dict:
    return {
        "split": split,
        "trained_states_evaluated": 0,
        "policy_digest": "x",
        "tasks": {
            t: {
                "layout_seeds": [offset + i for i in range(len(w))],
                "successes": w,
                "success_rate": sum(w) / len(w),
            }
            for t, w in wins.items()
        },
    }


def test_pooled_rates_and_each_seed_are_what_the_outcomes_say():
    a = _report({"reach": [True, False, True, True], "push": [False, False, True, False]})
    b = _report({"reach": [True, True, True, True], "push": [False, True, True, False]})
    out = pool([a, b], ["a", "b"])
    assert [s["successes"] for s in out["seeds"]] == [4, 6]
    assert out["seeds"][0]["wilson95"] == list(wilson_interval(4, 8))
    p = out["pooled"]
    assert (p["successes"], p["episodes"]) == (10, 16)
    assert p["wilson95"] == list(wilson_interval(10, 16))
    assert p["bootstrap_estimate"] == pytest.approx(10 / 16)
    low, high = p["seed_layout_bootstrap95"]
    assert low <= 10 / 16 <= high
    assert out["per_task_rates"] == {"reach": [0.75, 1.0], "push": [0.25, 0.5]}


def test_identical_seeds_give_an_interval_no_wider_than_the_layouts_alone():
    """Two seeds that agree on every layout: the seed adds no spread, so the bootstrap is the
    layouts' own (the same draw of layouts for both), never a point."""
    w = {"reach": [True, False] * 10}
    out = pool([_report(w), _report(w)], ["a", "b"])
    low, high = out["pooled"]["seed_layout_bootstrap95"]
    assert 0 < low < 0.5 < high < 1


def test_evaluations_that_cannot_be_pooled_are_refused_by_name(tmp_path, capsys):
    a = _report({"reach": [True, False]})
    with pytest.raises(ValueError, match="at least 2"):
        pool([a], ["a"])
    with pytest.raises(ValueError, match="b: split 'validation'"):
        pool([a, _report({"reach": [True, False]}, split="validation")], ["a", "b"])
    with pytest.raises(ValueError, match="same layouts"):
        pool([a, _report({"reach": [True, False]}, offset=5)], ["a", "b"])
    trained = {**a, "trained_states_evaluated": 2}
    with pytest.raises(ValueError, match="trained_states_evaluated 2"):
        pool([a, trained], ["a", "b"])
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(_report({"reach": [True, True]})))
    out = main(["--evals", str(pa), str(pb), "--out", str(tmp_path / "s.json")])
    assert json.loads((tmp_path / "s.json").read_text())["pooled"] == out["pooled"]
    with pytest.raises(SystemExit):
        main(["--evals", str(pa), str(tmp_path / "missing.json")])
    assert "no such file" in capsys.readouterr().err
