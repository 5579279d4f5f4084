"""Meta-World data layer: seeded layouts, expert collection, resume, chunks, normalizer, tokens."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open

pytest.importorskip("metaworld")

from examples.datasets.chunks import (
    ChunkDataset,
    Normalizer,
    compute_stats,
    episode_split,
    load_stats,
    save_stats,
)
from examples.datasets.tokenizer import InstructionTokenizer
from examples.envs.metaworld.collect import collect
from examples.envs.metaworld.collect import main as collect_main
from examples.envs.metaworld.env import MetaWorldCameras, expert_for, make_env, proprio
from examples.envs.metaworld.tasks import INSTRUCTIONS, TASKS_MT10

TASK = "drawer-close"  # short expert episodes (about 88 steps)
SIZE = 64
STRIDE = 2
RIG = MetaWorldCameras(image_size=SIZE)


def load(path):
    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    root = tmp_path_factory.mktemp("mw")
    manifest = collect([TASK], 2, root, rig=RIG, frame_stride=STRIDE, progress=False)
    return root, manifest


def test_same_layout_seed_same_layout_other_seeds_differ():
    a, b = make_env(TASK, seed=0), make_env(TASK, seed=1)
    try:
        first = a.reset(3)
        assert first.shape == (39,) and first.dtype == np.float32
        np.testing.assert_array_equal(first, b.reset(3))  # independent of the make seed
        other = a.reset(4)
        assert np.abs(other - first).max() > 1e-3
        for _ in range(5):
            a.step(np.ones(4, np.float32))
        np.testing.assert_array_equal(a.reset(3), first)  # independent of history
    finally:
        a.close()
        b.close()


def test_an_env_made_from_the_reused_task_sampling_is_the_one_made_afresh(monkeypatch):
    """The second env of a task in a process skips Meta-World's seeded sampling of its 50
    stored goals; it must be the env a fresh sampling gives, and leave ``_make_tasks`` and
    NumPy's global generator as they were."""
    import metaworld

    from examples.envs.metaworld import env as env_module

    original = metaworld._make_tasks
    calls = []

    def counting(*args, **kwargs):
        calls.append(kwargs.get("seed"))
        return original(*args, **kwargs)

    monkeypatch.setattr(env_module, "_SAMPLED_TASKS", {})
    monkeypatch.setattr(metaworld, "_make_tasks", counting)
    runs = []
    for _ in range(3):  # the first samples afresh (an empty cache), the others reuse it
        np.random.seed(11)  # noqa: NPY002  (the global generator Meta-World seeds)
        env = make_env(TASK, seed=2)
        try:
            tasks = [t.data for t in env._env.get_wrapper_attr("tasks")]
            obs = [env.reset(5)] + [env.step(np.full(4, 0.3, np.float32)).obs for _ in range(3)]
            draw = np.random.rand()  # noqa: NPY002
            runs.append((tasks, np.stack(obs), env.data.qpos.copy(), draw))
        finally:
            env.close()
    assert calls == [2]  # sampled once; the later envs reused it
    for tasks, obs, qpos, draw in runs[1:]:
        assert tasks == runs[0][0]
        np.testing.assert_array_equal(obs, runs[0][1])
        np.testing.assert_array_equal(qpos, runs[0][2])
        assert draw == runs[0][3]  # the global generator is where the fresh sampling left it
    assert metaworld._make_tasks is counting  # restored after each env was made


def test_render_views_shapes_and_depth():
    with make_env(TASK, rig=MetaWorldCameras(image_size=32)) as env:
        env.reset(0)
        views = env.render_views()
        assert set(views) == {"main", "left", "right", "wrist", "depth"}
        for v in ("main", "left", "right", "wrist"):
            assert views[v].shape == (32, 32, 3) and views[v].dtype == np.uint8
        assert not np.array_equal(views["left"], views["right"])
        depth = views["depth"]
        assert depth.shape == (32, 32) and depth.dtype == np.float32
        # The main camera looks at the table from 1.2 m: the centre is near, the sky far.
        assert 0.5 < depth[16, 16] < 2.0 and depth.max() > 50


