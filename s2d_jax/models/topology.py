"""Topology graph G_t, its GCN encoding U_t and the visual-topological fusion (paper §3.3).

Graph update (from the pose estimate only, never privileged state):
* the agent snaps to the nearest node within δ (``node_spacing``); farther than δ from
  every node it opens a new node there; consecutive current nodes are joined by an edge;
  the current node is marked explored;
* frontier nodes come from the motion primitives (forward, forward-left, forward-right at
  bearings 0, ±β, distance δ): a primitive is kept when the depth image says the way is
  free (the pixels where the primitive's horizontal ray meets the image: no return, or a
  return beyond the target's planar depth) and no node lies within δ/2 of its target;
  it is linked to the current node;
* capacity V_max with masks: when the graph is full no node is added (the agent snaps).
  Where the agent then stands farther than δ from every node, an unbounded graph would
  have opened and explored a node: such places are kept in a ring of the last S
  "overflow" places (S = LOC's window Δ), and a place farther than δ from every node and
  every ring entry counts once (``overflow``). LOC's explored count is the explored nodes
  plus that count (:func:`explored_count`), so a full graph does not read as stagnation
  while the agent flies over new ground, and hovering at one unmapped place still does.
  (Simplification: a place that left the ring counts again when revisited.) The node the
  agent snaps to from afar becomes current but is not marked explored: it was not reached.

Shortest paths d_G are exact metric path lengths (edge length = node distance), kept as
an all-pairs matrix and updated incrementally: a new leaf n linked to a gets
D[n, :] = D[a, :] + w; a new edge (a, b) gets D' = min(D, D[:, a] + w + D[b, :],
D[:, b] + w + D[a, :]). That is O(V²) per step instead of Floyd-Warshall's O(V³).

h_t = LN(f̂ + MHA(Q = f̂, K = U_t, V = U_t)), U_t from a 2-layer GCN with the symmetric
normalisation D^-1/2 (A + I) D^-1/2 over the valid nodes.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from s2d_jax.models.encoders import FewQueryAttention
from s2d_jax.models.grounding import focal_px

NODE_GEO_DIM = 7  # rel. position in the body frame (3), explored, frontier, current, d_G


@struct.dataclass
class GraphState:
    """pos [V, 3]; emb [V, d]; valid, explored [V]; adj [V, V] bool; dist [V, V] f32
    all-pairs path lengths (inf: unreachable/invalid); count [] nodes used; current [];
    spill_pos [S, 3]: the last S places explored with the graph full (a ring filled in
    order, so slot j holds one once overflow > j); overflow [] int32 such places counted
    (module docstring)."""

    pos: jax.Array
    emb: jax.Array
    valid: jax.Array
    explored: jax.Array
    adj: jax.Array
    dist: jax.Array
    count: jax.Array
    current: jax.Array
    spill_pos: jax.Array
    overflow: jax.Array


def init_graph(max_nodes: int, d: int, dtype=jnp.float32, spill: int = 1) -> GraphState:
    """An empty graph of ``max_nodes`` slots with a ring of ``spill`` overflow places."""
    v = max_nodes
    return GraphState(
        pos=jnp.zeros((v, 3), jnp.float32), emb=jnp.zeros((v, d), dtype),
        valid=jnp.zeros((v,), bool), explored=jnp.zeros((v,), bool),
        adj=jnp.zeros((v, v), bool), dist=jnp.full((v, v), jnp.inf, jnp.float32),
        count=jnp.zeros((), jnp.int32), current=jnp.zeros((), jnp.int32),
        spill_pos=jnp.zeros((spill, 3), jnp.float32), overflow=jnp.zeros((), jnp.int32))


def explored_count(g: GraphState) -> jax.Array:
    """|V^exp| as LOC's stagnation test reads it: explored nodes plus the places explored
    while the graph was full (``overflow``) -> [] int32."""
    return (jnp.sum(g.explored) + g.overflow).astype(jnp.int32)


def frontier_bearings(bearing_deg: float) -> tuple[float, ...]:
    """Bearings (rad, positive = left) of the forward, left and right primitives."""
    b = math.radians(bearing_deg)
    return (0.0, b, -b)


def primitive_free(depth: jax.Array, bearings, distance: float, fov_deg: float,
                   pitch_deg: float, d_sens: float) -> jax.Array:
    """Is the way free along each primitive? depth [H, W] -> free [P] bool.

    A horizontal ray at bearing β meets the image on the horizon row v_h = c_y − f tan θ
    at u = c_x − f tan β / cos θ. The 2×2 pixels around (u, v_h) are free when their
    depth is 0 / ≥ d_sens (no return) or larger than the target's planar depth
    δ cos β cos θ. A ray outside the image is not free.
    """
    hh, ww = depth.shape
    f = focal_px(ww, fov_deg)
    th = math.radians(pitch_deg)
    v_h = hh / 2.0 - f * math.tan(th)
    r0 = math.floor(v_h - 0.5)
    out = []
    for beta in bearings:
        u = ww / 2.0 - f * math.tan(beta) / math.cos(th)
        c0 = math.floor(u - 0.5)
        if not (0.0 <= v_h <= hh and 0.0 <= u <= ww):
            out.append(jnp.zeros((), bool))
            continue
        rows = [min(max(r, 0), hh - 1) for r in (r0, r0 + 1)]
        cols = [min(max(c, 0), ww - 1) for c in (c0, c0 + 1)]
        s = depth[jnp.array(rows)][:, jnp.array(cols)]
        planar = distance * math.cos(beta) * math.cos(th)
        out.append(jnp.all((s <= 0.0) | (s >= d_sens) | (s > planar)))
    return jnp.stack(out)


def _insert_leaves(g: GraphState, xs: jax.Array, nb: jax.Array, link, oks):
    """Append the nodes xs[j] [P, 3] with oks[j] at the next free slots, each a leaf linked
    to node nb when ``link`` (the exact APSP rows: d(n_j, ·) = w_j + d(nb, ·) and
    d(n_j, n_k) = w_j + w_k). One pass over the [V, V] arrays; full slots are skipped.

    Returns (graph, slots [P] int32, added [P] bool)."""
    v = g.valid.shape[0]
    ids = jnp.arange(v)
    slots, added, n = [], [], g.count
    for j in range(xs.shape[0]):
        ok = oks[j] & (n < v)
        slots.append(n)
        added.append(ok)
        n = n + ok.astype(jnp.int32)
    slots, added = jnp.stack(slots).astype(jnp.int32), jnp.stack(added)
    sel = (ids[None, :] == slots[:, None]) & added[:, None]  # [P, V]
    new = jnp.any(sel, axis=0)
    w = jnp.where(link, jnp.linalg.norm(xs - g.pos[nb][None], axis=-1), jnp.inf)  # [P]
    wv = jnp.sum(jnp.where(sel, w[:, None], 0.0), axis=0)  # [V] edge length of a new node
    row = g.dist[nb]  # d(nb, ·); symmetric
    nn = new[:, None] & new[None, :]
    dist = jnp.where(nn, jnp.where(ids[:, None] == ids[None, :], 0.0, wv[:, None] + wv[None, :]),
                     jnp.where(new[:, None], wv[:, None] + row[None, :],
                               jnp.where(new[None, :], row[:, None] + wv[None, :], g.dist)))
    lk = (ids == nb) & link
    adj = g.adj | (new[:, None] & lk[None, :]) | (lk[:, None] & new[None, :])
    pos = g.pos + jnp.sum(jnp.where(sel[..., None], xs[:, None, :] - g.pos[None], 0.0), axis=0)
    return (g.replace(pos=pos, valid=g.valid | new, adj=adj, dist=dist, count=n,
                      emb=jnp.where(new[:, None], 0, g.emb).astype(g.emb.dtype)),
            slots, added)


def _add_edge(g: GraphState, a: jax.Array, b: jax.Array, ok) -> GraphState:
    """Edge (a, b) of length |pos_a − pos_b| with the exact APSP update; no-op unless ok."""
    ids = jnp.arange(g.valid.shape[0])
    ok = ok & (a != b)
    w = jnp.where(ok, jnp.linalg.norm(g.pos[a] - g.pos[b]), jnp.inf)
    da, db = g.dist[a], g.dist[b]
    dist = jnp.minimum(g.dist, jnp.minimum(da[:, None] + w + db[None, :],
                                           db[:, None] + w + da[None, :]))
    ea, eb = (ids == a) & ok, (ids == b) & ok
    adj = g.adj | (ea[:, None] & eb[None, :]) | (eb[:, None] & ea[None, :])
    return g.replace(dist=dist, adj=adj)


def update_graph(g: GraphState, pose: jax.Array, depth: jax.Array, *, spacing: float,
                 bearings, fov_deg: float, pitch_deg: float, d_sens: float):
    """One step of the graph from pose_est [4] and depth [H, W].

    Returns (graph, frontier_idx [P] int32, frontier_added [P] bool): the slots of the
    frontier nodes opened this step (their embeddings are written after h_t).
    """
    v = g.valid.shape[0]
    ids = jnp.arange(v)
    p, yaw = pose[:3].astype(jnp.float32), pose[3].astype(jnp.float32)
    dd = jnp.where(g.valid, jnp.linalg.norm(g.pos - p[None], axis=-1), jnp.inf)
    near = jnp.argmin(dd).astype(jnp.int32)
    had = g.count > 0
    away = ~had | (dd[near] > spacing)
    add = away & (g.count < v)
    stranded = away & ~add  # new ground, graph full: the agent will snap from afar
    # Remember the place unless one of the last S is within δ.
    ring = jnp.arange(g.spill_pos.shape[0])
    ds = jnp.where(ring < g.overflow, jnp.linalg.norm(g.spill_pos - p[None], axis=-1), jnp.inf)
    spill = stranded & (jnp.min(ds) > spacing)
    slot_s = (ring == g.overflow % g.spill_pos.shape[0]) & spill
    g = g.replace(spill_pos=jnp.where(slot_s[:, None], p[None], g.spill_pos),
                  overflow=g.overflow + spill.astype(jnp.int32))
    prev = g.current
    g, slot, _ = _insert_leaves(g, p[None], prev, had, add[None])
    cur = jnp.where(add, slot[0], near).astype(jnp.int32)
    g = _add_edge(g, prev, cur, had & ~add)
    # Snapped from afar (stranded): the agent is not at that node, so it stays unexplored.
    g = g.replace(current=cur, explored=g.explored | ((ids == cur) & ~stranded))
    # frontier candidates: free, no node (nor an earlier candidate) within δ/2
    free = primitive_free(depth, bearings, spacing, fov_deg, pitch_deg, d_sens)
    ang = yaw + jnp.asarray(bearings, jnp.float32)
    xs = p[None] + spacing * jnp.stack([jnp.cos(ang), jnp.sin(ang), jnp.zeros_like(ang)], -1)
    clear = jnp.min(jnp.where(g.valid[None], jnp.linalg.norm(xs[:, None] - g.pos[None], axis=-1),
                              jnp.inf), axis=1) > 0.5 * spacing
    oks = []
    for j in range(len(bearings)):
        ok = free[j] & clear[j]
        for i in range(j):
            ok = ok & ~(oks[i] & (jnp.linalg.norm(xs[i] - xs[j]) <= 0.5 * spacing))
        oks.append(ok)
    return _insert_leaves(g, xs, cur, jnp.bool_(True), jnp.stack(oks))


def write_embeddings(g: GraphState, current_emb: jax.Array, frontier_emb: jax.Array,
                     frontier_idx: jax.Array, frontier_added: jax.Array) -> GraphState:
    """Set emb[current] = current_emb [d] and emb[frontier_idx[j]] = frontier_emb[j] [P, d]
    for the frontiers opened this step."""
    ids = jnp.arange(g.valid.shape[0])
    emb = jnp.where((ids == g.current)[:, None], current_emb[None, :].astype(g.emb.dtype), g.emb)
    for j in range(frontier_idx.shape[0]):
        sel = (ids == frontier_idx[j]) & frontier_added[j]
        emb = jnp.where(sel[:, None], frontier_emb[j][None, :].astype(g.emb.dtype), emb)
    return g.replace(emb=emb)


def normalized_adjacency(adj: jax.Array, valid: jax.Array) -> jax.Array:
    """Â = D^-1/2 (A + I) D^-1/2 restricted to the valid nodes: adj [V, V] -> [V, V]."""
    m = valid.astype(jnp.float32)
    a = adj.astype(jnp.float32) * m[:, None] * m[None, :] + jnp.diag(m)
    deg = jnp.sum(a, axis=1)
    inv = jnp.where(deg > 0, jax.lax.rsqrt(jnp.maximum(deg, 1e-12)), 0.0)
    return a * inv[:, None] * inv[None, :]


def relative_body(pos: jax.Array, pose: jax.Array) -> jax.Array:
    """Positions pos [..., 3] relative to pose [4] in its body frame (forward, left, up)."""
    d = pos - pose[:3]
    c, s = jnp.cos(pose[3]), jnp.sin(pose[3])
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                      d[..., 2]], axis=-1)


def node_features(g: GraphState, pose: jax.Array, pos_scale: float) -> jax.Array:
    """GCN input [V, d + 7]: embedding ‖ geometry (relative position / pos_scale, flags,
    d_G(v_t, v) / pos_scale)."""
    ids = jnp.arange(g.valid.shape[0])
    rel = relative_body(g.pos, pose) / pos_scale
    dg = g.dist[g.current]
    geo = jnp.concatenate([
        rel, g.explored[:, None], (g.valid & ~g.explored)[:, None], (ids == g.current)[:, None],
        jnp.where(jnp.isfinite(dg), dg / pos_scale, 0.0)[:, None]], axis=-1)
    geo = jnp.where(g.valid[:, None], geo, 0.0)
    return jnp.concatenate([g.emb.astype(jnp.float32), geo], axis=-1)


class TopologyFusion(nn.Module):
    """GCN over the graph and the cross-attention fusion: f̂ [d] -> h_t [d]."""

    d_h: int
    num_heads: int
    pos_scale: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f_hat: jax.Array, g: GraphState, pose: jax.Array) -> jax.Array:
        dt = self.dtype
        a_hat = normalized_adjacency(g.adj, g.valid).astype(dt)
        x = node_features(g, pose, self.pos_scale).astype(dt)
        b1 = self.param("gcn1_bias", nn.initializers.zeros, (self.d_h,)).astype(dt)
        b2 = self.param("gcn2_bias", nn.initializers.zeros, (self.d_h,)).astype(dt)
        x = nn.gelu(a_hat @ nn.Dense(self.d_h, use_bias=False, dtype=dt, name="gcn1")(x) + b1)
        u = a_hat @ nn.Dense(self.d_h, use_bias=False, dtype=dt, name="gcn2")(x) + b2
        att = FewQueryAttention(self.num_heads, dtype=dt, name="mha")(f_hat[None], u, g.valid)
        return nn.LayerNorm(dtype=dt, name="ln")(f_hat.astype(dt) + att[0])
