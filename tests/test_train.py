"""Trainer: compiled once, learns, skips non-finite updates, checkpoints round-trip; seeds
and reward weights are arguments of the compiled steps (vmap over them, no retrace)."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.configs import apply_overrides, preset
from s2d_jax.envs import language, splits
from s2d_jax.envs.metrics import summarize
from s2d_jax.rl import batch_env, clip
from s2d_jax.rl.checkpoint import Checkpointer
from s2d_jax.rl.grpo_step import grpo_knobs
from s2d_jax.rl.tracing import count_compiles
from s2d_jax.rl.train import make_train
from s2d_jax.rl.train_state import TrainState, guarded_update, make_optimizer

# The smoke preset (16×16 views, d_h 32, BC batch 8 over a 24-step horizon, GRPO 2 groups × 2
# trajectories), the configuration of tests/test_main_job.py: both modules use the session's
# trainer (conftest.py), so these tests reuse the steps the main-job run compiled.
CFG = apply_overrides(preset("smoke"), {"eval.splits": "val_unseen"})
BC_STEPS = 200  # more than the preset's: the tests drive bc_step themselves
N_EVAL = 192  # evaluated in chunks of eval.episodes (the compiled batch size)
KNOBS = grpo_knobs(CFG)  # the configured reward weights, ε_c, β and τ: the GRPO step's argument


@pytest.fixture(scope="module")
def trainer(smoke_trainer):
    assert smoke_trainer.config == CFG
    return smoke_trainer


@pytest.fixture(scope="module")
def clip_params():
    vocab = language.default_vocabulary()
    cam = CFG.env.camera
    return clip.init_clip(jax.random.PRNGKey(9), CFG.clip, vocab.size, (cam.height, cam.width),
                          CFG.env.task.max_tokens)


@pytest.fixture(scope="module")
def val_unseen():
    return splits.make_split("val_unseen", N_EVAL, CFG.env)


@pytest.fixture(scope="module")
def bc_run(trainer, smoke_detector):
    """BC for BC_STEPS steps (learned perception: the session's smoke detector, frozen in
    the state); returns (initial params, final state, losses)."""
    params0 = trainer.init_params(jax.random.PRNGKey(0))
    state = trainer.bc_init(params0, jax.random.PRNGKey(1), smoke_detector)
    losses = []
    for i in range(BC_STEPS):
        state, m = trainer.bc_step(state, jax.random.fold_in(jax.random.PRNGKey(2), i))
        if i % 10 == 0 or i == BC_STEPS - 1:
            losses.append(float(m["bc/loss"]))
    return params0, state, losses


def test_bc_learns_beyond_random(trainer, bc_run, val_unseen):
    params0, state, losses = bc_run
    assert trainer.traces["bc_step"] == 1, "bc_step retraced"
    assert losses[-1] < 0.6 * losses[0], losses
    key = jax.random.PRNGKey(3)
    n = CFG.eval.episodes
    chunks = [jax.tree.map(lambda x, i=i: x[i:i + n], val_unseen) for i in range(0, N_EVAL, n)]
    cat = lambda outs: {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    evaluate = lambda c: trainer.evaluate_rollout(state.params, c, key, state.perception)[0]
    bc = summarize(cat([jax.device_get(evaluate(c)) for c in chunks]))
    rand = summarize(cat([jax.device_get(trainer.evaluate_baselines(c, key))["random"]
                          for c in chunks]))
    # Random comes within 20 m of the goal on about 1 % of openfly episodes, and stops there
    # on about as many (2 and 1 of 192 on one 2-core EPYC). At p = 0.01 over 192 episodes
    # (λ = 1.92): P(>= 12) = Σ_{k>=12} Poisson(k; 1.92) ≈ 9e-7, P(>= 5) ≈ 0.046. So the
    # cloned policy must come within 20 m (OSR) on at least 12 of 192 episodes and 3x the
    # random policy's, which chance does not give, and also stop there (SR) on at least 5
    # and 2x random's. SR alone was the criterion (6 of 96), but the smoke policy's SR
    # depends on the CPU's float order: about 8 % on some machines, 5 of 96 on another, one
    # episode under the old threshold; there, over these 192, SR 9 and OSR 30 of 192.
    assert bc["osr"] >= max(3 * rand["osr"], 100 * 12 / N_EVAL), (bc, rand)
    assert bc["sr"] >= max(2 * rand["sr"], 100 * 5 / N_EVAL), (bc, rand)
    assert trainer.traces["evaluate_rollout"] == 1


def test_evaluation_counts_the_steps_loc_acted(trainer, bc_run, val_unseen):
    """The per-episode LOC counts of the evaluation (rl/evaluation.py, loc_activity) are the
    live steps of its own rollout whose policy internals say I_loc fired / LOC acted,
    counted here in numpy, step by step; the scripted baselines carry none."""
    _, state, _ = bc_run
    n = CFG.eval.episodes
    eps = jax.tree.map(lambda x: x[:n], val_unseen)
    per, roll = jax.device_get(trainer.evaluate_rollout(state.params, eps,
                                                        jax.random.PRNGKey(3), state.perception))
    tr = roll.transitions
    t_max, b = np.asarray(tr.mask).shape
    delta = CFG.model.stagnation_window
    for i in range(b):
        stag = act = still = 0
        # poses[s] is the pose before action s (the start pose before action 0)
        poses = [np.asarray(roll.start_pose[i])] + [np.asarray(tr.pose[t, i])
                                                   for t in range(t_max)]
        moved = [bool(tr.mask[s, i]) and
                 float(np.hypot(*(poses[s + 1][:2] - poses[s][:2]))) >= 0.5
                 for s in range(t_max)]
        for t in range(t_max):
            if tr.mask[t, i]:  # the env was live: an action the episode took
                stag += bool(tr.aux["loc_stagnant"][t, i])
                act += bool(tr.aux["loc_active"][t, i])
                # LOC acted after Δ actions (t-Δ .. t-1) none of which moved the UAV
                # 0.5 m or more horizontally
                still += bool(tr.aux["loc_active"][t, i]) and not any(
                    moved[max(0, t - delta):t])
        assert (per["stagnant_steps"][i], per["loc_steps"][i],
                per["loc_still_steps"][i]) == (stag, act, still), i
        # LOC acts only when stagnant; stagnation needs Δ steps of the episode first
        assert act <= stag <= max(0, per["steps"][i] - CFG.model.stagnation_window), i
    assert trainer.traces["evaluate_rollout"] == 1
    base = jax.device_get(trainer.evaluate_baselines(eps, jax.random.PRNGKey(3)))
    assert "loc_steps" not in base["random"]
    print("stagnant steps per episode:", per["stagnant_steps"], "LOC:", per["loc_steps"],
          "LOC standing still:", per["loc_still_steps"])


def test_final_evaluation_in_blocks_equals_one_call(trainer, bc_run, val_unseen):
    """``eval.block``: evaluate_all runs each split in blocks of the compiled batch size
    (no new evaluation program) and gets, episode for episode, what one call over the
    whole split gets: the noiseless greedy evaluation draws nothing from its key, so the
    blocks' keys (fold_in(k, b)) change nothing. (It traces a second evaluation shape, so
    it runs after the tests that count the evaluation's traces.)"""
    from s2d_jax.experiment import evaluate_all

    _, state, _ = bc_run
    n = CFG.eval.episodes
    eps = jax.tree.map(lambda x: x[:n], val_unseen)
    jax.block_until_ready(trainer.evaluate_rollout(state.params, eps, jax.random.PRNGKey(0),
                                                   state.perception))  # the block's program
    key = jax.random.PRNGKey(11)
    blocked = dataclasses.replace(CFG, eval=dataclasses.replace(CFG.eval, episodes=2 * n,
                                                                block=n))
    whole = dataclasses.replace(blocked, eval=dataclasses.replace(blocked.eval, block=0))
    # the BC row's parameters: the state's, every leaf halved (other greedy paths)
    bc_params = jax.tree.map(lambda x: x * 0.5, state.params)
    with count_compiles() as compiles:
        res_b, roll_b = evaluate_all(trainer, blocked, state.params, bc_params, key, False,
                                     state.perception)
    assert compiles["jit(evaluate_rollout)"] == 0, dict(compiles)
    res_w, roll_w = evaluate_all(trainer, whole, state.params, bc_params, key, False,
                                 state.perception)
    for row_b, row_w in ((res_b["val_unseen"], res_w["val_unseen"]),
                         (res_b["baselines"]["bc"]["val_unseen"],
                          res_w["baselines"]["bc"]["val_unseen"])):
        assert row_b["episodes"] == row_w["episodes"] == 2 * n
        for k in ("sr", "ne", "osr", "spl"):
            np.testing.assert_allclose(row_b[k], row_w[k], rtol=1e-5, atol=1e-4)
    # the per-episode metrics the plots read: the first block's rollout, the same paths
    per_b, per_w = roll_b["val_unseen"][1], roll_w["val_unseen"][1]
    np.testing.assert_allclose(per_b["ne"], per_w["ne"], rtol=1e-5, atol=1e-4)
    assert roll_b["val_unseen"][2].num_steps.shape == (n,)
    np.testing.assert_array_equal(roll_b["val_unseen"][2].num_steps,
                                  roll_w["val_unseen"][2].num_steps[:n])


