"""Stage 1: behaviour cloning on expert trajectories (paper Eq. L_BC).

The environment follows the expert (optionally DAgger-mixed with the policy's
own actions); the policy is teacher-forced through its carry on the recorded
observations, and the loss is the expert actions' negative log-likelihood
over live steps. We average over live steps instead of summing, a constant
rescaling of L_BC = −Σ_t log π(a*_t | c_t) that keeps the learning rate
independent of episode length.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from s2d_jax.envs.types import Observation


def replay_logits(policy, params, obs: Observation) -> jnp.ndarray:
    """Re-run the policy over recorded observations ``[T, B, ...]`` -> logits ``[T, B, A]``.

    The carry is rebuilt from the first frame, so the logits are exactly those
    the policy with ``params`` would have produced along the recorded path.
    """
    first = jax.tree.map(lambda x: x[0], obs)
    carry0 = jax.vmap(policy.initial_carry, in_axes=(None, 0))(params, first)
    step = jax.vmap(policy.step, in_axes=(None, 0, 0))

    def body(carry, obs_t):
        carry, logits, _ = step(params, carry, obs_t)
        return carry, logits.astype(jnp.float32)

    _, logits = jax.lax.scan(body, carry0, obs)
    return logits


def bc_loss(policy, params, obs: Observation, labels: jnp.ndarray, mask: jnp.ndarray):
    """Masked mean expert NLL. labels, mask ``[T, B]``. Returns ``(loss, metrics)``."""
    logits = replay_logits(policy, params, obs)
    nll = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
    w = mask.astype(jnp.float32)
    n = jnp.maximum(w.sum(), 1.0)
    loss = (nll * w).sum() / n
    acc = ((jnp.argmax(logits, -1) == labels) * w).sum() / n
    return loss, {"bc/loss": loss, "bc/accuracy": acc, "bc/steps": w.sum()}
