"""The pipeline and its CLIs: no import cycles, help texts, export with EMA, stages that skip."""

import argparse
import ast
import importlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from examples.pipeline.stages import evaluate_stage, export_stage, train_stage
from examples.policies.multiview.configuration import OBJECT_GOAL_DIMS
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.train.checkpoint import latest_checkpoint
from examples.train.trainer import TrainConfig
from examples.train.trainer import main as train_main
from geometry.io.atomic import load_tensors, write_json
from geometry.io.digest import module_digest

from ._tiny import tiny_run

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"

KNOWN_EDGES: set[tuple[str, str]] = set()  # no known cycle left


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Edges importer -> imported among examples modules, from every import statement
    (module level and inside functions alike), importing a module's packages included."""
    files = {_module_name(p): p for p in EXAMPLES.rglob("*.py")}
    graph: dict[str, set[str]] = {name: set() for name in files}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*anchor, *([base] if base else [])])
                targets.add(base)
                targets.update(f"{base}.{a.name}" for a in node.names)
        own = {name.rsplit(".", k)[0] for k in range(name.count(".") + 1)}
        for t in targets:
            # importing a.b.c runs a/__init__ and a/b/__init__ too (but not the importer's own)
            for k in range(t.count(".") + 1):
                mod = t.rsplit(".", k)[0]
                if mod in files and mod not in own:
                    graph[name].add(mod)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return [*stack[stack.index(m) :], m]
            if m not in state and (cycle := visit(m)):
                return cycle
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (cycle := visit(n)):
            return cycle
    return None


def test_find_cycle_sees_a_lazy_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_examples_import_graph_is_acyclic():
    graph = import_graph()
    assert {"examples.policies.multiview.modeling", "examples.train.features"} <= graph[
        "examples.eval.metaworld"
    ]
    assert find_cycle(graph) is None, find_cycle(graph)
    assert not any(m.startswith("examples.pipeline") for m in graph["examples.train.trainer"])


CLIS = (
    "examples.train.trainer",
    "examples.eval.metaworld",
    "examples.pipeline",
    "examples.datasets.lerobot",
    "examples.train.priors",
)


@pytest.mark.parametrize("module", CLIS)
def test_every_flag_has_help_and_shows_its_default(module):
    parser = importlib.import_module(module).build_parser()
    assert parser.formatter_class is argparse.ArgumentDefaultsHelpFormatter
    actions = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
    assert actions
    for a in actions:
        assert a.help and a.help != argparse.SUPPRESS and len(a.help) > 8, a.dest
    text = parser.format_help()
    assert text.count("(default:") == len(actions), text


def test_pipeline_runs_as_a_module():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "examples.pipeline", "--help"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "--eval-episodes" in out.stdout and "(default: all)" in out.stdout


def _train(run: Path, *extra: str) -> None:
    args = ["--run-dir", str(run), "--steps", "4", "--batch-size", "4", "--checkpoint-every", "2"]
    args += ["--device", "cpu"]
    train_main([*args, *extra])


def _assert_exported_ema(folder: Path, ckpt: Path) -> None:
    state = load_tensors(ckpt / "train_state.safetensors")
    ema = {k.removeprefix("ema/"): v for k, v in state.items() if k.startswith("ema/")}
    raw = load_tensors(ckpt / "policy" / "model.safetensors")
    exported = load_tensors(folder / "model.safetensors")
    assert ema and exported.keys() == raw.keys()
    assert any(not torch.equal(ema[k], raw[k]) for k in ema)  # EMA differs from the raw weights
    for k, v in exported.items():
        assert torch.equal(v, ema.get(k, raw[k])), k
    MultiViewVLAPolicy.from_pretrained(folder)  # a valid, checksummed checkpoint


def test_export_writes_the_ema_weights_from_both_entry_points(tmp_path):
    run = tiny_run(tmp_path)
    _train(run, "--ema", "0.5")
    ckpt = latest_checkpoint(run)
    assert ckpt.name == "step-0000004"
    _assert_exported_ema(run / "policy", ckpt)  # examples.train exports at its end
    shutil.rmtree(run / "policy")
    assert export_stage(run, log=lambda m: None) == run / "policy"  # the pipeline's stage
    _assert_exported_ema(run / "policy", ckpt)


def test_export_without_ema_copies_the_trained_weights(tmp_path):
    run = tiny_run(tmp_path)
    _train(run)
    raw = load_tensors(latest_checkpoint(run) / "policy" / "model.safetensors")
    exported = load_tensors(run / "policy" / "model.safetensors")
    assert exported.keys() == raw.keys()
    assert all(torch.equal(exported[k], raw[k]) for k in raw)