def test_grpo_step_compiles_once_and_reports(trainer, bc_run, clip_params):
    _, bc_state, _ = bc_run
    state = trainer.grpo_init(bc_state.params, clip_params, jax.random.PRNGKey(4),
                               bc_state.perception)
    for i in range(2):
        state, m = trainer.grpo_step(state, jax.random.PRNGKey(10 + i), KNOBS)
    assert trainer.traces["grpo_step"] == 1, "grpo_step retraced"
    m = jax.device_get(m)
    for k in ("reward/progress", "reward/goal", "reward/semantic", "reward/path",
              "grpo/kl", "grpo/clip_frac", "train/return", "train/loss"):
        assert np.isfinite(m[k]), k
    # π_ref stays the BC policy while π_θ moves.
    ref = jax.tree.leaves(state.ref_params)
    bc_leaves = jax.tree.leaves(bc_state.params)
    assert all(np.array_equal(a, b) for a, b in zip(ref, bc_leaves))
    assert int(state.step) == 2 * CFG.grpo.epochs * CFG.grpo.minibatches == 2
    assert int(state.skipped) == 0
    moved = [np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
             for a, b in zip(jax.tree.leaves(state.params), bc_leaves)]
    assert all(np.isfinite(d).all() for d in moved)
    # Two Adam updates at the schedule's learning rates lr_0 = 0.1·lr (warm-up start) and
    # lr_1 = lr. Adam moves an entry by lr_t·|m̂_t|/(√v̂_t + ε): at most 1 at t = 1 and,
    # by Cauchy–Schwarz over (g_1, g_2), at most
    # (0.09² / 0.000999 + 0.1² / 0.001)^½ · 0.001999^½ / 0.19 = 1.0014 at t = 2.
    lr = CFG.grpo.lr
    biggest = max(float(d.max()) for d in moved)
    assert biggest <= (0.1 + 1.0014) * lr * 1.001, biggest
    # an entry whose gradient kept its sign moves by about lr_0 + lr_1
    assert biggest >= 0.5 * lr, biggest
    assert sum(int((d > 0).sum()) for d in moved) > 0.5 * sum(d.size for d in moved)


