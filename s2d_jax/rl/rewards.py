"""Composite step reward r_t = r_prog + r_goal + r_sem + r_path (paper §3.4).

All functions are pure, single-example, jittable and vmappable; reward weights and
thresholds are traced leaves of :class:`~s2d_jax.configs.RewardParams`, the revisit
window ``w`` is a static int.

Indexing (paper, 1-based): action a_t is taken at step t in state s_t and leads to
s_{t+1}; r_t compares the reached observation t+1 with the window entries
j ∈ [t_w, t−1], t_w = max(1, t − w), with age weight exp(−μ (t − j)). The step just
left (j = t) is not in the window.

Mapping to 0-based arrays: a scan over time index k = 0, 1, ... calls
:func:`composite_reward` with ``t = k + 1``. The ring buffer of :class:`RewardState`
has ``W = window + 1`` slots: observation j lives in slot ``(j − 1) % W`` with
``step_hist = j``, so at step t it holds j ∈ [t − w, t] (observation t included, pushed
by the previous call) and the window mask keeps only t_w ≤ j ≤ t − 1. After the term
is computed, observation t+1 is pushed into slot ``t % W``.

The semantic term (Eq. r_sem) reads λ_s cos(ψ_I(I_{t+1}), ψ_T(L)), paid at every step.
With γ = 1 that sum grows with the episode's length: an agent that hovers beside a
landmark the instruction names collects λ_s·cos per extra step, which over a 40–60 step
horizon rivals λ_g and rewards delaying STOP. The default (``semantic="delta"``) pays the
same similarity as a potential-based shaping term (Ng, Harada & Russell, 1999),
r_sem = λ_s (cos_{t+1} − cos_t) with cos_1 of the start view: it still rewards reaching views
that match the instruction, its episode sum telescopes to λ_s (cos_T − cos_1) whatever the
number of steps, so hovering earns exactly nothing, and it leaves the optimal policy of the
other terms unchanged. ``semantic="absolute"`` is the equation as written.

Path compliance follows the paper's definitions exactly, and they leave two gaps that a
policy could use; they are documented here rather than patched, so that the term is the
paper's:

* the deviation counter n^dev resets whenever d(s_{t+1}, g) ≤ d(s_t, g) + ε_d, so a turn in
  place (d unchanged) resets it: moving away, turning, moving away never reaches n̄ = 1;
* the revisit test needs |ẑ_{t+1} − ẑ_j| ≤ δ_h, so with δ_h = 2 m a single 3 m vertical step
  (the OpenFly preset's up/down) is never a revisit of the cell below, while flying up and
  back down is (the return matches the observation two steps back).

The paper bounds each path penalty per step (n̄, d̄ ∈ [0, 1]) and says the terms are thereby
"bounded independently of route length". Summed over an episode they are not: the
deviation penalty can reach λ_c per step, the revisit penalty λ_r / (e^μ − 1), so over
T steps the path term scales with T while the progress term telescopes to at most λ_p.
On aerialvln-synth (T = 200) that decides GRPO: a BC policy that rarely succeeds pays
about −2.9 of path penalty an episode against +0.25 of progress, so stopping at once
(return 0) has the best group-relative advantage and the policy collapses to STOP
(docs/RESULTS.md, "AerialVLN on one NVIDIA H200"). ``path_scale = 1/T``
(``TrainConfig.path_reward = "episode"``) divides both penalties by the horizon, so their
episode sum stays within −(λ_c + λ_r / (e^μ − 1)) for any route length, the bound the
paper's sentence intends; ``"step"`` (default) is the equation as written.

A collision costs next to nothing under the paper's terms: a blocked move leaves the pose
where it was, so r_prog is 0 and the deviation counter resets (d unchanged); the first
blocked move is no revisit either (the step just left is not in the window), and the
next ones pay only the revisit penalty, which the episode form divides by T. On aerialvln-synth GRPO
took that free action: episodes grew longer and collisions rose 1.6–3.4× over BC
(docs/RESULTS.md). ``RewardParams.lam_col`` charges r_col = −λ_col per blocked move; it is
not one of the paper's terms, and its default 0 keeps the composite exactly the paper's.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax.numpy as jnp

from s2d_jax.configs import RewardParams

# r_prog and r_goal need only the simulator's distances: one definition, shared with the
# env's own State.reward (pinned API names, re-exported here).
from s2d_jax.envs.rewards import goal_reward, normalized_distance, progress_reward

__all__ = ["RewardState", "composite_reward", "deviation_penalty", "deviation_update",
           "goal_reward", "init_reward_state", "normalized_distance", "progress_reward",
           "revisit_indicator", "revisit_penalty", "semantic_delta_reward", "semantic_reward",
           "collision_penalty"]

_COS_EPS = 1e-8


def _cos(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Cosine similarity over the last axis (0 for a zero vector)."""
    num = jnp.sum(a * b, axis=-1)
    den = jnp.linalg.norm(a, axis=-1) * jnp.linalg.norm(b, axis=-1)
    return num / jnp.maximum(den, _COS_EPS)


