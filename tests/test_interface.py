"""The policy depends on the env interface only: imports, the EnvSpec, both presets."""

import ast
import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from s2d_jax import interface
from s2d_jax.configs import CameraConfig, EnvConfig, ModelConfig, PerceptionConfig
from s2d_jax.envs import make_config, spec_from_config
from s2d_jax.models import policy as P

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = os.path.join(ROOT, "s2d_jax", "models")


def _imported_modules(source: str, package: str) -> set[str]:
    """Every module ``source`` imports, relative imports resolved against ``package``."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)  # from pkg import module
    return names


def test_models_import_nothing_from_envs():
    files = sorted(f for f in os.listdir(MODELS) if f.endswith(".py"))
    assert "policy.py" in files and "encoders.py" in files
    for f in files:
        with open(os.path.join(MODELS, f)) as fh:
            mods = _imported_modules(fh.read(), "s2d_jax.models")
        bad = sorted(m for m in mods if m == "s2d_jax.envs" or m.startswith("s2d_jax.envs."))
        assert not bad, f"s2d_jax/models/{f} imports {bad}"


def test_import_scan_sees_every_form():
    # the scan above would catch each way of naming the simulator package
    src = ("import s2d_jax.envs.camera\nfrom s2d_jax import envs\n"
           "from ..envs.types import Scene\nfrom . import dta\n")
    mods = _imported_modules(src, "s2d_jax.models")
    assert {"s2d_jax.envs.camera", "s2d_jax.envs", "s2d_jax.envs.types",
            "s2d_jax.models.dta"} <= mods


def test_policy_import_loads_no_simulator_module():
    # transitively too: configs and interface do not pull the simulator in
    code = ("import sys, s2d_jax.models.policy, s2d_jax.models.encoders; "
            "print(sorted(m for m in sys.modules if m.startswith('s2d_jax.envs')))")
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_spec_from_config_reads_the_env_fields():
    cfg = EnvConfig(preset="aerialvln", camera=CameraConfig(width=24, height=16, fov_deg=70.0,
                                                             pitch_deg=10.0, d_sens=80.0),
                    perception=PerceptionConfig(k_max=5, m_max=3))
    assert spec_from_config(cfg) == interface.EnvSpec(
        num_actions=8, image_height=16, image_width=24, fov_deg=70.0, pitch_deg=10.0,
        d_sens=80.0, k_max=5, m_max=3)


def _obs(spec: interface.EnvSpec, n_tokens: int = 12) -> interface.Observation:
    z = jnp.zeros
    h, w, k, m = spec.image_height, spec.image_width, spec.k_max, spec.m_max
    return interface.Observation(
        rgb=z((h, w, 3)), depth=z((h, w)), pose_est=z(4),
        proposals=interface.Proposals(box=z((k, 4), jnp.int32), desc=z((k, interface.DESC_DIM)),
                                      valid=z(k, bool)),
        grounding=interface.Grounding(category=z(m, jnp.int32), color=z(m, jnp.int32),
                                      box=z((m, 4), jnp.int32), valid=z(m, bool)),
        tokens=z(n_tokens, jnp.int32), token_mask=jnp.arange(n_tokens) < 5,
        step=z((), jnp.int32))


MC = ModelConfig(d_h=16, num_heads=2, history=3, max_nodes=16, decoder_layers=1, lm_dim=16,
                 cnn_width=4, vocab_size=64)


# DESIGN §3: openfly has 10 actions (stop, forward 3/6/9 m, turns, up/down, left/right),
# aerialvln 8 (stop, forward 5 m, turns, up/down, left/right).
@pytest.mark.parametrize("name,num_actions", [("openfly-synth", 10), ("aerialvln-synth", 8)])
def test_make_policy_for_either_preset(name, num_actions):
    spec = spec_from_config(make_config(name))
    assert spec.num_actions == num_actions
    policy = P.make_policy(MC, spec)
    obs = _obs(spec)
    # shapes only (jax.eval_shape traces without compiling)
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0), obs)
    assert params["decoder"]["head"]["kernel"].shape == (MC.d_h, num_actions)

    def first_logits(p, o):
        return policy.step(p, policy.initial_carry(p, o), o)[1]

    logits = jax.eval_shape(first_logits, params, obs)
    assert logits.shape == (num_actions,) and logits.dtype == jnp.float32
    assert policy.num_actions == num_actions


@pytest.mark.parametrize("field", ["rgb", "proposals.box", "grounding.box"])
def test_init_refuses_an_observation_of_another_spec(field):
    spec = spec_from_config(make_config("openfly-synth"))
    other = {"rgb": dict(image_width=spec.image_width + 1), "proposals.box": dict(k_max=3),
             "grounding.box": dict(m_max=2)}[field]
    obs = _obs(dataclasses.replace(spec, **other))
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        P.make_policy(MC, spec).init(jax.random.PRNGKey(0), obs)
