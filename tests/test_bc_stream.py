"""Streamed BC (``bc.chunk`` > 0, rl/bc_step.py): episodes go on across steps, each is
trained to its STOP, ended slots restart, and the state checkpoints with its episodes.

The smoke preset with oracle perception (no detector to compile), 16 slots, chunks of 12
actions (its expert episodes take 8-25); the expectations come from one uninterrupted
expert rollout of the same starts.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.configs import BCConfig, apply_overrides, preset
from s2d_jax.rl import batch_env, rollout
from s2d_jax.rl.checkpoint import Checkpointer
from s2d_jax.rl.train import make_train

CHUNK = 12
CFG = apply_overrides(preset("smoke"), {"perception": "oracle", "bc.chunk": CHUNK,
                                        "bc.horizon": 0, "bc.replay": "stored",
                                        "bc.batch": 16})


@pytest.fixture(scope="module")
def streamed():
    """(trainer, state after bc_init, [(state, metrics)] of 3 steps, one-shot expert roll)."""
    trainer = make_train(CFG)
    params = trainer.init_params(jax.random.PRNGKey(0))
    state0 = trainer.bc_init(params, jax.random.PRNGKey(1))
    start = jax.tree.map(np.asarray, state0)  # the steps donate their input
    # The same starts flown by the expert in one rollout of the whole env horizon.
    env, _ = trainer.env_for(None)
    whole = rollout.unroll(env, rollout.expert_agent(CFG.env.preset), state0.stream.env_state,
                           jax.random.PRNGKey(5), CFG.env.max_steps)
    whole = jax.device_get(whole)
    steps, state = [], state0
    for i in range(3):
        state, m = trainer.bc_step(state, jax.random.fold_in(jax.random.PRNGKey(2), i))
        steps.append((jax.tree.map(np.asarray, state), jax.device_get(m)))
    return trainer, start, steps, whole


def test_streamed_episodes_go_on_and_restart(streamed):
    trainer, start, steps, whole = streamed
    lengths = np.asarray(whole.num_steps)  # [B] actions the expert takes, STOP included
    assert trainer.traces["bc_step"] == 1 and trainer.traces["bc_stream"] == 1
    assert np.all(np.asarray(start.stream.env_state.info.step) == 0)
    # Both kinds of slot must occur for the test to mean anything.
    long, short = lengths > CHUNK, lengths <= CHUNK
    assert long.any() and (lengths > 2 * CHUNK).any(), lengths
    assert short.any(), lengths
    s1, m1 = steps[0]
    # Step 1 trains on min(12, L_b) live actions of every slot and ends the short ones.
    assert m1["bc/steps"] == np.minimum(lengths, CHUNK).sum()
    assert m1["bc/episodes"] == short.sum()
    env1 = s1.stream.env_state.info
    # A long slot is where the one-shot expert was after 12 actions, carry and env alike ...
    np.testing.assert_allclose(np.asarray(env1.pose)[long],
                               np.asarray(whole.transitions.pose)[CHUNK - 1][long], atol=1e-4)
    assert np.all(np.asarray(env1.step)[long] == CHUNK)
    assert np.all(np.asarray(s1.stream.policy_carry.t)[long] == CHUNK)
    # ... and an ended slot holds a fresh episode at its first step, with a fresh carry.
    assert np.all(np.asarray(env1.step)[short] == 0)
    assert np.all(np.asarray(s1.stream.policy_carry.t)[short] == 0)
    assert np.all(np.asarray(s1.stream.policy_carry.hist.valid)[short] == 0)
    goal0, goal1 = np.asarray(start.stream.env_state.info.episode.goal), np.asarray(
        env1.episode.goal)
    assert not np.allclose(goal1[short], goal0[short])  # another episode
    np.testing.assert_array_equal(goal1[long], goal0[long])
    # Step 2: a slot longer than 24 actions is still on the one-shot path after 24.
    s2, m2 = steps[1]
    longer = lengths > 2 * CHUNK
    np.testing.assert_allclose(np.asarray(s2.stream.env_state.info.pose)[longer],
                               np.asarray(whole.transitions.pose)[2 * CHUNK - 1][longer],
                               atol=1e-4)
    # the long slots' second chunk: min(12, L_b − 12) live actions each (+ the new episodes')
    assert m2["bc/steps"] >= np.clip(lengths[long] - CHUNK, 0, CHUNK).sum()
    assert all(np.isfinite(m["bc/loss"]) and m["train/skipped"] == 0 for _, m in steps)


def test_streamed_state_checkpoints_with_its_episodes(streamed, tmp_path):
    trainer, start, steps, _ = streamed
    state = steps[-1][0]
    ckpt = Checkpointer(str(tmp_path / "bc"), {"config": "test"})
    ckpt.save(3, state)
    ckpt.close()
    like = trainer.bc_init(trainer.init_params(jax.random.PRNGKey(7)), jax.random.PRNGKey(8))
    back, _ = Checkpointer(str(tmp_path / "bc"), {"config": "test"}).restore(like)
    for a, b in zip(jax.tree.leaves(state.stream), jax.tree.leaves(back.stream)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(jax.tree.leaves(back.stream)) > 10


@pytest.mark.parametrize("change, field", [
    ({"horizon": 24}, "BCConfig.horizon"),
    ({"chunk": -1}, "BCConfig.chunk"),
    ({"replay": "truncated"}, "BCConfig.replay"),
])
def test_streamed_bc_needs_no_horizon(change, field):
    base = dict(chunk=CHUNK, horizon=0, replay="stored")
    with pytest.raises(ValueError, match=field):
        BCConfig(**dict(base, **change))
    for replay in ("stored", "recurrent"):
        assert dataclasses.replace(BCConfig(), **dict(base, replay=replay)).chunk == CHUNK


def test_streamed_recurrent_bc_carries_the_replays_last_carry_on(streamed):
    """``bc.replay=recurrent`` with ``bc.chunk``: truncated BPTT. The expert flies alone (the
    same path as the one-shot rollout) and the policy's carry entering the second chunk is
    the one the loss's replay of the first chunk ended with, under the parameters before
    the update: here recomputed independently by replaying the initial parameters over the
    one-shot rollout's first 12 observations."""
    from s2d_jax.rl import bc

    _, start, _, whole = streamed
    cfg = dataclasses.replace(CFG, bc=dataclasses.replace(CFG.bc, replay="recurrent"))
    trainer = make_train(cfg)
    params = trainer.init_params(jax.random.PRNGKey(0))
    state0 = trainer.bc_init(params, jax.random.PRNGKey(1))
    params0 = jax.tree.map(np.asarray, state0.params)
    state1, m1 = trainer.bc_step(state0, jax.random.fold_in(jax.random.PRNGKey(2), 0))
    state1, m1 = jax.device_get((state1, m1))
    lengths = np.asarray(whole.num_steps)
    long = lengths > CHUNK
    # The same episodes as the stored fixture's, the same live steps trained on.
    assert m1["bc/steps"] == np.minimum(lengths, CHUNK).sum()
    assert m1["bc/episodes"] == (~long).sum() and np.isfinite(m1["bc/loss"])
    np.testing.assert_allclose(np.asarray(state1.stream.env_state.info.pose)[long],
                               np.asarray(whole.transitions.pose)[CHUNK - 1][long], atol=1e-4)
    # The carry: the policy replayed from its initial carry over the first 12 frames.
    obs = jax.tree.map(lambda x: x[:CHUNK], whole.transitions.obs)
    carry0 = jax.vmap(trainer.policy.initial_carry, in_axes=(None, 0))(
        params0, jax.tree.map(lambda x: x[0], obs))
    _, want = jax.jit(lambda p, c, o: bc.replay_from(trainer.policy, p, c, o))(params0, carry0,
                                                                              obs)
    got = state1.stream.policy_carry
    assert np.all(np.asarray(got.t)[long] == CHUNK)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(jax.device_get(want))):
        np.testing.assert_allclose(np.asarray(a)[long], np.asarray(b)[long], atol=1e-4)
    # Ended slots start their next episode with a fresh carry.
    assert np.all(np.asarray(got.t)[~long] == 0)
    assert np.all(np.asarray(got.hist.valid)[~long] == 0)


