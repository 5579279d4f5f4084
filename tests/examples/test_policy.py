"""The composed policy: forward/backward, inference, the action queue, checkpoints, errors."""

import json
from dataclasses import asdict

import pytest
import torch

from examples.policies.multiview.configuration import FUSION_VARIANTS, PolicyConfig
from examples.policies.multiview.modeling import MultiViewVLAPolicy

from ._tiny import TINY, dataset_items, tiny_batch, tiny_policy

SYN = {"width": 8, "dim": 16, "depth": 1}


@pytest.mark.parametrize("geometry", ["g3t", "tokens", "views", "none"])
@pytest.mark.parametrize("prediction", ["action", "velocity"])
def test_forward_backward_every_ablation(geometry, prediction):
    policy = tiny_policy(geometry=geometry, prediction=prediction)
    batch = tiny_batch(policy)
    loss, info = policy(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    trainable = [p for p in policy.parameters() if p.requires_grad]
    assert all(p.grad is not None for p in trainable)
    # frozen encoders get no gradient and stay frozen
    for enc in (policy.geometry_encoder, policy.view_encoder):
        if enc is not None:
            assert all(p.grad is None and not p.requires_grad for p in enc.parameters())
    assert set(info) >= {"loss", "action_mse"}


def test_cached_features_equal_computed_features():
    policy = tiny_policy().eval()
    batch = tiny_batch(policy)
    feats = policy.geometry_features(batch["images"])
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    a = policy.predict_action_chunk(batch, noise=noise)
    b = policy.predict_action_chunk({**batch, **feats}, noise=noise)
    torch.testing.assert_close(a, b)


def test_geometry_branch_changes_the_actions():
    policy = tiny_policy(view_source="rendered").eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = tiny_batch(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    a = policy.predict_action_chunk(batch, noise=noise)
    other = {
        **batch,
        "images": {**batch["images"], "left": torch.zeros_like(batch["images"]["left"])},
    }
    assert not torch.allclose(a, policy.predict_action_chunk(other, noise=noise))


def test_select_action_queue():
    policy = tiny_policy().eval()
    batch = tiny_batch(policy, b=2)
    calls = []
    orig = policy.predict_action_chunk

    def counting(b, **kw):
        calls.append(1)
        return orig(b, **kw)

    policy.predict_action_chunk = counting
    assert policy.needs_observation
    torch.manual_seed(0)
    actions = [policy.select_action(batch) for _ in range(2 * policy.cfg.n_action_steps)]
    assert len(calls) == 2 and all(a.shape == (2, policy.cfg.action_dim) for a in actions)
    # the queue hands out the chunk's first n_action_steps actions in order
    torch.manual_seed(0)
    policy.reset()
    chunk = orig(batch)
    torch.testing.assert_close(torch.stack(actions[: policy.cfg.n_action_steps], 1), chunk[:, :2])
    policy.reset()
    assert policy.needs_observation
    with pytest.raises(ValueError, match="observation"):
        policy.select_action(None)


def test_save_load_round_trip(tmp_path):
    policy = tiny_policy().eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.save_pretrained(tmp_path)
    loaded = MultiViewVLAPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config == policy.config
    batch = tiny_batch(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    assert torch.equal(
        policy.predict_action_chunk(batch, noise=noise),
        loaded.predict_action_chunk(batch, noise=noise),
    )


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="geometry"):
        PolicyConfig(geometry="depth")
    with pytest.raises(ValueError, match="view_source"):
        PolicyConfig(view_source="diffusion")
    with pytest.raises(ValueError, match="semantic_path"):
        PolicyConfig(semantic_encoder="qwen_vl")
    with pytest.raises(ValueError, match="n_action_steps"):
        PolicyConfig(horizon=4, n_action_steps=8)
    with pytest.raises(ValueError, match="patch_size"):
        PolicyConfig(image_size=40, patch_size=16)
    with pytest.raises(ValueError, match="unknown PolicyConfig"):
        PolicyConfig.from_dict({"horizn": 3})
    # a sub-config may not contradict the policy's image size (nothing silently overridden)
    for name in ("geometry_encoder", "synthesizer"):
        with pytest.raises(ValueError, match=rf"{name}\['image_size'\] \(64\) must equal"):
            PolicyConfig(image_size=32, **{name: {"image_size": 64}})
    PolicyConfig(image_size=32, geometry_encoder={"image_size": 32})
    with pytest.raises(TypeError, match="time_sampler must be None or a sampler config"):
        PolicyConfig(time_sampler="beta")


def test_mismatched_dims_raise_naming_the_tensor():
    policy = tiny_policy()
    batch = tiny_batch(policy)
    with pytest.raises(ValueError, match="actions"):
        policy({**batch, "actions": batch["actions"][..., :3]})
    with pytest.raises(ValueError, match="state"):
        policy({**batch, "proprio": batch["proprio"][:, :2]})
    with pytest.raises(ValueError, match="wrist"):
        policy({**batch, "images": {"main": batch["images"]["main"]}})
    with pytest.raises(ValueError, match="images"):
        small = {k: v[..., :16, :16] for k, v in batch["images"].items()}
        policy({**batch, "images": small})


def test_learned_view_source_uses_only_the_main_view():
    policy = tiny_policy(view_source="learned", synthesizer={"width": 8, "dim": 16, "depth": 1})
    assert policy.synthesizer is not None and not any(
        p.requires_grad for p in policy.synthesizer.parameters()
    )
    policy.eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = tiny_batch(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    a = policy.predict_action_chunk(batch, noise=noise)
    no_side = {
        **batch,
        "images": {k: v for k, v in batch["images"].items() if k in ("main", "wrist")},
    }
    torch.testing.assert_close(policy.predict_action_chunk(no_side, noise=noise), a)
    other_main = {**batch, "images": {**batch["images"], "main": 255 - batch["images"]["main"]}}
    assert not torch.allclose(policy.predict_action_chunk(other_main, noise=noise), a)


# ----------------------------------------------------------------------------- config


def test_proprio_history_is_an_explicit_validated_field():
    assert PolicyConfig(proprio_dim=8, proprio_history=True).proprio_history
    assert not PolicyConfig(proprio_dim=8).proprio_history  # an 8-d state without history
    with pytest.raises(ValueError, match=r"proprio_dim \(7\).*proprio_history"):
        PolicyConfig(proprio_dim=7, proprio_history=True)
    # with normalisation statistics the per-step width is known: 4 entries per step
    stats = {k: {"q01": [0.0] * 4, "q99": [1.0] * 4} for k in ("action", "proprio")}
    PolicyConfig(proprio_dim=8, proprio_history=True, stats=stats)
    PolicyConfig(proprio_dim=4, stats=stats)
    with pytest.raises(ValueError, match=r"proprio_dim \(8\) must be 4 \* \(1 \+ 0\)"):
        PolicyConfig(proprio_dim=8, stats=stats)
    with pytest.raises(ValueError, match=r"proprio_dim \(4\) must be 4 \* \(1 \+ 1\)"):
        PolicyConfig(proprio_dim=4, proprio_history=True, stats=stats)
    with pytest.raises(TypeError, match="proprio_history must be a bool"):
        PolicyConfig(proprio_dim=8, proprio_history=1)


def test_the_residual_fusion_passes_the_semantic_tokens_and_so_the_instruction_through():
    """With the fusion's output projection at zero, the paper's fusion gives zero context (the
    head would read nothing of the instruction) and the residual one the semantic tokens
    exactly; with its trained weights, another instruction moves the residual context by the
    semantic tokens' change."""
    batch = tiny_batch(tiny_policy())
    other = dict(batch, instruction_ids=batch["instruction_ids"].flip(1))
    for variant in FUSION_VARIANTS:
        policy = tiny_policy(fusion_variant=variant).eval()
        assert policy.config["fusion_variant"] == variant
        with torch.no_grad():
            out = policy.fusion.attn.to_out
            out.weight.zero_(), out.bias.zero_()
            context, mask = policy.fused_context(batch)
            stacked = torch.stack([batch["images"][n] for n in ("main", "wrist")], dim=1)
            sem, sem_mask = policy.semantic(
                stacked, batch["instruction_ids"], batch["instruction_mask"]
            )
        assert torch.equal(mask, sem_mask)
        want = sem * sem_mask[..., None] if variant == "residual" else torch.zeros_like(sem)
        torch.testing.assert_close(context, want, rtol=0, atol=0)
        with torch.no_grad():
            moved = (policy.fused_context(other)[0] - context).abs().amax()
        assert (moved > 0) == (variant == "residual")
    with pytest.raises(ValueError, match=r"fusion_variant must be one of.*'gated'"):
        PolicyConfig(fusion_variant="gated")


def test_oracle_state_dims_are_validated_and_survive_json():
    cfg = PolicyConfig(proprio_dim=10, oracle_state_dims=[4, 5, 6, 36, 37, 38])
    assert cfg.oracle_state_dims == (4, 5, 6, 36, 37, 38)
    assert PolicyConfig.from_dict(json.loads(json.dumps(asdict(cfg)))) == cfg
    assert PolicyConfig().oracle_state_dims == ()  # the paper's inputs by default
    for bad, why in (((4, 4), "distinct"), ((-1,), "non-negative"), ((True,), "non-negative")):
        with pytest.raises(ValueError, match=f"oracle_state_dims must be.*{why}"):
            PolicyConfig(proprio_dim=10, oracle_state_dims=bad)


def _rewrite_saved_config(directory, edit):
    path = directory / "config.json"
    meta = json.loads(path.read_text())
    edit(meta.get("config", meta))  # nested or flat (with "_"-prefixed metadata) layouts
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("proprio_dim", [4, 8])
def test_configs_saved_before_the_explicit_fields_still_load(tmp_path, proprio_dim):
    policy = tiny_policy(proprio_dim=proprio_dim, proprio_history=proprio_dim == 8).eval()
    policy.save_pretrained(tmp_path)

    def to_old_format(config):
        for name in ("proprio_history", "time_sampler", "seed"):
            del config[name]
        config.update(use_wrist=True, fusion_variant="paper", num_views=2, num_inference_steps=4)

    _rewrite_saved_config(tmp_path, to_old_format)
    loaded = MultiViewVLAPolicy.from_pretrained(tmp_path).eval()
    # the old code inferred the history from proprio_dim == 8
    assert loaded.cfg.proprio_history == (proprio_dim == 8)
    assert loaded.config == policy.config
    batch = tiny_batch(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    assert torch.equal(
        loaded.predict_action_chunk(batch, noise=noise),
        policy.predict_action_chunk(batch, noise=noise),
    )


@pytest.mark.parametrize(
    ("name", "value"),
    [("use_wrist", False), ("num_views", 3)],
)
def test_old_configs_with_a_removed_option_set_raise(tmp_path, name, value):
    tiny_policy().save_pretrained(tmp_path)
    _rewrite_saved_config(tmp_path, lambda config: config.update({name: value}))
    with pytest.raises(ValueError, match=rf"{name}={value!r}.*no longer supported"):
        MultiViewVLAPolicy.from_pretrained(tmp_path)


def test_time_sampler_is_configurable_and_round_trips(tmp_path):
    from aml.flow import BetaTime, LogitNormalTime

    default = tiny_policy()
    assert default.head.time_sampler == LogitNormalTime()  # the head's default for "action"
    assert default.config["time_sampler"] == LogitNormalTime().to_config()  # resolved, saved
    assert tiny_policy(prediction="velocity").head.time_sampler == BetaTime()
    beta = {"name": "BetaTime", "alpha": 2.0, "beta": 1.0, "s": 0.99}
    policy = tiny_policy(time_sampler=beta)  # e.g. every prediction type on GR00T's sampler
    assert policy.head.time_sampler == BetaTime(alpha=2.0, beta=1.0, s=0.99)
    policy.save_pretrained(tmp_path)
    loaded = MultiViewVLAPolicy.from_pretrained(tmp_path)
    assert loaded.head.time_sampler == policy.head.time_sampler
    assert loaded.config["time_sampler"] == beta
    g = lambda: torch.Generator().manual_seed(3)
    torch.testing.assert_close(
        loaded.head.time_sampler(64, generator=g()),
        BetaTime(alpha=2.0, beta=1.0, s=0.99)(64, generator=g()),
    )
    with pytest.raises(ValueError, match="time sampler 'Gamma'"):
        PolicyConfig(time_sampler={"name": "Gamma"})


def test_building_and_loading_leave_the_global_rng_alone(tmp_path):
    cfg = asdict(PolicyConfig(**{**TINY, "view_source": "learned", "synthesizer": SYN}))
    state = torch.get_rng_state()
    policy = MultiViewVLAPolicy(**cfg)
    assert torch.equal(torch.get_rng_state(), state)
    policy.save_pretrained(tmp_path)
    MultiViewVLAPolicy.from_pretrained(tmp_path)
    assert torch.equal(torch.get_rng_state(), state)
    # the initialisation comes from the config's seed alone
    torch.manual_seed(123)
    again = MultiViewVLAPolicy(**cfg).state_dict()
    other = MultiViewVLAPolicy(**{**cfg, "seed": 1}).state_dict()
    for k, v in policy.state_dict().items():
        assert torch.equal(v, again[k]), k
    assert any(not torch.equal(v, other[k]) for k, v in policy.state_dict().items())


# ----------------------------------------------------------------------------- features


def test_cached_features_are_checked_against_the_policy():
    policy = tiny_policy().eval()
    batch = tiny_batch(policy)
    feats = policy.geometry_features(batch["images"])
    with pytest.raises(ValueError, match="view_latents"):
        policy.predict_action_chunk(
            {**batch, **feats, "view_latents": feats["view_latents"][:, :1]}
        )
    with pytest.raises(ValueError, match="vggt_tokens"):
        policy.predict_action_chunk(
            {**batch, **feats, "vggt_tokens": feats["vggt_tokens"][..., :8]}
        )
    tokens_only = tiny_policy(geometry="tokens")
    with pytest.raises(ValueError, match="vggt_tokens"):
        tokens_only.predict_action_chunk({**batch, "vggt_tokens": feats["vggt_tokens"][:, :3]})


def test_only_the_missing_cached_feature_is_computed():
    policy = tiny_policy().eval()
    batch = tiny_batch(policy)
    feats = policy.geometry_features(batch["images"])
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    ref = policy.predict_action_chunk(batch, noise=noise)
    # side views absent but their latents cached: the tokens still come from the main view
    no_side = {k: v for k, v in batch["images"].items() if k in ("main", "wrist")}
    got = policy.predict_action_chunk(
        {**batch, "images": no_side, "view_latents": feats["view_latents"]}, noise=noise
    )
    torch.testing.assert_close(got, ref)


@pytest.mark.parametrize("view_source", ["rendered", "learned"])
def test_feature_cache_builder_uses_the_policy_path(tmp_path, view_source):
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.train.features import build_training_set, resize_images

    policy = tiny_policy(view_source=view_source, synthesizer=SYN).eval()
    with torch.no_grad():  # weights that make every view and every encoder matter
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    stored = tiny_batch(policy, b=5, seed=2, size=48)  # stored at 48 px, the policy's is 32
    items = dataset_items(stored, task_index=4)
    ts = build_training_set(
        items, policy, InstructionTokenizer(), cache_dir=tmp_path, batch_size=2, log=lambda m: m
    )
    images = {k: resize_images(v, policy.cfg.image_size) for k, v in stored["images"].items()}
    want = policy.geometry_features(images)
    assert set(want) == {"vggt_tokens", "view_latents"}
    for name, value in want.items():
        got = getattr(ts, name)
        assert got.dtype == torch.float16
        torch.testing.assert_close(got.float(), value, atol=2e-3, rtol=2e-3)
    assert torch.equal(ts.images["main"], images["main"])


def test_feature_cache_builder_lights_the_frozen_inputs_at_each_level(tmp_path):
    """brightness_levels: the frozen features of the images scaled by each factor, through the
    policy's own path, beside the unscaled ones; a run's training set keeps them on disk."""
    from examples.datasets.tokenizer import InstructionTokenizer
    from examples.train.features import build_training_set, resize_images, scale_brightness
    from examples.train.run_inputs import load_training_set, save_training_set

    policy = tiny_policy(synthesizer=SYN).eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    stored = tiny_batch(policy, b=4, seed=3, size=32)
    items = dataset_items(stored, task_index=1)
    ts = build_training_set(
        items,
        policy,
        InstructionTokenizer(),
        cache_dir=tmp_path / "cache",
        brightness_levels=(0.6, 1.4),
        log=lambda m: m,
    )
    images = {k: resize_images(v, policy.cfg.image_size) for k, v in stored["images"].items()}
    assert ts.brightness_levels == (0.6, 1.4)
    for i, factor in enumerate(ts.brightness_levels):
        want = policy.geometry_features({k: scale_brightness(v, factor) for k, v in images.items()})
        for name, value in want.items():
            lit = ts.lit_features[name][i]
            torch.testing.assert_close(lit.float(), value, atol=2e-3, rtol=2e-3)
            assert not torch.allclose(lit.float(), getattr(ts, name).float(), atol=1e-2)
    assert torch.equal(ts.images["main"], images["main"])  # the stored images stay unscaled
    save_training_set(tmp_path / "set.safetensors", ts)
    back = load_training_set(tmp_path / "set.safetensors")
    assert back.brightness_levels == ts.brightness_levels
    for name, value in ts.lit_features.items():
        assert torch.equal(back.lit_features[name], value)


def test_prepare_refuses_a_run_prepared_with_other_brightness_levels(tmp_path):
    from examples.pipeline.prepare import prepare
    from geometry.io.atomic import write_json

    run = tmp_path / "run"
    run.mkdir()
    write_json(run / "prepared.json", {"frames": 1, "brightness_levels": []})
    with pytest.raises(ValueError, match=r"prepared with brightness_levels \[\]"):
        prepare(tmp_path / "data", run, brightness_levels=(0.5,), log=lambda m: m)
    assert prepare(tmp_path / "data", run, log=lambda m: m) == run  # the same: reused


def test_frozen_encoders_are_copied_from_a_donor_run(tmp_path):
    from examples.pipeline.prepare import FROZEN, copy_frozen_encoders

    donor = tiny_policy(seed=1)
    donor.save_pretrained(tmp_path / "init_policy")
    for kw in ({}, {"geometry": "tokens", "prediction": "velocity"}, {"view_source": "rendered"}):
        policy = tiny_policy(seed=2, **kw)
        copy_frozen_encoders(policy, tmp_path, log=lambda m: None)
        for name in FROZEN:
            mine = getattr(policy, name)
            if mine is None:
                continue
            theirs = getattr(donor, name).state_dict()
            for key, value in mine.state_dict().items():
                torch.testing.assert_close(value, theirs[key], rtol=0, atol=0)
            assert not any(p.requires_grad for p in mine.parameters())
        # the trained parts keep their own initialisation
        ours, donors = policy.semantic.parameters(), donor.semantic.parameters()
        assert not torch.equal(next(ours), next(donors))
    tiny_policy(view_source="rendered").save_pretrained(tmp_path / "r" / "init_policy")
    with pytest.raises(ValueError, match="has no synthesizer"):
        copy_frozen_encoders(tiny_policy(), tmp_path / "r", log=lambda m: None)
    bigger = tiny_policy(geometry_encoder={"dim": 48, "depth": 1, "num_heads": 2})
    with pytest.raises(ValueError, match="geometry_encoder config"):
        copy_frozen_encoders(bigger, tmp_path, log=lambda m: None)


@pytest.mark.parametrize("fuser", ["concat", "cross_attention", "self_attention"])
def test_an_ablation_fuser_replaces_g3t(fuser):
    from g3t import BASELINES

    policy = tiny_policy(fuser=fuser).eval()
    assert type(policy.g3t) is BASELINES[fuser]
    batch = tiny_batch(policy)
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (3, policy.cfg.horizon, policy.cfg.action_dim) and chunk.isfinite().all()
    with pytest.raises(ValueError, match="fuser must be one of"):
        PolicyConfig(fuser="qformer")


def test_the_denoising_steps_are_a_config_field_that_a_load_can_override(tmp_path):
    policy = tiny_policy().eval()
    with torch.no_grad():  # away from the zero-initialised output layers
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.save_pretrained(tmp_path)
    assert policy.head.num_inference_steps == 4 == policy.cfg.num_inference_steps
    one = MultiViewVLAPolicy.from_pretrained(tmp_path, num_inference_steps=1).eval()
    assert one.head.num_inference_steps == 1
    batch = tiny_batch(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    # the same weights, another sampler: one Euler step lands on the first prediction
    context, mask = policy._context(batch)
    expected = policy.head.predict_action(
        context, state=batch["proprio"], context_mask=mask, noise=noise, num_steps=1
    )
    torch.testing.assert_close(one.predict_action_chunk(batch, noise=noise), expected)
    assert not torch.allclose(policy.predict_action_chunk(batch, noise=noise), expected)
    with pytest.raises(ValueError, match="num_inference_steps"):
        PolicyConfig(num_inference_steps=0)


def test_step_budgeted_pretraining_gives_the_same_priors_on_every_rebuild(tmp_path):
    """With step budgets the frozen priors do not depend on the machine's speed or load: two
    pre-trainings of the same initial policy on the same frames are bit-identical, and so is
    one that keeps its loops' state and one that finds that state finished."""
    from examples.pipeline.prepare import FROZEN, pretrain_frozen_encoders

    batch = tiny_batch(tiny_policy(), b=6, seed=3)
    g = torch.Generator().manual_seed(4)
    items = [
        {
            "images": {v: batch["images"][v][i] for v in ("main", "left", "right")},
            "depth": 0.5 + torch.rand(1, 32, 32, generator=g),
        }
        for i in range(6)
    ]
    runs = []
    for state_dir in (None, None, tmp_path / "state", tmp_path / "state"):
        policy = tiny_policy(seed=1)
        info = pretrain_frozen_encoders(
            policy, items, seconds=(1e-9,) * 3, steps=(3, 2, 4), state_dir=state_dir
        )
        assert [info[n]["steps"] for n in FROZEN] == [3, 2, 4]  # the steps bind, not seconds
        runs.append({n: getattr(policy, n).state_dict() for n in FROZEN})
    untrained = tiny_policy(seed=1)
    assert sorted(p.name for p in (tmp_path / "state").iterdir()) == sorted(FROZEN)
    for name in FROZEN:
        first = runs[0][name]
        for other in runs[1:]:
            assert all(torch.equal(first[k], other[name][k]) for k in first)
        before = getattr(untrained, name).state_dict()
        assert any(not torch.equal(first[k], before[k]) for k in first)  # it did train
    for bad in ((3, 2), (3, 0, 4), (3, 2.5, 4)):
        with pytest.raises(ValueError, match="steps must be three positive integers"):
            pretrain_frozen_encoders(tiny_policy(), items, seconds=(1.0,) * 3, steps=bad)


def _lerobot_policy():
    from examples.datasets.tokenizer import InstructionTokenizer

    tok = InstructionTokenizer()
    return tiny_policy(stats=_stats(), tokenizer=tok.to_config(), vocab_size=tok.vocab_size)


def _stats(width_a=4, width_p=4):
    g = torch.Generator().manual_seed(5)
    lo_a, lo_p = -torch.rand(width_a, generator=g) - 0.5, -torch.rand(width_p, generator=g) - 0.5
    return {
        "action": {"q01": lo_a.tolist(), "q99": (-lo_a).tolist()},
        "proprio": {"q01": lo_p.tolist(), "q99": (0.5 - lo_p).tolist()},
    }


def _raw(policy, b=3, seed=0):
    """A LeRobot batch and the prepared batch it stands for."""
    g = torch.Generator().manual_seed(seed)
    s = policy.cfg.image_size
    images = {
        v: torch.randint(0, 256, (b, 3, s, s), generator=g, dtype=torch.uint8)
        for v in policy.required_views
    }
    texts = ["close the drawer", "open the drawer now", "push the unknown gizmo"][:b]
    proprio = torch.rand(b, policy.cfg.proprio_dim, generator=g) * 2 - 1
    state = torch.cat([policy.normalizer.unnormalize_proprio(proprio), torch.randn(b, 35)], -1)
    raw = {f"observation.images.{v}": x.float() / 255 for v, x in images.items()}
    raw |= {"observation.state": state, "task": texts}
    ids, mask = policy.tokenizer.encode(texts, policy.cfg.max_text_len)
    prepared = {
        "images": images,
        "proprio": policy.normalizer.normalize_proprio(state[:, :4]),
        "instruction_ids": ids,
        "instruction_mask": mask,
    }
    return raw, prepared


def test_a_lerobot_batch_acts_like_the_prepared_batch_in_environment_units(tmp_path):
    policy = _lerobot_policy().eval()
    with torch.no_grad():  # away from the zero-initialised output layers
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    raw, prepared = _raw(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    want = policy.predict_action_chunk(prepared, noise=noise)
    got = policy.predict_action_chunk(policy.from_lerobot(raw), noise=noise)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    assert want.abs().max() > 1e-3  # not a trivial zero chunk
    # select_action on a raw observation returns the environment's units, from its queue
    torch.manual_seed(0)
    policy.reset()
    first = policy.select_action(prepared)
    torch.manual_seed(0)
    policy.reset()
    first_raw = policy.select_action(raw)
    torch.testing.assert_close(first_raw, policy.normalizer.unnormalize_action(first))
    # a saved policy carries its statistics and vocabulary: it acts the same after a reload
    policy.save_pretrained(tmp_path / "p")
    again = MultiViewVLAPolicy.from_pretrained(tmp_path / "p").eval()
    torch.testing.assert_close(
        again.predict_action_chunk(again.from_lerobot(raw), noise=noise), want
    )


def test_a_lerobot_training_batch_gives_the_prepared_loss():
    policy = _lerobot_policy()
    raw, prepared = _raw(policy)
    g = torch.Generator().manual_seed(1)
    actions = torch.rand(3, policy.cfg.horizon, policy.cfg.action_dim, generator=g) * 2 - 1
    pad = torch.zeros(3, policy.cfg.horizon, dtype=torch.bool)
    pad[1, -1] = True
    raw |= {"action": policy.normalizer.unnormalize_action(actions), "action_is_pad": pad}
    prepared |= {"actions": actions, "action_is_pad": pad}
    loss_raw, _ = policy({**raw, "generator": torch.Generator().manual_seed(2)})
    loss, _ = policy({**prepared, "generator": torch.Generator().manual_seed(2)})
    torch.testing.assert_close(loss_raw, loss, rtol=1e-5, atol=1e-6)


def test_a_malformed_lerobot_batch_is_named():
    policy = _lerobot_policy()
    raw, _ = _raw(policy)
    bad = {k: v for k, v in raw.items() if k != "observation.images.wrist"}
    with pytest.raises(ValueError, match=r"observation\.images\.wrist"):
        policy.from_lerobot(bad)
    with pytest.raises(ValueError, match="list of 3 instruction strings"):
        policy.from_lerobot({**raw, "task": "close the drawer"})  # not broadcast
    with pytest.raises(ValueError, match=r"S >= 4"):
        policy.from_lerobot({**raw, "observation.state": torch.zeros(3, 2)})
    with pytest.raises(ValueError, match="action"):
        policy.from_lerobot({**raw, "action": torch.zeros(3, policy.cfg.horizon + 1, 4)})
    with pytest.raises(ValueError, match="vocab_size is 20"):
        _ = tiny_policy(stats=_stats()).tokenizer  # the default vocabulary needs more ids
    main = raw["observation.images.main"]
    with pytest.raises(ValueError, match="uint8 or float"):
        policy.from_lerobot({**raw, "observation.images.main": (main * 255).to(torch.int32)})
    # another camera name maps onto the policy's view
    front = {**raw, "observation.images.front": main}
    del front["observation.images.main"]
    out = policy.from_lerobot(front, cameras={"main": "observation.images.front"})
    assert torch.equal(out["images"]["main"], (main * 255).round().to(torch.uint8))


def test_a_policy_from_an_offline_hub_repo_id_acts_from_raw_observations(tmp_path, monkeypatch):
    """The LeRobot user's path: from_pretrained("org/name") from the hub cache, offline, then
    select_action on a raw observation, in the environment's units."""
    from tests.geometry.test_checkpoint import _hub_cache

    policy = _lerobot_policy().eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    cache = _hub_cache(tmp_path, policy, repo="models--org--policy")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    loaded = MultiViewVLAPolicy.from_pretrained("org/policy").eval()
    raw, _ = _raw(policy)
    actions = []
    for model in (policy, loaded):
        model.reset()
        torch.manual_seed(3)
        actions.append(model.select_action(raw))
    torch.testing.assert_close(actions[1], actions[0], rtol=0, atol=0)
    assert actions[0].shape == (3, 4)
    # environment units: the normalised action is a different number
    assert not torch.allclose(actions[0], policy.normalizer.normalize_action(actions[0]))


def test_conv_stem_policy_round_trips_and_bad_stems_raise(tmp_path):
    policy = tiny_policy(semantic_stem="conv").eval()
    assert type(policy.semantic.patch_embed).__name__ == "ConvStem"
    policy.save_pretrained(tmp_path)
    loaded = MultiViewVLAPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config["semantic_stem"] == "conv"
    batch = tiny_batch(policy)
    noise = torch.randn(3, policy.cfg.horizon, policy.cfg.action_dim)
    assert torch.equal(
        policy.predict_action_chunk(batch, noise=noise),
        loaded.predict_action_chunk(batch, noise=noise),
    )
    with pytest.raises(ValueError, match="semantic_stem must be one of"):
        PolicyConfig(semantic_stem="resnet")
    with pytest.raises(ValueError, match="power-of-2 patch_size"):
        PolicyConfig(semantic_stem="conv", image_size=96, patch_size=12)
