"""Trainer factory: behaviour cloning and GRPO as single compiled steps.

``make_train(config)`` builds the env, the policy and the frozen image–text
encoder's hooks, and returns a :class:`Trainer` of pure functions:

* ``bc_step(state, key) -> (state, metrics)``: sample training episodes,
  roll the expert out, teacher-force the policy, one optimiser update;
* ``grpo_step(state, key) -> (state, metrics)``: sample G episodes, roll out
  M trajectories each with π_old (the current parameters), composite rewards,
  returns and group advantages, then E epochs × minibatches of GRPO updates
  against the frozen BC reference — one ``jax.jit`` function, compiled once;
* ``evaluate(params, episodes, key, noise) -> per-episode metrics``: greedy
  rollouts scored with the benchmark protocol, vmappable over parameter sets,
  seeds and traced noise levels.

Both steps skip (and count) an update whose loss or gradient is not finite.
With a ``mesh`` the batch axis of every rollout is sharded over its ``data``
axis and parameters stay replicated (data parallelism by ``jax.sharding``).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from s2d_jax.configs import NoiseParams, TrainConfig
from s2d_jax.envs import metrics as env_metrics
from s2d_jax.envs import spec_from_config, splits
from s2d_jax.envs.nav_env import NavEnv
from s2d_jax.models.policy import make_policy
from s2d_jax.rl import bc, clip, grpo, rewards, rollout


@struct.dataclass
class TrainState:
    """Everything a stage needs to continue: params, optimiser, counters, RNG."""

    params: Any
    opt_state: Any
    ref_params: Any  # frozen π_ref (GRPO); None during BC
    clip_params: Any  # frozen ψ_I, ψ_T of the composite reward (GRPO); None during BC
    step: jnp.ndarray  # [] int32 updates attempted
    skipped: jnp.ndarray  # [] int32 updates skipped for non-finite loss/gradient
    rng: jnp.ndarray  # PRNG key carried across steps (checkpointed)


class Trainer(NamedTuple):
    env: NavEnv
    policy: Any
    init_params: Callable
    bc_init: Callable
    bc_step: Callable
    grpo_init: Callable
    grpo_step: Callable
    grpo_collect: Callable  # (state, key) -> Rollout, traceable (fused inside grpo_step)
    grpo_collect_loop: Callable  # (state, key) -> Rollout, one jitted call per time step
    grpo_update: Callable  # jitted (state, rollout, key) -> (state, metrics)
    evaluate: Callable
    evaluate_rollout: Callable
    evaluate_baselines: Callable
    evaluate_agent: Callable
    reset_batch: Callable  # (key, episodes [B], noise=None) -> batched env state (sharded)


def make_optimizer(lr: float, total_steps: int, max_grad_norm: float):
    """Adam with global-norm clipping and a warm-up + cosine schedule."""
    total = max(int(total_steps), 1)
    warmup = max(1, min(20, total // 10))
    schedule = optax.warmup_cosine_decay_schedule(0.1 * lr, lr, warmup, max(total, warmup + 1),
                                                  end_value=0.1 * lr)
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(schedule))


def _tree_finite(tree) -> jnp.ndarray:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def guarded_update(optimizer, state: TrainState, loss, grads) -> tuple[TrainState, jnp.ndarray]:
    """Apply the update only when loss and gradients are finite; count skips."""
    ok = jnp.isfinite(loss) & _tree_finite(grads)
    safe_grads = jax.tree.map(lambda g: jnp.where(ok, g, jnp.zeros_like(g)), grads)
    updates, opt_state = optimizer.update(safe_grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)
    state = state.replace(params=keep(params, state.params),
                          opt_state=keep(opt_state, state.opt_state),
                          skipped=state.skipped + (~ok).astype(jnp.int32))
    return state, ok


# One trainer per (configuration, mesh) per process. Its functions are pure, so sharing is
# safe, and a repeated or resumed run in the same process (a notebook, the tests) reuses the
# compiled steps: tracing a step anew in a process with another tracing history lowers to
# a module whose private function numbering differs, so even the persistent compilation
# cache would miss and compile it once more.
@functools.lru_cache(maxsize=8)
def make_train(config: TrainConfig, mesh: Mesh | None = None) -> Trainer:
    """Build the trainer's pure functions for ``config`` (see module docstring)."""
    env = NavEnv(config.env)
    env_cfg = config.env
    policy = make_policy(config.model, spec_from_config(env_cfg))
    horizon = env_cfg.max_steps
    g_cfg, b_cfg = config.grpo, config.bc
    bc_horizon = b_cfg.horizon or horizon
    grpo_horizon = g_cfg.horizon or horizon
    bc_opt = make_optimizer(b_cfg.lr, b_cfg.schedule_steps or b_cfg.steps, 1.0)
    grpo_opt = make_optimizer(g_cfg.lr, g_cfg.iterations * g_cfg.epochs * g_cfg.minibatches,
                              g_cfg.max_grad_norm)
    v_reset = jax.vmap(env.reset)
    # ψ_I on every new view, [B, H, W, 3] -> [B, E], in ClipConfig.compute_dtype
    encode_views = jax.vmap(functools.partial(clip.encode_image,
                                              compute_dtype=config.clip.compute_dtype),
                            in_axes=(None, 0))

    def shard(tree):
        if mesh is None:
            return tree
        spec = NamedSharding(mesh, PartitionSpec("data"))
        return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, spec), tree)

    def reset_batch(key, episodes, noise: NoiseParams | None = None):
        n = episodes.start_pose.shape[0]
        noise = NoiseParams() if noise is None else noise
        noise_b = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (n,)),
                               noise)
        return shard(v_reset(jax.random.split(key, n), shard(episodes), noise_b))

    def sample_train(key, n):
        """n training episodes [n] and their route validity [n] bool (invalid: masked out)."""
        return splits.sample_split_episodes(key, "train", n, env_cfg)

    # ------------------------------------------------------------------ init
    def init_params(key):
        key_ep, key_reset, key_pol = jax.random.split(key, 3)
        state = reset_batch(key_reset, sample_train(key_ep, 1)[0])
        obs = jax.tree.map(lambda x: x[0], state.obs)
        return policy.init(key_pol, obs)

    def _new_state(params, optimizer, key, ref_params=None, clip_params=None):
        state = TrainState(params=params, opt_state=optimizer.init(params),
                           ref_params=ref_params, clip_params=clip_params,
                           step=jnp.zeros((), jnp.int32), skipped=jnp.zeros((), jnp.int32),
                           rng=jnp.copy(key))
        if mesh is not None:
            # Replicated over the mesh, as the step returns it: otherwise the second call
            # sees other input shardings than the first and compiles the step again.
            state = jax.device_put(state, NamedSharding(mesh, PartitionSpec()))
        return state

    # ------------------------------------------------------------------ BC
    def bc_init(params, key):
        return _new_state(jax.tree.map(jnp.copy, params), bc_opt, key)

    def bc_step(state: TrainState, key):
        key_ep, key_reset, key_roll = jax.random.split(key, 3)
        episodes, valid = sample_train(key_ep, b_cfg.batch)
        state0 = reset_batch(key_reset, episodes)
        stored = b_cfg.replay == "stored"
        if b_cfg.dagger_beta > 0.0 or stored:
            agent = rollout.policy_agent(policy, state.params, "sample",
                                         expert_preset=env_cfg.preset, beta=b_cfg.dagger_beta,
                                         record_carry=stored)
        else:
            agent = rollout.expert_agent(env_cfg.preset)
        roll = rollout.unroll(env, agent, state0, key_roll, bc_horizon)
        tr = jax.lax.stop_gradient(roll.transitions)
        mask = tr.mask & valid[None, :]  # an episode without a valid route teaches nothing
        carries = tr.aux["carry"] if stored else None
        view = (tr.aux["phi"], tr.aux["phi_ok"]) if "phi" in tr.aux else None
        (loss, m), grads = jax.value_and_grad(
            lambda p: bc.bc_loss(policy, p, tr.obs, tr.label, mask, carries, view,
                                 b_cfg.inflection_weight),
            has_aux=True)(state.params)
        state, ok = guarded_update(bc_opt, state, loss, grads)
        state = state.replace(step=state.step + 1)
        m = dict(m, **{"train/grad_norm": optax.tree.norm(grads),
                       "train/skipped": state.skipped.astype(jnp.float32)})
        return state, m

    # ------------------------------------------------------------------ GRPO
    def grpo_init(bc_params, clip_params, key):
        # Fresh buffers: the step donates its state, and callers keep using ``bc_params``.
        copy = lambda t: jax.tree.map(jnp.copy, t)
        return _new_state(copy(bc_params), grpo_opt, key, ref_params=copy(bc_params),
                          clip_params=copy(clip_params))

    def reward_hook(clip_params, txt_emb, rparams):
        step_terms = jax.vmap(
            functools.partial(rewards.composite_reward, window=config.reward_window,
                              eps_g=env_cfg.success_radius, semantic=config.semantic_reward),
            in_axes=(0, 0, 0, 0, 0, 0, 0, 0, 0, None))

        def hook(rstate, state, act, next_state):
            emb_next = encode_views(clip_params, next_state.obs.rgb)
            t = state.info.step + 1  # paper's 1-based step of this action
            rstate_new, terms = step_terms(
                rstate, t, act.action == 0, state.info.dist, next_state.info.dist,
                state.info.d_start, next_state.obs.pose_est[:, :3], emb_next, txt_emb,
                rparams)
            live = state.done < 0.5
            rstate_new = jax.tree.map(
                lambda a, b: jnp.where(live.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
                rstate_new, rstate)
            return rstate_new, {k: jnp.where(live, v, 0.0) for k, v in terms.items()}

        return hook

    def grpo_prepare(params, clip_params, key, g):
        """Sample G episodes, repeat each M times, reset, initial reward state."""
        key_ep, key_reset = jax.random.split(key)
        episodes, valid = jax.tree.map(lambda x: rollout.repeat_episodes(x, g_cfg.group_size),
                                       sample_train(key_ep, g))
        state0 = reset_batch(key_reset, episodes)
        txt_emb = jax.vmap(clip.encode_text, in_axes=(None, 0, 0))(
            clip_params, episodes.tokens, episodes.token_mask)
        emb0 = encode_views(clip_params, state0.obs.rgb)
        rstate0 = jax.vmap(rewards.init_reward_state, in_axes=(None, None, 0, 0, 0))(
            config.reward_window, emb0.shape[-1], state0.obs.pose_est[:, :3], emb0, txt_emb)
        return state0, shard(rstate0), txt_emb, valid

    def grpo_parts(params, ref_params, clip_params, txt_emb):
        hook = reward_hook(clip_params, txt_emb, config.reward)
        agent = rollout.policy_agent(policy, params, "sample", ref_params=ref_params,
                                     record_carry=g_cfg.replay == "stored")
        return agent, hook

    def grpo_rollout(params, ref_params, clip_params, key, g):
        key_prep, key_roll = jax.random.split(key)
        state0, rstate0, txt_emb, valid = grpo_prepare(params, clip_params, key_prep, g)
        agent, hook = grpo_parts(params, ref_params, clip_params, txt_emb)
        roll = rollout.unroll(env, agent, state0, key_roll, grpo_horizon, hook, rstate0)
        return mask_invalid(roll, valid)

    def mask_invalid(roll, valid):
        """Steps of an episode without a valid route are masked out of returns and losses."""
        return roll._replace(transitions=roll.transitions._replace(
            mask=roll.transitions.mask & valid[None, :]))

    # The unfused path: the same rollout as one jitted call per time step from Python.
    @jax.jit
    def _loop_init(params, ref_params, clip_params, key):
        key_prep, key_roll = jax.random.split(key)
        state0, rstate0, txt_emb, valid = grpo_prepare(params, clip_params, key_prep,
                                                       g_cfg.episodes_per_iter)
        agent, _ = grpo_parts(params, ref_params, clip_params, txt_emb)
        keys = jax.random.split(key_roll, grpo_horizon)
        return (agent.init(state0), rstate0, state0), txt_emb, keys, valid

    @jax.jit
    def _loop_step(params, ref_params, clip_params, txt_emb, carry, key_t):
        agent, hook = grpo_parts(params, ref_params, clip_params, txt_emb)
        return rollout.make_body(env, agent, hook)(carry, key_t)

    def grpo_collect_loop(state: TrainState, key) -> rollout.Rollout:
        p, r, c = state.params, state.ref_params, state.clip_params
        carry, txt_emb, keys, valid = _loop_init(p, r, c, jax.random.fold_in(key, 0))
        state0, trs = carry[2], []
        for t in range(grpo_horizon):
            carry, tr = _loop_step(p, r, c, txt_emb, carry, keys[t])
            trs.append(tr)
        roll = rollout.finish(state0, carry, jax.tree.map(lambda *x: jnp.stack(x), *trs))
        return mask_invalid(roll, valid)

    def to_groups(x, g):
        """[T, G·M, ...] -> [G, M, T, ...]."""
        x = x.reshape((x.shape[0], g, -1) + x.shape[2:])
        return jnp.moveaxis(x, 0, 2)

    def grpo_collect(state: TrainState, key):
        """Roll out M trajectories for each of G sampled episodes with π_old = state.params."""
        return grpo_rollout(state.params, state.ref_params, state.clip_params,
                            jax.random.fold_in(key, 0), g_cfg.episodes_per_iter)

    def grpo_step(state: TrainState, key):
        return grpo_update(state, grpo_collect(state, key), key)

    def grpo_update(state: TrainState, roll: rollout.Rollout, key):
        """Returns, group advantages and E epochs × minibatches of GRPO updates."""
        g, m = g_cfg.episodes_per_iter, g_cfg.group_size
        key_perm = jax.random.fold_in(key, 1)
        tr = jax.lax.stop_gradient(roll.transitions)
        returns = grpo.discounted_returns(tr.extras["total"], tr.mask, g_cfg.gamma)
        adv = grpo.group_advantages(returns.reshape(g, m), g_cfg.eps_adv)
        logp_all = jax.nn.log_softmax(tr.logits, axis=-1)
        logp_old = jnp.take_along_axis(logp_all, tr.action[..., None], axis=-1)[..., 0]
        ref_logits = tr.aux["ref_logits"]  # π_ref along the same observations

        n_mb = g_cfg.minibatches
        mb_g = g // n_mb

        def select(x, idx):  # time-major [T, G·M, ...] -> minibatch of groups idx
            x = x.reshape((x.shape[0], g, m) + x.shape[2:])[:, idx]
            return x.reshape((x.shape[0], mb_g * m) + x.shape[3:])

        def mb_loss(params, idx):
            obs = jax.tree.map(lambda x: select(x, idx), tr.obs)
            # φ is parameter-free: every pass reuses the rollout's instead of re-sorting depth
            view = (select(tr.aux["phi"], idx), select(tr.aux["phi_ok"], idx))
            if g_cfg.replay == "stored":
                carries = jax.tree.map(lambda x: select(x, idx), tr.aux["carry"])
                logits = bc.stored_logits(policy, params, carries, obs, view)
            else:
                logits = bc.replay_logits(policy, params, obs, view)
            gm = lambda x: to_groups(select(x, idx), mb_g)
            return grpo.grpo_loss(to_groups(logits, mb_g), gm(tr.action), gm(logp_old),
                                  gm(ref_logits), adv[idx], gm(tr.mask), g_cfg.clip_eps,
                                  g_cfg.beta)

        @jax.named_scope("update")  # labels the update's kernels in profiles
        def update(state, idx):
            (loss, mets), grads = jax.value_and_grad(mb_loss, has_aux=True)(state.params, idx)
            state, ok = guarded_update(grpo_opt, state, loss, grads)
            mets = dict(mets, **{"train/loss": loss, "train/grad_norm": optax.tree.norm(grads)})
            return state.replace(step=state.step + 1), mets

        def epoch(state, key_e):
            perm = jax.random.permutation(key_e, g).reshape(n_mb, mb_g)
            return jax.lax.scan(update, state, perm)

        state, mets = jax.lax.scan(epoch, state, jax.random.split(key_perm, g_cfg.epochs))
        out = jax.tree.map(jnp.mean, mets)
        live = tr.mask.astype(jnp.float32)
        for name, v in tr.extras.items():
            out[f"reward/{name}"] = jnp.mean(jnp.sum(v * live, axis=0))
        # train/sr is the benchmark's SR (the protocol's final-position test, STOP or not),
        # computed by the same function evaluation uses; train/stop_in_goal is what r_goal
        # pays for: STOP executed within the success radius.
        per = score(roll, roll.final_state.info.episode, with_reference=False)
        stop_in_goal = roll.final_state.info.stopped & (
            roll.final_state.info.dist <= env_cfg.success_radius)
        out.update({"train/return": jnp.mean(returns), "train/return_std": jnp.std(returns),
                    "train/sr": 100.0 * jnp.mean(per["success"]),
                    "train/stop_in_goal": 100.0 * jnp.mean(stop_in_goal.astype(jnp.float32)),
                    "train/episode_len": jnp.mean(live.sum(0)),
                    "train/adv_abs": jnp.mean(jnp.abs(adv)),
                    "train/skipped": state.skipped.astype(jnp.float32)})
        return state, out

    # ------------------------------------------------------------------ evaluation
    def score(roll, episodes, with_reference=True):
        """Per-episode protocol metrics ``{name: [B]}`` of a rollout: the one success test
        that evaluation and ``train/sr`` share (nDTW/SDTW need the reference)."""
        ref = (episodes.reference, episodes.reference_len) if with_reference else ()
        fn = lambda p, n, gl, *r: env_metrics.episode_metrics(
            p, n, gl, *r, protocol=env_cfg.protocol, success_radius=env_cfg.success_radius)
        return jax.vmap(fn)(rollout.positions(roll), roll.num_steps, episodes.goal, *ref)

    def rollout_agent(agent, episodes, key, noise: NoiseParams | None = None):
        """(per-episode benchmark metrics ``{name: [B]}``, the rollout) of ``agent``."""
        key_reset, key_roll = jax.random.split(key)
        state0 = reset_batch(key_reset, episodes, noise)
        roll = rollout.unroll(env, agent, state0, key_roll, horizon)
        per = dict(score(roll, episodes), steps=roll.num_steps.astype(jnp.float32),
                   collisions=roll.final_state.info.collisions.astype(jnp.float32))
        return per, roll

    def evaluate_agent(agent, episodes, key, noise: NoiseParams | None = None):
        """Per-episode benchmark metrics ``{name: [B]}`` of ``agent`` on ``episodes``."""
        return rollout_agent(agent, episodes, key, noise)[0]

    def evaluate_baselines(episodes, key, noise: NoiseParams | None = None):
        """Per-episode metrics of every baseline in ``rollout.BASELINE_NAMES`` (one rollout)."""
        nb, n = len(rollout.BASELINE_NAMES), episodes.start_pose.shape[0]
        tiled = jax.tree.map(lambda x: jnp.concatenate([x] * nb), episodes)
        kinds = jnp.repeat(jnp.arange(nb, dtype=jnp.int32), n)
        per = evaluate_agent(rollout.baseline_agent(kinds, env_cfg.preset), tiled, key, noise)
        return {name: jax.tree.map(lambda x, i=i: x[i * n:(i + 1) * n], per)
                for i, name in enumerate(rollout.BASELINE_NAMES)}

    def evaluate(params, episodes, key, noise: NoiseParams | None = None):
        """Greedy S2D policy; vmap over ``params``, ``key`` or ``noise`` for sweeps."""
        return evaluate_agent(rollout.policy_agent(policy, params, "greedy"), episodes, key,
                              noise)

    def evaluate_rollout(params, episodes, key):
        """``evaluate`` plus the greedy rollout itself (paths, frames, policy internals)."""
        return rollout_agent(rollout.policy_agent(policy, params, "greedy"), episodes, key)

    return Trainer(env=env, policy=policy, init_params=jax.jit(init_params), bc_init=bc_init,
                   bc_step=jax.jit(bc_step, donate_argnums=0), grpo_init=grpo_init,
                   grpo_step=jax.jit(grpo_step, donate_argnums=0), grpo_collect=grpo_collect,
                   grpo_collect_loop=grpo_collect_loop,
                   grpo_update=jax.jit(grpo_update),
                   evaluate=jax.jit(evaluate), evaluate_rollout=jax.jit(evaluate_rollout),
                   evaluate_baselines=jax.jit(evaluate_baselines),
                   evaluate_agent=evaluate_agent, reset_batch=reset_batch)
