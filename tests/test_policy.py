"""The full S2D policy: carry over 100 steps, compile-once, gradients, LOC ablation, bf16."""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.configs import CameraConfig, EnvConfig, ModelConfig, PerceptionConfig
from s2d_jax.envs import spec_from_config
from s2d_jax.interface import DESC_DIM, Grounding, Observation, Proposals
from s2d_jax.models import policy as P
from s2d_jax.rl.tracing import count_compiles

ENV = EnvConfig(camera=CameraConfig(width=16, height=16),
                perception=PerceptionConfig(k_max=3, m_max=2))
SPEC = spec_from_config(ENV)
MC = ModelConfig(d_h=16, num_heads=2, history=3, max_nodes=32, stagnation_window=3,
                 decoder_layers=1, lm_dim=16, cnn_width=4, vocab_size=64, prompt_len=28)
T, K, M, N = 100, 3, 2, 10
# Tiny programs: XLA's backend optimisations cost more compile time than they save here.
FAST = {"xla_backend_optimization_level": 0}
_jit = functools.partial(jax.jit, compiler_options=FAST)


def _trajectory():
    """Fly forward δ = 6 m a step (t < 8), hover (8 ≤ t < 40: stagnation), fly on."""
    x = np.concatenate([6.0 * np.arange(8), np.full(32, 42.0), 42.0 + 6.0 * np.arange(1, 61)])
    return np.stack([x, 0.3 * np.sin(np.arange(T)), np.full(T, 10.0), np.zeros(T)], 1)


def make_obs_seq(seed=0) -> Observation:
    """[T, ...] synthetic observations; no valid proposal at t < 2."""
    r = np.random.RandomState(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    depth = r.uniform(8.0, 60.0, (T, 16, 16))
    depth[r.rand(T, 16, 16) < 0.2] = 0.0
    box = np.sort(r.randint(0, 17, (T, K, 2, 2)), axis=2).transpose(0, 1, 3, 2).reshape(T, K, 4)
    pvalid = (r.rand(T, K) < 0.7) & (np.arange(T) >= 2)[:, None]
    return Observation(
        rgb=f32(r.rand(T, 16, 16, 3)), depth=f32(depth), pose_est=f32(_trajectory()),
        proposals=Proposals(box=jnp.asarray(box), desc=f32(r.rand(T, K, DESC_DIM)),
                            valid=jnp.asarray(pvalid)),
        grounding=Grounding(category=jnp.asarray(r.randint(1, 12, (T, M))),
                            color=jnp.asarray(r.randint(0, 8, (T, M))),
                            box=jnp.asarray(box[:, :M]), valid=jnp.asarray(r.rand(T, M) < 0.7)),
        tokens=jnp.asarray(np.tile(r.randint(0, 64, N), (T, 1))),
        token_mask=jnp.asarray(np.tile(np.arange(N) < 7, (T, 1))),
        step=jnp.arange(T, dtype=jnp.int32))


def _first(tree):
    return jax.tree_util.tree_map(lambda x: x[0], tree)


def _rollout(policy, params, obs_seq):
    """-> carry0, carries [T, ...] (after each step), logits [T, A], aux [T, ...]."""
    carry0 = policy.initial_carry(params, _first(obs_seq))

    def body(c, o):
        c, logits, aux = policy.step(params, c, o)
        return c, (c, logits, aux)

    _, (carries, logits, aux) = jax.lax.scan(body, carry0, obs_seq)
    return carry0, carries, logits, aux


def _at(tree, *ts):
    return jax.tree_util.tree_map(lambda x: jnp.stack([x[t] for t in ts]), tree)


@pytest.fixture(scope="module")
def base():
    policy = P.make_policy(MC, SPEC)
    obs = make_obs_seq()
    # an RBG key compiles the initialisers much faster than threefry on CPU
    params = _jit(policy.init)(jax.random.key(0, impl="rbg"), _first(obs))
    chex.clear_trace_counter()
    def base_rollout(params, obs_seq):
        return _rollout(policy, params, obs_seq)

    rollout = _jit(chex.assert_max_traces(base_rollout, n=1))
    return policy, params, obs, rollout(params, obs), rollout


def test_carry_keeps_shapes_and_dtypes_over_100_steps(base):
    policy, params, _, (carry0, carries, logits, aux), _ = base
    carry = jax.tree_util.tree_map(lambda x: x[-1], carries)
    chex.assert_trees_all_equal_shapes_and_dtypes(carry0, carry)
    assert logits.shape == (T, policy.num_actions) and logits.dtype == jnp.float32
    assert np.isfinite(np.asarray(logits)).all()
    assert int(carry.t) == T and 1 < int(carry.graph.count) <= MC.max_nodes
    a = np.asarray(aux["alpha"])  # [T, H]: zero at t = 0, then sums to 1 over valid frames
    np.testing.assert_allclose(a.sum(1), [0.0] + [1.0] * (T - 1), atol=1e-5)
    kv = np.asarray(aux["key_valid"])
    assert kv[0].tolist() == [False, False] and kv[1].tolist() == [True, False] and kv[2:].all()
    assert aux["eta"].shape == (T, K) and aux["prompt"].shape == (T, MC.prompt_len)
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(params))


