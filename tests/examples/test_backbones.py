"""The paper's own backbones inside the example policy, each choice end to end.

The weights are tiny and random, saved to folders and loaded through the policy's options: the
image-edit generator is a real ``diffusers.LongCatImageEditPipeline``, the VAE its real
``AutoencoderKL``, the VLM a real Qwen2.5-VL (:mod:`tests.hf_tiny`). VGGT is a stand-in with
VGGT's checkpoint, constructor and aggregator output format (:mod:`tests.vggt_standin`): the
``vggt`` package is not on PyPI. Each choice builds its features through the latent cache,
trains a few steps, is saved, loaded and acts on a raw (LeRobot-style) observation.
"""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from examples.datasets.tokenizer import InstructionTokenizer
from examples.policies.multiview.backbones import resolve_weights
from examples.policies.multiview.configuration import PolicyConfig
from examples.policies.multiview.modeling import MultiViewVLAPolicy
from examples.train.features import build_training_set, resize_images
from examples.train.trainer import TrainConfig, Trainer
from geometry.io.digest import module_digest
from tests.hf_tiny import tiny_longcat_edit_pipeline, tiny_qwen_vl
from tests.vggt_standin import FakeVGGT, install_fake_vggt

from ._tiny import TINY, dataset_items, tiny_batch, tiny_policy

pytest.importorskip("diffusers")

STATS = {k: {"q01": [-1.0] * 4, "q99": [1.0] * 4} for k in ("action", "proprio")}
VGGT_EMBED = 8  # the stand-in's embed_dim: tokens 2 * 8 wide


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    (root / "vggt").mkdir()
    save_file(FakeVGGT(VGGT_EMBED, 2).state_dict(), str(root / "vggt" / "model.safetensors"))
    tiny_longcat_edit_pipeline().save_pretrained(root / "longcat")
    model, processor = tiny_qwen_vl("qwen2_5_vl")
    model.save_pretrained(root / "qwen")
    processor.save_pretrained(root / "qwen")
    return root


def choice(name: str, root) -> dict:
    vggt = dict(
        geometry_backbone="vggt",
        geometry_path=str(root / "vggt"),
        geometry_options={"image_size": 28, "model_kwargs": {"embed_dim": VGGT_EMBED, "depth": 2}},
        geometry_encoder={},
    )
    views = dict(view_path=str(root / "longcat"), view_options={"size": 32}, view_encoder={})
    edit = dict(view_source="edit", synthesizer={}, **views)
    vae = dict(view_source="rendered_vae", synthesizer={}, **views)
    qwen = dict(semantic_encoder="qwen_vl", semantic_path=str(root / "qwen"))
    return {
        "vggt": vggt,
        "edit": edit,
        "rendered_vae": vae,
        "paper": {**vggt, **edit, **qwen},  # the paper's configuration
    }[name]


def raw_observation(policy: MultiViewVLAPolicy, seed: int = 5) -> dict:
    g = torch.Generator().manual_seed(seed)
    obs = {
        f"observation.images.{v}": torch.randint(0, 256, (1, 3, 48, 48), generator=g).to(
            torch.uint8
        )
        for v in policy.required_views
    }
    return {**obs, "observation.state": torch.rand(1, 4, generator=g), "task": ["open drawer"]}


def digests(policy: MultiViewVLAPolicy) -> dict:
    return {
        n: module_digest(m)
        for n, m in policy.external_backbones().items()
        if isinstance(m, nn.Module)
    }


