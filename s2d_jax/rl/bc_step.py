"""Stage 1 as one pure step: expert rollout, teacher-forced loss, one guarded update.

``make_bc_step(config, env_for, policy) -> (bc_step(state, key) -> (state, metrics),
make_stream(state, key) -> state)``. Static: every shape, count and switch of
``config.bc`` and ``config.env`` (batch, horizon or chunk, replay, ``dagger_beta``,
``image_sigma``: each training episode runs under image noise σ ~ U[0, image_sigma]) and the
learning-rate schedule; traced: the state and the key, so ``jax.vmap`` over keys runs
several seeds as one program.

Two ways to feed the expert's episodes (``BCConfig.chunk``):

* per step (chunk 0): ``batch`` fresh episodes, rolled out for the horizon T; the steps
  after an expert's STOP are masked padding, and an episode longer than T is cut;
* streamed (chunk C > 0): ``batch`` episodes stay in the state (:class:`BCStream`) and
  every step rolls them on for C actions, as PureJaxRL keeps its env state across
  updates. The policy's carry goes on with them, so the loss sees each step with the
  history it had; a slot whose episode ended gets a fresh episode (and fresh carries) for
  the next step. Every episode is trained to its STOP, the only padding is the rest of
  the chunk an episode ends in, and the updates come T / C times as often for the same
  env steps. Two losses:

  - ``replay="stored"``: the policy runs beside the expert and its carry before every step
    is recorded; the loss evaluates all C·B steps at once (``bc.stored_logits``), the
    gradient through the current step only. The carries entering a chunk were recorded
    under the parameters of one update earlier (the rest of the chunk under the current
    ones), one update staler at the chunk's first step.
  - ``replay="recurrent"``: truncated backpropagation through time. The expert flies
    alone; the loss replays the policy from the carry the chunk started with (held fixed,
    its instruction encoding recomputed) through the C steps, the gradient through every
    carry inside the chunk, and the replay's last carry goes on to the next chunk. The
    history buffer and DTA's relevance weights learn from the steps that read them,
    which the stored carries never let them. Measured (docs/RESULTS.md, "BC's replay at
    the quick size"): on one H100 the recurrent replay of fresh 40-step episodes gave
    8.3 points more SR than the stored one at the same batch; truncated at 20-action
    chunks it gave none on a 2-core CPU. The quick preset therefore replays fresh batches
    (8 episodes over 40 steps, the cost of a 16-episode streamed stored step there);
    the aerialvln preset streams through stored carries, its routes being 141 actions.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from s2d_jax.configs import BCConfig, NoiseParams, TrainConfig
from s2d_jax.models.policy import initial_carry_batched
from s2d_jax.rl import batch_env, bc, rollout
from s2d_jax.rl.train_state import TrainState, guarded_update, make_optimizer


@struct.dataclass
class BCStream:
    """The streamed BC batch between steps (B = ``bc.batch``)."""

    env_state: Any  # batched env state [B] the next chunk starts from
    policy_carry: Any  # PolicyCarry [B] of π_θ before that chunk's first step
    expert_carry: Any  # ExpertCarry [B]
    valid: jnp.ndarray  # [B] bool: the slot's episode has a valid route (else masked)


def bc_optimizer(b_cfg: BCConfig):
    """The BC optimiser: the shared schedule over ``schedule_steps`` (0: ``steps``)
    updates, gradients clipped at global norm 1."""
    return make_optimizer(b_cfg.lr, b_cfg.schedule_steps or b_cfg.steps, 1.0)


def make_bc_step(config: TrainConfig, env_for: Callable, policy) -> tuple[Callable, Callable]:
    """``(bc_step, make_stream)`` for ``config`` (module docstring); ``env_for(
    state.perception) -> (env, reset_batch)`` from :func:`s2d_jax.rl.perception.make_env_for`
    (the env the policy acts in, learned perception or not). ``make_stream(state, key)``
    gives a streamed run's state its first episodes (the identity with chunk 0)."""
    env_cfg, b_cfg = config.env, config.bc
    streamed = b_cfg.chunk > 0
    horizon = b_cfg.chunk if streamed else (b_cfg.horizon or env_cfg.max_steps)
    optimizer = bc_optimizer(b_cfg)
    stored = b_cfg.replay == "stored"

    # The policy runs beside the expert in the rollout for DAgger mixing (its own actions)
    # and for the stored replay (its carry before every step); otherwise the expert flies
    # alone and the loss's replay is the policy's only pass.
    runs_policy = b_cfg.dagger_beta > 0.0 or stored

    def agent_for(params):
        if runs_policy:
            return rollout.policy_agent(policy, params, "sample",
                                        expert_preset=env_cfg.preset, beta=b_cfg.dagger_beta,
                                        record_carry=stored)
        return rollout.expert_agent(env_cfg.preset)

    def fresh(params, env_pair, key_ep, key_reset):
        """``batch`` new training episodes: (env state, (policy carry, expert carry), valid)."""
        episodes, valid = batch_env.sample_train(key_ep, b_cfg.batch, env_cfg)
        noise = None
        if b_cfg.image_sigma > 0:  # each episode's σ ~ U[0, image_sigma], as CLIP's views
            sigma = jax.random.uniform(jax.random.fold_in(key_reset, 1), (b_cfg.batch,))
            noise = NoiseParams(image_sigma=sigma * b_cfg.image_sigma)
        state0 = env_pair[1](key_reset, episodes, noise)
        agent = agent_for(params)
        if runs_policy:
            return state0, agent.init(state0), valid
        # The expert flies alone: a streamed replay keeps the policy's carry beside the
        # expert's (fresh batches replay from the first frame and need none).
        policy_carry = initial_carry_batched(policy, params, state0.obs) if streamed else None
        return state0, (policy_carry, agent.init(state0)), valid

    def make_stream(state: TrainState, key) -> TrainState:
        if not streamed:
            return state
        env0, (pc, ec), valid = fresh(state.params, env_for(state.perception),
                                      *jax.random.split(key))
        return state.replace(stream=BCStream(env0, pc, ec, valid))

    def bc_step(state: TrainState, key) -> tuple[TrainState, dict]:
        """Roll the expert out for T steps (``bc.horizon`` fresh episodes, or ``bc.chunk``
        steps of the streamed ones), teacher-force the policy on the recorded observations
        [T, B] (paper Eq. L_BC), one optimiser update. Metrics: ``bc/loss``,
        ``bc/accuracy``, ``bc/steps`` (live steps trained on), ``bc/episodes`` (episodes
        that ended in the rollout), ``train/grad_norm``, ``train/skipped``, all []."""
        key_ep, key_reset, key_roll = jax.random.split(key, 3)
        env_pair = env_for(state.perception)
        env = env_pair[0]
        agent = agent_for(state.params)
        if streamed:
            s = state.stream
            roll, carry_end = rollout.unroll(
                env, agent, s.env_state, key_roll, horizon, return_carry=True,
                agent_carry0=(s.policy_carry, s.expert_carry) if runs_policy else s.expert_carry)
            valid = s.valid
        else:
            state0, _, valid = fresh(state.params, env_pair, key_ep, key_reset)
            roll = rollout.unroll(env, agent, state0, key_roll, horizon)
        tr = jax.lax.stop_gradient(roll.transitions)
        mask = tr.mask & valid[None, :]  # an episode without a valid route teaches nothing
        view = (tr.aux["phi"], tr.aux["phi_ok"]) if "phi" in tr.aux else None
        w_infl = config.bc.inflection_weight

        def loss_fn(p):  # -> (loss, (metrics, the policy's carry after the chunk or None))
            if streamed and not stored:
                # Truncated BPTT: replayed from the carry the chunk started with (held
                # fixed), the gradient through every carry inside the chunk.
                first = jax.tree.map(lambda x: x[0], tr.obs)
                carry0 = bc.with_instruction(policy, p, s.policy_carry, first)
                logits, end = bc.replay_from(policy, p, carry0, tr.obs, view)
                loss, m = bc.nll_loss(logits, tr.label, mask, w_infl)
                return loss, (m, end)
            carries = tr.aux["carry"] if stored else None
            loss, m = bc.bc_loss(policy, p, tr.obs, tr.label, mask, carries, view, w_infl)
            return loss, (m, None)

        (loss, (m, replay_end)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params)
        ended = roll.final_state.done > 0.5  # [B]
        state, _ = guarded_update(optimizer, state, loss, grads)
        if streamed:
            # Ended slots restart with fresh episodes; their carries start from the updated
            # parameters (the instruction encoding is recomputed in the loss anyway). The
            # others go on with the carry the rollout (or, without the policy in the
            # rollout, the loss's replay) ended the chunk with.
            env0, carry0, valid0 = fresh(state.params, env_pair, key_ep, key_reset)
            pick = lambda new, old: batch_env.select_slots(ended, new, old)
            policy_end = carry_end[0] if runs_policy else replay_end
            expert_end = carry_end[1] if runs_policy else carry_end
            state = state.replace(stream=BCStream(
                env_state=pick(env0, roll.final_state),
                policy_carry=pick(carry0[0], jax.lax.stop_gradient(policy_end)),
                expert_carry=pick(carry0[1], expert_end), valid=pick(valid0, valid)))
        state = state.replace(step=state.step + 1)
        m = dict(m, **{"bc/episodes": jnp.sum(ended & valid).astype(jnp.float32),
                       "train/grad_norm": optax.tree.norm(grads),
                       "train/skipped": state.skipped.astype(jnp.float32)})
        return state, m

    return bc_step, make_stream
