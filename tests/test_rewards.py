"""Composite reward terms against hand-computed numbers."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.configs import RewardParams
from s2d_jax.rl import rewards as R

E = np.eye(4, dtype=np.float32)  # e_a, e_b, e_c, e_d orthonormal descriptors


def test_progress_reward():
    # D = max(100, 1) = 100; d̄_t = 0.5, d̄_{t+1} = 0.4 -> 1 · (0.5 − 0.4) = 0.1
    assert float(R.progress_reward(50.0, 40.0, 100.0, 1.0, 1.0)) == pytest.approx(0.1)
    # clipping: d̄ = clip(150/100) = 1, d̄_{t+1} = 0.9 -> 2 · 0.1 = 0.2
    assert float(R.progress_reward(150.0, 90.0, 100.0, 2.0, 1.0)) == pytest.approx(0.2)
    # ε_n guards a zero start distance: D = max(0, 5) = 5; (4/5 − 2/5) = 0.4
    assert float(R.progress_reward(4.0, 2.0, 0.0, 1.0, 5.0)) == pytest.approx(0.4)


def test_goal_reward():
    assert float(R.goal_reward(True, 19.0, 20.0, 3.0)) == pytest.approx(3.0)
    assert float(R.goal_reward(True, 20.0, 20.0, 3.0)) == pytest.approx(3.0)  # ≤ ε_g
    assert float(R.goal_reward(True, 20.5, 20.0, 3.0)) == 0.0
    assert float(R.goal_reward(False, 5.0, 20.0, 3.0)) == 0.0  # no STOP, no bonus


def test_deviation_update_and_penalty():
    # 40.6 > 40 + 0.5 -> counter 2 -> 3
    assert int(R.deviation_update(2, 40.0, 40.6, 0.5)) == 3
    # 40.4 ≤ 40.5 -> reset to 0
    assert int(R.deviation_update(2, 40.0, 40.4, 0.5)) == 0
    # n̄ = min(3, 4)/4 = 0.75; −2 · 0.75 · 0.5 = −0.75
    assert float(R.deviation_penalty(3, 0.5, 4, 2.0)) == pytest.approx(-0.75)
    # saturates at w: min(9, 4)/4 = 1 -> −2 · 1 · 0.5 = −1
    assert float(R.deviation_penalty(9, 0.5, 4, 2.0)) == pytest.approx(-1.0)


def test_revisit_penalty_hand():
    pos_next = jnp.array([0.0, 0.0, 10.0])
    # entry 0 matches (1 m away, same altitude, same descriptor), age 1;
    # entry 1 is 1 m away but its descriptor is orthogonal (s_vis = 0.5 < 0.9), age 3.
    pos_hist = jnp.array([[1.0, 0.0, 10.0], [0.0, 1.0, 10.0]])
    emb_hist = jnp.asarray(E[[0, 1]])
    args = (0.0 + pos_next, pos_hist, jnp.asarray(E[0]), emb_hist, jnp.array([1, 3]),
            jnp.array([True, True]))
    thr = dict(delta_r=3.0, delta_h=2.0, rho_v=0.9, mu=0.5, lam_r=2.0)
    # −λ_r e^{−0.5·1} = −2 e^{−0.5}
    assert float(R.revisit_penalty(*args, **thr)) == pytest.approx(-2.0 * math.exp(-0.5))
    # both matching: −2 (e^{−0.5} + e^{−1.5})
    both = (pos_next, pos_hist, jnp.asarray(E[0]), jnp.asarray(E[[0, 0]])) + args[4:]
    assert float(R.revisit_penalty(*both, **thr)) == pytest.approx(
        -2.0 * (math.exp(-0.5) + math.exp(-1.5)))
    # masked out -> 0
    masked = args[:5] + (jnp.array([False, True]),)
    assert float(R.revisit_penalty(*masked, **thr)) == 0.0


def test_revisit_penalty_each_test():
    thr = dict(delta_r=3.0, delta_h=2.0, rho_v=0.9, mu=0.5, lam_r=1.0)
    e = jnp.asarray(E[[0]])
    one = (jnp.array([1]), jnp.array([True]))
    # 3-D distance sqrt(2² + 2²) = 2.83 ≤ 3 -> match: −e^{−0.5}
    p = R.revisit_penalty(jnp.array([2.0, 2.0, 5.0]), jnp.zeros((1, 3)).at[0, 2].set(5.0),
                          jnp.asarray(E[0]), e, *one, **thr)
    assert float(p) == pytest.approx(-math.exp(-0.5))
    # 3-D distance sqrt(2² + 2² + 1²) = 3 -> match at the boundary (≤ δ_r)
    p = R.revisit_penalty(jnp.array([2.0, 2.0, 1.0]), jnp.zeros((1, 3)),
                          jnp.asarray(E[0]), e, *one, **thr)
    assert float(p) == pytest.approx(-math.exp(-0.5))
    # altitude gap 2.5 > δ_h = 2 although δ_r = 3 holds -> no match
    p = R.revisit_penalty(jnp.array([0.0, 0.0, 2.5]), jnp.zeros((1, 3)),
                          jnp.asarray(E[0]), e, *one, **thr)
    assert float(p) == 0.0
    # 3.5 m away -> no match
    p = R.revisit_penalty(jnp.array([3.5, 0.0, 0.0]), jnp.zeros((1, 3)),
                          jnp.asarray(E[0]), e, *one, **thr)
    assert float(p) == 0.0
    # descriptor at 60°: cos = 0.5, s_vis = 0.75 < 0.9 -> no match; with ρ_v = 0.7 -> match
    emb = jnp.array([0.5, math.sqrt(0.75), 0.0, 0.0])
    p = R.revisit_penalty(jnp.zeros(3), jnp.zeros((1, 3)), emb, e, *one, **thr)
    assert float(p) == 0.0
    p = R.revisit_penalty(jnp.zeros(3), jnp.zeros((1, 3)), emb, e, *one,
                          **{**thr, "rho_v": 0.7})
    assert float(p) == pytest.approx(-math.exp(-0.5))


def test_semantic_reward():
    # cos((1, 1), (1, 0)) = 1/√2; 0.5 / √2 = 0.35355
    r = R.semantic_reward(jnp.array([1.0, 1.0]), jnp.array([2.0, 0.0]), 0.5)
    assert float(r) == pytest.approx(0.5 / math.sqrt(2.0))


# ----------------------------------------------------------------------------- composite

W = 2
PARAMS = RewardParams(lam_p=1.0, lam_g=2.0, lam_s=0.5, lam_r=1.0, lam_c=1.0, eps_n=1.0,
                      eps_d=0.5, delta_r=3.0, delta_h=2.0, rho_v=0.9, mu=0.5)
EPS_G = 20.0  # the success radius


@functools.partial(jax.jit, static_argnames=("window", "semantic"))
def _run(pos, emb, dist, stop, txt, params, window, semantic="absolute", path_scale=1.0,
         blocked=None):
    """Scan composite_reward over a sequence: pos [T+1, 3], emb [T+1, E], dist [T+1];
    blocked [T] (None: no move blocked)."""
    rs0 = R.init_reward_state(window, emb.shape[-1], pos[0], emb[0], txt)
    blocked = jnp.zeros(stop.shape, bool) if blocked is None else blocked

    def body(rs, k):
        t = k + 1  # 0-based scan index k -> paper step t = k + 1
        rs, terms = R.composite_reward(rs, t, stop[k], dist[k], dist[k + 1], dist[0],
                                       pos[k + 1], emb[k + 1], txt, params, window, EPS_G,
                                       semantic, path_scale, blocked=blocked[k])
        return rs, (terms, rs.n_dev)

    return jax.lax.scan(body, rs0, jnp.arange(pos.shape[0] - 1))


# observation j (1-based) = row j − 1
HAND_POS = np.array([[0, 0, 10], [10, 0, 10], [12, 0, 10], [10, 0, 10], [0, 0, 10],
                     [11, 0, 10]], np.float32)
HAND_EMB = E[[0, 1, 1, 1, 0, 1]]
HAND_DIST = np.array([100, 90, 95, 97, 96, 15], np.float32)
HAND_STOP = np.array([False, False, False, False, True])


@pytest.fixture(scope="module")
def hand_sequence():
    rs, (terms, n_dev) = _run(HAND_POS, HAND_EMB, HAND_DIST, HAND_STOP, jnp.asarray(E[0]),
                              PARAMS, W)
    return rs, jax.tree.map(np.asarray, terms), np.asarray(n_dev)


def test_semantic_delta_form_on_the_hand_sequence():
    # cos(ψ_I(I_j), e_a) for j = 1..6 with descriptors a, b, b, b, a, b: 1, 0, 0, 0, 1, 0.
    # delta: λ_s (cos_{t+1} − cos_t) = 0.5 · (0−1, 0−0, 0−0, 1−0, 0−1)
    _, (terms, _) = _run(HAND_POS, HAND_EMB, HAND_DIST, HAND_STOP, jnp.asarray(E[0]), PARAMS,
                         W, "delta")
    sem = np.asarray(terms["semantic"])
    np.testing.assert_allclose(sem, [-0.5, 0.0, 0.0, 0.5, -0.5], atol=1e-6)
    # It telescopes: Σ = λ_s (cos_6 − cos_1) = 0.5 · (0 − 1)
    assert float(sem.sum()) == pytest.approx(-0.5, abs=1e-6)
    # t = 5 total: 0.81 + 2 − 0.5 − (e^{−1} + e^{−0.5})
    assert float(terms["total"][4]) == pytest.approx(
        0.81 + 2.0 - 0.5 - math.exp(-0.5) - math.exp(-1.0), abs=1e-5)


def _semantic_return(views, semantic):
    """Σ_t r_sem over a trajectory whose views are rows of ``views`` (pose and distance fixed,
    so every other term is zero or equal), with ψ_T(L) = (0.6, 0.8, 0, 0)."""
    n = views.shape[0]
    txt = jnp.asarray([0.6, 0.8, 0.0, 0.0], jnp.float32)
    pos = np.tile(np.array([[0.0, 0.0, 10.0]], np.float32), (n, 1))
    dist = np.full(n, 50.0, np.float32)
    _, (terms, _) = _run(pos, views, dist, np.zeros(n - 1, bool), txt, PARAMS, W, semantic)
    return float(np.asarray(terms["semantic"]).sum())


def test_hovering_cannot_raise_the_semantic_return():
    # Start view e_c (cos 0 with the instruction), then a view close to it (e_a: cos 0.6).
    # Reaching e_a once and hovering there 6 more steps:
    #   delta:    Σ = λ_s (cos_T − cos_1) = 0.5 (0.6 − 0) = 0.3 for either trajectory;
    #   absolute: Σ = λ_s · 0.6 per step on e_a: 0.3 once, 0.3 · 7 = 2.1 after hovering.
    direct = E[[2, 0]]
    hover = E[[2, 0, 0, 0, 0, 0, 0, 0]]
    assert _semantic_return(direct, "delta") == pytest.approx(0.3, abs=1e-6)
    assert _semantic_return(hover, "delta") == pytest.approx(0.3, abs=1e-6)
    assert _semantic_return(direct, "absolute") == pytest.approx(0.3, abs=1e-6)
    assert _semantic_return(hover, "absolute") == pytest.approx(2.1, abs=1e-5)


def test_composite_hand_sequence(hand_sequence):
    _, terms, n_dev = hand_sequence
    e1, e2 = math.exp(-0.5), math.exp(-1.0)
    # progress λ_p (d̄_t − d̄_{t+1}), D = 100: 1−.9, .9−.95, .95−.97, .97−.96, .96−.15
    np.testing.assert_allclose(terms["progress"], [0.1, -0.05, -0.02, 0.01, 0.81], atol=1e-6)
    # counter: 90<100.5 -> 0; 95>90.5 -> 1; 97>95.5 -> 2; 96≤97.5 -> 0; 15 -> 0
    np.testing.assert_array_equal(n_dev, [0, 1, 2, 0, 0])
    # deviation −λ_c min(n, 2)/2 d̄_{t+1}: t=2 −0.5·0.95, t=3 −1·0.97
    np.testing.assert_allclose(terms["deviation"], [0, -0.475, -0.97, 0, 0], atol=1e-6)
    # revisit, w = 2:
    # t=1 window ∅; t=2 window {1}: obs 3 (12,0,10) vs obs 1 (0,0,10) far -> 0;
    # t=3 window {1, 2}: obs 4 = obs 2 (age 1) -> −e^{−0.5}; obs 3 (j = t) excluded;
    # t=4 window {2, 3}: obs 5 = obs 1 but j = 1 < t_w = 2 -> 0;
    # t=5 window {3, 4}: obs 6 (11,0,10) 1 m from obs 3 (age 2) and obs 4 (age 1), same
    #     descriptor -> −(e^{−1} + e^{−0.5})
    np.testing.assert_allclose(terms["revisit"], [0, 0, -e1, 0, -(e1 + e2)], atol=1e-6)
    # semantic λ_s cos(ψ_I(I_{t+1}), e_a): only obs 5 is e_a -> 0.5 at t = 4
    np.testing.assert_allclose(terms["semantic"], [0, 0, 0, 0.5, 0], atol=1e-6)
    # goal: STOP at t = 5 with d = 15 ≤ 20 -> λ_g = 2
    np.testing.assert_allclose(terms["goal"], [0, 0, 0, 0, 2.0], atol=1e-6)
    np.testing.assert_allclose(terms["path"], terms["revisit"] + terms["deviation"], atol=1e-6)
    np.testing.assert_array_equal(terms["collision"], np.zeros(5))  # no move blocked
    total = terms["progress"] + terms["goal"] + terms["semantic"] + terms["path"]
    np.testing.assert_allclose(terms["total"], total, atol=1e-6)
    # t=5 total: 0.81 + 2 + 0 − (e^{−1} + e^{−0.5}) = 1.82555
    assert terms["total"][4] == pytest.approx(0.81 + 2.0 - e1 - e2, abs=1e-5)


def test_ring_buffer_contents(hand_sequence):
    rs, _, _ = hand_sequence
    # W = 3 slots; obs j in slot (j − 1) % 3: obs 4 -> 0, obs 5 -> 1, obs 6 -> 2
    np.testing.assert_array_equal(np.asarray(rs.step_hist), [4, 5, 6])
    np.testing.assert_allclose(np.asarray(rs.pos_hist)[2], [11, 0, 10])
    assert bool(np.all(np.asarray(rs.hist_mask)))


def test_path_terms_follow_the_paper_including_its_gaps():
    """The paper's n^dev resets when a step does not move away by more than ε_d, so a turn in
    place resets it; its altitude test keeps a 3 m vertical step (δ_h = 2 m) from being a
    revisit, while flying up and back down is one (rl/rewards.py module docstring)."""
    # Deviation: d = 100 → 104 (away, n = 1) → 104 (turn in place, n resets to 0) → 108 (n = 1)
    # −λ_c min(n, 2)/2 d̄: t=1 −1·0.5·1.0 (d̄ = clip(104/100) = 1), t=2 0, t=3 −0.5·1.0
    pos = np.tile(np.array([[0.0, 0.0, 10.0]], np.float32), (4, 1))
    pos[1:, 0] = [5.0, 5.0, 10.0]
    emb = E[[0, 1, 2, 3]]  # all views different: no revisit
    _, (terms, n_dev) = _run(pos, emb, np.array([100, 104, 104, 108], np.float32),
                             np.zeros(3, bool), jnp.asarray(E[0]), PARAMS, W)
    np.testing.assert_array_equal(np.asarray(n_dev), [1, 0, 1])
    np.testing.assert_allclose(np.asarray(terms["deviation"]), [-0.5, 0.0, -0.5], atol=1e-6)
    # Revisit: z = 10 → 13 (up 3 m) → 10 (down) → 13, the same descriptor throughout.
    # t=1: window ∅. t=2: obs 3 (z 10) vs obs 1 (z 10; j = 1, age t − j = 1): −e^{−0.5}.
    # t=3: obs 4 (z 13) vs obs 2 (z 13, age 1) −e^{−0.5}; vs obs 1: |13 − 10| = 3 > δ_h.
    pos = np.array([[0, 0, 10], [0, 0, 13], [0, 0, 10], [0, 0, 13]], np.float32)
    _, (terms, _) = _run(pos, E[[0, 0, 0, 0]], np.full(4, 50.0, np.float32),
                         np.zeros(3, bool), jnp.asarray(E[1]), PARAMS, W)
    e1 = math.exp(-0.5)
    np.testing.assert_allclose(np.asarray(terms["revisit"]), [0.0, -e1, -e1], atol=1e-6)


def test_episode_path_form_on_the_hand_sequence():
    """path_scale = 1/T (TrainConfig.path_reward = "episode") divides both path penalties
    and nothing else: the hand sequence above at T = 5."""
    _, (terms, _) = _run(HAND_POS, HAND_EMB, HAND_DIST, HAND_STOP, jnp.asarray(E[0]), PARAMS,
                         W, "absolute", 1.0 / 5)
    terms = jax.tree.map(np.asarray, terms)
    e1, e2 = math.exp(-0.5), math.exp(-1.0)
    # deviation [0, −0.475, −0.97, 0, 0] / 5; revisit [0, 0, −e^{−0.5}, 0, −(e^{−1} + e^{−0.5})] / 5
    np.testing.assert_allclose(terms["deviation"], [0, -0.095, -0.194, 0, 0], atol=1e-6)
    np.testing.assert_allclose(terms["revisit"], [0, 0, -e1 / 5, 0, -(e1 + e2) / 5], atol=1e-6)
    # the other terms are those of the step form
    np.testing.assert_allclose(terms["progress"], [0.1, -0.05, -0.02, 0.01, 0.81], atol=1e-6)
    np.testing.assert_allclose(terms["semantic"], [0, 0, 0, 0.5, 0], atol=1e-6)
    np.testing.assert_allclose(terms["goal"], [0, 0, 0, 0, 2.0], atol=1e-6)


def test_episode_path_form_keeps_a_long_flight_bounded():
    """200 steps straight away from the goal, 5 m a step (no revisit: δ_r = 3 m). With
    d̄ clipped at 1 and w = 2 the counter's n̄ is 0.5 at t = 1 and 1 after, so the step
    form's deviation sum is −λ_c (0.5 + 199) = −199.5; divided by T = 200 it is −0.9975,
    inside the bound −λ_c = −1 for any horizon."""
    t = 200
    pos = np.zeros((t + 1, 3), np.float32)
    pos[:, 0] = 5.0 * np.arange(t + 1)
    pos[:, 2] = 10.0
    emb = np.repeat(E[:1], t + 1, axis=0)
    dist = (100.0 + 5.0 * np.arange(t + 1)).astype(np.float32)
    args = (pos, emb, dist, np.zeros(t, bool), jnp.asarray(E[1]), PARAMS, W, "absolute")
    step_sum = float(np.asarray(_run(*args)[1][0]["path"]).sum())
    episode_sum = float(np.asarray(_run(*args, 1.0 / t)[1][0]["path"]).sum())
    assert step_sum == pytest.approx(-199.5, abs=1e-3)
    assert episode_sum == pytest.approx(-0.9975, abs=1e-5)


def test_step_reward_binds_the_path_scale():
    from s2d_jax.configs import preset
    from s2d_jax.rl.grpo_step import step_reward

    cfg = preset("smoke")  # GRPO horizon 12
    assert step_reward(cfg).keywords["path_scale"] == 1.0
    episode = dataclasses.replace(cfg, path_reward="episode")
    assert step_reward(episode).keywords["path_scale"] == pytest.approx(1 / 12)


def test_collision_term_charges_each_blocked_move_and_nothing_else():
    """λ_col = 0.25 (not a paper term, default 0). Start (0, 0, 10) at d = 100; step 1 flies
    5 m toward the goal (d 95); steps 2 and 3 are blocked moves: the pose and d stay. All
    views differ (no revisit).
    progress λ_p (d̄_t − d̄_{t+1}), D = 100: 1 − 0.95 = 0.05, then 0, 0;
    deviation: 95 ≤ 100.5, 95 ≤ 95.5, 95 ≤ 95.5 -> n stays 0 -> 0;
    collision −λ_col per blocked move: 0, −0.25, −0.25; total = progress + collision."""
    pos = np.array([[0, 0, 10], [5, 0, 10], [5, 0, 10], [5, 0, 10]], np.float32)
    dist = np.array([100, 95, 95, 95], np.float32)
    blocked = jnp.array([False, True, True])
    args = (pos, E[[0, 1, 2, 3]], dist, np.zeros(3, bool), jnp.asarray(E[0]))
    _, (terms, n_dev) = _run(*args, PARAMS.replace(lam_col=0.25), W, blocked=blocked)
    terms = jax.tree.map(np.asarray, terms)
    np.testing.assert_allclose(terms["collision"], [0.0, -0.25, -0.25], atol=1e-7)
    np.testing.assert_allclose(terms["progress"], [0.05, 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(n_dev), [0, 0, 0])
    np.testing.assert_allclose(terms["path"], [0.0, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(terms["total"], [0.05, -0.25, -0.25], atol=1e-6)
    # The paper's terms alone (λ_col = 0, the default): the blocked moves cost nothing.
    _, (free, _) = _run(*args, PARAMS, W, blocked=blocked)
    np.testing.assert_allclose(np.asarray(free["collision"]), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(free["total"]), [0.05, 0.0, 0.0], atol=1e-6)


def test_composite_first_steps_window():
    # obs 2 = obs 1: t = 1 has an empty window -> 0; t = 2 with obs 3 = obs 1 = obs 2:
    # window {1} (age 1) -> −e^{−0.5}; obs 2 is j = t and excluded.
    pos = np.zeros((3, 3), np.float32)
    emb = E[[0, 0, 0]]
    dist = np.array([50, 50, 50], np.float32)
    _, (terms, _) = _run(pos, emb, dist, np.zeros(2, bool), jnp.asarray(E[1]), PARAMS, W)
    np.testing.assert_allclose(np.asarray(terms["revisit"]), [0, -math.exp(-0.5)], atol=1e-6)


def test_composite_vmaps_over_params():
    pos = np.zeros((3, 3), np.float32)
    emb = E[[0, 0, 0]]
    dist = np.array([50, 50, 50], np.float32)
    lam_r = jnp.array([1.0, 3.0])
    batched = jax.vmap(lambda lr: _run(pos, emb, dist, np.zeros(2, bool), jnp.asarray(E[1]),
                                       PARAMS.replace(lam_r=lr), W)[1][0]["revisit"])(lam_r)
    np.testing.assert_allclose(np.asarray(batched)[:, 1], [-math.exp(-0.5),
                                                           -3 * math.exp(-0.5)], atol=1e-6)


def test_bad_window():
    with pytest.raises(ValueError, match="window"):
        R.init_reward_state(0, 4, jnp.zeros(3), jnp.zeros(4), jnp.zeros(4))