@pytest.mark.parametrize("name", ["vggt", "edit", "rendered_vae", "paper"])
def test_each_backbone_choice_end_to_end(name, weights, tmp_path, monkeypatch):
    install_fake_vggt(monkeypatch)
    vocab = InstructionTokenizer().vocab_size  # the training set's instructions
    policy = tiny_policy(**choice(name, weights), stats=STATS, vocab_size=vocab)
    external = policy.external_backbones()
    assert (
        set(external)
        == {
            "vggt": {"vggt_tokens"},
            "edit": {"view_latents"},
            "rendered_vae": {"view_latents"},
            "paper": {"vggt_tokens", "view_latents"},
        }[name]
    )
    # the backbones are frozen and stay out of the policy's weights
    own = {id(p) for p in policy.parameters()}
    for module in external.values():
        if isinstance(module, nn.Module):
            assert all(not p.requires_grad and id(p) not in own for p in module.parameters())
    if name == "vggt":
        assert policy._feature_shapes["vggt_tokens"][1:] == (4, 2 * VGGT_EMBED)  # 28 px: 2 x 2
    if name in ("edit", "rendered_vae"):
        assert policy._feature_shapes["view_latents"][1:] == (2, 4, 64)  # 32 px, 16 channels
        assert policy.required_views == (
            ("main", "wrist", "left", "right") if name == "rendered_vae" else ("main", "wrist")
        )

    # features through the latent cache, equal to the policy's own path; built once
    stored = tiny_batch(policy, b=4, seed=2, size=48)
    items = dataset_items(stored, task_index=1)
    logs: list[str] = []
    build = lambda log: build_training_set(
        items, policy, InstructionTokenizer(), cache_dir=tmp_path / "cache", batch_size=2, log=log
    )
    data = build(logs.append)
    images = {k: resize_images(v, policy.cfg.image_size) for k, v in stored["images"].items()}
    want = policy.geometry_features(images)
    for feature, value in want.items():
        torch.testing.assert_close(getattr(data, feature).float(), value, atol=2e-3, rtol=2e-3)
    again: list[str] = []
    build(again.append)
    cached = [m for m in again if "computed" in m]
    assert cached and all(": 0 computed" in m for m in cached), again

    # a few training steps: the backbones do not change, the rest does
    before, trained = digests(policy), module_digest(policy)
    cfg = TrainConfig(steps=2, batch_size=2, warmup_steps=1, checkpoint_every=100, log_every=1)
    Trainer(policy, data, cfg, tmp_path / "run").fit(progress=False)
    assert digests(policy) == before and module_digest(policy) != trained

    # save, load (the backbones from their paths again), act on a raw observation
    policy.eval().save_pretrained(tmp_path / "policy")
    loaded = MultiViewVLAPolicy.from_pretrained(tmp_path / "policy").eval()
    assert loaded.config == policy.config and digests(loaded) == before
    obs = raw_observation(policy)
    actions = []
    for p in (policy, loaded):
        torch.manual_seed(3)
        actions.append(p.select_action(obs))
    assert actions[0].shape == (1, 4) and torch.isfinite(actions[0]).all()
    torch.testing.assert_close(actions[0], actions[1])


def test_missing_weights_name_the_option_and_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"geometry_path='.*nowhere'.*hub cache"):
        tiny_policy(
            geometry_backbone="vggt", geometry_path=str(tmp_path / "nowhere"), geometry_encoder={}
        )
    with pytest.raises(FileNotFoundError, match=r"view_path='org/absent-model'"):
        resolve_weights("view_path", "org/absent-model", filenames=["*"])


@pytest.mark.parametrize(
    "options, message",
    [
        (dict(geometry_backbone="vggt", geometry_encoder={}), "needs geometry_path"),
        (dict(geometry_backbone="vgg"), "geometry_backbone must be one of"),
        (
            dict(
                geometry_backbone="vggt",
                geometry_path="x",
                geometry_encoder={},
                geometry_options={"image_size": 30},
            ),
            r"multiple of 14",
        ),
        (
            dict(
                geometry_backbone="vggt",
                geometry_path="x",
                geometry_encoder={},
                geometry_options={"size": 28},
            ),
            r"geometry_options has unknown keys \['size'\]",
        ),
        (dict(geometry_backbone="vggt", geometry_path="x"), "geometry_encoder configures"),
        (dict(geometry_options={"image_size": 28}), "geometry_options configures VGGT"),
        (dict(view_source="edit", view_encoder={}, synthesizer={}), "needs view_path"),
        (dict(view_source="edit", view_path="x"), "view_encoder configures"),
        (
            dict(
                view_source="edit",
                view_path="x",
                view_encoder={},
                synthesizer={},
                view_options={"prompts": ["left"]},
            ),
            "two edit prompts",
        ),
        (
            dict(
                view_source="rendered_vae",
                view_path="x",
                view_encoder={},
                synthesizer={},
                view_options={"size": 40},
            ),
            "multiple of 16",
        ),
        (dict(view_options={"size": 32}), "view_options configures"),
        (dict(view_source="sketch"), "view_source must be one of"),
    ],
)
def test_bad_backbone_options_are_one_line_errors(options, message):
    with pytest.raises(ValueError, match=message):
        PolicyConfig(**{**TINY, **options})
