"""GRPO: group-normalised advantages, clipped surrogate with exact KL (paper §3.4).

Shapes: G episodes (groups), M trajectories per group, T time steps, A actions.
No critic: the baseline is the group mean of the episode returns.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def discounted_returns(rewards, mask, gamma):
    """R(ξ) = Σ_t γ^{t−1} r_t over the valid steps.

    rewards, mask [T, ...] (time-major; step t = 1 is index 0); gamma scalar
    (may be traced). Returns [...].
    """
    chex.assert_equal_shape([rewards, mask])
    steps = jnp.arange(rewards.shape[0], dtype=jnp.float32)
    disc = jnp.power(jnp.asarray(gamma, jnp.float32), steps)
    disc = disc.reshape((-1,) + (1,) * (rewards.ndim - 1))
    return jnp.sum(disc * rewards * mask.astype(rewards.dtype), axis=0)


def group_advantages(returns, eps):
    """A_i = (R_i − μ_R) / (σ_R + ε_A) with the population σ over the last axis.

    returns [..., M] -> [..., M]. Identical returns give zeros.
    """
    mu = jnp.mean(returns, axis=-1, keepdims=True)
    sigma = jnp.sqrt(jnp.mean(jnp.square(returns - mu), axis=-1, keepdims=True))
    return (returns - mu) / (sigma + eps)


def categorical_kl(logits_p, logits_q):
    """Exact KL(p ‖ q) = Σ_a p_a (log p_a − log q_a) over the last axis -> [...].

    Clamped at 0 so rounding never makes it negative.
    """
    chex.assert_equal_shape([logits_p, logits_q])
    logp = jax.nn.log_softmax(logits_p, axis=-1)
    logq = jax.nn.log_softmax(logits_q, axis=-1)
    kl = jnp.sum(jnp.exp(logp) * (logp - logq), axis=-1)
    return jnp.maximum(kl, 0.0)


def _traj_mean(x, mask):
    """1/T_i Σ_t mask·x per trajectory, T_i = max(Σ_t mask, 1): [G, M, T] -> [G, M]."""
    m = mask.astype(x.dtype)
    t_i = jnp.maximum(jnp.sum(m, axis=-1), 1.0)
    return jnp.sum(m * x, axis=-1) / t_i


def _surrogate(logp, logp_old, advantages, clip_eps):
    """ρ and ℓ = min(ρA, clip(ρ, 1−ε_c, 1+ε_c)A), all [G, M, T]."""
    ratio = jnp.exp(logp - logp_old)
    adv = advantages[..., None]
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    return ratio, jnp.minimum(ratio * adv, clipped * adv)


def grpo_objective(logp, logp_old, advantages, kl, mask, clip_eps, beta):
    """J = mean_G [1/M Σ_i 1/T_i Σ_t mask (ℓ_{i,t} − β KL_{i,t})] (to maximise).

    logp, logp_old, kl, mask [G, M, T]; advantages [G, M]; clip_eps, beta scalars.
    """
    chex.assert_rank([logp, logp_old, kl, mask], 3)
    chex.assert_equal_shape([logp, logp_old, kl, mask])
    chex.assert_shape(advantages, logp.shape[:2])
    _, ell = _surrogate(logp, logp_old, advantages, clip_eps)
    per_traj = _traj_mean(ell - beta * kl, mask)
    return jnp.mean(per_traj)


def grpo_loss(logits, actions, logp_old, ref_logits, advantages, mask, clip_eps, beta):
    """Loss −J_GRPO and metrics for one minibatch of groups.

    logits, ref_logits [G, M, T, A] (current and frozen BC reference policy);
    actions [G, M, T] int; logp_old [G, M, T] log π_old(a_t) from the rollout;
    advantages [G, M]; mask [G, M, T] valid steps. ``ref_logits`` and
    ``logp_old`` are treated as constants.
    """
    chex.assert_rank(logits, 4)
    chex.assert_equal_shape([logits, ref_logits])
    chex.assert_shape([actions, logp_old, mask], logits.shape[:3])
    ref_logits = jax.lax.stop_gradient(ref_logits)
    logp_old = jax.lax.stop_gradient(logp_old)
    advantages = jax.lax.stop_gradient(advantages)
    log_pi = jax.nn.log_softmax(logits, axis=-1)
    logp = jnp.take_along_axis(log_pi, actions[..., None].astype(jnp.int32), axis=-1)[..., 0]
    kl = categorical_kl(logits, ref_logits)
    objective = grpo_objective(logp, logp_old, advantages, kl, mask, clip_eps, beta)

    m = mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(m), 1.0)
    ratio = jnp.exp(logp - logp_old)
    entropy = -jnp.sum(jnp.exp(log_pi) * log_pi, axis=-1)
    clipped = (jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32)
    metrics = {
        "grpo/objective": objective,
        "grpo/kl": jnp.sum(m * kl) / n,
        "grpo/clip_frac": jnp.sum(m * clipped) / n,
        "grpo/ratio_mean": jnp.sum(m * ratio) / n,
        "grpo/entropy": jnp.sum(m * entropy) / n,
    }
    metrics = jax.tree.map(jax.lax.stop_gradient, metrics)
    return -objective, metrics