def deviation_update(n_dev, d_t, d_next, eps_d):
    """n_{t+1}^dev = n_t^dev + 1 if d(s_{t+1}, g) > d(s_t, g) + ε_d, else 0."""
    return jnp.where(d_next > d_t + eps_d, n_dev + 1, 0).astype(jnp.int32)


def deviation_penalty(n_dev_next, d_next_bar, w, lam_c):
    """−λ_c n̄_{t+1}^dev d̄_{t+1}, n̄ = min(n_{t+1}^dev, w) / w."""
    n_bar = jnp.minimum(n_dev_next, w) / w
    return -lam_c * n_bar * d_next_bar


def revisit_indicator(pos_next, pos_hist, emb_next, emb_hist, delta_r, delta_h, rho_v):
    """I_rev(t+1, j) for every buffer entry j -> [W] bool.

    pos_next [3] = (x̂, ŷ, ẑ) of the estimated pose; pos_hist [W, 3]; emb_next [E] and
    emb_hist [W, E] frozen image descriptors ψ_I. The three tests: 3-D distance ≤ δ_r,
    altitude difference ≤ δ_h, s_vis = (1 + cos) / 2 ≥ ρ_v.
    """
    near = jnp.linalg.norm(pos_hist - pos_next[None, :], axis=-1) <= delta_r
    level = jnp.abs(pos_hist[:, 2] - pos_next[2]) <= delta_h
    s_vis = 0.5 * (1.0 + _cos(emb_next[None, :], emb_hist))
    return near & level & (s_vis >= rho_v)


def revisit_penalty(pos_next, pos_hist, emb_next, emb_hist, age, hist_mask,
                    delta_r, delta_h, rho_v, mu, lam_r):
    """−λ_r Σ_j exp(−μ (t − j)) I_rev(t+1, j) over the valid window entries.

    pos_next [3], pos_hist [W, 3], emb_next [E], emb_hist [W, E], age [W] = t − j,
    hist_mask [W] bool (entries inside the window). Returns a scalar.
    """
    w_ = pos_hist.shape[0]
    chex.assert_shape(pos_next, (3,))
    chex.assert_shape(pos_hist, (w_, 3))
    chex.assert_shape([age, hist_mask], (w_,))
    chex.assert_shape(emb_hist, (w_, emb_next.shape[-1]))
    rev = revisit_indicator(pos_next, pos_hist, emb_next, emb_hist, delta_r, delta_h, rho_v)
    weight = jnp.exp(-mu * age.astype(jnp.float32))
    return -lam_r * jnp.sum(jnp.where(rev & hist_mask, weight, 0.0))


def semantic_reward(img_emb, txt_emb, lam_s):
    """r_sem = λ_s cos(ψ_I(I_{t+1}), ψ_T(L)); img_emb, txt_emb [E] (the paper's form)."""
    return lam_s * _cos(img_emb, txt_emb)


def semantic_delta_reward(img_emb, txt_emb, cos_prev, lam_s):
    """Length-neutral r_sem = λ_s (cos(ψ_I(I_{t+1}), ψ_T(L)) − cos_t), cos_t the previous
    view's similarity (module docstring). Returns (reward, cos_{t+1})."""
    c = _cos(img_emb, txt_emb)
    return lam_s * (c - cos_prev), c


def collision_penalty(blocked, lam_col):
    """r_col = −λ_col if the move was blocked, else 0 (not a paper term: module docstring)."""
    return jnp.where(blocked, -lam_col, 0.0)


# ----------------------------------------------------------------------------- composite


class RewardState(NamedTuple):
    """Rollout-side reward bookkeeping (W = window + 1 ring-buffer slots).

    n_dev [] int32 the counter n_t^dev; pos_hist [W, 3] estimated positions q̂_j;
    emb_hist [W, E] descriptors ψ_I(I_j); step_hist [W] int32 the 1-based step j of
    each slot; hist_mask [W] bool slot filled; sem_prev [] cos(ψ_I(I_t), ψ_T(L)) of the
    latest observation (the delta form of r_sem pays the change from it).
    """

    n_dev: jnp.ndarray
    pos_hist: jnp.ndarray
    emb_hist: jnp.ndarray
    step_hist: jnp.ndarray
    hist_mask: jnp.ndarray
    sem_prev: jnp.ndarray


def _check_window(window) -> int:
    if not isinstance(window, int) or isinstance(window, bool) or window < 1:
        raise ValueError(f"reward window w must be a positive int, got {window!r}")
    return window