def test_finished_stages_are_skipped(tmp_path):
    run = tiny_run(tmp_path)
    logs: list[str] = []
    config = TrainConfig(steps=2, batch_size=4)
    ckpt = train_stage(run, config, log=logs.append)
    assert ckpt.name == "step-0000002"
    manifest = (ckpt / "manifest.json").stat().st_mtime_ns
    assert train_stage(run, config, log=logs.append) == ckpt
    assert (ckpt / "manifest.json").stat().st_mtime_ns == manifest
    assert any("skip" in m for m in logs)

    weights = (run / "policy" / "model.safetensors").stat().st_mtime_ns
    logs.clear()
    export_stage(run, log=logs.append)
    assert (run / "policy" / "model.safetensors").stat().st_mtime_ns == weights
    assert any("skip" in m for m in logs)

    # an evaluation of this very policy with the same protocol is reused
    policy = MultiViewVLAPolicy.from_pretrained(run / "policy")
    tasks = {t: {"success_rate": 1.0} for t in policy.cfg.tasks}
    done = {"policy_digest": module_digest(policy), "episodes_per_task": 3, "tasks": tasks}
    done["max_steps"] = 500
    write_json(run / "eval" / "eval.json", done)
    logs.clear()
    report = evaluate_stage(run / "policy", episodes=3, out=run / "eval", log=logs.append)
    assert report == json.loads((run / "eval" / "eval.json").read_text())
    assert any("skip" in m for m in logs)


def test_a_rollout_is_seeded_locally(tmp_path):
    from examples.datasets.chunks import Normalizer
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.envs.metaworld.env import MetaWorldCameras
    from examples.eval.metaworld import rollout

    from ._tiny import tiny_policy

    tokenizer = InstructionTokenizer()
    policy = tiny_policy(vocab_size=tokenizer.vocab_size).eval()
    stats = {k: {"q01": [-1.0] * 4, "q99": [1.0] * 4} for k in ("action", "proprio")}
    kw = dict(rig=MetaWorldCameras(image_size=32), normalizer=Normalizer(stats, clip=False))
    kw |= dict(tokenizer=tokenizer, max_steps=3, record=True)
    torch.manual_seed(5)
    before = torch.random.get_rng_state()
    a = rollout(policy, "drawer-open", 100_000, seed=1, **kw)
    assert torch.equal(torch.random.get_rng_state(), before)
    b = rollout(policy, "drawer-open", 100_000, seed=1, **kw)
    assert all((x == y).all() for x, y in zip(a["frames"], b["frames"], strict=True))
    assert a["inferences"] >= 1


def test_prepare_then_train_and_export_through_the_cli(tmp_path, monkeypatch, capsys):
    """The stages end to end on a tiny collection: prepare, train, export; rerun skips all."""
    from examples.pipeline import main

    data, run = tmp_path / "data", tmp_path / "run"
    tiny = ["--tasks", "drawer-close", "--episodes", "1", "--image-size", "32"]
    tiny += ["--data", str(data), "--run", str(run), "--workers", "1", "--nproc", "1"]
    tiny += ["--pretrain-steps", "2", "2", "2", "--steps", "2"]
    tiny += ["--synthesizer-seconds", "0.5", "--batch-size", "2", "--ema", "0.5", "--device", "cpu"]
    assert main(["export", *tiny]) == run / "policy"
    prepared = (run / "prepared.json").stat().st_mtime_ns
    assert not (run / "pretrain_state").exists()  # the loops' state goes once the run is prepared
    ckpt = latest_checkpoint(run)
    assert ckpt.name == "step-0000002"
    _assert_exported_ema(run / "policy", ckpt)
    policy = MultiViewVLAPolicy.from_pretrained(run / "policy")
    assert policy.cfg.tasks == ("drawer-close",)
    # the states its demonstrations started from (examples.datasets.splits): layout 0 of the train
    # split
    assert policy.cfg.trained_states == {"drawer-close": ["layout:0"]}
    manifest = (ckpt / "manifest.json").stat().st_mtime_ns
    main(["export", *tiny])  # a restarted job redoes nothing
    assert (run / "prepared.json").stat().st_mtime_ns == prepared
    assert (ckpt / "manifest.json").stat().st_mtime_ns == manifest
    # other options on the prepared run: refused by name, before any stage runs
    for flags, problem in [
        (["--prediction", "velocity"], "prediction='velocity' (the run's is 'action')"),
        (["--aux-state"], "aux_state_dims="),
        (["--pretrain-steps", "5", "5", "5"], "pre-training budgets"),
    ]:
        with pytest.raises(SystemExit) as exit_:
            main(["export", *tiny, *flags])
        assert exit_.value.code == 2
        assert problem in capsys.readouterr().err
    assert (run / "prepared.json").stat().st_mtime_ns == prepared

    # --collected trains on the folder as it is (a LIBERO collection, say): nothing collects
    import examples.pipeline.cli as cli

    def no_collection(*a, **kw):
        raise AssertionError("--collected must not collect")

    monkeypatch.setattr(cli, "collect_stage", no_collection)
    other = ["--data", str(data), "--run", str(tmp_path / "run2"), "--frozen-from", str(run)]
    main(["prepare", "--collected", *other, "--device", "cpu", "--aux-state"])
    assert (tmp_path / "run2" / "prepared.json").exists()
    # --aux-state: the policy learns the object and goal positions; the set carries the state
    from examples.train.run_inputs import load_run_inputs

    aux, ts = load_run_inputs(tmp_path / "run2")
    assert aux.cfg.aux_state_dims == OBJECT_GOAL_DIMS and aux.aux_head is not None
    assert ts.state is not None and ts.state.shape == (len(ts), 39)
    loss, info = aux(ts.batch(torch.arange(2), torch.Generator().manual_seed(0)))
    assert info["aux_state_mse"] > 0
    assert aux.cfg.semantic_stem == "patch"  # the default
    conv = ["--data", str(data), "--run", str(tmp_path / "run4"), "--frozen-from", str(run)]
    main(["prepare", "--collected", *conv, "--device", "cpu", "--semantic-stem", "conv"])
    stem, _ = load_run_inputs(tmp_path / "run4")
    assert stem.cfg.semantic_stem == "conv"
    assert type(stem.semantic.patch_embed).__name__ == "ConvStem"
    with pytest.raises(FileNotFoundError, match=r"--collected: no manifest\.json"):
        main(["prepare", "--collected", "--data", str(tmp_path), "--run", str(tmp_path / "r3")])
    with pytest.raises(ValueError, match="--collected and --lerobot"):
        fresh = ["--data", str(data), "--run", str(tmp_path / "run5")]
        main(["prepare", "--collected", *fresh, "--lerobot", str(tmp_path)])