def test_collect_shapes_dtypes_and_success(collection):
    root, manifest = collection
    assert manifest["tasks"] == [TASK] and len(manifest["episodes"]) == 2
    assert manifest["rig"] == RIG.to_dict() and manifest["frame_stride"] == STRIDE
    for k, entry in enumerate(manifest["episodes"]):
        assert entry["task"] == TASK and entry["task_index"] == TASKS_MT10.index(TASK)
        assert entry["layout_seed"] == k and entry["success"]
        ep = load(root / entry["file"])
        t = entry["length"]
        assert ep["state"].shape == (t, 39) and ep["state"].dtype == torch.float32
        assert ep["action"].shape == (t, 4) and ep["action"].dtype == torch.float32
        assert ep["action"].abs().max() <= 1.0
        assert ep["success"].dtype == torch.bool and ep["success"][-1]
        first = int(torch.nonzero(ep["success"])[0])
        assert first == entry["first_success"] and not ep["success"][:first].any()
        assert t == first + 11  # stops 10 steps after the first success
        np.testing.assert_array_equal(ep["frame_index"].numpy(), np.arange(0, t, STRIDE))
        n = len(ep["frame_index"])
        assert entry["num_frames"] == n
        for v in ("main", "left", "right", "wrist"):
            assert ep[f"rgb_{v}"].shape == (n, 3, SIZE, SIZE)
            assert ep[f"rgb_{v}"].dtype == torch.uint8
        assert ep["depth_main"].shape == (n, SIZE, SIZE)
        assert ep["depth_main"].dtype == torch.float16
    # The recorded first state is the layout's reset observation.
    with make_env(TASK) as env:
        first_state = load(root / manifest["episodes"][1]["file"])["state"][0]
        np.testing.assert_array_equal(first_state.numpy(), env.reset(1))


def mtimes(root):
    return {p.name: p.stat().st_mtime_ns for p in (root / "episodes").iterdir()}


def test_resume_skips_finished_episodes(collection, tmp_path):
    src, manifest = collection
    root = tmp_path / "mw"
    shutil.copytree(src, root)
    before = mtimes(root)
    # Everything done: nothing is rewritten.
    again = collect([TASK], 2, root, rig=RIG, frame_stride=STRIDE, progress=False)
    assert mtimes(root) == before and again["episodes"] == manifest["episodes"]
    # A file written just before a crash, missing from the manifest, is recovered as is.
    data = json.loads((root / "manifest.json").read_text())
    data["episodes"] = data["episodes"][:1]
    (root / "manifest.json").write_text(json.dumps(data))
    again = collect([TASK], 2, root, rig=RIG, frame_stride=STRIDE, progress=False)
    assert mtimes(root) == before
    assert [e["file"] for e in again["episodes"]] == [e["file"] for e in manifest["episodes"]]
    # A missing episode is collected again, and only that one; collection is deterministic.
    lost = root / manifest["episodes"][0]["file"]
    lost.unlink()
    collect([TASK], 2, root, rig=RIG, frame_stride=STRIDE, progress=False)
    after = mtimes(root)
    kept = manifest["episodes"][1]["file"].split("/")[-1]
    assert after[kept] == before[kept] and lost.name in after
    torch.testing.assert_close(load(lost), load(src / manifest["episodes"][0]["file"]))
    # Different settings would mix incompatible episodes.
    with pytest.raises(ValueError, match="frame_stride"):
        collect([TASK], 2, root, rig=RIG, frame_stride=1, progress=False)


def test_cli_resumes_and_prints_table(collection, tmp_path, capsys):
    src, _ = collection
    root = tmp_path / "mw"
    shutil.copytree(src, root)
    argv = ["--tasks", TASK, "--episodes", "2", "--out", str(root)]
    collect_main([*argv, "--frame-stride", str(STRIDE), "--image-size", str(SIZE), "--quiet"])
    out = capsys.readouterr().out
    assert re.search(rf"{TASK}\s+2\s+100%", out)