@pytest.fixture(scope="module")
def fused_collect(trainer):
    """The fused GRPO rollout, jitted once for the module, at the configured knobs."""
    collect = jax.jit(trainer.grpo_collect)
    return lambda state, key, knobs=KNOBS: collect(state, key, knobs)


@pytest.fixture(scope="module")
def grpo_batch(trainer, bc_run, clip_params, fused_collect):
    """A GRPO state at the BC parameters and one fused rollout of it (2 groups × 2)."""
    state = trainer.grpo_init(bc_run[1].params, clip_params, jax.random.PRNGKey(4),
                               bc_run[1].perception)
    key = jax.random.PRNGKey(31)
    return state, key, fused_collect(state, key)


def _objective_at(trainer, state, params, roll, key):
    """J of one recorded batch at ``params`` (π_old = the rollout's policy): the objective
    grpo_update reports is computed before its (single, E = mb = 1) update."""
    return float(trainer.grpo_update(state.replace(params=params), roll, key,
                                     KNOBS)[1]["grpo/objective"])


def test_grpo_updates_raise_the_surrogate_on_their_batch(trainer, grpo_batch):
    """Repeated GRPO updates on one recorded batch move π_θ toward its better trajectories:
    the clipped surrogate J rises from 0 well above what a no-op, a random or the reversed
    update of the same size reaches."""
    assert CFG.grpo.epochs == CFG.grpo.minibatches == 1
    state0, key, roll = grpo_batch
    state, objs = state0, []
    for _ in range(10):
        state, m = trainer.grpo_update(state, roll, key, KNOBS)
        objs.append(float(m["grpo/objective"]))
    assert int(state.skipped) == 0
    # At θ = π_old = π_ref: ρ = 1 and KL = 0, so J = mean_i A_i, and the advantages of each
    # group sum to 0 -> J = 0 (a no-op update stays there).
    assert abs(objs[0]) < 1e-5, objs
    # Both groups have distinct returns, so |A_i| = 1 for all four trajectories (M = 2).
    adv_abs = float(m["train/adv_abs"])
    assert adv_abs > 0.99, adv_abs
    # Clipping caps the gain at ε_c·mean|A| = 0.2 (every ratio at 1 ± ε_c in A's direction).
    # After 9 updates J must reach a tenth of that.
    gain_cap = CFG.grpo.clip_eps * adv_abs
    assert objs[-1] >= 0.1 * gain_cap, objs
    # Controls with the same displacement Δ = θ_10 − θ_0: its entries shuffled with random
    # signs (the same size, no direction) and −Δ (the reversed update).
    theta0 = state0.params
    delta = jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), state.params, theta0)
    rng = np.random.default_rng(0)
    shuffled = jax.tree.map(
        lambda d: rng.permutation(d.ravel()).reshape(d.shape) * rng.choice([-1.0, 1.0], d.shape),
        delta)
    add = lambda t, d, c: jax.tree.map(lambda a, b: a + c * jnp.asarray(b, a.dtype), t, d)
    j_rand = _objective_at(trainer, state0, add(theta0, shuffled, 1.0), roll, key)
    j_back = _objective_at(trainer, state0, add(theta0, delta, -1.0), roll, key)
    assert abs(j_rand) < 0.25 * objs[-1], (j_rand, objs)
    assert j_back < -0.25 * objs[-1], (j_back, objs)


def _masked_entropy(logits, mask, tau):
    """Mean entropy of softmax(logits / τ) over the valid steps, in float64 numpy."""
    z = np.asarray(logits, np.float64) / tau
    z = z - z.max(-1, keepdims=True)
    p = np.exp(z) / np.exp(z).sum(-1, keepdims=True)
    ent = -(p * np.log(np.maximum(p, 1e-300))).sum(-1)
    m = np.asarray(mask, np.float64)
    return float((ent * m).sum() / m.sum())


