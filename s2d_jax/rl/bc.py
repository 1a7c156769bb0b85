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

from s2d_jax.interface import Observation
from s2d_jax.models.policy import initial_carry_batched


def with_instruction(policy, params, carry, first_obs: Observation):
    """``carry`` [B, ...] with its instruction encoding (``instr_tok``, ``instr_mask``,
    ``instr_emb``) recomputed under ``params`` from ``first_obs`` [B, ...]: the carry's only
    fields that depend on the parameters at an episode's start, so the text encoder is
    trained by every replay that starts from a recorded carry."""
    fresh = initial_carry_batched(policy, params, first_obs)
    return carry.replace(instr_tok=fresh.instr_tok, instr_mask=fresh.instr_mask,
                         instr_emb=fresh.instr_emb)


def replay_from(policy, params, carry0, obs: Observation, view=None):
    """Re-run the policy from ``carry0`` [B, ...] over recorded observations ``[T, B, ...]``
    -> ``(logits [T, B, A], carry after the last step [B, ...])``, the gradient through
    every step's carry. ``view``: the rollout's ``(aux["phi"], aux["phi_ok"])``
    ``[T, B, ...]``, so the parameter-free spatial encoding is not recomputed (see
    ``stored_logits``).

    What a step computes before it reads the carry (``policy.perceive``: ψ_I's CNN, the
    boxes' depth geometry, the grounding under the episode's ē, which no step changes) runs
    for all T·B frames at once before the scan, as one batched call and, under the
    gradient, one batched transpose; the scan keeps only the sequential part (graph, DTA,
    LOC, decoder). The logits are the step-by-step ones (tests/test_policy.py); in a
    profile of the quick preset's BC loss on 2 CPU cores the T sequential depth sorts and
    convolutions were 23 % of its time (docs/PERFORMANCE.md)."""
    over_b = jax.vmap(policy.perceive, in_axes=(None, 0, 0, 0))
    perceived = jax.vmap(over_b, in_axes=(None, 0, None, 0))(params, obs, carry0.instr_emb,
                                                              view)
    step = jax.vmap(lambda p, c, o, q: policy.step(p, c, o, perceived=q),
                    in_axes=(None, 0, 0, 0))

    def body(carry, xs):
        obs_t, perceived_t = xs
        carry, logits, _ = step(params, carry, obs_t, perceived_t)
        return carry, logits.astype(jnp.float32)

    carry_end, logits = jax.lax.scan(body, carry0, (obs, perceived))
    return logits, carry_end


def replay_logits(policy, params, obs: Observation, view=None) -> jnp.ndarray:
    """Re-run the policy over recorded observations ``[T, B, ...]`` -> logits ``[T, B, A]``.

    The carry is rebuilt from the first frame, so the logits are exactly those
    the policy with ``params`` would have produced along the recorded path.
    """
    first = jax.tree.map(lambda x: x[0], obs)
    carry0 = initial_carry_batched(policy, params, first)
    return replay_from(policy, params, carry0, obs, view)[0]


def stored_logits(policy, params, carries, obs: Observation, view=None) -> jnp.ndarray:
    """Evaluate the policy on every recorded step at once -> logits ``[T, B, A]``.

    ``carries`` ``[T, B, ...]`` are the policy carries recorded *before* each step
    (``policy_agent(record_carry=True)``); the instruction encoding is recomputed with
    ``params`` from the first frame, so the text encoder is trained as in the recurrent
    replay. History buffer, graph and LOC ring stay those of the recorded run: with the
    rollout's parameters the logits equal ``replay_logits`` exactly; after an update they
    are a first-order approximation (the gradient reaches the current step only, as with
    stored recurrent states in R2D2-style training). All T·B steps run as one ``vmap``,
    so the update has no sequential depth. ``view`` ``(phi [T, B, K+M, 5], phi_ok)``, the
    rollout's ``aux["phi"], aux["phi_ok"]``, spares every replay the per-view depth sort
    (parameter-free, so the logits are the same; on 2 CPU cores a stored-replay GRPO
    iteration at 64×64, H 16, d_h 128 took 1.93 s with it against 2.35 s without).
    """
    t, b = obs.rgb.shape[:2]
    fresh = with_instruction(policy, params, jax.tree.map(lambda x: x[0], carries),
                             jax.tree.map(lambda x: x[0], obs))
    over_t = lambda x: jnp.broadcast_to(x[None], (t,) + x.shape)
    carries = carries.replace(instr_tok=over_t(fresh.instr_tok),
                              instr_mask=over_t(fresh.instr_mask),
                              instr_emb=over_t(fresh.instr_emb))
    flat = lambda x: x.reshape((t * b,) + x.shape[2:])
    view = None if view is None else jax.tree.map(flat, view)
    _, logits, _ = jax.vmap(policy.step, in_axes=(None, 0, 0, 0))(
        params, jax.tree.map(flat, carries), jax.tree.map(flat, obs), view)
    return logits.astype(jnp.float32).reshape((t, b) + logits.shape[1:])


def inflection_weights(labels: jnp.ndarray, weight) -> jnp.ndarray:
    """Per-step loss weights ``[T, B]`` of inflection weighting (Krantz et al. 2020).

    labels ``[T, B]`` expert actions. Step t weighs ``weight`` where a*_t ≠ a*_{t−1}
    (t = 0 counts as a change), else 1. On our routes most expert actions repeat the one
    before (forward, forward, ...), so plain cloning learns the rare decisions — a turn's
    onset, the STOP at the goal — last; this is where the learner's errors compound.
    ``weight`` 1 gives the paper's unweighted L_BC.
    """
    changed = jnp.concatenate([jnp.ones_like(labels[:1], bool), labels[1:] != labels[:-1]], 0)
    return jnp.where(changed, jnp.asarray(weight, jnp.float32), 1.0)


def nll_loss(logits: jnp.ndarray, labels: jnp.ndarray, mask: jnp.ndarray,
             inflection_weight=1.0):
    """Masked (weighted) mean expert NLL of ``logits`` [T, B, A]; labels, mask ``[T, B]``.
    Returns ``(loss, metrics)``.

    With ``inflection_weight`` > 1 each live step weighs :func:`inflection_weights` and the
    loss is Σ w·nll / Σ w; ``bc/accuracy`` stays the unweighted per-step accuracy.
    """
    nll = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
    w = mask.astype(jnp.float32)
    n = jnp.maximum(w.sum(), 1.0)
    wl = w * inflection_weights(labels, inflection_weight)
    loss = (nll * wl).sum() / jnp.maximum(wl.sum(), 1.0)
    acc = ((jnp.argmax(logits, -1) == labels) * w).sum() / n
    return loss, {"bc/loss": loss, "bc/accuracy": acc, "bc/steps": w.sum()}


def bc_loss(policy, params, obs: Observation, labels: jnp.ndarray, mask: jnp.ndarray,
            carries=None, view=None, inflection_weight=1.0):
    """:func:`nll_loss` of the policy's logits on a recorded expert trajectory.
    Returns ``(loss, metrics)``.

    Without ``carries`` the policy is replayed through its carry from the first frame
    (:func:`replay_logits`, exact, T sequential steps, the gradient through the whole
    history); with the carries recorded before each step by the policy itself during the
    rollout (``BCConfig.replay = "stored"``) every step is evaluated at once
    (:func:`stored_logits`): the same logits, the gradient through the current step only.
    """
    if carries is None:
        logits = replay_logits(policy, params, obs, view)
    else:
        logits = stored_logits(policy, params, carries, obs, view)
    return nll_loss(logits, labels, mask, inflection_weight)
