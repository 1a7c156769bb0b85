"""Benchmark statistics of a split: its routes, the expert and the scripted baselines.

Everything runs on the one stepper that training and evaluation use: ``NavEnv.step``
driven by :func:`s2d_jax.rl.rollout.unroll`, with the agents of :mod:`s2d_jax.rl.rollout`
(the expert and the baselines themselves are defined once, in :mod:`s2d_jax.envs.expert`).
``docs/RESULTS.md`` ("Expert and baselines per split") quotes :func:`report`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from s2d_jax.configs import EnvConfig
from s2d_jax.envs import metrics, routes, splits
from s2d_jax.envs.nav_env import NavEnv
from s2d_jax.envs.types import Episode
from s2d_jax.rl import rollout


def rollout_metrics(env: NavEnv, agent: rollout.Agent, episodes: Episode, key) -> dict:
    """Per-episode metrics ``{name: [B]}`` of ``agent`` flying ``episodes`` [B] in ``env``
    for ``max_steps`` steps: the protocol's metrics (:func:`metrics.episode_metrics`, nDTW /
    SDTW under the aerialvln protocol) and how each was flown (:func:`rollout.episode_stats`:
    ``steps``, ``collisions``, ``stopped``, ``repeat_collisions``)."""
    cfg = env.config
    key_reset, key_roll = jax.random.split(key)
    state0 = jax.vmap(env.reset)(jax.random.split(key_reset, episodes.goal.shape[0]), episodes)
    roll = rollout.unroll(env, agent, state0, key_roll, cfg.max_steps)
    ref = (episodes.reference, episodes.reference_len) if cfg.protocol == "aerialvln" else ()
    score = lambda p, n, g, *r: metrics.episode_metrics(
        p, n, g, *r, protocol=cfg.protocol, success_radius=cfg.success_radius)
    per = jax.vmap(score)(rollout.positions(roll), roll.num_steps, episodes.goal, *ref)
    return dict(per, **rollout.episode_stats(roll))


def baseline_metrics(env: NavEnv, episodes: Episode, key) -> dict:
    """``{name: {metric: [B]}}`` for every agent of ``rollout.BASELINE_NAMES`` (the scripted
    baselines and the expert) on ``episodes`` [B], all in one rollout of the tiled batch."""
    names, n = rollout.BASELINE_NAMES, episodes.goal.shape[0]
    tiled = jax.tree.map(lambda x: jnp.concatenate([x] * len(names)), episodes)
    kinds = jnp.repeat(jnp.arange(len(names), dtype=jnp.int32), n)
    per = rollout_metrics(env, rollout.baseline_agent(kinds, env.config.preset), tiled, key)
    return {name: jax.tree.map(lambda x, i=i: x[i * n:(i + 1) * n], per)
            for i, name in enumerate(names)}


def flying_config(env_cfg: EnvConfig) -> EnvConfig:
    """``env_cfg`` under kinematic dynamics with a 4x4 camera: what the expert and the
    scripted baselines fly in here. None of them reads the images, so their paths and
    metrics are those of the full camera; the episodes themselves are always sampled with
    ``env_cfg`` (its camera decides the hidden-first-landmark test, envs/task_rules.py)."""
    return dataclasses.replace(env_cfg, dynamics="kinematic",
                               camera=dataclasses.replace(env_cfg.camera, width=4, height=4))


def expert_steps(split_name: str, env_cfg: EnvConfig, num_episodes: int,
                 seed: int = 0) -> np.ndarray:
    """Actions ``[B]`` (STOP included) the expert takes on the split's first
    ``num_episodes`` episodes: the length a training horizon must cover."""
    episodes = splits.make_split(split_name, num_episodes, env_cfg)
    env = NavEnv(flying_config(env_cfg))
    fn = jax.jit(lambda e, k: rollout_metrics(env, rollout.expert_agent(env_cfg.preset), e, k))
    return np.asarray(fn(episodes, jax.random.PRNGKey(seed))["steps"])


def report(split_name: str, env_cfg: EnvConfig, num_episodes: int, seed: int = 0) -> dict:
    """Route statistics and expert / baseline metrics of a split's first ``num_episodes``
    under kinematic dynamics (percent / metres), flown in :func:`flying_config`.

    Keys: split, preset, episodes, valid_routes, route_length_m, start_goal_m, subgoals,
    "expert" (the aggregated metrics plus mean_steps and collisions) and "baselines"
    (the same row for 'random', 'stop' and 'forward').
    """
    episodes, ok = splits.make_split(split_name, num_episodes, env_cfg, with_valid=True)
    env = NavEnv(flying_config(env_cfg))
    out = {"split": split_name, "preset": env_cfg.preset, "episodes": num_episodes,
           "valid_routes": float(jnp.mean(ok)),
           "route_length_m": float(jnp.mean(jax.vmap(routes.route_length)(episodes))),
           "start_goal_m": float(jnp.mean(jnp.linalg.norm(
               episodes.goal[:, :2] - episodes.start_pose[:, :2], axis=-1))),
           "subgoals": float(jnp.mean(jnp.sum(episodes.subgoal_valid, -1)))}
    per = jax.jit(lambda e, k: baseline_metrics(env, e, k))(episodes, jax.random.PRNGKey(seed))
    for name, m in per.items():
        row = {k: float(v) for k, v in metrics.aggregate(m).items()}
        row["mean_steps"] = row.pop("steps")
        if name == "expert":
            out["expert"] = row
        else:
            out.setdefault("baselines", {})[name] = row
    return out
