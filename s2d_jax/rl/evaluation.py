"""Evaluation rollouts scored with the benchmark protocol.

:func:`make_score` is the one success test that evaluation and GRPO's ``train/sr``
share; :func:`make_evaluation` builds the greedy-policy and baseline evaluations, pure
functions of (parameters, episodes, key, noise), so a sweep over parameter sets, seeds or
traced noise levels is a ``vmap``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from s2d_jax.configs import EnvConfig, NoiseParams
from s2d_jax.envs import metrics as env_metrics
from s2d_jax.rl import rollout


def make_score(env_cfg: EnvConfig) -> Callable:
    """``score(roll, episodes [B], with_reference=True) -> {name: [B]}``: per-episode
    protocol metrics of a rollout (nDTW/SDTW need the reference path)."""

    def score(roll: rollout.Rollout, episodes, with_reference: bool = True) -> dict:
        ref = (episodes.reference, episodes.reference_len) if with_reference else ()
        fn = lambda p, n, gl, *r: env_metrics.episode_metrics(
            p, n, gl, *r, protocol=env_cfg.protocol, success_radius=env_cfg.success_radius)
        return jax.vmap(fn)(rollout.positions(roll), roll.num_steps, episodes.goal, *ref)

    return score


class Evaluation(NamedTuple):
    """Evaluation functions (shapes: B episodes, T = env.max_steps)."""

    # (params, episodes, key, noise=None, perception=None) -> {name: [B]}
    evaluate: Callable
    # (params, episodes, key, perception=None) -> ({name: [B]}, Rollout [T, B])
    evaluate_rollout: Callable
    evaluate_baselines: Callable  # (episodes, key, noise=None) -> {baseline: {name: [B]}}
    # (agent, episodes, key, noise=None, perception=None) -> {name: [B]}
    evaluate_agent: Callable
    # (params, episodes, key) -> {name: [B]}: the greedy policy on the simulator's exact
    # proposals and grounding, whatever the configured perception
    evaluate_oracle: Callable


# A horizontal displacement below this (m) is no move: turns in place, vertical moves and
# blocked moves (the smallest translation primitive is 3 m on openfly, 5 m on aerialvln).
STILL_EPS = 0.5


def loc_activity(roll: rollout.Rollout, window: int) -> dict:
    """Per episode [B], for an S2D policy's rollout (scripted agents: ``{}``): the live steps
    at which LOC's stagnation test I_loc fired ("stagnant_steps": no node explored in the
    last Δ steps, Eq. loc_score) and those at which LOC acted ("loc_steps": stagnant with a
    reachable frontier, e_loc ≠ 0; always 0 with ``model.loc`` off, where I_loc still says
    how often it would have fired). Whether LOC can matter on a benchmark is whether its
    agents stagnate (docs/RESULTS.md, "The cumulative ladder on one H100").

    "loc_still_steps": the LOC steps at which none of the ``window`` (Δ) actions before it
    moved the UAV horizontally by ``STILL_EPS`` or more: the stagnation of standing still
    (turning around in place, climbing, pushing against a wall), not of flying back over
    explored ground, the loop LOC's frontier cue exists for. On openfly-synth six 30° turns
    (a turn-around) trip Δ = 6 (docs/RESULTS.md, "The ablation at the `sweep` preset")."""
    tr = roll.transitions
    if "loc_active" not in tr.aux:
        return {}
    live = tr.mask                                                       # [T, B]
    count = lambda x: jnp.sum(live & x.astype(bool), axis=0).astype(jnp.float32)
    # moved[s]: action s displaced the UAV horizontally (pose after s against before s).
    before = jnp.concatenate([roll.start_pose[None, :, :2], tr.pose[:-1, :, :2]], axis=0)
    moved = (jnp.linalg.norm(tr.pose[..., :2] - before, axis=-1) >= STILL_EPS) & live
    # moves among actions t-Δ .. t-1 = C[t-1] - C[t-Δ-1] with C the running count.
    c = jnp.cumsum(moved.astype(jnp.int32), axis=0)
    c = jnp.concatenate([jnp.zeros((window + 1,) + c.shape[1:], c.dtype), c], axis=0)
    t = tr.mask.shape[0]
    recent = c[window:window + t] - c[:t]                                # [T, B]
    return {"loc_steps": count(tr.aux["loc_active"]),
            "stagnant_steps": count(tr.aux["loc_stagnant"]),
            "loc_still_steps": count(tr.aux["loc_active"] & (recent == 0))}


def make_evaluation(env_for: Callable, policy, env_cfg: EnvConfig) -> Evaluation:
    """Greedy S2D policy and scripted baselines over ``env_cfg.max_steps`` steps.

    ``env_for(perception) -> (env, reset_batch)`` (:func:`s2d_jax.rl.perception.make_env_for`):
    learned agents act in the env of the configured perception, for the detector
    parameters ``perception`` (traced, vmappable; None in oracle mode). The scripted
    baselines read no proposals: they run in the plain env."""
    score = make_score(env_cfg)
    horizon = env_cfg.max_steps
    window = policy.model_cfg.stagnation_window  # Δ of LOC's stagnation test

    def rollout_agent(agent, episodes, key, noise: NoiseParams | None = None,
                      perception=None, plain: bool = False):
        """(per-episode benchmark metrics ``{name: [B]}``, the rollout) of ``agent``."""
        env, reset_batch = env_for(perception) if not plain else env_for.plain
        key_reset, key_roll = jax.random.split(key)
        state0 = reset_batch(key_reset, episodes, noise)
        roll = rollout.unroll(env, agent, state0, key_roll, horizon)
        per = dict(score(roll, episodes), **rollout.episode_stats(roll))
        per.update(loc_activity(roll, window))
        return per, roll

    def evaluate_agent(agent, episodes, key, noise: NoiseParams | None = None,
                       perception=None):
        """Per-episode benchmark metrics ``{name: [B]}`` of ``agent`` on ``episodes``."""
        return rollout_agent(agent, episodes, key, noise, perception)[0]

    def evaluate_baselines(episodes, key, noise: NoiseParams | None = None):
        """Per-episode metrics of every baseline in ``rollout.BASELINE_NAMES`` (one rollout)."""
        nb, n = len(rollout.BASELINE_NAMES), episodes.start_pose.shape[0]
        tiled = jax.tree.map(lambda x: jnp.concatenate([x] * nb), episodes)
        kinds = jnp.repeat(jnp.arange(nb, dtype=jnp.int32), n)
        per = rollout_agent(rollout.baseline_agent(kinds, env_cfg.preset), tiled, key, noise,
                            plain=True)[0]
        return {name: jax.tree.map(lambda x, i=i: x[i * n:(i + 1) * n], per)
                for i, name in enumerate(rollout.BASELINE_NAMES)}

    def evaluate(params, episodes, key, noise: NoiseParams | None = None, perception=None):
        """Greedy S2D policy; vmap over ``params``, ``key``, ``noise`` or ``perception``
        for sweeps."""
        return evaluate_agent(rollout.policy_agent(policy, params, "greedy"), episodes, key,
                              noise, perception)

    def evaluate_rollout(params, episodes, key, perception=None):
        """``evaluate`` plus the greedy rollout itself (paths, frames, policy internals)."""
        return rollout_agent(rollout.policy_agent(policy, params, "greedy"), episodes, key,
                             perception=perception)

    def evaluate_oracle(params, episodes, key):
        """``evaluate`` of the same parameters in the plain env: exact detections and Γ
        from the simulator (the oracle perception). With learned perception this is the
        gap its detector costs this very policy (#21's "gap to oracle perception"); the
        policy was trained on the detector's outputs, not on these."""
        return rollout_agent(rollout.policy_agent(policy, params, "greedy"), episodes, key,
                             plain=True)[0]

    return Evaluation(evaluate, evaluate_rollout, evaluate_baselines, evaluate_agent,
                      evaluate_oracle)
