"""Typed configs: presets by name, dotted overrides, one clear error per bad key."""

import pytest

from s2d_jax.configs import EnvConfig, apply_overrides, preset, to_dict
from s2d_jax.envs import make_config


def test_presets_by_name():
    assert preset("quick").model.d_h == 64
    assert preset("full").env.camera.width == 64
    with pytest.raises(ValueError, match="unknown preset 'fast'"):
        preset("fast")


def test_dotted_overrides_coerce_strings():
    cfg = apply_overrides(preset("quick"), {"model.d_h": "32", "env.camera.width": 48,
                                            "grpo.beta": "0.1", "model.loc": "false",
                                            "reward.lam_s": "0.2",
                                            "eval.splits": "val_unseen,test"})
    assert cfg.model.d_h == 32 and cfg.env.camera.width == 48
    assert cfg.grpo.beta == 0.1 and cfg.model.loc is False
    assert cfg.reward.lam_s == 0.2
    assert cfg.eval.splits == ("val_unseen", "test")
    # The original preset is untouched (frozen dataclasses).
    assert preset("quick").model.d_h == 64


@pytest.mark.parametrize("overrides, message", [
    ({"model.dh": 1}, "unknown config key 'model.dh'"),
    ({"nope": 1}, "unknown config key 'nope'"),
    ({"model.d_h": "abc"}, "config key 'model.d_h': expected int"),
    ({"model.d_h": 1.5}, "config key 'model.d_h': expected an int"),
    ({"model.loc": "maybe"}, "config key 'model.loc': expected a bool"),
    ({"model": 3}, "config key 'model' is a section"),
    ({"model.d_h.x": 3}, "is not a section"),
])
def test_bad_overrides_name_the_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(preset("quick"), overrides)


