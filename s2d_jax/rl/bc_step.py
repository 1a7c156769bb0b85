"""Stage 1 as one pure step: expert rollout, teacher-forced loss, one guarded update.

``make_bc_step(config, env, policy, reset_batch) -> bc_step(state, key) -> (state,
metrics)``. Static: every shape, count and switch of ``config.bc`` and ``config.env``
(batch, horizon, replay, ``dagger_beta``) and the learning-rate schedule; traced: the
state and the key, so ``jax.vmap`` over keys runs several seeds as one program.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax

from s2d_jax.configs import BCConfig, TrainConfig
from s2d_jax.rl import batch_env, bc, rollout
from s2d_jax.rl.train_state import TrainState, guarded_update, make_optimizer


def bc_optimizer(b_cfg: BCConfig):
    """The BC optimiser: the shared schedule over ``schedule_steps`` (0: ``steps``)
    updates, gradients clipped at global norm 1."""
    return make_optimizer(b_cfg.lr, b_cfg.schedule_steps or b_cfg.steps, 1.0)


def make_bc_step(config: TrainConfig, env_for: Callable, policy) -> Callable:
    """The BC step for ``config`` (module docstring); ``env_for(state.perception) -> (env,
    reset_batch)`` from :func:`s2d_jax.rl.perception.make_env_for` (the env the policy
    acts in, learned perception or not)."""
    env_cfg, b_cfg = config.env, config.bc
    horizon = b_cfg.horizon or env_cfg.max_steps
    optimizer = bc_optimizer(b_cfg)
    stored = b_cfg.replay == "stored"

    def bc_step(state: TrainState, key) -> tuple[TrainState, dict]:
        """Sample ``bc.batch`` training episodes, roll the expert out for the BC horizon T,
        teacher-force the policy on the recorded observations [T, B] (paper Eq. L_BC), one
        optimiser update. Metrics: ``bc/loss``, ``bc/accuracy``, ``bc/steps``,
        ``train/grad_norm``, ``train/skipped``, all []."""
        key_ep, key_reset, key_roll = jax.random.split(key, 3)
        env, reset_batch = env_for(state.perception)
        episodes, valid = batch_env.sample_train(key_ep, b_cfg.batch, env_cfg)
        state0 = reset_batch(key_reset, episodes)
        if b_cfg.dagger_beta > 0.0 or stored:
            # The policy runs beside the expert: its own actions for DAgger mixing, its
            # carry before every step for the stored replay.
            agent = rollout.policy_agent(policy, state.params, "sample",
                                         expert_preset=env_cfg.preset, beta=b_cfg.dagger_beta,
                                         record_carry=stored)
        else:
            agent = rollout.expert_agent(env_cfg.preset)
        roll = rollout.unroll(env, agent, state0, key_roll, horizon)
        tr = jax.lax.stop_gradient(roll.transitions)
        mask = tr.mask & valid[None, :]  # an episode without a valid route teaches nothing
        carries = tr.aux["carry"] if stored else None
        view = (tr.aux["phi"], tr.aux["phi_ok"]) if "phi" in tr.aux else None
        (loss, m), grads = jax.value_and_grad(
            lambda p: bc.bc_loss(policy, p, tr.obs, tr.label, mask, carries, view,
                                 config.bc.inflection_weight),
            has_aux=True)(state.params)
        state, _ = guarded_update(optimizer, state, loss, grads)
        state = state.replace(step=state.step + 1)
        m = dict(m, **{"train/grad_norm": optax.tree.norm(grads),
                       "train/skipped": state.skipped.astype(jnp.float32)})
        return state, m

    return bc_step
