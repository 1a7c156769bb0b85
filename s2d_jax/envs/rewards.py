"""The reward terms that need only the simulator's distances (paper §3.4, Eqs. r_prog, r_goal).

Pure, single-example, jittable and vmappable. They are defined once, here, so that the
env's own ``State.reward`` (unit weights) and the composite reward of ``s2d_jax.rl.rewards``
(traced weights, which re-exports these names as its pinned API) compute the same terms.
"""

from __future__ import annotations

import jax.numpy as jnp


def normalized_distance(d, d_start, eps_n):
    """d̄ = clip(d / D_ξ, 0, 1) with D_ξ = max(d(s_1, g), ε_n)."""
    d_xi = jnp.maximum(d_start, eps_n)
    return jnp.clip(d / d_xi, 0.0, 1.0)


def progress_reward(d_t, d_next, d_start, lam_p, eps_n):
    """r_prog = λ_p (d̄_t − d̄_{t+1})."""
    return lam_p * (normalized_distance(d_t, d_start, eps_n)
                    - normalized_distance(d_next, d_start, eps_n))


def goal_reward(is_stop, d_next, eps_g, lam_g):
    """r_goal = λ_g if a_t = STOP and d(s_{t+1}, g) ≤ ε_g, else 0."""
    hit = jnp.logical_and(is_stop, d_next <= eps_g)
    return jnp.where(hit, lam_g, 0.0)
