"""LOC: stagnation, frontier scoring and the LOC cue against hand numbers."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.models import loc as L
from s2d_jax.models import topology as T

FAST = {"xla_backend_optimization_level": 0}  # tiny programs: compile time dominates
_jit = functools.partial(jax.jit, compiler_options=FAST)


def test_select_frontier_hand_scores():
    # ē = (1, 0). Frontier = nodes 0, 1, 2 (node 3 is explored, not a frontier).
    # cos: e0 = (1, 0) -> 1, e1 = (0, 1) -> 0, e2 = (−1, 0) -> −1  =>  s̄ = 1, 0.5, 0.
    # d_G = 10, 4, 2 (node 3: 0, ignored) -> d_min = 2, d_max = 10:
    # d̄ = 8/8, 2/8, 0/8 = 1, 0.25, 0  =>  score = 0, 0.25, 0  =>  v* = 1.
    emb = jnp.array([[1.0, 0], [0, 1], [-1, 0], [1, 0]])
    dist = jnp.array([10.0, 4, 2, 0])
    mask = jnp.array([True, True, True, False])
    idx, valid = L.select_frontier(emb, jnp.array([1.0, 0]), dist, mask)
    assert int(idx) == 1 and bool(valid)
    # scaled ē and embeddings (cosine is scale-free) and d_G = 3, 4, 2: d_min 2, d_max 4
    # -> d̄ = 0.5, 1, 0; score = 1 − 0.5 = 0.5, 0.5 − 1 = −0.5, 0 − 0 = 0 -> v* = 0.
    idx, _ = L.select_frontier(3 * emb, jnp.array([5.0, 0]), jnp.array([3.0, 4, 2, 0]), mask)
    assert int(idx) == 0


def test_select_frontier_single_and_empty():
    emb = jnp.array([[1.0, 0], [0, 1]])
    # one frontier node: d_min = d_max -> d̄ = 0/(0 + ε) = 0; it is selected
    idx, valid = L.select_frontier(emb, jnp.array([1.0, 0]), jnp.array([5.0, 7.0]),
                                   jnp.array([False, True]))
    assert int(idx) == 1 and bool(valid)
    idx, valid = L.select_frontier(emb, jnp.array([1.0, 0]), jnp.array([jnp.inf, 7.0]),
                                   jnp.zeros(2, bool))
    assert not bool(valid) and int(idx) == 0


def test_stagnation_hand_sequence():
    # Δ = 3; explored counts per step t = 0..8: 1 1 1 1 2 2 2 2 3.
    # stagnant iff t ≥ 3 and count(t) == count(t − 3):
    # t=3: 1 == 1 yes; t=4: 2 vs 1 no; t=5: 2 vs 1 no; t=6: 2 vs 1 no; t=7: 2 == 2 yes;
    # t=8: 3 vs 2 no. (t < 3: never.)
    counts = [1, 1, 1, 1, 2, 2, 2, 2, 3]
    expected = [False, False, False, True, False, False, False, True, False]
    ring = L.init_ring(3)
    upd = jax.jit(L.stagnation_update)
    got = []
    for t, c in enumerate(counts):
        ring, s = upd(ring, jnp.int32(t), jnp.int32(c))
        got.append(bool(s))
    assert got == expected


# Node embeddings of the star graph below, against ē = (1, 0, 0, 0):
# node 0 (current, explored) cos 1; node 1 cos 1; node 2 cos −0.5 (|e| = 2); node 3 cos 0.8;
# nodes 4, 5 (not in the graph) cos 1.
NODE_EMB = np.array([[1.0, 0, 0, 0], [2, 0, 0, 0], [-1, 0, np.sqrt(3.0), 0], [0.8, 0.6, 0, 0],
                     [1, 0, 0, 0], [1, 0, 0, 0]])


@pytest.fixture(scope="module")
def graph_and_module():
    # a star: explored node 0 (current) linked to frontiers 1, 2, 3 at 6, 4, 5 m
    v = 6
    adj = np.zeros((v, v), bool)
    adj[0, 1:4] = adj[1:4, 0] = True
    dist = np.full((v, v), np.inf, np.float32)
    edge = np.array([0.0, 6, 4, 5])
    dist[:4, :4] = edge[:, None] + edge[None, :]
    np.fill_diagonal(dist[:4, :4], 0.0)
    g = T.init_graph(v, 4).replace(
        pos=jnp.array([[0.0, 0, 0], [6, 0, 0], [0, 4, 0], [0, -5, 0], [0, 0, 0], [0, 0, 0]]),
        emb=jnp.asarray(NODE_EMB, jnp.float32),
        valid=jnp.arange(v) < 4, explored=jnp.arange(v) == 0, adj=jnp.asarray(adj),
        dist=jnp.asarray(dist), count=jnp.int32(4))
    mod = L.LocModule(4, 100.0)
    params = _jit(mod.init)(jax.random.PRNGKey(0), g, jnp.ones(4), jnp.zeros(4), True)
    return g, params


def _gelu(x):  # flax's nn.gelu: the tanh approximation
    return 0.5 * x * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x**3)))


def test_loc_cue_only_when_stagnant_with_frontier(graph_and_module):
    g, params = graph_and_module
    e_bar = jnp.array([1.0, 0.0, 0.0, 0.0])
    apply = _jit(L.LocModule(4, 100.0).apply)
    e_loc, active, target = apply(params, g, e_bar, jnp.zeros(4), True)
    # Frontier = nodes 1, 2, 3 (node 0 is explored, 4 and 5 are not in the graph).
    # d_G(0, v) = 6, 4, 5 -> d_min = 4, d_max = 6, d̄ = 2/2, 0/2, 1/2 = 1, 0, 0.5;
    # s̄ = (1 + cos)/2 = (1 + 1)/2, (1 − 0.5)/2, (1 + 0.8)/2 = 1, 0.25, 0.9;
    # score = s̄ − d̄ = 0, 0.25, 0.4 -> v* = 3: neither the nearest (2) nor the most
    # similar (1), nor the explored current node 0 (cos 1, d 0).
    assert bool(active) and int(target) == 3
    # e_loc = Enc_loc(v*) = W2 gelu(W1 f + b1) + b2 over f = e_3 ‖ (pos_3 − pose) / 100 in
    # the body frame (yaw 0: (0, −5, 0) / 100) ‖ d_G(0, 3) / 100 = 5 / 100.
    p = jax.tree.map(np.asarray, params["params"])
    f = np.concatenate([NODE_EMB[3], [0.0, -0.05, 0.0], [0.05]])
    want = _gelu(f @ p["enc1"]["kernel"] + p["enc1"]["bias"]) @ p["enc2"]["kernel"]
    want = want + p["enc2"]["bias"]
    np.testing.assert_allclose(np.asarray(e_loc), want, rtol=1e-5, atol=1e-6)
    assert np.abs(want).max() > 1e-3
    e_loc, active, target = apply(params, g, e_bar, jnp.zeros(4), False)  # not stagnant
    assert not bool(active) and int(target) == -1
    np.testing.assert_array_equal(e_loc, np.zeros(4))
    explored = g.replace(explored=g.valid)  # no frontier left
    e_loc, active, _ = apply(params, explored, e_bar, jnp.zeros(4), True)
    assert not bool(active)
    np.testing.assert_array_equal(e_loc, np.zeros(4))
    off = L.LocModule(4, 100.0, enabled=False)  # loc=False ablation: zeros always
    e_loc, active, _ = _jit(off.apply)(params, g, e_bar, jnp.zeros(4), True)
    assert not bool(active)
    np.testing.assert_array_equal(e_loc, np.zeros(4))


@pytest.mark.parametrize("name,window", [("quick", None), ("aerialvln", 12)])
def test_the_experts_own_flight_rarely_trips_stagnation(name, window):
    """I_loc (no newly explored node in Δ steps) means the agent is stuck, not that it is
    turning, when Δ exceeds a corner's turns in place: the route expert, flying every
    episode to its goal, trips it less than once in two episodes — `quick` at its preset's
    Δ = 6 (30° turns), aerialvln at Δ = 12 (15° turns: a right-angle corner is 6 steps in
    place, and at the preset's Δ = 6 the expert trips it 9.75 times an episode, which the
    preset accepts for the SR it measured: configs.AERIALVLN_STAGNATION). The policy runs
    beside the expert (β = 0: the expert flies), so the counts are LOC's own, on the
    preset's graph (V_max, δ); views and d_h are shrunk, which the graph does not read."""
    from s2d_jax.configs import apply_overrides, preset
    from s2d_jax.envs import splits
    from s2d_jax.rl import rollout
    from s2d_jax.rl.train import make_train

    overrides = {"env.camera.width": 16, "env.camera.height": 16, "model.d_h": 32,
                 "perception": "oracle"}
    if window is not None:
        overrides["model.stagnation_window"] = window
    cfg = apply_overrides(preset(name), overrides)
    tr = make_train(cfg)
    agent = rollout.policy_agent(tr.policy, tr.init_params(jax.random.PRNGKey(0)), "greedy",
                                 expert_preset=cfg.env.preset, beta=0.0)
    eps = splits.make_split("val_unseen", 16, cfg.env)
    per = jax.device_get(jax.jit(lambda e, k: tr.evaluate_agent(agent, e, k))(
        eps, jax.random.PRNGKey(1)))
    assert np.all(per["success"] > 0.5)  # the expert's flights: every one reaches its goal
    assert float(np.mean(per["stagnant_steps"])) < 0.5, per["stagnant_steps"]


