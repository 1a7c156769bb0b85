"""Trainer assembly: behaviour cloning, GRPO and evaluation as compiled pure functions.

``make_train(config, mesh=None)`` builds the env and the policy and assembles the
builders' pure functions into a :class:`Trainer`:

* ``bc_step(state, key) -> (state, metrics)`` (:mod:`s2d_jax.rl.bc_step`; with
  ``bc.chunk`` > 0 the state carries the streamed episodes, which ``bc_init`` starts);
* ``grpo_step(state, key, knobs) -> (state, metrics)`` (:mod:`s2d_jax.rl.grpo_step`): one
  ``jax.jit`` program from the group rollout to the last minibatch update; ``knobs``
  (:class:`~s2d_jax.rl.grpo_step.GRPOKnobs`: reward weights, ε_c, β, τ) are traced, and
  ``trainer.grpo_knobs`` holds the configured ones;
* ``evaluate(params, episodes, key, noise, perception) -> per-episode metrics`` and its
  relatives
  (:mod:`s2d_jax.rl.evaluation`), vmappable over parameter sets, seeds and noise levels.

Both steps skip (and count) an update whose loss or gradient is not finite, and donate
their input state. With a ``mesh`` the batch axis of every rollout is sharded over its
``data`` axis and parameters stay replicated (data parallelism by ``jax.sharding``).

Nothing is cached across calls: each ``make_train`` compiles its own steps on first use,
so keep the trainer to reuse them (a resumed run: ``experiment.run(..., trainer=)``).
:func:`static_config` says which configuration fields its programs are built from.
``trainer.traces`` counts how often each jitted function was traced.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from s2d_jax.configs import ClipConfig, EvalConfig, GRPOConfig, RewardParams, TrainConfig
from s2d_jax.envs import spec_from_config
from s2d_jax.envs.nav_env import NavEnv
from s2d_jax.models.policy import make_policy
from s2d_jax.rl import batch_env
from s2d_jax.rl.bc_step import bc_optimizer, make_bc_step
from s2d_jax.rl.evaluation import make_evaluation
from s2d_jax.rl.grpo_step import GRPOKnobs, grpo_knobs, make_grpo_step
from s2d_jax.rl.perception import make_env_for
from s2d_jax.rl.tracing import TraceCounter
from s2d_jax.rl.train_state import new_train_state


class Trainer(NamedTuple):
    config: TrainConfig  # the configuration the functions were built for
    env: NavEnv
    policy: Any
    init_params: Callable  # jitted (key) -> params
    bc_init: Callable  # (params, key, perception=None) -> TrainState
    bc_step: Callable  # jitted (state, key) -> (state, metrics), donates state
    grpo_init: Callable  # (bc_params, clip_params, key, perception=None) -> TrainState
    grpo_step: Callable  # jitted (state, key, knobs) -> (state, metrics), donates state
    grpo_collect: Callable  # (state, key, knobs) -> Rollout, traceable (fused in grpo_step)
    grpo_collect_loop: Callable  # (state, key, knobs) -> Rollout, a jitted call per time step
    grpo_update: Callable  # jitted (state, rollout, key, knobs) -> (state, metrics)
    grpo_knobs: GRPOKnobs  # the configured knobs (float32 leaves)
    evaluate: Callable  # jitted (params, episodes, key, noise=None, perception=None) -> {..}
    evaluate_rollout: Callable  # jitted (params, episodes, key, perception=None) -> (.., Rollout)
    evaluate_baselines: Callable  # jitted (episodes, key, noise=None) -> {baseline: {..}}
    evaluate_agent: Callable  # (agent, episodes, key, noise=None) -> {name: [B]}
    evaluate_oracle: Callable  # jitted (params, episodes, key) -> {..}: exact perception
    reset_batch: Callable  # (key, episodes [B], noise=None) -> plain batched env state (sharded)
    env_for: Callable  # (perception) -> (env, reset_batch) the policy acts in (rl/perception.py)
    traces: TraceCounter  # traces of each jitted function above, by field name


def static_config(config: TrainConfig) -> TrainConfig:
    """``config`` with every field no trainer program reads set to its default.

    What is left is what the compiled steps close over: the env, the model, the BC and
    GRPO sections (shapes, counts, switches, learning rates and their schedules, γ, ε_A),
    the reward window and the semantic-reward form, and the frozen encoder's compute
    dtype, the perception mode and the detector's sizes and thresholds (learned perception
    runs inside the steps). Reset: the seed, the logging, evaluation and checkpoint
    cadences, the evaluation section, the encoder's and the detector's training (or the
    pretrained files they come from), and what the GRPO step takes as traced
    ``GRPOKnobs`` (the reward weights, ``grpo.clip_eps``, ``grpo.beta``,
    ``grpo.temperature``). Two configs with equal static parts can share one trainer.
    """
    g0 = GRPOConfig()
    d = TrainConfig()
    return dataclasses.replace(
        config, seed=d.seed, eval=EvalConfig(), reward=RewardParams(),
        log_every=d.log_every, eval_every=d.eval_every, checkpoint_every=d.checkpoint_every,
        clip=ClipConfig(compute_dtype=config.clip.compute_dtype),
        detect=dataclasses.replace(config.detect, steps=d.detect.steps, batch=d.detect.batch,
                                   lr=d.detect.lr, episodes=d.detect.episodes,
                                   pretrained=d.detect.pretrained),
        grpo=dataclasses.replace(config.grpo, clip_eps=g0.clip_eps, beta=g0.beta,
                                 temperature=g0.temperature, eval_every=g0.eval_every))


def make_train(config: TrainConfig, mesh: Mesh | None = None) -> Trainer:
    """Build the trainer's pure functions for ``config`` (see module docstring)."""
    env = NavEnv(config.env)
    policy = make_policy(config.model, spec_from_config(config.env))  # the trainer's one policy
    shard = batch_env.make_shard(mesh)
    env_for = make_env_for(config, env, shard)  # learned or oracle perception
    reset_batch = env_for.plain[1]
    evaluation = make_evaluation(env_for, policy, config.env)
    bc_opt = bc_optimizer(config.bc)
    grpo = make_grpo_step(config, env_for, policy, shard, mesh)
    traces = TraceCounter()

    def jit(name, fn, **kwargs):
        return jax.jit(traces.counted(name, fn), **kwargs)

    def init_params(key):
        key_ep, key_reset, key_pol = jax.random.split(key, 3)
        state = reset_batch(key_reset, batch_env.sample_train(key_ep, 1, config.env)[0])
        obs = jax.tree.map(lambda x: x[0], state.obs)
        return policy.init(key_pol, obs)

    bc_step, make_stream = make_bc_step(config, env_for, policy)
    # Streamed BC's first episodes (bc.chunk > 0): a key of its own, apart from the steps'
    # fold_in(key, i); one small program (env reset and the policy's initial carry).
    make_stream = jit("bc_stream", make_stream)

    def bc_init(params, key, perception=None):
        # Fresh buffers: the step donates its state, and callers keep using ``params``.
        copy = lambda t: jax.tree.map(jnp.copy, t)
        state = new_train_state(copy(params), bc_opt, key, perception=copy(perception),
                                mesh=mesh)
        if config.bc.chunk > 0:  # at chunk 0 make_stream is the identity: no compile
            state = make_stream(state, jax.random.split(key)[1])
        return state

    return Trainer(
        config=config, env=env, policy=policy, init_params=jit("init_params", init_params),
        bc_init=bc_init,
        bc_step=jit("bc_step", bc_step, donate_argnums=0),
        grpo_init=grpo.init, grpo_step=jit("grpo_step", grpo.step, donate_argnums=0),
        grpo_collect=grpo.collect, grpo_collect_loop=grpo.collect_loop,
        grpo_update=jit("grpo_update", grpo.update), grpo_knobs=grpo_knobs(config),
        evaluate=jit("evaluate", evaluation.evaluate),
        evaluate_rollout=jit("evaluate_rollout", evaluation.evaluate_rollout),
        evaluate_baselines=jit("evaluate_baselines", evaluation.evaluate_baselines),
        evaluate_agent=evaluation.evaluate_agent,
        evaluate_oracle=jit("evaluate_oracle", evaluation.evaluate_oracle),
        reset_batch=reset_batch, env_for=env_for,
        traces=traces)