def test_sampling_temperature_is_the_policy_sampled_and_optimised(trainer, grpo_batch,
                                                                  fused_collect):
    """grpo.temperature τ (a traced knob: no new compile) is the policy the rollout samples
    and the update optimises, π_τ = softmax(z / τ). At τ = 1e-3 the sampled action is the
    argmax of the recorded logits z at every step whose top-two gap exceeds 0.02 (the
    runner-up then has probability < e^-20); at τ = 1 the same key samples off the argmax
    somewhere. In the update at θ = π_old the ratio π_τ / π_old,τ is 1 at τ = 0.5 (π_old
    taken at τ too) and the reported entropy is softmax(z / 0.5)'s, not softmax(z)'s
    (numpy below)."""
    state0, key, roll1 = grpo_batch
    copy = lambda t: jax.tree.map(jnp.copy, t)
    state = copy(state0)
    with count_compiles() as compiles:
        cold = jax.device_get(fused_collect(state, key,
                                            KNOBS.replace(temperature=jnp.float32(1e-3))))
    assert compiles["jit(grpo_collect)"] == 0, compiles
    tr = cold.transitions
    z, a, mask = np.asarray(tr.logits), np.asarray(tr.action), np.asarray(tr.mask)
    top2 = np.sort(z, -1)[..., -2:]
    clear = mask & (top2[..., 1] - top2[..., 0] > 0.02)
    assert clear.sum() >= 0.8 * mask.sum() > 0, (clear.sum(), mask.sum())
    np.testing.assert_array_equal(a[clear], z.argmax(-1)[clear])
    tr1 = jax.device_get(roll1.transitions)  # τ = 1, the same key
    m1 = np.asarray(tr1.mask)
    assert (np.asarray(tr1.action) != np.asarray(tr1.logits).argmax(-1))[m1].any()
    # The update at τ = 0.5 on the τ = 1 batch (E = minibatches = 1: the metrics are those
    # of θ = π_old = π_ref, before the one update)
    assert CFG.grpo.epochs == CFG.grpo.minibatches == 1
    half = KNOBS.replace(temperature=jnp.float32(0.5))
    mets = {t: jax.device_get(trainer.grpo_update(copy(state0), roll1, key, k)[1])
            for t, k in ((1.0, KNOBS), (0.5, half))}
    for t in (1.0, 0.5):
        np.testing.assert_allclose(mets[t]["grpo/ratio_mean"], 1.0, rtol=1e-5)
        np.testing.assert_allclose(mets[t]["grpo/kl"], 0.0, atol=1e-6)
        np.testing.assert_allclose(mets[t]["grpo/entropy"],
                                   _masked_entropy(tr1.logits, m1, t), rtol=1e-4)
    # not vacuous: tempering changes the entropy by more than the tolerance
    assert abs(_masked_entropy(tr1.logits, m1, 0.5) - _masked_entropy(tr1.logits, m1, 1.0)) > 0.01


def _scan_lengths(jaxpr, out=None):
    """Lengths of every ``scan`` in a jaxpr, its sub-jaxprs included."""
    out = [] if out is None else out
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            out.append(eqn.params["length"])
        for v in eqn.params.values():
            for sub in v if isinstance(v, (list, tuple)) else [v]:
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    _scan_lengths(sub.jaxpr, out)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    _scan_lengths(sub, out)
    return out


def test_stored_replay_step_has_the_recurrent_signature(trainer, bc_run, clip_params):
    """grpo.replay="stored" traces to a step with the same state and metrics as the
    recurrent one; its rollout records the policy carry before every step, and its update
    evaluates all T steps at once: no T-step scan, where the recurrent replay has one
    forward and one backward. (Traced only: compiling the stored step costs about a minute
    on 2 cores; its numerics are tested at the policy level, in tests/test_policy.py.)"""
    stored = make_train(dataclasses.replace(CFG, grpo=dataclasses.replace(CFG.grpo,
                                                                          replay="stored")))
    state = stored.grpo_init(bc_run[1].params, clip_params, jax.random.PRNGKey(4),
                              bc_run[1].perception)
    key = jax.random.PRNGKey(21)
    chex.assert_trees_all_equal_shapes_and_dtypes(
        jax.eval_shape(stored.grpo_step, state, key, KNOBS),
        jax.eval_shape(trainer.grpo_step, state, key, KNOBS))
    t = CFG.grpo.horizon
    b = CFG.grpo.episodes_per_iter * CFG.grpo.group_size
    roll_s = jax.eval_shape(stored.grpo_collect, state, key, KNOBS)
    roll_r = jax.eval_shape(trainer.grpo_collect, state, key, KNOBS)
    assert "carry" in roll_s.transitions.aux and "carry" not in roll_r.transitions.aux
    obs1 = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[2:], x.dtype),
                        roll_s.transitions.obs)
    carry1 = jax.eval_shape(trainer.policy.initial_carry, state.params, obs1)
    per_step = jax.tree.map(lambda x: jax.ShapeDtypeStruct((t, b) + x.shape, x.dtype), carry1)
    chex.assert_trees_all_equal_shapes_and_dtypes(roll_s.transitions.aux["carry"], per_step)
    lengths_s = _scan_lengths(jax.make_jaxpr(stored.grpo_update)(state, roll_s, key,
                                                                 KNOBS).jaxpr)
    lengths_r = _scan_lengths(jax.make_jaxpr(trainer.grpo_update)(state, roll_r, key,
                                                                  KNOBS).jaxpr)
    assert t not in lengths_s and lengths_r.count(t) == 2, (lengths_s, lengths_r)


def _expected_reward_terms(tr, d_start, p, w):
    """Progress, goal and deviation terms [T, B] from the recorded transitions, in numpy:
    d_t = d before the action (d_start at t = 0, else the previous step's d_{t+1})."""
    dist, mask = np.asarray(tr.dist, np.float64), np.asarray(tr.mask, bool)
    d_t = np.concatenate([d_start[None], dist[:-1]])
    big_d = np.maximum(d_start, p.eps_n)  # D = max(d(s_1, g), ε_n)
    bar = lambda d: np.clip(d / big_d, 0.0, 1.0)
    progress = p.lam_p * (bar(d_t) - bar(dist))
    # ε_g is the env's success radius (the paper's definition of the goal term)
    eps_g = CFG.env.success_radius
    goal = np.where((np.asarray(tr.action) == 0) & (dist <= eps_g), p.lam_g, 0.0)
    deviation = np.zeros_like(dist)
    n = np.zeros(dist.shape[1])
    for t in range(dist.shape[0]):  # n_{t+1} = n_t + 1 if d_{t+1} > d_t + ε_d, else 0
        n = np.where(mask[t], np.where(dist[t] > d_t[t] + p.eps_d, n + 1, 0), n)
        deviation[t] = -p.lam_c * np.minimum(n, w) / w * bar(dist[t])
    return {k: np.where(mask, v, 0.0) for k, v in
            (("progress", progress), ("goal", goal), ("deviation", deviation))}