@pytest.mark.parametrize("overrides, message", [
    ({"preset": "carla"}, r"EnvConfig.preset \(unknown action preset\).*got 'carla'"),
    ({"dynamics": "airsim"}, r"EnvConfig.dynamics \(unknown dynamics\).*got 'airsim'"),
    ({"camera.width": 0}, "resolution must be positive"),
    ({"camera.height": -4}, "resolution must be positive"),
    ({"camera.fov_deg": 190.0}, "fov_deg"),
])
def test_bad_env_config(overrides, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(EnvConfig(), overrides)


def test_registry_names_and_errors():
    assert make_config("openfly-synth").max_steps == 100
    aerial = make_config("aerialvln-synth")
    assert aerial.preset == "aerialvln" and aerial.max_steps == 500
    assert aerial.protocol == "aerialvln"
    assert make_config("openfly-synth", {"camera.width": 64}).camera.width == 64
    with pytest.raises(ValueError, match="unknown env name 'habitat'"):
        make_config("habitat")
    with pytest.raises(ValueError, match="unknown config key 'camera.widht'"):
        make_config("openfly-synth", {"camera.widht": 64})


def test_to_dict_is_json_ready():
    import json

    d = json.loads(json.dumps(to_dict(preset("quick")), default=float))
    assert d["env"]["camera"]["width"] == 32 and d["reward"]["lam_p"] == 1.0


# Every field with a valid range or a closed set of values, tried as a user would with
# --set: each bad value stops at once with one message naming the field and the key.
BAD_VALUES = [
    ("seed", "1.5", "expected int"),
    ("reward_window", 0, "TrainConfig.reward_window"),
    ("log_every", 0, "TrainConfig.log_every"),
    ("eval_every", 0, "TrainConfig.eval_every"),
    ("checkpoint_every", 0, "TrainConfig.checkpoint_every"),
    ("semantic_reward", "sum", "TrainConfig.semantic_reward"),
    ("path_reward", "sum", "TrainConfig.path_reward"),
    ("env.preset", "carla", "EnvConfig.preset"),
    ("env.protocol", "r2r", "EnvConfig.protocol"),
    ("env.dynamics", "airsim", "EnvConfig.dynamics"),
    ("env.max_steps", 0, "EnvConfig.max_steps"),
    ("env.success_radius", 0.0, "EnvConfig.success_radius"),
    ("env.collision_margin", -1.0, "EnvConfig.collision_margin"),
    ("env.scene.grid", 0, "SceneConfig.grid"),
    ("env.scene.num_objects", 10, "SceneConfig.num_objects"),
    ("env.scene.num_landmarks", 0, "SceneConfig.num_landmarks"),
    ("env.scene.block_size", 3.0, "SceneConfig.block_size"),
    ("env.scene.street_width", 0.0, "SceneConfig.street_width"),
    ("env.scene.min_building_height", 0.0, "SceneConfig.min_building_height"),
    ("env.scene.max_building_height", 5.0, "SceneConfig.max_building_height"),
    ("env.scene.landmark_distractor_frac", 1.5, "SceneConfig.landmark_distractor_frac"),
    ("env.scene.setback", -1.0, "SceneConfig.setback"),
    ("env.scene.empty_lot_frac", 1.0, "SceneConfig.empty_lot_frac"),
    ("env.camera.width", 0, "CameraConfig.width"),
    ("env.camera.fov_deg", 180.0, "CameraConfig.fov_deg"),
    ("env.camera.pitch_deg", 95.0, "CameraConfig.pitch_deg"),
    ("env.camera.d_sens", 0.0, "CameraConfig.d_sens"),
    ("env.camera.object_chunk", 0, "CameraConfig.object_chunk"),
    ("env.perception.k_max", 0, "PerceptionConfig.k_max"),
    ("env.perception.m_max", 0, "PerceptionConfig.m_max"),
    ("env.perception.min_pixels", 0, "PerceptionConfig.min_pixels"),
    ("env.uav.mass", 0.0, "UAVConfig.mass"),
    ("env.uav.substeps", 0, "UAVConfig.substeps"),
    ("env.uav.max_tilt_deg", 85.0, "UAVConfig.max_tilt_deg"),
    ("env.uav.att_freq", 200.0, "UAVConfig.att_freq"),
    ("env.uav.max_thrust", 3.0, "UAVConfig.max_thrust"),
    ("env.task.min_subgoals", 0, "TaskConfig.min_subgoals"),
    ("env.task.max_subgoals", 0, "TaskConfig.max_subgoals"),
    ("env.task.altitude_min", 0.0, "TaskConfig.altitude_min"),
    ("env.task.altitude_max", 5.0, "TaskConfig.altitude_max"),
    ("env.task.max_tokens", 8, "TaskConfig.max_tokens"),
    ("env.task.max_ref_len", 4, "TaskConfig.max_ref_len"),
    ("env.task.num_train_scenes", 0, "TaskConfig.num_train_scenes"),
    ("env.task.num_eval_scenes", 0, "TaskConfig.num_eval_scenes"),
    ("env.task.min_start_goal", 10.0, "TaskConfig.min_start_goal"),
    ("env.task.goal_height_above", 2.0, "TaskConfig.goal_height_above"),
    ("model.d_h", 15, "ModelConfig.d_h"),
    ("model.num_heads", 0, "ModelConfig.num_heads"),
    ("model.history", 0, "ModelConfig.history"),
    ("model.key_frames", 9, "ModelConfig.key_frames"),
    ("model.max_nodes", 1, "ModelConfig.max_nodes"),
    ("model.stagnation_window", 0, "ModelConfig.stagnation_window"),
    ("model.decoder_layers", 0, "ModelConfig.decoder_layers"),
    ("model.text_layers", -1, "ModelConfig.text_layers"),
    ("model.lm_layers", -1, "ModelConfig.lm_layers"),
    ("model.lm_dim", 30, "ModelConfig.lm_dim"),
    ("model.cnn_width", 0, "ModelConfig.cnn_width"),
    ("model.vocab_size", 0, "ModelConfig.vocab_size"),
    ("model.node_spacing", 0.0, "ModelConfig.node_spacing"),
    ("model.loc_eps", 0.0, "ModelConfig.loc_eps"),
    ("model.compute_dtype", "float16", "ModelConfig.compute_dtype"),
    ("model.frontier_bearing_deg", 50.0, "ModelConfig.frontier_bearing_deg"),
    ("model.prompt_len", 20, "ModelConfig.prompt_len"),
    ("clip.steps", 0, "ClipConfig.steps"),
    ("clip.batch", 1, "ClipConfig.batch"),
    ("clip.lr", 0.0, "ClipConfig.lr"),
    ("clip.temperature", 0.0, "ClipConfig.temperature"),
    ("clip.d_embed", 0, "ClipConfig.d_embed"),
    ("clip.min_pixels", 0, "ClipConfig.min_pixels"),
    ("clip.compute_dtype", "int8", "ClipConfig.compute_dtype"),
    ("bc.steps", 0, "BCConfig.steps"),
    ("bc.batch", 0, "BCConfig.batch"),
    ("bc.lr", -1e-3, "BCConfig.lr"),
    ("bc.dagger_beta", 1.5, "BCConfig.dagger_beta"),
    ("bc.inflection_weight", 0.5, "BCConfig.inflection_weight"),
    ("bc.image_sigma", -0.05, "BCConfig.image_sigma"),
    ("bc.horizon", -1, "BCConfig.horizon"),
    ("bc.horizon", 500, "bc.horizon"),  # > env.max_steps (with bc.chunk=0, see below)
    ("bc.horizon", 40, "BCConfig.horizon"),  # streamed (chunk 20, below): horizon must be 0
    ("bc.replay", "truncated", "BCConfig.replay"),  # "recurrent" or "stored"
    ("bc.chunk", -1, "BCConfig.chunk"),
    ("grpo.iterations", 0, "GRPOConfig.iterations"),
    ("grpo.episodes_per_iter", 0, "GRPOConfig.episodes_per_iter"),
    ("grpo.group_size", 0, "GRPOConfig.group_size"),
    ("grpo.group_size", 1, "GRPOConfig.group_size"),
    ("grpo.epochs", 0, "GRPOConfig.epochs"),
    ("grpo.minibatches", 3, "GRPOConfig.episodes_per_iter"),  # 4 episodes, 3 minibatches
    ("grpo.lr", 0.0, "GRPOConfig.lr"),
    ("grpo.clip_eps", 0.0, "GRPOConfig.clip_eps"),
    ("grpo.beta", -0.1, "GRPOConfig.beta"),
    ("grpo.temperature", 0.0, "GRPOConfig.temperature"),
    ("grpo.eps_adv", 0.0, "GRPOConfig.eps_adv"),
    ("grpo.gamma", 1.5, "GRPOConfig.gamma"),
    ("grpo.max_grad_norm", 0.0, "GRPOConfig.max_grad_norm"),
    ("grpo.horizon", 101, "grpo.horizon"),
    ("grpo.replay", "parallel", "GRPOConfig.replay"),
    ("grpo.eval_every", 0, "GRPOConfig.eval_every"),
    ("eval.episodes", 0, "EvalConfig.episodes"),
    ("eval.block", -1, "EvalConfig.block"),
    ("eval.block", 24, "EvalConfig.block"),  # the quick preset's 64 episodes: not a divisor
    ("eval.splits", "val_unseen,nosuch", "EvalConfig.splits"),
    ("eval.splits", "test,test", "EvalConfig.splits"),
    ("reward.lam_s", -0.1, "RewardParams.lam_s"),
    ("reward.rho_v", 1.5, "RewardParams.rho_v"),
    ("reward.eps_n", 0.0, "RewardParams.eps_n"),
    ("reward.delta_r", 0.0, "RewardParams.delta_r"),
    ("reward.mu", -1.0, "RewardParams.mu"),
]


@pytest.mark.parametrize("key, value, where", BAD_VALUES)
def test_every_ranged_field_is_checked_when_set(key, value, where):
    # The quick preset's BC samples fresh batches (chunk 0), where bc.horizon's own range
    # applies; streamed BC (chunk > 0) refuses any non-zero horizon (the rows above say so).
    base = {"bc.chunk": 20} if (key, value) == ("bc.horizon", 40) else {}
    with pytest.raises(ValueError) as err:
        apply_overrides(preset("quick"), {**base, key: value})
    msg = str(err.value)
    assert where in msg and key in msg, msg


def test_the_valid_values_pass():
    """The boundary values each rule admits are accepted (the rules are not too strict)."""
    cfg = apply_overrides(preset("quick"), {
        "grpo.group_size": 2, "grpo.gamma": 1.0, "grpo.beta": 0.0, "bc.dagger_beta": 1.0,
        "bc.horizon": 100, "bc.chunk": 0, "env.scene.empty_lot_frac": 0.0,
        "reward.rho_v": 1.0, "reward.lam_s": 0.0, "eval.splits": "train",
        "model.key_frames": 8, "model.prompt_len": 2 + 8 * (6 + 3 * 4)})
    assert cfg.grpo.group_size == 2 and cfg.eval.splits == ("train",)
    # the smallest streamed chunk (streamed BC needs horizon 0)
    assert apply_overrides(preset("quick"), {"bc.chunk": 1, "bc.horizon": 0}).bc.chunk == 1


def test_the_main_job_rejects_bad_values_before_any_work(tmp_path, capsys):
    from experiments import grpo_openfly

    for flags, key in ((["--set", "grpo.group_size=0"], "grpo.group_size"),
                       (["--set", "eval.splits=val_unseen,nosuch"], "eval.splits"),
                       (["--seed", "1", "--set", "seed=7"], "--seed 1")):
        run_dir = tmp_path / key.replace(".", "_")
        rc = grpo_openfly.main(flags + ["--run-dir", str(run_dir), "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2 and key in err and "Traceback" not in err, err
        assert not run_dir.exists()  # nothing was started or written


def test_seed_flag_equals_set_seed():
    from experiments.grpo_openfly import build_config, parse_args

    assert build_config(parse_args(["--seed", "7"])).seed == 7
    assert build_config(parse_args(["--set", "seed=7"])).seed == 7
    assert build_config(parse_args(["--seed", "7", "--set", "seed=7"])).seed == 7
    assert build_config(parse_args([])).seed == 0


def test_config_json_round_trip_and_errors():
    import json

    from s2d_jax.configs import from_dict

    for name in ("quick", "full", "smoke"):
        cfg = apply_overrides(preset(name), {"eval.splits": "val_unseen,test"})
        assert from_dict(json.loads(json.dumps(to_dict(cfg), default=float))) == cfg
    data = json.loads(json.dumps(to_dict(preset("quick")), default=float))
    data["reward"]["eps_g"] = 20.0  # a key this version no longer has
    with pytest.raises(ValueError, match="unknown config key 'reward.eps_g'"):
        from_dict(data)
