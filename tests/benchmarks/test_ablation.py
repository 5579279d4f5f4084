"""The ablation study: its tiny CI version end to end, resuming, and its statistics."""

import itertools
import json
from pathlib import Path

import pytest

from examples.studies import ablation
from examples.studies.stats import wilson_interval
from tests.benchmarks._schema import check_document


@pytest.mark.slow
def test_quick_run_and_resume(tmp_path, monkeypatch, quick_work):
    """Two rows train and evaluate for real on a tiny collection; a rerun reuses the units."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    quick_work(tmp_path / "work")
    argv = ["--quick", "--out", str(tmp_path)]
    doc = ablation.main(argv)
    results = check_document(doc, tmp_path, "ablation", argv)
    rows = results["rows"]
    assert set(rows) == {"baseline", "full"}
    for name, row in rows.items():
        assert row["n"] == 2 and len(row["per_seed"]) == 1  # 2 tasks x 1 layout x 1 seed
        assert row["ci95"] == pytest.approx(list(wilson_interval(row["k"], row["n"])))
        assert row["prediction"] == ablation.CONFIGS[name]["prediction"]
    # the frozen encoders are the donor's in every run
    runs = tmp_path / "work" / "runs"
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    full = MultiViewVLAPolicy.from_pretrained(runs / "full" / "seed0" / "policy")
    base = MultiViewVLAPolicy.from_pretrained(runs / "baseline" / "seed0" / "policy")
    assert base.geometry_encoder is None and full.synthesizer is not None
    assert full.head.time_sampler.to_config() == base.head.time_sampler.to_config()
    units = sorted(p.name for p in (tmp_path / "units").iterdir())
    assert units == ["baseline_seed0.json", "full_seed0.json"]
    # each unit records which frozen priors it used: the donor's, recomputed from the policy
    stored = {u: json.loads((tmp_path / "units" / u).read_text())["result"] for u in units}
    assert stored["baseline_seed0.json"]["priors"] is None  # no frozen module at all
    assert stored["full_seed0.json"]["priors"] == ablation.priors_fingerprint(full)
    for result in stored.values():  # the training time is the one its checkpoint recorded
        state = json.loads((Path(result["checkpoint"]) / "train_state.json").read_text())
        assert result["train_seconds"] == state["seconds"] > 0
    full.synthesizer.state_dict()[next(iter(full.synthesizer.state_dict()))].add_(1.0)
    assert ablation.priors_fingerprint(full) != stored["full_seed0.json"]["priors"]
    stamps = [p.stat().st_mtime_ns for p in sorted((tmp_path / "units").iterdir())]
    again = ablation.main(argv)  # resumes: nothing is recomputed
    assert again["results"]["rows"] == rows
    assert [p.stat().st_mtime_ns for p in sorted((tmp_path / "units").iterdir())] == stamps
    # --first-seed shifts the seeds: seed 1 has no unit yet, so a report finds nothing
    with pytest.raises(SystemExit, match="no finished"):
        ablation.main([*argv, "--report-only", "--first-seed", "1"])
    with pytest.raises(ValueError, match="--first-seed"):
        ablation.main([*argv, "--first-seed", "-1"])
    # another work folder copies these priors (--frozen-from): its runs pre-train nothing and
    # record the donor and its budgets; its units are keyed by the donor
    donor = runs / "full" / "seed0"
    more = tmp_path / "more"
    quick_work(more / "work")
    other = ablation.main(["--quick", "--out", str(more), "--frozen-from", str(donor)])
    assert other["config"]["frozen_from"] == str(donor)
    prepared = json.loads((more / "work" / "runs" / "full" / "seed0" / "prepared.json").read_text())
    donor_prepared = json.loads((donor / "prepared.json").read_text())
    assert prepared["pretraining"]["frozen_from"] == str(donor)
    assert prepared["pretraining"]["budgets"] == donor_prepared["pretraining"]["budgets"]
    moved = json.loads((more / "units" / "full_seed0.json").read_text())
    assert moved["result"]["priors"] == stored["full_seed0.json"]["priors"]
    assert moved["config"]["frozen_from"] == str(donor)
    with pytest.raises(ValueError, match="--frozen-from must be a prepared run"):
        ablation.main([*argv, "--frozen-from", str(tmp_path / "nothing")])


@pytest.mark.slow
def test_quick_grid_evaluates_each_row_at_each_step_count(tmp_path, monkeypatch, quick_work):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    quick_work(tmp_path / "work")
    argv = ["--quick", "--study", "grid", "--out", str(tmp_path)]
    results = check_document(ablation.main(argv), tmp_path, "ablation", argv)
    grid = results["grid"]
    assert set(grid) == {"action", "velocity"}
    assert set(grid["action"]) == {"16"} and set(grid["velocity"]) == {"8"}
    for by_chunk in grid.values():
        for cell in by_chunk.values():
            assert set(cell) == {"1", "4"}
            for c in cell.values():
                assert c["n"] == 2 and c["heldout_mse"] >= 0
    # the chunk-8 run really predicts 8 actions and executes 4
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    run = tmp_path / "work" / "runs" / "velocity_h8" / "seed0" / "policy"
    cfg = MultiViewVLAPolicy.from_pretrained(run).cfg
    assert (cfg.horizon, cfg.n_action_steps, cfg.prediction) == (8, 4, "velocity")


def _unit(successes):
    return {"tasks": successes}


def test_summary_pools_episodes_and_compares_rows():
    units = {
        "baseline": [_unit({"reach": [1, 0, 0, 0]}), _unit({"reach": [0, 0, 1, 0]})],
        "full": [_unit({"reach": [1, 1, 1, 1]}), _unit({"reach": [1, 1, 1, 0]})],
    }
    s = ablation.summarize(units)
    base, full = s["rows"]["baseline"], s["rows"]["full"]
    assert (base["k"], base["n"], full["k"], full["n"]) == (2, 8, 7, 8)
    assert base["per_seed"] == [0.25, 0.25] and full["per_seed"] == [1.0, 0.75]
    (cmp,) = s["comparisons"]
    assert (cmp["a"], cmp["b"]) == ("full", "baseline")
    assert cmp["difference"] == pytest.approx(5 / 8)
    assert cmp["resolved"] == (cmp["ci95"][0] > 0)
    table = ablation.format_table(s)
    assert "| full - baseline | +62.5" in table
    assert "Frozen priors" not in table  # nothing recorded, nothing claimed
    units["full"][1]["priors"] = "abc"
    units["baseline"][0]["priors"] = "ignored"  # the baseline has no frozen module
    table = ablation.format_table(ablation.summarize(units))
    assert "hashes it alone): full: unrecorded, abc." in table
    alone = ablation.format_table(ablation.summarize({"full": units["full"]}))
    assert "| full |" in alone and "comparison" not in alone  # no empty comparison table


def test_grid_summary_reports_the_chunk_drop_per_prediction():
    def unit(short_wins, mse):
        by = {"4": {"tasks": {"reach": short_wins}, "heldout": {"mse": mse}}}
        return {"tasks": {"reach": short_wins}, "by_steps": by}

    units = {
        "action_h8": [unit([1, 1, 1, 1], 0.1)],
        "action_h30": [unit([1, 1, 1, 0], 0.2)],
        "velocity_h8": [unit([1, 1, 1, 1], 0.1)],
        "velocity_h30": [unit([0, 0, 0, 0], 0.4)],
    }
    s = ablation.summarize(units)
    assert s["grid"]["velocity"]["30"]["4"]["heldout_mse"] == pytest.approx(0.4)
    drops = {d["prediction"]: d for d in s["chunk_drops"]}
    assert drops["action"]["difference"] == pytest.approx(0.25)
    assert drops["velocity"]["difference"] == pytest.approx(1.0)
    assert drops["velocity"]["chunks"] == [8, 30]
    table = ablation.format_table(s)
    assert "| velocity | 4 | 8 -> 30 | +100.0" in table
    # the velocity head loses 75 points more than AML; its interval is the MOVER one
    (contrast,) = s["drop_contrasts"]
    assert contrast["prediction"] == "velocity" and contrast["difference"] == pytest.approx(0.75)
    from examples.studies.stats import drop_difference_interval

    ref = drop_difference_interval(((4, 4), (0, 4)), ((4, 4), (3, 4)))
    assert contrast["ci95"] == pytest.approx(list(ref[1:]))
    assert "| velocity | action | 4 | 8 -> 30 | +75.0" in table
    # with the chunk-8 runs missing, the drop runs from the shortest chunk measured
    del units["action_h8"], units["velocity_h8"]
    units["full"], units["g3t_velocity"] = [unit([1, 1, 0, 0], 0.1)], [unit([1, 1, 1, 0], 0.1)]
    drops = {d["prediction"]: d for d in ablation.summarize(units)["chunk_drops"]}
    assert drops["velocity"]["chunks"] == [16, 30]
    assert drops["velocity"]["difference"] == pytest.approx(0.75)


def test_every_row_shares_the_time_sampler_and_the_view_source_unless_it_names_one():
    for name in ablation.CONFIGS:
        o = ablation.overrides(name, 3)
        assert o["time_sampler"] == ablation.TIME_SAMPLER and o["seed"] == 3
        assert o["view_source"] == ("rendered" if name == "oracle" else "learned")
    ladder = [ablation.overrides(n, 0) for n in ablation.LADDER]
    # consecutive rungs differ in one option
    for a, b in itertools.pairwise(ladder):
        assert len({k for k in a if a[k] != b[k]}) == 1


def test_a_work_folder_with_priors_of_other_budgets_is_refused(tmp_path):
    from examples.pipeline.prepare import pretrain_budget_record
    from geometry.io.atomic import write_json

    seconds = {"encoder_seconds": 90.0, "autoencoder_seconds": 60.0, "synthesizer_seconds": 120.0}
    asked = {**seconds, "pretrain_steps": (10, 20, 30)}
    write_json(
        tmp_path / "prepared.json",
        {"pretraining": {"budgets": pretrain_budget_record((90.0, 60.0, 120.0), None)}},
    )
    with pytest.raises(ValueError, match="pre-trained with budgets"):
        ablation.check_donor_budgets(tmp_path, asked)
    ablation.check_donor_budgets(tmp_path, {**seconds, "pretrain_steps": None})  # the same
    write_json(
        tmp_path / "prepared.json",
        {"pretraining": {"budgets": pretrain_budget_record((1.0, 1.0, 1.0), (10, 20, 30))}},
    )
    ablation.check_donor_budgets(tmp_path, asked)  # steps bind: the seconds are moot
    with pytest.raises(ValueError, match="pre-trained with budgets"):
        ablation.check_donor_budgets(tmp_path, {**asked, "pretrain_steps": (10, 20, 31)})
    write_json(tmp_path / "prepared.json", {"frames": 3})  # written before budgets were kept
    ablation.check_donor_budgets(tmp_path, {**seconds, "pretrain_steps": None})
    with pytest.raises(ValueError, match="None"):
        ablation.check_donor_budgets(tmp_path, asked)


def test_rows_name_real_prepare_and_training_options():
    """A row's "prepare" options are keyword arguments of prepare and its "train" options are
    TrainConfig fields (a misspelt one would fail only after an hour of study)."""
    import dataclasses
    import inspect

    from examples.pipeline.prepare import prepare
    from examples.train.features import check_brightness_levels
    from examples.train.trainer import TrainConfig

    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    for name, config in ablation.CONFIGS.items():
        assert set(config.get("prepare", {})) <= set(inspect.signature(prepare).parameters), name
        assert set(config.get("train", {})) <= fields, name
    row = ablation.CONFIGS["full_prior_brightness"]
    assert check_brightness_levels(row["prepare"]["brightness_levels"]) == (0.5, 0.75, 1.25, 1.5)
    assert row["train"] == {"prior_brightness": True}


def test_every_ablation_fuser_has_a_row_that_builds_it():
    import g3t
    from examples.policies.multiview.modeling import MultiViewVLAPolicy

    assert set(ablation.FUSER_ROWS) == set(g3t.BASELINES)
    for name in ablation.FUSER_ROWS:
        config = ablation.CONFIGS[name]
        assert config["fuser"] == name and config["prediction"] == "action", name
        fuser = MultiViewVLAPolicy(fuser=config["fuser"]).g3t
        assert type(fuser) is g3t.BASELINES[name]


def test_every_rows_policy_options_make_a_valid_policy_config():
    """The options a row passes to prepare are PolicyConfig fields with valid values (a row
    with the auxiliary targets needs the data's state statistics: fields only)."""
    import dataclasses

    from examples.policies.multiview.configuration import PolicyConfig

    fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    for name in ablation.CONFIGS:
        options = ablation.overrides(name, 0)
        for key in ("train", "prepare"):
            options.pop(key, None)
        assert set(options) <= fields, name
        if "aux_state_dims" in options:
            continue
        cfg = PolicyConfig(**options)
        for key, value in options.items():
            assert getattr(cfg, key) == value, name
    assert PolicyConfig(**ablation.overrides("full_conv", 0)).semantic_stem == "conv"
