"""Topology graph update, incremental shortest paths, GCN normalisation, fusion."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.models import topology as T

BEARINGS = T.frontier_bearings(30.0)  # (0, +30°, −30°)
C30, S30 = math.cos(math.radians(30)), 0.5
FAST = {"xla_backend_optimization_level": 0}  # tiny programs: compile time dominates
_jit = functools.partial(jax.jit, compiler_options=FAST)
_update = _jit(functools.partial(T.update_graph, spacing=6.0, bearings=BEARINGS,
                               fov_deg=90.0, pitch_deg=0.0, d_sens=100.0))
FREE = jnp.zeros((8, 8))  # no return anywhere: every primitive is free


def _pose(x, y=0.0, z=0.0, yaw=0.0):
    return jnp.array([x, y, z, yaw], jnp.float32)


def test_normalized_adjacency_three_node_path():
    # path 0 - 1 - 2 (+ an invalid 4th node linked to 2): A + I = [[1,1,0],[1,1,1],[0,1,1]],
    # degrees (2, 3, 2) -> Â_ij = (A+I)_ij / sqrt(d_i d_j):
    # [[1/2, 1/√6, 0], [1/√6, 1/3, 1/√6], [0, 1/√6, 1/2]]; the invalid node's row/col are 0.
    adj = np.zeros((4, 4), bool)
    adj[0, 1] = adj[1, 0] = adj[1, 2] = adj[2, 1] = adj[2, 3] = adj[3, 2] = True
    a = T.normalized_adjacency(jnp.asarray(adj), jnp.array([True, True, True, False]))
    r6 = 1 / math.sqrt(6)
    expected = [[0.5, r6, 0, 0], [r6, 1 / 3, r6, 0], [0, r6, 0.5, 0], [0, 0, 0, 0]]
    np.testing.assert_allclose(a, expected, atol=1e-6)


def test_primitive_free_hand_depth():
    # 8x8, fov 90: f = 4, c = (4, 4), horizon row v_h = 4 -> rows 3, 4. Columns:
    # β = 0 -> u = 4 -> cols 3, 4; β = +30° -> u = 4 − 4 tan 30° = 1.691 -> cols 1, 2;
    # β = −30° -> u = 6.309 -> cols 5, 6. Target planar depths: 6 (forward) and
    # 6 cos 30° = 5.196 (sides).
    d = np.zeros((8, 8), np.float32)
    d[3:5, 3:5] = 3.0  # obstacle at 3 m < 6: forward blocked
    d[3:5, 1:3] = 10.0  # return beyond 5.196: left free
    d[3:5, 5:7] = 5.0  # 5 < 5.196: right blocked
    free = T.primitive_free(jnp.asarray(d), BEARINGS, 6.0, 90.0, 0.0, 100.0)
    assert free.tolist() == [False, True, False]
    d[3:5, 5:7] = 5.3
    d[3:5, 3:5] = 120.0  # ≥ d_sens: no return -> free
    assert T.primitive_free(jnp.asarray(d), BEARINGS, 6.0, 90.0, 0.0, 100.0).tolist() == [
        True, True, True]
    # pitch 60° down: v_h = 4 − 4 tan 60° = −2.93 is above the image -> nothing is free
    assert not T.primitive_free(jnp.asarray(d), BEARINGS, 6.0, 90.0, 60.0, 100.0).any()


def test_update_graph_hand_sequence():
    g = T.init_graph(8, 4)
    # step 1 at the origin: node 0 (explored) + frontiers 1 (6, 0), 2 (5.196, 3), 3 (5.196, −3)
    # (1 and 2 are 2·6·sin 15° = 3.106 > δ/2 = 3 apart), each linked to 0 with length 6.
    g, f_idx, f_new = _update(g, _pose(0.0), FREE)
    assert int(g.count) == 4 and int(g.current) == 0
    assert f_idx.tolist() == [1, 2, 3] and f_new.all()
    np.testing.assert_allclose(g.pos[:4], [[0, 0, 0], [6, 0, 0], [6 * C30, 3, 0],
                                           [6 * C30, -3, 0]], atol=1e-5)
    np.testing.assert_allclose(g.dist[0, :4], [0, 6, 6, 6], atol=1e-5)
    assert float(g.dist[1, 2]) == pytest.approx(12.0)  # via node 0
    assert g.explored.tolist() == [True] + [False] * 7
    # step 2 at (4, 0): node 1 is 2 m away (≤ δ) -> snap, explore it. Frontiers from (4, 0):
    # (10, 0) is 4 m from node 1 -> node 4 (length 4); (9.196, ±3) are 4.0 from nodes 2/3
    # and 3.106 from node 4 -> nodes 5, 6 of length hypot(3.196, 3) = 4.3835.
    g, f_idx, f_new = _update(g, _pose(4.0), FREE)
    assert int(g.current) == 1 and int(g.count) == 7 and f_idx.tolist() == [4, 5, 6]
    side = math.hypot(4 + 6 * C30 - 6, 3)
    np.testing.assert_allclose(g.dist[0, 4:7], [10, 6 + side, 6 + side], atol=1e-4)
    assert float(g.dist[2, 4]) == pytest.approx(16.0)  # 2 -> 0 -> 1 -> 4
    # step 3 at (20, 0): 10 m from node 4 > δ -> new node 7 linked to node 1 (length 14);
    # the graph is now full (8 nodes): no frontier is added.
    g, _, f_new = _update(g, _pose(20.0), FREE)
    assert int(g.current) == 7 and int(g.count) == 8 and not f_new.any()
    assert float(g.dist[0, 7]) == pytest.approx(20.0)
    assert int(g.overflow) == 0  # node 7 was stored
    # step 4 at (40, 0): full -> snap to the nearest node (7) instead of adding one; the
    # place, 20 m > δ from every node, is one an unbounded graph would have explored
    g, _, _ = _update(g, _pose(40.0), FREE)
    assert int(g.current) == 7 and int(g.count) == 8
    assert int(g.overflow) == 1 and g.spill_pos[0].tolist() == [40.0, 0.0, 0.0]
    assert int(T.explored_count(g)) == 3 + 1  # nodes 0, 1, 7 explored + one overflow place
    # step 5 at (10.5, 0): snap to node 4; the new edge 7-4 of length 10 shortens d(7, 4)
    # from 7-1-4 = 14 + 4 = 18 to 10; d(7, 5) stays 7-1-5 = 14 + 4.3835 (7-4-1-5 = 18.38).
    g, _, _ = _update(g, _pose(10.5), FREE)
    assert int(g.current) == 4
    assert float(g.dist[7, 4]) == pytest.approx(10.0)
    assert float(g.dist[5, 7]) == pytest.approx(14.0 + side, abs=1e-4)
    assert float(g.dist[0, 7]) == pytest.approx(20.0)  # 0-1-7 = 20 = 0-1-4-7
    assert g.explored.tolist() == [True, True, False, False, True, False, False, True]
    assert bool(g.adj[4, 7]) and bool(g.adj[7, 4]) and not bool(g.adj[4, 5])
    assert int(g.overflow) == 1  # node 4 lies 0.5 m away: nothing new


def test_full_graph_counts_new_ground_once():
    # capacity 4, ring of 2 overflow places, δ = 6. Step at the origin: node 0 (explored)
    # and frontiers 1 (6, 0), 2, 3 fill the graph. Explored count 1.
    g, _, _ = _update(T.init_graph(4, 2, spill=2), _pose(0.0), FREE)
    assert int(g.count) == 4 and int(T.explored_count(g)) == 1
    counts = []
    # x = 30: 24 m from node 1 -> new place, count 2; x = 32: 2 m from the ring's (30, 0)
    # -> hovering, still 2; x = 50: new, 3 (ring: 30, 50); x = 70: new, 4 (ring slot 0
    # replaced: 70, 50); x = 30 again: 20 m from both ring places -> counted again, 5 (the
    # documented simplification; ring slot 1: 70, 30); x = 5: 1 m from frontier node 1
    # -> snap, node 1 explored (explored nodes 2), ring unchanged -> 6.
    for x in (30.0, 32.0, 50.0, 70.0, 30.0, 5.0):
        g, _, _ = _update(g, _pose(x), FREE)
        counts.append(int(T.explored_count(g)))
    assert counts == [2, 2, 3, 4, 5, 6]
    assert int(g.overflow) == 4 and int(g.current) == 1
    np.testing.assert_allclose(g.spill_pos, [[70, 0, 0], [30, 0, 0]])


def _floyd(pos, adj, valid):
    v = pos.shape[0]
    w = np.where(adj, np.linalg.norm(pos[:, None] - pos[None], axis=-1), np.inf)
    w[np.arange(v), np.arange(v)] = np.where(valid, 0.0, np.inf)
    for k in range(v):
        w = np.minimum(w, w[:, k:k + 1] + w[k:k + 1, :])
    return w


def test_incremental_distances_match_floyd_warshall():
    rng = np.random.RandomState(3)
    g = T.init_graph(24, 4)
    pose = np.zeros(4, np.float32)
    for _ in range(40):
        pose[:2] += rng.uniform(-5, 5, 2)
        pose[3] = rng.uniform(-np.pi, np.pi)
        depth = jnp.asarray(rng.choice([0.0, 2.0, 50.0], (8, 8)).astype(np.float32))
        g, _, _ = _update(g, jnp.asarray(pose), depth)
    valid = np.asarray(g.valid)
    assert valid.sum() > 10
    ref = _floyd(np.asarray(g.pos), np.asarray(g.adj), valid)
    got = np.asarray(g.dist)
    np.testing.assert_allclose(got[valid][:, valid], ref[valid][:, valid], rtol=1e-5)
    assert np.isinf(got[~valid]).all()
    assert np.array_equal(np.asarray(g.adj), np.asarray(g.adj).T)


def test_write_embeddings():
    g, f_idx, f_new = _update(T.init_graph(8, 2), _pose(0.0), FREE)
    f_new = f_new.at[1].set(False)
    g = T.write_embeddings(g, jnp.array([1.0, 2.0]), jnp.array([[3.0, 3], [4, 4], [5, 5]]),
                           f_idx, f_new)
    np.testing.assert_array_equal(g.emb[:4], [[1, 2], [3, 3], [0, 0], [5, 5]])


def test_fusion_without_nodes_is_ln_fhat():
    d = 8
    mod = T.TopologyFusion(d, 2, 100.0)
    f_hat = jnp.asarray(np.random.RandomState(0).randn(d), jnp.float32)
    g_empty = T.init_graph(8, d)
    params = _jit(mod.init)(jax.random.PRNGKey(0), f_hat, g_empty, _pose(0.0))
    apply = _jit(mod.apply)
    h = apply(params, f_hat, g_empty, _pose(0.0))
    ln = params["params"]["ln"]
    expected = (f_hat - f_hat.mean()) / jnp.sqrt(f_hat.var() + 1e-6) * ln["scale"] + ln["bias"]
    np.testing.assert_allclose(h, expected, atol=1e-5)  # MHA term exactly zero
    g, _, _ = _update(T.init_graph(8, d), _pose(0.0), FREE)
    g = g.replace(emb=jnp.ones_like(g.emb))
    h2 = apply(params, f_hat, g, _pose(0.0))
    assert np.isfinite(np.asarray(h2)).all() and float(jnp.abs(h2 - h).max()) > 1e-4