def _recorded_terms(roll):
    """(transitions on the host, the reward terms by hand from the recorded distances)."""
    fused = jax.device_get(roll.transitions)
    # Distances by hand (openfly: 3-D) from the start pose, the goal and the recorded poses.
    goal = np.asarray(batch_env.outcome(roll.final_state).episodes.goal, np.float64)  # [B, 3]
    d_start = np.linalg.norm(np.asarray(roll.start_pose)[:, :3] - goal, axis=-1)
    d_next = np.linalg.norm(np.asarray(fused.pose)[..., :3] - goal, axis=-1)  # [T, B]
    np.testing.assert_allclose(fused.dist, d_next, rtol=1e-5, atol=1e-4)
    return fused, _expected_reward_terms(fused, d_start, CFG.reward, CFG.reward_window)


def _covers_every_term(fused, want) -> bool:
    """A STOP inside the radius (once), a deviation streak, progress of both signs, an
    episode that ended before the horizon, and revisit and semantic terms that pay."""
    return bool(want["goal"].sum() == CFG.reward.lam_g and (want["deviation"] < 0).any()
                and (want["progress"] > 0).any() and (want["progress"] < 0).any()
                and not fused.mask.all() and (fused.extras["revisit"] != 0).any()
                and (fused.extras["semantic"] != 0).any())


@pytest.fixture(scope="module")
def covering(grpo_batch, fused_collect):
    """(key, rollout, host transitions, terms by hand) of the first key of 38, 39, ... whose
    GRPO batch has one STOP inside the radius, a deviation streak, progress of both signs
    and an early end: the tests below need every term to pay. Which key that is follows
    the policy and the CPU's float order; what the tests assert holds for every key."""
    state = grpo_batch[0]
    for i in range(38, 38 + 40):
        key = jax.random.PRNGKey(i)
        roll = fused_collect(state, key)
        fused, want = _recorded_terms(roll)
        if _covers_every_term(fused, want):
            return key, roll, fused, want
    raise AssertionError("no key of 38..77 gives a batch in which every reward term pays")


def test_unfused_loop_rolls_out_what_the_fused_step_does(trainer, grpo_batch, covering):
    """The bench's unfused loop (one jitted call per time step from Python) must be the same
    work as the fused rollout inside grpo_step: same actions, logits and reward terms; and
    the reward terms are those of the recorded distances (checked here in numpy)."""
    state, _, _ = grpo_batch
    key, _, fused, want = covering
    loop = jax.device_get(trainer.grpo_collect_loop(state, key, KNOBS).transitions)
    t = CFG.grpo.horizon or CFG.env.max_steps
    b = CFG.grpo.episodes_per_iter * CFG.grpo.group_size
    assert loop.action.shape == fused.action.shape == (t, b)
    np.testing.assert_array_equal(loop.action, fused.action)
    np.testing.assert_array_equal(loop.mask, fused.mask)
    np.testing.assert_allclose(loop.logits, fused.logits, atol=1e-4)
    np.testing.assert_allclose(loop.aux["ref_logits"], fused.aux["ref_logits"], atol=1e-4)
    for name, v in fused.extras.items():
        np.testing.assert_allclose(loop.extras[name], v, atol=1e-4, err_msg=name)
    for name, v in want.items():
        np.testing.assert_allclose(fused.extras[name], v, atol=1e-5, err_msg=name)
    np.testing.assert_allclose(fused.extras["path"],
                               fused.extras["revisit"] + fused.extras["deviation"], atol=1e-6)
    total = sum(fused.extras[k] for k in ("progress", "goal", "semantic", "path", "collision"))
    np.testing.assert_allclose(fused.extras["total"], total, atol=1e-5)


def test_nan_update_is_skipped_and_counted():
    opt = make_optimizer(1e-2, 10, 1.0)
    params = {"w": jnp.ones(3), "b": jnp.zeros(())}
    state = TrainState(params=params, opt_state=opt.init(params), ref_params=None,
                       clip_params=None, perception=None, step=jnp.zeros((), jnp.int32),
                       skipped=jnp.zeros((), jnp.int32), rng=jax.random.PRNGKey(0))
    bad = {"w": jnp.array([1.0, jnp.nan, 0.0]), "b": jnp.ones(())}
    new, ok = guarded_update(opt, state, jnp.float32(1.0), bad)
    assert not bool(ok) and int(new.skipped) == 1
    np.testing.assert_array_equal(new.params["w"], params["w"])
    new, ok = guarded_update(opt, new, jnp.float32(jnp.inf), {"w": jnp.ones(3), "b": jnp.ones(())})
    assert not bool(ok) and int(new.skipped) == 2
    new, ok = guarded_update(opt, new, jnp.float32(1.0), {"w": jnp.ones(3), "b": jnp.ones(())})
    assert bool(ok) and int(new.skipped) == 2
    assert not np.allclose(new.params["w"], params["w"])  # a finite update is applied


