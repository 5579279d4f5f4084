"""The robustness study: its tiny CI version, and the drop and kept-fraction statistics."""

import json

import pytest

from examples.pipeline.prepare import pretrain_budgets
from examples.studies import ablation, robustness, stats
from tests.benchmarks._schema import check_document


@pytest.mark.slow
def test_quick_run(tmp_path, monkeypatch, quick_work):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    quick_work(tmp_path / "work")
    argv = ["--quick", "--out", str(tmp_path)]
    results = check_document(robustness.main(argv), tmp_path, "robustness", argv)
    pooled = results["rows"]["full"]
    assert set(pooled) == {"clean", "lighting:1", "instruction:1"}
    assert all(r["n"] == 2 for r in pooled.values())  # 2 tasks x 1 layout
    assert "drop" in pooled["lighting:1"] and "drop" not in pooled["clean"]


def test_summary_computes_the_drop_and_the_kept_fraction():
    units = {
        "full": {
            "clean": {"reach": [1, 1, 1, 1], "push": [1, 1, 0, 0]},
            "camera:1": {"reach": [1, 1, 1, 0], "push": [1, 0, 0, 0]},
        }
    }
    rows = robustness.summarize(units)["rows"]["full"]
    assert rows["clean"]["rate"] == pytest.approx(0.75)
    assert rows["camera:1"]["kept"] == pytest.approx(0.5 / 0.75)
    assert rows["camera:1"]["drop"]["difference"] == pytest.approx(0.25)
    assert not rows["camera:1"]["drop"]["resolved"]
    assert "| full | camera:1 | 50.0%" in robustness.format_table({"rows": {"full": rows}})


def test_later_rows_are_compared_with_the_first_in_success_and_in_drop():
    full = {
        "clean": {"reach": [1] * 8 + [0] * 2},
        "camera:1": {"reach": [1] * 6 + [0] * 4},
        "lighting:1": {"reach": [1] * 2 + [0] * 8},
    }
    base = {"clean": {"reach": [1] * 6 + [0] * 4}, "camera:1": {"reach": [1] * 6 + [0] * 4}}
    summary = robustness.summarize({"full": full, "baseline": base})
    by_key = {c["perturbation"]: c for c in summary["comparisons"]}
    assert set(by_key) == {"clean", "camera:1"}  # lighting: the baseline was not evaluated
    assert all(c["row"] == "baseline" and c["against"] == "full" for c in by_key.values())
    assert by_key["clean"]["success"]["difference"] == pytest.approx(-0.2)
    assert "drop" not in by_key["clean"]
    cam = by_key["camera:1"]
    assert cam["success"]["difference"] == pytest.approx(0.0)
    # the baseline loses 0 points, the full model 20: the baseline's drop is 20 points smaller
    assert cam["drop"]["difference"] == pytest.approx(-0.2)
    want = stats.drop_difference_interval(((6, 10), (6, 10)), ((8, 10), (6, 10)))
    assert cam["drop"]["ci95"] == pytest.approx(list(want[1:]))
    assert not cam["drop"]["resolved"]
    table = robustness.format_table(summary)
    assert "| baseline - full | camera:1 | +0.0 [" in table
    # a single row has nothing to compare
    assert robustness.summarize({"full": full})["comparisons"] == []


def test_rows_missing_from_the_work_folder_train_with_its_priors_budgets(tmp_path):
    args = robustness.build_parser().parse_args(
        ["--work", str(tmp_path), "--rows", "baseline", "--pretrain-steps", "30", "20", "50"]
    )
    ab = robustness.training_arguments(args)
    assert ab.work == tmp_path and ab.configs == ["baseline"] and ab.inference_steps == [4]
    budgets = pretrain_budgets(ab)
    assert budgets["pretrain_steps"] == (30, 20, 50)
    # a donor pre-trained for those steps is accepted; one pre-trained for seconds is refused
    donor = tmp_path / "donor"
    donor.mkdir()
    record = {"budgets": {"seconds": None, "steps": [30, 20, 50]}}
    (donor / "prepared.json").write_text(json.dumps({"pretraining": record}))
    ablation.check_donor_budgets(donor, budgets)
    plain = pretrain_budgets(
        robustness.training_arguments(
            robustness.build_parser().parse_args(["--work", str(tmp_path)])
        )
    )
    with pytest.raises(ValueError, match="budgets"):
        ablation.check_donor_budgets(donor, plain)


def _units(clean: int, perturbed: dict[str, int], n: int = 10) -> dict[str, dict[str, list[bool]]]:
    outcome = lambda k: {"reach": [True] * k + [False] * (n - k)}
    return {"clean": outcome(clean), **{key: outcome(k) for key, k in perturbed.items()}}


def test_the_goal_needs_every_family_at_or_above_the_target_and_none_trained_on():
    from examples.envs.metaworld.perturb import FAMILIES
    from examples.studies.stats import ratio_interval

    every = {f"{f}:1": 9 for f in FAMILIES}
    summary = robustness.summarize({"full": _units(10, every)})
    assert summary["goals"]["full"]["met"]  # 90% kept everywhere
    kept = summary["rows"]["full"]["camera:1"]
    assert kept["kept_ci95"] == list(ratio_interval(9, 10, 10, 10))
    assert kept["kept_ci95"][0] < 0.9 < kept["kept_ci95"][1]
    low = robustness.summarize({"full": _units(10, {**every, "layout:1": 7})})["goals"]["full"]
    assert not low["met"] and low["below_target"] == ["layout:1"]
    part = robustness.summarize({"full": _units(10, {"lighting:1": 9})})["goals"]["full"]
    assert not part["met"] and "camera" in part["not_evaluated"]
    # a brightness augmentation over 0.5-1.5x covers the lighting family's 0.7x: not zero-shot
    trained = robustness.summarize({"full_prior_brightness": _units(10, every)})
    goal = trained["goals"]["full_prior_brightness"]
    assert goal["in_distribution"] == ["lighting:1"] and not goal["met"]
    assert robustness.in_distribution("full_brightness", "lighting:2")  # 0.5x: inside
    assert not robustness.in_distribution("full_brightness", "lighting:3")  # 0.3x: outside
    assert not robustness.in_distribution("full", "lighting:1")


def test_the_kept_ratio_interval_matches_katz():
    from examples.studies.stats import ratio_interval

    low, high = ratio_interval(43, 100, 54, 100)
    assert (round(low, 3), round(high, 3)) == (0.596, 1.063)
    assert ratio_interval(0, 10, 5, 10) == (0.0, 0.0)
    assert ratio_interval(3, 10, 0, 10) == (0.0, float("inf"))