def test_step_compiles_once(base):
    _, params, _, first, rollout = base
    other = make_obs_seq(seed=1)  # new values, same shapes: no retrace, no recompile
    with count_compiles() as compiles:  # assert_max_traces(n=1) raises on a retrace
        logits = rollout(params, other)[2]
    assert not compiles, compiles  # nor a compilation
    assert float(jnp.abs(logits - first[2]).max()) > 1e-4


def test_loc_fires_while_hovering(base):
    aux = base[3][3]
    active = np.asarray(aux["loc_active"])
    # each flying step snaps onto the previous step's forward frontier (a newly explored
    # node); hovering from t = 8 explores nothing: count(t) == count(t − 3) from t = 10 on
    assert not active[:10].any() and active[10:40].all()
    assert (np.asarray(aux["loc_target"])[active] >= 0).all()


def test_ablation_loc_changes_only_the_loc_cue(base):
    # one batched step of the loc=False policy from the carries before t = 5 (flying, LOC
    # inactive) and t = 20 (hovering, active): e_loc = 0, so logits match the full policy
    # at t = 5 and differ at t = 20; the carry it produces is the full policy's.
    policy, params, obs, (_, carries, logits_full, aux_full), _ = base
    assert not bool(aux_full["loc_active"][5]) and bool(aux_full["loc_active"][20])
    off = P.make_policy(dataclasses.replace(MC, loc=False), SPEC)
    step = _jit(P.policy_step_batched, static_argnums=0)
    carry, logits, aux = step(off, params, _at(carries, 4, 19), _at(obs, 5, 20))
    assert not np.asarray(aux["loc_active"]).any()
    np.testing.assert_allclose(logits[0], logits_full[5], atol=1e-5)
    assert float(jnp.abs(logits[1] - logits_full[20]).max()) > 1e-4
    chex.assert_trees_all_close(carry, _at(carries, 5, 20), atol=1e-5)


def test_relevance_retention_in_the_policy(base):
    # history_retention="relevance" beside the newest frame (R = 1), same parameters: the
    # buffer (H = 3) fills in order, so steps t <= 3 see the ring's history and give its
    # logits; from the push at t = 3 on it keeps other frames than the ring's last three,
    # and the frame just pushed is always among them.
    policy, params, obs, (_, carries_ring, logits_ring, aux_ring), _ = base
    rel = P.make_policy(dataclasses.replace(MC, history_retention="relevance",
                                            history_recent=1), SPEC)
    _, carries, logits, aux = _jit(functools.partial(_rollout, rel))(params, obs)
    np.testing.assert_allclose(logits[:4], logits_ring[:4], atol=1e-5)
    steps, ring = np.asarray(carries.hist.step), np.asarray(carries_ring.hist.step)
    assert all(t in steps[t] for t in range(T))  # the newest frame is kept
    assert (np.sort(steps, 1) != np.sort(ring, 1)).any(1)[3:].mean() > 0.5
    assert float(jnp.abs(logits[4:] - logits_ring[4:]).max()) > 1e-4
    # the recorded key frames' times are frames the buffer held at that step (before the
    # step's own push), under either rule
    for buf_steps, a in ((steps, aux), (ring, aux_ring)):
        held = np.concatenate([np.full((1, MC.history), -1), buf_steps[:-1]])
        ks, kv = np.asarray(a["key_step"]), np.asarray(a["key_valid"])
        assert all(set(ks[t][kv[t]]) <= set(held[t]) for t in range(T))
    # the ring's slot s holds frame t − 1 − ((t − 1 − s) mod H) at step t (H = 3)
    t = np.arange(1, T)[:, None]
    idx = np.asarray(aux_ring["key_idx"])[1:]
    want = t - 1 - ((t - 1 - idx) % MC.history)
    kv = np.asarray(aux_ring["key_valid"])[1:]
    np.testing.assert_array_equal(np.asarray(aux_ring["key_step"])[1:][kv], want[kv])