def init_reward_state(window: int, embed_dim: int, pos0, emb0, txt_emb) -> RewardState:
    """State before the first action: slot 0 holds observation j = 1 (pos0 [3], emb0 [E]);
    txt_emb [E] ψ_T(L) gives the start view's similarity cos_1."""
    slots = _check_window(window) + 1
    if not isinstance(embed_dim, int) or embed_dim < 1:
        raise ValueError(f"embed_dim must be a positive int, got {embed_dim!r}")
    chex.assert_shape(pos0, (3,))
    chex.assert_shape(emb0, (embed_dim,))
    pos_hist = jnp.zeros((slots, 3), jnp.float32).at[0].set(pos0)
    emb_hist = jnp.zeros((slots, embed_dim), jnp.float32).at[0].set(emb0)
    step_hist = jnp.zeros((slots,), jnp.int32).at[0].set(1)
    hist_mask = jnp.zeros((slots,), bool).at[0].set(True)
    chex.assert_shape(txt_emb, (embed_dim,))
    return RewardState(jnp.zeros((), jnp.int32), pos_hist, emb_hist, step_hist, hist_mask,
                       _cos(emb0, txt_emb).astype(jnp.float32))


def composite_reward(rstate: RewardState, t, is_stop, d_t, d_next, d_start, pos_next_est,
                     emb_next, txt_emb, params: RewardParams, window: int, eps_g,
                     semantic: str = "delta", path_scale: float = 1.0, blocked=False):
    """One step of the composite reward (paper Eq. r_t) and the state update.

    t [] int: 1-based step of the action just taken; is_stop [] bool; d_t, d_next,
    d_start [] distances d(s_t, g), d(s_{t+1}, g), d(s_1, g) (privileged, simulator
    side); pos_next_est [3] estimated position q̂_{t+1}; emb_next [E] ψ_I(I_{t+1});
    txt_emb [E] ψ_T(L); eps_g [] the success radius (the paper's ε_g); ``semantic``
    (static) "delta" or "absolute" (module docstring); ``path_scale`` multiplies both
    path-compliance penalties (1: the paper's per-step form; 1/T: the episode form of
    ``TrainConfig.path_reward``, module docstring); ``blocked`` [] bool the move was
    blocked (a collision; charged by λ_col, 0 by default). Returns (rstate_next, terms)
    with scalar terms "progress", "goal", "semantic", "path" (= "revisit" + "deviation"),
    "collision" and "total".
    """
    w = _check_window(window)
    if semantic not in ("delta", "absolute"):
        raise ValueError(f"semantic reward form must be 'delta' or 'absolute', got {semantic!r}")
    slots = w + 1
    chex.assert_shape(rstate.pos_hist, (slots, 3))
    p = params
    t = jnp.asarray(t, jnp.int32)

    r_prog = progress_reward(d_t, d_next, d_start, p.lam_p, p.eps_n)
    r_goal = goal_reward(is_stop, d_next, eps_g, p.lam_g)
    r_sem, cos_next = semantic_delta_reward(emb_next, txt_emb, rstate.sem_prev, p.lam_s)
    if semantic == "absolute":
        r_sem = p.lam_s * cos_next

    # Revisit window j ∈ [max(1, t − w), t − 1], age t − j ∈ [1, w].
    t_w = jnp.maximum(1, t - w)
    j = rstate.step_hist
    in_win = rstate.hist_mask & (j >= t_w) & (j <= t - 1)
    r_rev = path_scale * revisit_penalty(pos_next_est, rstate.pos_hist, emb_next,
                                         rstate.emb_hist, t - j, in_win, p.delta_r,
                                         p.delta_h, p.rho_v, p.mu, p.lam_r)

    n_next = deviation_update(rstate.n_dev, d_t, d_next, p.eps_d)
    r_dev = path_scale * deviation_penalty(n_next, normalized_distance(d_next, d_start, p.eps_n),
                                           w, p.lam_c)

    # Push observation t+1 into slot t % W (overwrites j = t + 1 − W = t − w, which
    # leaves the window at step t + 1).
    slot = jnp.mod(t, slots)
    rstate_next = RewardState(
        n_dev=n_next,
        pos_hist=rstate.pos_hist.at[slot].set(pos_next_est),
        emb_hist=rstate.emb_hist.at[slot].set(emb_next),
        step_hist=rstate.step_hist.at[slot].set(t + 1),
        hist_mask=rstate.hist_mask.at[slot].set(True),
        sem_prev=cos_next.astype(jnp.float32),
    )
    r_path = r_rev + r_dev
    r_col = collision_penalty(blocked, p.lam_col)
    terms = {
        "progress": r_prog,
        "goal": r_goal,
        "semantic": r_sem,
        "path": r_path,
        "revisit": r_rev,
        "deviation": r_dev,
        "collision": r_col,
        "total": r_prog + r_goal + r_sem + r_path + r_col,
    }
    terms = {k: jnp.asarray(v, jnp.float32) for k, v in terms.items()}
    return rstate_next, terms
