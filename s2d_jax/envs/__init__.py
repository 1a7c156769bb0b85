"""Simulator side: registry of navigation environments.

``make("openfly-synth")`` and ``make("aerialvln-synth")`` build a
:class:`~s2d_jax.envs.nav_env.NavEnv` with the benchmark's action preset,
step limit and metric protocol; ``config_overrides`` takes dotted keys of
:class:`~s2d_jax.configs.EnvConfig` (``{"camera.width": 64, "dynamics": "mjx"}``).
``spec_from_config`` gives the static :class:`~s2d_jax.interface.EnvSpec` a policy is
built for (``models.policy.make_policy(model_cfg, spec)``).
"""

from __future__ import annotations

import contextlib
import io

from s2d_jax.configs import AERIALVLN_ENV, OPENFLY_ENV, EnvConfig, apply_overrides
from s2d_jax.envs import actions
from s2d_jax.interface import EnvSpec


def _import_mjx_quietly() -> None:
    """Import ``mujoco.mjx`` once, dropping the two lines it prints to stdout when the
    optional Warp backend is not installed ("Failed to import warp: ...", "Failed to
    import mujoco_warp: ..."). The simulator calls MJX's JAX backend only, so those lines
    would only mislead; anything else printed is passed through."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        import mujoco.mjx  # noqa: F401
    for line in buf.getvalue().splitlines():
        if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
            print(line)


_import_mjx_quietly()

ENV_CONFIGS: dict[str, EnvConfig] = {
    "openfly-synth": OPENFLY_ENV,
    "aerialvln-synth": AERIALVLN_ENV,
}


def make_config(name: str, config_overrides: dict | None = None) -> EnvConfig:
    """The registered env config with overrides applied (clear errors on bad keys)."""
    if name not in ENV_CONFIGS:
        raise ValueError(f"unknown env name {name!r}; expected one of {sorted(ENV_CONFIGS)}")
    return apply_overrides(ENV_CONFIGS[name], config_overrides)


def spec_from_config(cfg: EnvConfig) -> EnvSpec:
    """What a policy is told about the env ``cfg`` builds: its action count, camera and
    perception capacities (see :class:`~s2d_jax.interface.EnvSpec`)."""
    cam, per = cfg.camera, cfg.perception
    return EnvSpec(num_actions=actions.num_actions(cfg.preset), image_height=cam.height,
                   image_width=cam.width, fov_deg=cam.fov_deg, pitch_deg=cam.pitch_deg,
                   d_sens=cam.d_sens, k_max=per.k_max, m_max=per.m_max)


def make(name: str, config_overrides: dict | None = None):
    """Build the registered environment ``name`` (see module docstring)."""
    from s2d_jax.envs.nav_env import NavEnv

    return NavEnv(make_config(name, config_overrides))


__all__ = ["ENV_CONFIGS", "make", "make_config", "spec_from_config"]