def test_nan_in_bc_step_is_skipped(trainer, bc_run):
    _, state, _ = bc_run
    leaves, treedef = jax.tree.flatten(state.params)
    poisoned = jax.tree.unflatten(treedef, [leaves[0] * jnp.nan] + [jnp.copy(x)
                                                                  for x in leaves[1:]])
    # bc_step donates its input: poison a full copy so the fixture's buffers stay alive.
    bad = jax.tree.map(jnp.copy, state).replace(params=poisoned)
    before = jax.tree.map(np.asarray, bad.params)
    skipped = int(bad.skipped)
    out, m = trainer.bc_step(bad, jax.random.PRNGKey(5))
    assert int(out.skipped) == skipped + 1 and float(m["train/skipped"]) == skipped + 1
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(out.params)):
        np.testing.assert_array_equal(a, np.asarray(b))


def test_checkpoint_round_trip(tmp_path, trainer, bc_run):
    _, state, _ = bc_run
    state = jax.tree.map(jnp.copy, state)
    ck = Checkpointer(str(tmp_path / "bc"), {"preset": "test"})
    ck.save(7, state)
    like = trainer.bc_init(trainer.init_params(jax.random.PRNGKey(1)), jax.random.PRNGKey(1),
                           state.perception)
    restored, _ = ck.restore(like)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert ck.latest_step() == 7
    # A restored state drives the compiled step without a recompile (resume must not pay
    # for compiling again): restored leaves are placed like the step's own outputs.
    restored = ck.restore(like)[0]
    with count_compiles() as compiles:
        for i in range(2):
            restored, _ = trainer.bc_step(restored, jax.random.PRNGKey(20 + i))
    assert compiles["jit(bc_step)"] == 0, "bc_step recompiled after a restore"
    assert trainer.traces["bc_step"] == 1, "bc_step retraced after a restore"
    other = Checkpointer(str(tmp_path / "bc"), {"preset": "other"})
    with pytest.raises(ValueError, match="written by another configuration: key 'preset'"):
        other.restore(like)
    with pytest.raises(ValueError, match="no checkpoint found"):
        Checkpointer(str(tmp_path / "empty"), {}).restore(like)


def test_evaluate_vmaps_over_parameter_sets_and_noise(trainer, bc_run, val_unseen):
    params0, state, _ = bc_run
    n = CFG.eval.episodes
    eps = jax.tree.map(lambda x: x[:n], val_unseen)
    # Rows: (initial params, no noise), (BC params, no noise), (BC params, noisy).
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b, b]), params0, state.params)
    from s2d_jax.configs import NoiseParams

    noise = NoiseParams(image_sigma=jnp.array([0.0, 0.0, 0.2]),
                        pose_drift_sigma=jnp.array([0.0, 0.0, 1.0]),
                        miss_rate=jnp.array([0.0, 0.0, 0.5]),
                        label_noise=jnp.array([0.0, 0.0, 0.5]))
    key = jax.random.PRNGKey(6)
    det = state.perception

    def sweep_row(p, nz):
        # the evaluation, and what the policy sees at its reset (the same key) and after
        # one forward 3 m
        # (the env of learned perception: its proposals come from the frozen detector)
        env, reset_batch = trainer.env_for(det)
        s0 = reset_batch(jax.random.split(key)[0], eps, nz)
        s1 = jax.vmap(env.step)(s0, jnp.ones((n,), jnp.int32))
        return (trainer.evaluate(p, eps, key, nz, det), s0.obs.rgb, s0.obs.proposals,
                s1.obs.pose_est, batch_env.outcome(s1).collisions)

    # One compiled sweep over (parameter set, noise level) pairs.
    out, rgb, props, pose_est, coll = jax.device_get(jax.jit(jax.vmap(sweep_row))(stacked, noise))
    assert out["success"].shape == (3, n) and np.all(np.isfinite(out["ne"]))
    # Rows 0 and 1 (zero noise) equal direct evaluations of their parameter sets.
    for row, params in ((0, params0), (1, state.params)):
        direct = jax.device_get(trainer.evaluate_rollout(params, eps, key, det)[0])
        for k in ("ne", "success", "steps"):
            np.testing.assert_allclose(out[k][row], direct[k], rtol=1e-4, atol=1e-3)
    # The noise reaches the observations. RGB: x + σ·N(0, 1) clipped to [0, 1], σ = 0.2;
    # the RMS change is σ where no clipping cuts it, less where it does.
    np.testing.assert_array_equal(rgb[0], rgb[1])
    rms = float(np.sqrt(np.mean((rgb[2] - rgb[1]) ** 2)))
    assert 0.1 < rms < 0.2 * 1.05, rms
    # Pose estimate after forward 3 m: exactly (3, 0, 0, 0) without drift; with σ = 1 m
    # per executed action a random walk step is added to every moved episode.
    moved = coll[1] == 0
    assert moved.sum() >= n // 2
    np.testing.assert_allclose(pose_est[1][moved], np.tile([3.0, 0, 0, 0], (moved.sum(), 1)),
                               atol=1e-4)
    drift = np.abs(pose_est[2][moved] - pose_est[1][moved])[:, :3]
    assert (drift.max(-1) > 1e-2).all(), drift
    # Misses (0.5) and label flips (0.5) change the detector's proposals.
    assert props.valid[1].any()
    assert not (np.array_equal(props.valid[2], props.valid[1])
                and np.array_equal(props.desc[2], props.desc[1]))
    # ... and the outcome: the same policy flies other paths under noise.
    assert not np.allclose(out["ne"][2], out["ne"][1], atol=1e-3), out["ne"]