def test_gradients_finite(base):
    policy, params, obs, (_, carries, _, _), _ = base
    carry = jax.tree_util.tree_map(lambda x: x[19], carries)  # full buffer, LOC active
    o = jax.tree_util.tree_map(lambda x: x[20], obs)

    def loss(p):
        logits = policy.step(p, carry, o)[1]
        return -jax.nn.log_softmax(logits)[1]

    grads = _jit(jax.grad(loss))(params)
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree_util.tree_leaves(grads))
    # (node_proj and frontier_bias reach the logits through later steps only)
    for part in ("vision", "grounding", "topology", "dta", "loc", "decoder"):
        norm = sum(float(jnp.sum(g**2)) for g in jax.tree_util.tree_leaves(grads[part]))
        assert norm > 0, part


def test_stored_replay_matches_the_recurrent_one_at_rollout_params(base):
    """bc.stored_logits evaluates all T steps at once from the carries recorded before each
    step; with the rollout's parameters it reproduces the recurrent logits at every step."""
    from s2d_jax.rl import bc

    policy, params, obs, (carry0, carries, logits, aux), rollout = base
    before = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b[:-1]]),
                                    carry0, carries)  # carry before step t, [T, ...]
    batch1 = lambda tree: jax.tree_util.tree_map(lambda x: x[:, None], tree)  # [T, 1, ...]
    stored = _jit(lambda p: bc.stored_logits(policy, p, batch1(before), batch1(obs))[:, 0])
    np.testing.assert_allclose(stored(params), logits, atol=1e-4)
    # The rollout's φ (aux) in place of the recomputed one: the same logits, and the view's
    # geometry really is what the step computed (boxes with depth are valid, φ bounded).
    view = batch1((aux["phi"], aux["phi_ok"]))
    cached = _jit(lambda p: bc.stored_logits(policy, p, batch1(before), batch1(obs), view))
    np.testing.assert_allclose(cached(params)[:, 0], stored(params), atol=1e-6)
    assert aux["phi"].shape[-1] == 5 and np.asarray(aux["phi_ok"]).any()
    replayed = _jit(lambda p: bc.replay_logits(policy, p, batch1(obs), view)[:, 0])
    np.testing.assert_allclose(replayed(params), logits, atol=1e-4)  # recurrent, cached φ
    # Other parameters: step 0 (empty history and graph) still agrees; later steps read the
    # history the rollout's parameters wrote, which the recurrent replay recomputes.
    other = jax.tree_util.tree_map(lambda x: x * 1.5, params)
    s, r = np.asarray(stored(other)), np.asarray(rollout(other, obs)[2])
    np.testing.assert_allclose(s[0], r[0], atol=1e-4)
    assert np.abs(s[1:] - r[1:]).max() > 1e-3


def _primitives(jaxpr, inside_scan=False, found=None):
    """{(primitive name, inside a scan's body)} over ``jaxpr`` and every jaxpr nested in it."""
    found = set() if found is None else found
    for eqn in jaxpr.eqns:
        found.add((eqn.primitive.name, inside_scan))
        for v in eqn.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(sub, "jaxpr", sub)  # ClosedJaxpr -> Jaxpr
                if hasattr(inner, "eqns"):
                    _primitives(inner, inside_scan or eqn.primitive.name == "scan", found)
    return found


def test_replay_perceives_all_frames_before_its_scan(base):
    """bc.replay_logits runs each frame's perception (ψ_I's convolutions, the boxes' depth
    sort, the grounding) for all T frames before its sequential scan, and its loss and
    gradient are those of stepping the policy frame by frame with perception inside every
    step (_rollout), under parameters other than the fixture's."""
    from s2d_jax.rl import bc

    policy, params, obs, _, _ = base
    tt = 24  # past t = 10, where LOC starts firing on this trajectory
    seq = jax.tree_util.tree_map(lambda x: x[:tt], obs)
    other = jax.tree_util.tree_map(lambda x: x * 1.5, params)
    labels = jnp.arange(tt) % policy.num_actions

    def nll(logits):  # [tt, A] -> mean NLL of the fixed labels
        return -jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(logits), labels[:, None], 1))

    batch1 = lambda tree: jax.tree_util.tree_map(lambda x: x[:, None], tree)  # [T, 1, ...]
    replayed = lambda p: nll(bc.replay_logits(policy, p, batch1(seq))[:, 0])
    stepped = lambda p: nll(_rollout(policy, p, seq)[2])
    prims = _primitives(jax.make_jaxpr(replayed)(other).jaxpr)
    for name in ("conv_general_dilated", "sort"):
        assert (name, False) in prims and (name, True) not in prims, name
    assert ("conv_general_dilated", True) in _primitives(jax.make_jaxpr(stepped)(other).jaxpr)
    (l_r, g_r), (l_s, g_s) = (_jit(jax.value_and_grad(f))(other) for f in (replayed, stepped))
    np.testing.assert_allclose(float(l_r), float(l_s), rtol=1e-5)
    assert float(l_s) > 0.5  # a real loss: not saturated at 0
    # float32 sums in another order: a few of 10^5 entries differ by up to 9e-6
    chex.assert_trees_all_close(g_r, g_s, rtol=1e-3, atol=1e-5)