def test_select_slots_takes_new_leaves_where_picked():
    """A restart replaces ended slots only, whatever each leaf's trailing shape."""
    pick = jnp.array([True, False, True])
    new = {"pose": jnp.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]), "t": jnp.array([0, 0, 0])}
    old = {"pose": jnp.array([[7.0, 7.0], [8.0, 8.0], [9.0, 9.0]]), "t": jnp.array([5, 6, 7])}
    out = batch_env.select_slots(pick, new, old)
    # Slots 0 and 2 come from `new`, slot 1 from `old`:
    np.testing.assert_array_equal(out["pose"], [[1.0, 1.0], [8.0, 8.0], [3.0, 3.0]])
    np.testing.assert_array_equal(out["t"], [0, 6, 0])


def test_training_image_noise_reaches_the_streamed_views(streamed):
    """``bc.image_sigma`` starts each training episode under Gaussian image noise of its
    own σ ~ U[0, image_sigma]: the same starts (same keys, same parameters) as the clean
    fixture, with the same poses and depth, and RGB that differs from the clean render by
    the noise. Clipping to [0, 1] can only shrink a pixel's change, so each episode's
    per-pixel difference has a std of at most its σ (up to the sampling error) and, for
    pixels away from 0 and 1 (most of a render: sky, ground and box colours), close to it."""
    top = 0.1
    trainer = make_train(dataclasses.replace(CFG, bc=dataclasses.replace(CFG.bc,
                                                                          image_sigma=top)))
    params = trainer.init_params(jax.random.PRNGKey(0))
    noisy = jax.device_get(trainer.bc_init(params, jax.random.PRNGKey(1)).stream.env_state)
    clean = streamed[1].stream.env_state
    sigma = np.asarray(noisy.info.noise.image_sigma)
    assert sigma.shape == (CFG.bc.batch,) and np.all((sigma >= 0.0) & (sigma <= top)), sigma
    assert np.unique(sigma).size == CFG.bc.batch, sigma  # drawn per episode
    np.testing.assert_array_equal(np.asarray(clean.info.noise.image_sigma), 0.0)
    np.testing.assert_array_equal(noisy.info.pose, clean.info.pose)
    np.testing.assert_array_equal(noisy.obs.depth, clean.obs.depth)
    diff = (np.asarray(noisy.obs.rgb) - np.asarray(clean.obs.rgb)).reshape(CFG.bc.batch, -1)
    std = diff.std(axis=1)
    # A sample std over n = 16 x 16 x 3 = 768 pixel values errs by about σ / sqrt(2n), 2.6 %
    # of σ: 8 % is three such errors.
    assert np.all(std <= 1.08 * sigma + 1e-3), (std, sigma)
    assert np.all(std >= 0.7 * sigma - 1e-3), (std, sigma)