def test_collect_with_two_workers_matches_one_process(tmp_path):
    tasks = ["drawer-open", "button-press-topdown"]
    kw = dict(rig=MetaWorldCameras(image_size=16), max_steps=6, progress=False)
    manifest = collect(tasks, 1, tmp_path / "two", workers=2, **kw)
    reference = collect(tasks, 1, tmp_path / "one", workers=1, **kw)
    assert [e["task"] for e in manifest["episodes"]] == tasks
    for e in manifest["episodes"]:
        ep = load(tmp_path / "two" / e["file"])
        assert e["length"] == 6 and ep["rgb_wrist"].shape == (6, 3, 16, 16)
        torch.testing.assert_close(ep, load(tmp_path / "one" / e["file"]))
    assert len(reference["episodes"]) == 2


def test_chunks_pad_and_align_with_recorded_actions(collection):
    root, manifest = collection
    horizon = 16
    ds = ChunkDataset(root, horizon=horizon, include_depth=True, proprio_history=True)
    norm = ds.normalizer
    assert len(ds) == sum(e["num_frames"] for e in manifest["episodes"])
    episodes = {i: load(root / e["file"]) for i, e in enumerate(manifest["episodes"])}
    lo = torch.tensor(ds.stats["action"]["q01"])
    hi = torch.tensor(ds.stats["action"]["q99"])
    for index in [0, 1, len(ds) // 2, len(ds) - 2, len(ds) - 1]:
        item = ds[index]
        ep, t = episodes[item["episode"]], item["frame"]
        raw = ep["action"]
        length = len(raw)
        assert item["frame"] in ep["frame_index"].tolist()
        assert item["images"]["main"].shape == (3, SIZE, SIZE)
        assert item["images"]["main"].dtype == torch.uint8
        j = ep["frame_index"].tolist().index(t)
        torch.testing.assert_close(item["images"]["wrist"], ep["rgb_wrist"][j])
        assert item["depth"].shape == (1, SIZE, SIZE) and item["depth"].dtype == torch.float32
        torch.testing.assert_close(item["state"], ep["state"][t])
        prev = ep["state"][max(t - 1, 0), :4]
        torch.testing.assert_close(
            item["proprio"], norm.normalize_proprio(torch.cat([ep["state"][t, :4], prev]))
        )
        # Padding: real steps t..T-1, then the last action repeated, flagged exactly.
        n_real = min(horizon, length - t)
        expected_pad = torch.arange(horizon) >= n_real
        assert torch.equal(item["action_is_pad"], expected_pad)
        real = norm.normalize_action(raw[t : t + n_real])
        torch.testing.assert_close(item["actions"][:n_real], real)
        last = norm.normalize_action(raw[-1]).expand(horizon - n_real, 4)
        torch.testing.assert_close(item["actions"][n_real:], last)
        # The chunk's first action is the one recorded at the frame (where inside [q01, q99]).
        first = norm.unnormalize_action(item["actions"][0])
        inside = (raw[t] >= lo) & (raw[t] <= hi)
        torch.testing.assert_close(first[inside], raw[t][inside], atol=1e-6, rtol=0)
        assert item["instruction"] in INSTRUCTIONS[TASK]
    assert ds[len(ds) - 1]["action_is_pad"].any()  # the last frame's chunk runs past the end
    # Phrasings are chosen per item index, deterministically, and all of them occur.
    assert [ds[i]["instruction"] for i in range(6)] == [INSTRUCTIONS[TASK][i % 3] for i in range(6)]
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["images"]["left"].shape == (4, 3, SIZE, SIZE)
    assert batch["actions"].shape == (4, horizon, 4) and len(batch["instruction"]) == 4


def test_dataset_resize_views_and_split(collection, tmp_path):
    root, manifest = collection
    train, val = episode_split(manifest, 0.5, seed=0)
    assert sorted(train + val) == [0, 1] and len(val) == 1
    assert episode_split(root, 0.5, seed=0) == (train, val)
    ds = ChunkDataset(
        root, horizon=1, views=("main",), episodes=val, image_size=32, include_depth=True
    )
    item = ds[0]
    assert set(item["images"]) == {"main"} and item["images"]["main"].shape == (3, 32, 32)
    assert item["depth"].shape == (1, 32, 32) and item["actions"].shape == (1, 4)
    assert item["proprio"].shape == (4,) and item["episode"] == val[0]
    stats = compute_stats(root, episodes=train)
    save_stats(stats, tmp_path / "stats.json")
    assert load_stats(tmp_path / "stats.json") == stats
    assert stats["num_episodes"] == 1


def test_normalizer_round_trip_and_clipping():
    g = torch.Generator().manual_seed(0)
    q01 = [-1.0, -0.5, 0.0, 1.0]
    q99 = [1.0, 0.5, 2.0, 1.0]  # the last dimension is constant
    stats = {"action": {"q01": q01, "q99": q99}, "proprio": {"q01": q01, "q99": q99}}
    norm = Normalizer(stats)
    lo, hi = torch.tensor(q01), torch.tensor(q99)
    x = lo + (hi - lo) * torch.rand(256, 4, generator=g)
    y = norm.normalize_action(x)
    assert y.dtype == torch.float32 and y.abs().max() <= 1.0
    torch.testing.assert_close(norm.unnormalize_action(y), x, atol=1e-6, rtol=0)
    edges = norm.normalize_action(torch.stack([lo, hi]))
    torch.testing.assert_close(edges[:, :3], torch.tensor([[-1.0] * 3, [1.0] * 3]))
    assert torch.equal(edges[:, 3], torch.zeros(2))  # a constant maps to 0
    far = norm.normalize_action(torch.tensor([5.0, -5.0, 5.0, 1.0]))
    assert torch.equal(far[:3], torch.tensor([1.0, -1.0, 1.0]))  # clipped
    assert Normalizer(stats, clip=False).normalize_action(torch.tensor([3.0, 0, 0, 1]))[0] == 3
    p = np.concatenate([x[:8].numpy(), x[8:16].numpy()], axis=-1)  # [8, 8] with history
    q = norm.normalize_proprio(p)
    assert isinstance(q, np.ndarray) and q.shape == (8, 8)
    np.testing.assert_allclose(norm.unnormalize_proprio(q), p, atol=1e-6)
    with pytest.raises(ValueError, match=r"\[\.\.\., 4\]"):
        norm.normalize_action(torch.zeros(3, 5))


def test_proprio_is_the_robot_state_only():
    obs = np.arange(39, dtype=np.float32)
    np.testing.assert_array_equal(proprio(obs), obs[:4])
    both = proprio(torch.from_numpy(obs)[None], torch.from_numpy(obs + 100)[None])
    assert both.shape == (1, 8) and both[0, 4] == 100
    with pytest.raises(ValueError, match="39"):
        proprio(obs[:18])


def test_an_oracle_reads_the_named_state_after_each_steps_robot_state(collection):
    """``oracle_dims`` appends ``obs[dims]`` to each step's ``obs[:4]``, in the dataset as in
    the environment's ``proprio``; its statistics cover the wider proprio."""
    obs = np.arange(39, dtype=np.float32)
    dims = (4, 5, 6, 36, 37, 38)
    np.testing.assert_array_equal(proprio(obs, oracle_dims=dims), obs[[0, 1, 2, 3, *dims]])
    both = proprio(torch.from_numpy(obs), torch.from_numpy(obs + 100), dims)
    assert both.tolist() == [*obs[[0, 1, 2, 3, *dims]], *(obs + 100)[[0, 1, 2, 3, *dims]]]
    with pytest.raises(ValueError, match="oracle_dims must index the 39-d"):
        proprio(obs, oracle_dims=(39,))
    root, _ = collection
    ds = ChunkDataset(root, horizon=2, oracle_dims=dims, clip=False)
    assert len(ds.stats["proprio"]["q01"]) == 10
    item = ds[3]
    raw = ds.normalizer.unnormalize_proprio(item["proprio"])
    want = proprio(item["state"].double().numpy(), oracle_dims=dims)
    np.testing.assert_allclose(raw.numpy(), want, atol=1e-5)
    with pytest.raises(ValueError, match=r"stats\['proprio'\] has 4 dims; the proprio has 10"):
        ChunkDataset(root, horizon=2, oracle_dims=dims, stats=compute_stats(root))


def test_tokenizer_round_trip_padding_and_config():
    tok = InstructionTokenizer()
    texts = [p for ps in INSTRUCTIONS.values() for p in ps]
    ids, mask = tok.encode(texts)
    assert ids.dtype == torch.int64 and mask.dtype == torch.bool and ids.shape == mask.shape
    assert tok.decode(ids) == texts  # every instruction is lowercase words already
    assert torch.equal(mask.sum(1), torch.tensor([len(t.split()) for t in texts]))
    assert torch.all(ids[~mask] == tok.PAD) and torch.all(ids[mask] >= 2)
    ids, mask = tok.encode(["Open, the DRAWER!", "open the zebra"], max_len=6)
    assert ids.shape == (2, 6)
    assert tok.decode(ids) == ["open the drawer", "open the <unk>"]
    assert tok.encode("open the drawer", max_len=2)[0].tolist() == ids[:1, :2].tolist()
    again = InstructionTokenizer.from_config(json.loads(json.dumps(tok.to_config())))
    assert again.vocab_size == tok.vocab_size and torch.equal(
        again.encode(texts)[0], tok.encode(texts)[0]
    )


def test_unknown_task_and_bad_horizon_raise(collection):
    root, _ = collection
    for call in (lambda: make_env("open-drawer"), lambda: expert_for("open-drawer")):
        with pytest.raises(ValueError, match=r"'open-drawer'.*valid names: assembly, basketball"):
            call()
    with pytest.raises(ValueError, match="drop the '-v3' suffix"):
        make_env("drawer-open-v3")
    with pytest.raises(ValueError, match="open-drawer"):
        collect(["open-drawer"], 1, root / "never", progress=False)
    assert not (root / "never").exists()
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        ChunkDataset(root, horizon=0)
    with pytest.raises(ValueError, match="views"):
        ChunkDataset(root, views=("top",))


def _run_python(code: str, **env: str) -> str:
    # a clean GL setting: this process imported mujoco with MUJOCO_GL=egl (which also sets
    # PYOPENGL_PLATFORM)
    base = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run(
        [sys.executable, "-c", code],
        env={**base, **env},
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_importing_the_env_module_changes_no_environment_variable():
    code = (
        "import os, sys\n"
        "before = dict(os.environ)\n"
        "import examples.envs.metaworld.env, examples.envs.metaworld\n"
        "assert dict(os.environ) == before, set(os.environ.items()) ^ set(before.items())\n"
        "assert 'mujoco' not in sys.modules  # so a caller can still pick the GL backend\n"
        "print('ok')\n"
    )
    assert _run_python(code) == "ok"


@pytest.mark.parametrize(("preset", "expected"), [(None, "egl"), ("osmesa", "osmesa")])
def test_making_an_env_defaults_the_gl_backend_only_when_unset(preset, expected):
    code = (
        "import os\n"
        "from examples.envs.metaworld.env import make_env\n"
        "make_env('drawer-close').close()\n"
        "import mujoco.gl_context as g\n"
        "print(os.environ.get('MUJOCO_GL'), g._MUJOCO_GL)\n"
    )
    env = {} if preset is None else {"MUJOCO_GL": preset}
    assert _run_python(code, **env) == f"{expected} {expected}"


def test_the_normaliser_takes_the_widths_of_its_statistics():
    """Other data sets (an imported LeRobot one) have other widths: 7-d actions and a 9-d
    proprio (18 with history) round-trip; a width the statistics do not have is named."""
    g = torch.Generator().manual_seed(0)
    lo_a, lo_p = -torch.rand(7, generator=g) - 0.1, -torch.rand(9, generator=g) - 0.1
    stats = {
        "action": {"q01": lo_a.tolist(), "q99": (-lo_a).tolist()},
        "proprio": {"q01": lo_p.tolist(), "q99": (-2 * lo_p).tolist()},
    }
    norm = Normalizer(stats, clip=False)
    a = torch.rand(5, 7, generator=g, dtype=torch.float64) * 0.1
    p = torch.rand(3, 18, generator=g, dtype=torch.float64) * 0.1
    torch.testing.assert_close(norm.unnormalize_action(norm.normalize_action(a)), a)
    torch.testing.assert_close(norm.unnormalize_proprio(norm.normalize_proprio(p)), p)
    # the two stacked steps use the same per-dimension map
    torch.testing.assert_close(norm.normalize_proprio(p)[:, 9:], norm.normalize_proprio(p[:, 9:]))
    with pytest.raises(ValueError, match=r"action must be \[\.\.\., 7\]; got \(2, 4\)"):
        norm.normalize_action(torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"\[\.\.\., 9\] or \[\.\.\., 18\]"):
        norm.normalize_proprio(torch.zeros(2, 8))
    with pytest.raises(ValueError, match="equal-length"):
        Normalizer({**stats, "action": {"q01": [0.0, 1.0], "q99": [1.0]}})


def test_a_corpus_of_the_other_40_tasks_indexes_its_own_tasks(collection, tmp_path):
    """Tasks outside MT10 (the priors' pre-training corpus): the collection carries their
    instructions, task_index indexes its own task list, and the data set reads it; an MT10
    collection refuses them rather than mixing two meanings of task_index."""
    from examples.datasets.chunks import task_instructions
    from examples.envs.metaworld.tasks import TASKS_ALL, TASKS_OTHER, expand_tasks

    assert (
        len(TASKS_ALL) == 50 and len(TASKS_OTHER) == 40 and not set(TASKS_OTHER) & set(TASKS_MT10)
    )
    assert expand_tasks(["other40", "reach"]) == (*TASKS_OTHER, "reach")
    root = tmp_path / "corpus"
    kw = dict(rig=RIG, frame_stride=8, progress=False, max_steps=40)
    manifest = collect(["plate-slide", "door-close"], 1, root, **kw)
    manifest = collect(["plate-slide", "door-close", "drawer-close"], 1, root, **kw)  # resumed
    assert manifest["tasks"] == ["plate-slide", "door-close", "drawer-close"]
    assert [e["task_index"] for e in manifest["episodes"]] == [0, 1, 2]
    assert manifest["instructions"]["plate-slide"] == ["plate slide"]
    assert manifest["instructions"]["drawer-close"][0] == "close the drawer"
    tasks, phrasings = task_instructions(manifest)
    assert tasks == ("plate-slide", "door-close", "drawer-close")
    item = ChunkDataset(root, horizon=4)[0]
    assert item["task_index"] == 0 and item["instruction"] == "plate slide"
    mt10_root, _ = collection
    with pytest.raises(ValueError, match="collection of MT10 tasks"):
        collect(["plate-slide"], 1, mt10_root, rig=RIG, frame_stride=STRIDE, progress=False)


def test_the_env_follows_the_env_protocol_and_ends_at_its_step_limit():
    from examples.envs.base import SimEnv, Step

    env = make_env(TASK, seed=0)
    try:
        assert isinstance(env, SimEnv)
        env.reset(0)
        steps = [env.step(np.zeros(4, np.float32)) for _ in range(env.max_steps)]
        assert all(isinstance(s, Step) and s.obs.shape == (39,) for s in steps)
        assert [s.success for s in steps] == [s.info["success"] for s in steps]
        assert [s.done for s in steps] == [False] * (env.max_steps - 1) + [True]
    finally:
        env.close()