def test_the_default_process_count_follows_the_device(monkeypatch):
    from examples.pipeline.cli import default_nproc

    monkeypatch.setattr(torch.cuda, "device_count", lambda: 3)
    assert default_nproc("cuda") == 3  # one process per GPU, each on cuda:LOCAL_RANK
    assert default_nproc("cuda:2") == 1  # one named GPU: one process
    assert default_nproc("cpu") == min(2, os.cpu_count() or 1)


def test_the_train_stage_passes_the_device_to_training(tmp_path, monkeypatch):
    import examples.pipeline.stages as stages

    seen = []
    monkeypatch.setattr(stages.tr, "main", seen.append)
    run = tiny_run(tmp_path)
    with pytest.raises(RuntimeError, match="without a final checkpoint"):
        train_stage(run, TrainConfig(steps=2, batch_size=4), device="cuda:1", log=lambda m: None)
    (args,) = seen
    assert args[args.index("--device") + 1] == "cuda:1"


@pytest.mark.parametrize(
    ("flags", "problem"),
    [
        (["--steps", "-1"], "steps must be an integer >= 1; got -1"),
        (["--batch-size", "0"], "batch_size must be an integer >= 1; got 0"),
        (["--ema", "nan"], "ema_decay must lie in [0, 1); got nan"),
        (["--minutes", "-5"], "--minutes must be a positive number of minutes; got -5.0"),
        (["--episodes", "0"], "--episodes must be >= 1; got 0"),
        (["--encoder-seconds", "-1"], "--encoder-seconds must be a positive number"),
        (["--geometry-backbone", "vggt"], "geometry_backbone='vggt' needs geometry_path"),
        (
            ["--geometry-backbone", "vggt", "--geometry-path", "/nowhere/vggt"],
            "--geometry-path='/nowhere/vggt': no such local folder or file",
        ),
        (
            ["--view-source", "edit", "--view-path", "x", "--view-options", '{"steps": 2}'],
            "view_options has unknown keys ['steps']",
        ),
        (["--view-options", "[1]"], "must be a JSON object"),
    ],
)
def test_bad_pipeline_flags_are_refused_before_collection(
    tmp_path, monkeypatch, capsys, flags, problem
):
    import examples.pipeline.cli as cli

    monkeypatch.setattr(cli, "collect_stage", lambda *a, **k: pytest.fail("work started"))
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--data", str(tmp_path / "d"), "--run", str(tmp_path / "r"), *flags])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert problem in err and "Traceback" not in err


def test_frozen_from_none_pre_trains_in_the_run():
    """scripts/main.sh passes the release; --frozen-from none (given after it) undoes that."""
    from examples.pipeline.cli import build_parser

    ap = build_parser()
    release = ["--frozen-from", "releases/metaworld-other40"]
    assert ap.parse_args(release).frozen_from == Path("releases/metaworld-other40")
    assert ap.parse_args([*release, "--frozen-from", "none"]).frozen_from is None
    assert ap.parse_args([]).frozen_from is None
    main_sh = Path(__file__).resolve().parents[2] / "scripts" / "main.sh"
    assert "--frozen-from releases/metaworld-other40" in main_sh.read_text()