def test_truncated_replay_from_a_recorded_carry(base):
    """bc.replay_from, started at step k from the carry recorded before it (its instruction
    encoding recomputed by bc.with_instruction), reproduces the rollout's logits from k on
    and ends with its last carry. Under other parameters its first step is the stored
    replay's (the same carry, the same step) and its later steps are not: it recomputes
    the history from k on, where the stored replay reads the recorded one."""
    from s2d_jax.rl import bc

    policy, params, obs, (carry0, carries, logits, _), _ = base
    before = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b[:-1]]),
                                    carry0, carries)
    batch1 = lambda tree: jax.tree_util.tree_map(lambda x: x[:, None], tree)  # [T, 1, ...]
    k = 6
    tail = jax.tree_util.tree_map(lambda x: x[k:, None], obs)
    start = jax.tree_util.tree_map(lambda x: x[k][None], before)  # [1, ...]

    def truncated(p):
        c = bc.with_instruction(policy, p, start, jax.tree_util.tree_map(lambda x: x[0], tail))
        out, end = bc.replay_from(policy, p, c, tail)
        return out[:, 0], end

    out, end = _jit(truncated)(params)
    np.testing.assert_allclose(out, logits[k:], atol=1e-4)
    chex.assert_trees_all_close(jax.tree_util.tree_map(lambda x: x[0], end),
                                jax.tree_util.tree_map(lambda x: x[-1], carries), atol=1e-4)
    other = jax.tree_util.tree_map(lambda x: x * 1.5, params)
    t_other = np.asarray(_jit(truncated)(other)[0])
    s_other = np.asarray(_jit(lambda p: bc.stored_logits(policy, p, batch1(before),
                                                         batch1(obs))[:, 0])(other))[k:]
    np.testing.assert_allclose(t_other[0], s_other[0], atol=1e-4)
    assert np.abs(t_other[1:] - s_other[1:]).max() > 1e-3


def test_agent_records_the_carry_before_its_step(base):
    """policy_agent(record_carry=True) puts the carry the step *started from* in aux."""
    from types import SimpleNamespace

    from s2d_jax.rl import rollout as R

    policy, params, obs, (carry0, carries, logits, _), _ = base
    agent = R.policy_agent(policy, params, "greedy", record_carry=True)
    batch1 = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)  # [1, ...]
    at = lambda tree, t: jax.tree_util.tree_map(lambda x: x[t], tree)
    act = _jit(lambda c, o: agent.act((c, None), SimpleNamespace(obs=o), jax.random.key(0,
                                                                       impl="rbg"))[1])
    out = act(batch1(at(carries, 4)), batch1(at(obs, 5)))  # step t = 5 from the carry after t = 4
    chex.assert_trees_all_close(out.aux["carry"], batch1(at(carries, 4)))
    np.testing.assert_allclose(out.logits[0], logits[5], atol=1e-5)


def test_batched_bfloat16_step(base):
    _, params, obs, (carry0, _, logits_f32, _), _ = base
    bf16 = P.make_policy(dataclasses.replace(MC, compute_dtype="bfloat16"), SPEC)
    pair = jax.tree_util.tree_map(lambda a, b: jnp.stack([a[0], b[0]]), obs, make_obs_seq(1))

    @_jit
    def first_step(params, pair):
        carry = jax.vmap(bf16.initial_carry, in_axes=(None, 0))(params, pair)
        return (carry,) + P.policy_step_batched(bf16, params, carry, pair)[:2]

    carry, out, logits = first_step(params, pair)
    chex.assert_trees_all_equal_shapes_and_dtypes(carry, out)
    assert out.hist.h.dtype == jnp.bfloat16 and logits.dtype == jnp.float32
    assert logits.shape == (2, bf16.num_actions) and np.isfinite(np.asarray(logits)).all()
    np.testing.assert_allclose(logits[0], logits_f32[0], atol=0.1)  # bf16 vs fp32, step 0
    assert float(jnp.abs(logits[0] - logits[1]).max()) > 1e-3


@pytest.mark.parametrize("field,value", [
    ("prompt_len", 20), ("compute_dtype", "float16"), ("d_h", 15),
    ("frontier_bearing_deg", 50.0), ("key_frames", 5)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        P.make_policy(dataclasses.replace(MC, **{field: value}), SPEC)


def test_param_count(base):
    params = base[1]
    assert P.param_count(params) == sum(int(np.prod(x.shape))
                                        for x in jax.tree_util.tree_leaves(params))
