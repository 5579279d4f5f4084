"""End-to-end check of the plugin against real LeRobot, in LeRobot's own environment.

Run from the repository root: ``python plugins/lerobot_policy_aml_g3t/check_plugin.py [OUT]``
(``scripts/test.sh`` runs it in ``.venv-lerobot``). It

1. writes a data set with LeRobot's own ``LeRobotDataset.create`` (two episodes, one
   non-square image camera, 4-d state and action, two tasks);
2. trains ``--policy.type=aml_g3t`` on it for 3 steps with ``lerobot-train``, the released
   priors of ``releases/metaworld-other40`` frozen;
3. loads the checkpoint as ``lerobot-eval`` does (``make_policy`` with ``--policy.path`` and
   the processors saved beside it) and as a bare ``from_pretrained`` without a data set, and
   acts on a frame of the data set: an action in the data set's units, the checkpoint's
   weights exactly, equal actions from both loads with the same noise.

Exit status 0 when every check holds; a failed check raises.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
REPO_ID = "local/aml_g3t_check"


def write_data_set(root: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.images.front": {
            "dtype": "image",
            "shape": (48, 64, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
    }
    ds = LeRobotDataset.create(REPO_ID, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for episode, task in enumerate(("open the drawer", "press the red button")):
        for t in range(12):
            ds.add_frame(
                {
                    "observation.images.front": rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
                    "observation.state": rng.uniform(-1, 1, 4).astype(np.float32),
                    "action": (0.1 * t + episode + rng.uniform(-0.1, 0.1, 4)).astype(np.float32),
                    "task": task,
                }
            )
        ds.save_episode()
    ds.finalize()


def train(data: Path, out: Path) -> Path:
    command = [
        str(Path(sys.executable).with_name("lerobot-train")),
        "--policy.type=aml_g3t",
        f"--policy.priors={ROOT / 'releases' / 'metaworld-other40'}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={data}",
        "--steps=3",
        "--batch_size=2",
        "--save_freq=3",
        "--log_freq=1",
        "--num_workers=0",
        "--eval_freq=0",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    subprocess.run(command, check=True, cwd=ROOT)
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    assert (checkpoint / "model.safetensors").is_file(), f"no checkpoint in {checkpoint}"
    return checkpoint


def act(checkpoint: Path, data: Path) -> None:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot_policy_aml_g3t import AMLG3TPolicy
    from safetensors.torch import load_file

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.pretrained_path = checkpoint
    assert cfg.type == "aml_g3t" and cfg.stats and cfg.priors_sha256, cfg
    meta = LeRobotDatasetMetadata(REPO_ID, root=data)
    policy = make_policy(cfg, ds_meta=meta).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    saved = load_file(str(checkpoint / "model.safetensors"))
    own = policy.state_dict()
    assert set(saved) == set(own), sorted(set(saved) ^ set(own))[:5]
    assert all(torch.equal(saved[k], own[k]) for k in saved), "weights differ from the checkpoint"

    frame = LeRobotDataset(REPO_ID, root=data)[0]
    obs = {k: v for k, v in frame.items() if k.startswith("observation.")}
    obs["task"] = frame["task"]
    bare = AMLG3TPolicy.from_pretrained(checkpoint).eval()  # no data set: the config's stats
    actions = []
    for p in (policy, bare):
        p.reset()
        torch.manual_seed(0)
        with torch.no_grad():
            actions.append(post(p.select_action(pre(dict(obs)))))
    assert actions[0].shape == (1, 4) and torch.isfinite(actions[0]).all(), actions[0]
    torch.testing.assert_close(actions[0], actions[1])
    print(f"check_plugin: trained 3 steps under lerobot-train, loaded, acted: {actions[0]}")


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="aml_g3t_"))
    data, run = out / "data", out / "train"
    write_data_set(data)
    act(train(data, run), data)


if __name__ == "__main__":
    main()
