"""Typed configs: presets by name, dotted overrides, one clear error per bad key."""

import pytest

from s2d_jax.configs import EnvConfig, apply_overrides, preset, to_dict, validate_env_config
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
    ({"preset": "carla"}, "EnvConfig.preset: unknown action preset 'carla'"),
    ({"dynamics": "airsim"}, "EnvConfig.dynamics: unknown dynamics 'airsim'"),
    ({"camera.width": 0}, "resolution must be positive"),
    ({"camera.height": -4}, "resolution must be positive"),
    ({"camera.fov_deg": 190.0}, "fov_deg"),
])
def test_bad_env_config(overrides, message):
    with pytest.raises(ValueError, match=message):
        validate_env_config(apply_overrides(EnvConfig(), overrides))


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