def test_bad_grpo_config_never_reaches_the_trainer():
    """The config itself refuses (tests/test_configs.py tries every rule), so make_train
    is never called with it."""
    with pytest.raises(ValueError, match="GRPOConfig.episodes_per_iter must be divisible"):
        dataclasses.replace(CFG.grpo, episodes_per_iter=3, minibatches=2)
    with pytest.raises(ValueError, match="GRPOConfig.replay must be one of"):
        dataclasses.replace(CFG.grpo, replay="parallel")


def test_stored_bc_step_has_the_recurrent_signature(trainer, bc_run):
    """bc.replay="stored" (the aerialvln preset's BC, streamed there: tests/test_bc_stream.py)
    traces to a step with the same state and metrics as the recurrent one; its logits equal
    the recurrent replay's at the rollout's parameters (tests/test_policy.py, stored replay)
    and the aerialvln_smoke preset runs it end to end (tests/test_aerialvln.py)."""
    stored = make_train(dataclasses.replace(CFG, bc=dataclasses.replace(CFG.bc,
                                                                        replay="stored")))
    state = stored.bc_init(bc_run[0], jax.random.PRNGKey(1), bc_run[1].perception)
    key = jax.random.PRNGKey(2)
    chex.assert_trees_all_equal_shapes_and_dtypes(jax.eval_shape(stored.bc_step, state, key),
                                                  jax.eval_shape(trainer.bc_step, state, key))



def test_train_sr_is_the_protocols_sr_on_the_same_rollout(trainer, grpo_batch, covering):
    """train/sr (GRPO) and evaluation use one success definition, the OpenFly protocol's:
    the final position within the success radius (3-D, strict), STOP or not. STOP inside
    the radius, what r_goal pays, is reported apart as train/stop_in_goal."""
    state, _, _ = grpo_batch
    key, roll, _, _ = covering  # the batch with a STOP inside the radius
    _, m = trainer.grpo_update(state, roll, key, KNOBS)
    roll, m = jax.device_get((roll, m))
    # By hand: the position after the last action taken, its 3-D distance to the goal.
    t, pose = roll.num_steps, np.asarray(roll.transitions.pose)  # [T, B, 4]
    start = np.asarray(roll.start_pose)
    final = np.where((t > 0)[:, None], pose[np.maximum(t - 1, 0), np.arange(len(t)), :3],
                     start[:, :3])
    end = batch_env.outcome(roll.final_state)
    goal = np.asarray(end.episodes.goal)
    ne = np.linalg.norm(final - goal, axis=-1)
    sr = 100.0 * np.mean(ne < CFG.env.success_radius)
    assert sr > 0.0  # not vacuous: at least one of the 4 trajectories ends in the radius
    assert float(m["train/sr"]) == pytest.approx(sr, abs=1e-4)
    stopped = np.asarray(end.stopped)
    sig = 100.0 * np.mean(stopped & (ne <= CFG.env.success_radius))
    assert float(m["train/stop_in_goal"]) == pytest.approx(sig, abs=1e-4)
    # The evaluation's per-episode metrics of the same positions give the same SR.
    from s2d_jax.envs.metrics import episode_metrics
    from s2d_jax.rl.rollout import positions

    per = jax.vmap(lambda p, n, g: episode_metrics(p, n, g, protocol="openfly"))(
        positions(roll), roll.num_steps, goal)
    assert 100.0 * float(np.mean(per["success"])) == pytest.approx(sr, abs=1e-4)


# Each reward weight and the term of the composite reward it scales (paper Eq. r_t).
WEIGHTED_TERMS = {"lam_p": "progress", "lam_g": "goal", "lam_s": "semantic",
                  "lam_r": "revisit", "lam_c": "deviation"}


def test_reward_weights_are_arguments_of_the_compiled_grpo_step(trainer, grpo_batch, covering):
    """New reward weights reuse the compiled GRPO step (no retrace, no compilation), and a
    zero weight removes exactly its own term from the logged reward: the rollout (π_old,
    the same key) is the same, every other term stays as it was."""
    state0, _, _ = grpo_batch
    key = covering[0]  # the batch in which every term pays

    def run(knobs):  # the step donates its state: a fresh copy each time
        return jax.device_get(trainer.grpo_step(jax.tree.map(jnp.copy, state0), key, knobs)[1])

    base = run(KNOBS)
    terms = tuple(WEIGHTED_TERMS.values())
    for term in terms:  # not vacuous: every term pays something in this batch
        assert base[f"reward/{term}"] != 0.0, (term, base)
    with count_compiles() as compiles:
        for weight, term in WEIGHTED_TERMS.items():
            m = run(grpo_knobs(CFG, reward=CFG.reward.replace(**{weight: 0.0})))
            assert m[f"reward/{term}"] == 0.0, (weight, m)
            for other in terms:
                if other != term:
                    np.testing.assert_allclose(m[f"reward/{other}"], base[f"reward/{other}"],
                                               rtol=1e-6, err_msg=f"{weight}: {other}")
            cut = base[f"reward/{term}"]
            np.testing.assert_allclose(m["reward/total"], base["reward/total"] - cut,
                                       rtol=1e-5, atol=1e-6, err_msg=weight)
            if term in ("revisit", "deviation"):  # r_path = r_rev + r_dev
                np.testing.assert_allclose(m["reward/path"], base["reward/path"] - cut,
                                           rtol=1e-5, atol=1e-6, err_msg=weight)
    assert compiles["jit(grpo_step)"] == 0, "new reward weights compiled the GRPO step again"
    assert trainer.traces["grpo_step"] == 1, "new reward weights retraced the GRPO step"