def test_evaluation_counts_loc_steps_standing_still_by_hand():
    """rl/evaluation.loc_activity on a hand-made rollout, Δ = 2 (T 6, B 2).

    Episode 0 starts at (0, 0); the poses after each action are (3,0) (3,0) (3,0) (3,0)
    (6,0) (6,0): actions 0 and 4 move it 3 m, the others (turns, a climb) do not.
    LOC acts at t = 2..5. The Δ actions before t are t-2, t-1: at t=2 actions 0, 1 (one
    move), t=3 actions 1, 2 (none), t=4 actions 2, 3 (none), t=5 actions 3, 4 (one move)
    -> 4 LOC steps, 2 of them standing still. I_loc is also set at t = 1 -> 5 stagnant.
    Episode 1 starts at (10, 10) and is live for 3 actions; a 0.4 m drift at action 1 is
    below STILL_EPS (0.5 m), so at t=2 (actions 0, 1) it stood still. LOC acts at t = 2, 3,
    4, but t = 3 and 4 are after the episode ended -> 1 LOC step, 1 standing still."""
    from s2d_jax.rl import evaluation as E
    from s2d_jax.rl.rollout import Rollout, Transition

    x0 = [3, 3, 3, 3, 6, 6]
    x1 = [10, 10.4, 10.4, 10.4, 10.4, 10.4]
    pose = np.zeros((6, 2, 4), np.float32)
    pose[:, 0, 0], pose[:, 1, 0], pose[:, 1, 1] = x0, x1, 10.0
    active = np.array([[0, 0], [0, 0], [1, 1], [1, 1], [1, 1], [1, 0]], bool)
    stagnant = active.copy()
    stagnant[1, 0] = True
    mask = np.array([[1, 1], [1, 1], [1, 1], [1, 0], [1, 0], [1, 0]], bool)
    tr = Transition(obs=None, action=None, label=None, logits=None, mask=jnp.asarray(mask),
                    pose=jnp.asarray(pose), dist=None, blocked=None, extras={},
                    aux={"loc_active": jnp.asarray(active),
                         "loc_stagnant": jnp.asarray(stagnant)})
    start = jnp.array([[0.0, 0, 5, 0], [10, 10, 5, 0]])
    out = jax.device_get(E.loc_activity(Rollout(tr, start, None, None), window=2))
    np.testing.assert_array_equal(out["loc_steps"], [4, 1])
    np.testing.assert_array_equal(out["stagnant_steps"], [5, 1])
    np.testing.assert_array_equal(out["loc_still_steps"], [2, 1])
