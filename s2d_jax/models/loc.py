"""Local-optimum cognition (LOC, paper Eq. loc_score).

* stagnation I_loc(t) = I(t ≥ Δ) · I(V_t^exp \\ V_{t−Δ}^exp = ∅), from a ring of the
  explored-node counts of the last Δ steps (the explored set only grows, so "no newly
  explored node" is "equal counts"; ``topology.explored_count``: with the graph at its
  capacity, the new places it can no longer store count as explored nodes, since the
  paper's graph has no capacity and would have opened them);
* over the reachable unexplored frontier F_t: score(v) = (1 + cos(e_v, ē))/2 −
  (d_G(v_t, v) − d_min)/(d_max − d_min + ε), v* = argmax;
* e_loc = Enc_loc(v*) when stagnant and F_t ≠ ∅, else zeros.

Steps t are 0-based here (t = actions taken before the current one), so t ≥ Δ compares
the current explored set with the one Δ steps ago, as the paper's 1-based t ≥ Δ + 1 does
(at the paper's t = Δ the reference set V_0 is empty and the test cannot fire).
"""

from __future__ import annotations

from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from s2d_jax.models.topology import GraphState, relative_body


def init_ring(delta: int) -> jax.Array:
    return jnp.zeros((delta,), jnp.int32)


def stagnation_update(ring: jax.Array, t: jax.Array, explored_count: jax.Array):
    """ring [Δ] int32 (explored counts of steps t−Δ..t−1 at slots τ mod Δ), t [],
    explored_count [] (after this step's graph update) -> (ring, stagnant [] bool)."""
    delta = ring.shape[0]
    sel = jnp.arange(delta) == (t % delta)
    past = jnp.sum(jnp.where(sel, ring, 0))  # count at step t − Δ
    stagnant = (t >= delta) & (explored_count == past)
    return jnp.where(sel, explored_count, ring).astype(ring.dtype), stagnant


def select_frontier(node_emb: jax.Array, instr_emb: jax.Array, graph_dist: jax.Array,
                    frontier_mask: jax.Array, eps: float = 1e-6):
    """v* = argmax_{v∈F} [(1 + cos(e_v, ē))/2 − (d_G(v) − d_min)/(d_max − d_min + ε)].

    node_emb [V, d], instr_emb [d], graph_dist [V], frontier_mask [V] ->
    (idx [] int32, valid [] bool); extrema over the frontier set; valid False (idx 0)
    when the frontier is empty.
    """
    chex.assert_rank(node_emb, 2)
    chex.assert_shape(instr_emb, (node_emb.shape[1],))
    e = node_emb.astype(jnp.float32)
    q = instr_emb.astype(jnp.float32)
    cos = (e @ q) / jnp.maximum(jnp.linalg.norm(e, axis=-1) * jnp.linalg.norm(q), 1e-12)
    d = jnp.where(frontier_mask, graph_dist.astype(jnp.float32), 0.0)
    d_min = jnp.min(jnp.where(frontier_mask, d, jnp.inf))
    d_max = jnp.max(jnp.where(frontier_mask, d, -jnp.inf))
    d_bar = jnp.where(frontier_mask, (d - d_min) / (d_max - d_min + eps), 0.0)
    score = jnp.where(frontier_mask, 0.5 * (1.0 + cos) - d_bar, -jnp.inf)
    valid = jnp.any(frontier_mask)
    return jnp.where(valid, jnp.argmax(score), 0).astype(jnp.int32), valid


class LocModule(nn.Module):
    """graph, ē [d], pose [4], stagnant [] -> (e_loc [d], active [], target [] (−1 none))."""

    d_h: int
    pos_scale: float
    eps: float = 1e-6
    enabled: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, g: GraphState, e_bar, pose, stagnant):
        dist = g.dist[g.current]
        frontier = g.valid & ~g.explored & jnp.isfinite(dist)
        idx, has_frontier = select_frontier(g.emb, e_bar, dist, frontier, self.eps)
        active = stagnant & has_frontier & self.enabled
        e_loc = jnp.zeros((self.d_h,), self.dtype)
        if self.enabled or self.is_initializing():
            feats = jnp.concatenate([
                g.emb[idx].astype(jnp.float32), relative_body(g.pos[idx], pose) / self.pos_scale,
                jnp.where(has_frontier, dist[idx], 0.0)[None] / self.pos_scale])
            x = nn.gelu(nn.Dense(self.d_h, dtype=self.dtype, name="enc1")(feats))
            x = nn.Dense(self.d_h, dtype=self.dtype, name="enc2")(x)  # Enc_loc(v*)
            e_loc = jnp.where(active, x, 0.0).astype(self.dtype)
        return e_loc, active, jnp.where(active, idx, -1)