def test_collision_cost_charges_the_envs_blocked_moves(trainer, grpo_batch, fused_collect):
    """λ_col (not a paper term, default 0) charges each blocked move the env counts: per
    episode, Σ_t r_col of the rollout's reward terms is −λ_col × the env's own counter of
    blocked moves (an independent count, kept by the simulator); at λ_col = 0 it is 0."""
    state = grpo_batch[0]
    knobs = grpo_knobs(CFG, reward=CFG.reward.replace(lam_col=0.5))
    for i in range(60, 60 + 40):  # the first key of 60, 61, ... whose batch collides
        roll = fused_collect(state, jax.random.PRNGKey(i), knobs)
        counts = np.asarray(batch_env.outcome(roll.final_state).collisions)
        if counts.sum() > 0:
            break
    else:
        raise AssertionError("no key of 60..99 gives a batch with a blocked move")
    tr = jax.device_get(roll.transitions)
    charged = (np.asarray(tr.extras["collision"]) * np.asarray(tr.mask)).sum(axis=0)
    np.testing.assert_allclose(charged, -0.5 * counts, atol=1e-6)
    free = jax.device_get(fused_collect(state, jax.random.PRNGKey(i)).transitions)
    assert not np.asarray(free.extras["collision"]).any()
    # The update's logs: the env's counter of blocked moves, and the episodes with 3 or more
    # blocked moves in a row. The sampled batch has no such run, so the flags the update
    # reads are replaced by hand-made ones inside each episode's live steps (nothing else
    # in the update reads them): episode 0 blocked at its steps 0-2 (a run of 3: stuck),
    # episode 1 at 0, 1 and 3 (runs of 2 and 1: not), episodes 2 and 3 never; expected
    # 1 of 4 = 25 %, counted here by walking each episode's flags.
    mask = np.asarray(tr.mask)                                        # [T, B]
    assert mask[:4].all(), "every episode of the batch lives 4 steps"
    hand = np.zeros_like(mask)
    hand[[0, 1, 2], 0] = True
    hand[[0, 1, 3], 1] = True
    roll = roll._replace(transitions=roll.transitions._replace(blocked=jnp.asarray(hand)))
    mets = jax.device_get(trainer.grpo_update(state, roll, jax.random.PRNGKey(i), knobs)[1])
    np.testing.assert_allclose(mets["train/collisions"], counts.mean(), rtol=1e-6)
    stuck = []
    for col in (hand & mask).T:
        run = best = 0
        for b in col:
            run = run + 1 if b else 0
            best = max(best, run)
        stuck.append(best >= 3)
    assert stuck == [True, False, False, False]
    np.testing.assert_allclose(mets["train/deadlock_rate"], 25.0, atol=1e-4)


def _update_norms(new_a, new_b, old):
    """(‖Δθ_a − Δθ_b‖, ‖Δθ_b‖) over all parameters, Δθ = new − old, in float64."""
    leaves = lambda t: [np.asarray(x, np.float64) for x in jax.tree.leaves(t)]
    da = [a - o for a, o in zip(leaves(new_a), leaves(old))]
    db = [b - o for b, o in zip(leaves(new_b), leaves(old))]
    norm = lambda xs: float(np.sqrt(sum(np.sum(x * x) for x in xs)))
    return norm([a - b for a, b in zip(da, db)]), norm(db)


def test_vmap_over_keys_equals_the_seeds_one_by_one(trainer, grpo_batch):
    """A sweep over seeds is a ``jax.vmap`` of the step over its key: two keys at once give
    what the two keys give one by one: the same metrics and the same update (the GRPO step
    here; BC's, through the sweep's own vmapped program, in tests/test_sweep.py,
    test_vmapped_seeds_equal_seeds_one_by_one). The update is compared by its norm, as
    tests/test_sharding.py does: some leaves (the attention key biases: softmax ignores a
    shift shared by every key) get gradients of pure rounding, which Adam scales to a step
    of about the learning rate, so their entries follow the float order of the batched
    matmuls rather than the data. The text embeddings are such leaves too (the rows of
    tokens whose gradient, a scatter-add, cancels to rounding): with them the batched and
    the one-by-one updates of the second key differed by 1.2e-3 of the update's norm (CPU,
    commit d2c03c7), most of it (9.3e-6 of 1.03e-5) in the prompt encoder's embedding
    table. The two keys' updates differ from each other by 1.4 times the update's norm."""
    keys = jnp.stack([jax.random.PRNGKey(50), jax.random.PRNGKey(51)])
    copy = lambda t: jax.tree.map(jnp.copy, t)
    cases = (("grpo", lambda s, k: trainer.grpo_step(s, k, KNOBS), grpo_batch[0]),)
    for name, step, state in cases:
        both = jax.device_get(jax.jit(jax.vmap(step, in_axes=(None, 0)))(copy(state), keys))
        old = jax.device_get(state.params)
        for i in range(2):
            new, m = jax.device_get(step(copy(state), keys[i]))
            new_v, m_v = jax.tree.map(lambda x, i=i: x[i], both)
            for k in m:  # the floor: KL and J are zero up to rounding at π_θ = π_ref
                np.testing.assert_allclose(m_v[k], m[k], rtol=1e-5, atol=1e-6,
                                           err_msg=f"{name} {i} {k}")
            assert int(new_v.step) == int(new.step) and int(new_v.skipped) == int(new.skipped)
            diff, size = _update_norms(new_v.params, new.params, old)
            assert size > 0.0 and diff <= 3e-3 * size, (name, i, diff, size)
