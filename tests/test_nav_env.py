"""Env invariants: compile once, shapes, no NaN, action semantics, collisions, episode end."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.configs import EnvConfig, NoiseParams, apply_overrides
from s2d_jax.envs import actions, make, splits
from s2d_jax.envs.nav_env import NavEnv, to_episode_frame
from s2d_jax.envs.state import NavInfo
from s2d_jax.envs.types import Scene
from s2d_jax.rl import rewards

B = 8


@pytest.fixture(scope="module")
def env():
    return make("openfly-synth", {"camera.width": 16, "camera.height": 12, "max_steps": 6})


@pytest.fixture(scope="module")
def fns(env):
    """One vmapped reset and one vmapped step, each traced at most once in this module."""
    reset = jax.jit(jax.vmap(chex.assert_max_traces(env.reset, n=1)))
    step = jax.jit(jax.vmap(chex.assert_max_traces(env.step, n=1)))
    return reset, step


@pytest.fixture(scope="module")
def episodes(env):
    # Episodes whose routes fit the default 100-step limit (a route valid for this env's
    # 6-step limit rarely exists, and make_split refuses invalid ones); the invariants below
    # only need real scenes, starts and instructions.
    return splits.make_split("val_unseen", B, dataclasses.replace(env.config, max_steps=100))


ZERO_NOISE = jax.tree.map(lambda x: jnp.full(B, x, jnp.float32), NoiseParams())


def _free_street_episodes(episodes, yaws):
    """Same episodes, started above the intersection (60, 60) where every move is free."""
    n = len(yaws)
    eps = jax.tree.map(lambda x: x[:n], episodes)
    start = jnp.stack([jnp.full(n, 60.0), jnp.full(n, 60.0), jnp.full(n, 20.0),
                       jnp.asarray(yaws, jnp.float32)], -1)
    return eps.replace(start_pose=start)


def test_reset_and_step_shapes_no_nan(env, fns, episodes):
    reset, step = fns
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    noisy = jax.tree.map(lambda x: jnp.full(B, x, jnp.float32), NoiseParams(0.05, 0.1, 0.1, 0.1))
    state = reset(keys, episodes, noisy)
    cfg = env.config
    chex.assert_shape(state.obs.rgb, (B, 12, 16, 3))
    chex.assert_shape(state.obs.depth, (B, 12, 16))
    chex.assert_shape(state.obs.pose_est, (B, 4))
    chex.assert_shape(state.obs.proposals.box, (B, cfg.perception.k_max, 4))
    chex.assert_shape(state.obs.tokens, (B, cfg.task.max_tokens))
    # The episode frame starts at the origin with zero drift.
    np.testing.assert_allclose(state.obs.pose_est, 0.0, atol=1e-5)
    rng = np.random.default_rng(0)
    for _ in range(4):
        a = jnp.asarray(rng.integers(1, env.action_size, B), jnp.int32)
        state = step(state, a)
        for leaf in jax.tree.leaves(state.obs):
            assert np.all(np.isfinite(np.asarray(leaf, np.float64))), "non-finite observation"
    assert np.all(np.asarray(state.info.step) == 4)
    assert np.all(np.isfinite(np.asarray(state.reward)))


def test_every_action_moves_as_its_table_says(fns, episodes):
    reset, step = fns
    n = actions.num_actions("openfly")
    yaws = [0.0, np.pi / 2]
    all_acts, all_yaws = np.tile(np.arange(n), len(yaws)), np.repeat(yaws, n)
    for lo in range(0, len(all_acts), B):  # all 20 (action, yaw) pairs, B at a time
        acts, yaw_list = all_acts[lo:lo + B], all_yaws[lo:lo + B]
        pad = B - len(acts)
        acts_p = np.concatenate([acts, np.zeros(pad, int)])
        yaw_p = np.concatenate([yaw_list, np.zeros(pad)])
        eps = _free_street_episodes(episodes, yaw_p)
        state = reset(jax.random.split(jax.random.PRNGKey(1), B), eps, ZERO_NOISE)
        state = step(state, jnp.asarray(acts_p, jnp.int32))
        for b in range(len(acts)):
            want = np.asarray(actions.target_pose(eps.start_pose[b], acts[b], "openfly"))
            got = np.asarray(state.info.pose[b])
            if acts[b] == actions.STOP:
                want = np.asarray(eps.start_pose[b])
            np.testing.assert_allclose(got, want, atol=1e-4, err_msg=f"action {acts[b]}")
        assert int(np.asarray(state.info.collisions).sum()) == 0


def test_table_semantics_by_hand():
    # Yaw 90° (facing +y): forward 9 m -> +9 y; left 3 m -> −3 x; turn right 30° -> yaw 60°.
    pose = jnp.array([10.0, 20.0, 30.0, np.pi / 2])
    np.testing.assert_allclose(actions.target_pose(pose, 9, "openfly"),
                               [10.0, 29.0, 30.0, np.pi / 2], atol=1e-5)
    np.testing.assert_allclose(actions.target_pose(pose, 6, "openfly"),
                               [7.0, 20.0, 30.0, np.pi / 2], atol=1e-5)
    np.testing.assert_allclose(actions.target_pose(pose, 3, "openfly"),
                               [10.0, 20.0, 30.0, np.pi / 3], atol=1e-5)
    # AerialVLN: right 5 m at yaw 0 -> −5 y; down 2 m; turn left 15°.
    pose = jnp.array([0.0, 0.0, 10.0, 0.0])
    np.testing.assert_allclose(actions.target_pose(pose, 7, "aerialvln"), [0, -5, 10, 0],
                               atol=1e-5)
    np.testing.assert_allclose(actions.target_pose(pose, 5, "aerialvln"), [0, 0, 8, 0],
                               atol=1e-5)
    np.testing.assert_allclose(actions.target_pose(pose, 2, "aerialvln"),
                               [0, 0, 10, np.radians(15)], atol=1e-5)


def test_move_into_a_box_is_blocked_and_counted(env, fns, episodes):
    reset, step = fns
    s = episodes.scene.center.shape[1]
    # One 10 m cube whose near face is at x = 105; the UAV starts at x = 100 facing +x.
    center = jnp.zeros((B, s, 3)).at[:, 0].set(jnp.array([110.0, 60.0, 20.0]))
    half = jnp.zeros((B, s, 3)).at[:, 0].set(5.0)
    valid = jnp.zeros((B, s), bool).at[:, 0].set(True)
    scene = Scene(center=center, half=half, category=jnp.zeros((B, s), jnp.int32),
                  color=jnp.zeros((B, s), jnp.int32), valid=valid)
    start = jnp.tile(jnp.array([100.0, 60.0, 20.0, 0.0]), (B, 1))
    eps = episodes.replace(scene=scene, start_pose=start)
    state = reset(jax.random.split(jax.random.PRNGKey(2), B), eps, ZERO_NOISE)
    # With the 1 m margin the inflated face is at x = 104: forward 9 m (-> 109) and 6 m
    # (-> 106) cross it and are blocked; forward 3 m (-> 103) and down 3 m are free.
    acts = jnp.array([9, 8, 1, 5, 9, 9, 9, 9], jnp.int32)
    state = step(state, acts)
    coll = np.asarray(state.info.collisions)
    np.testing.assert_array_equal(coll, [1, 1, 0, 0, 1, 1, 1, 1])
    np.testing.assert_allclose(np.asarray(state.info.pose[0]), start[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(state.info.pose[2, 0]), 103.0, atol=1e-5)
    state = step(state, acts)
    assert int(np.asarray(state.info.collisions)[0]) == 2  # counted again
    assert np.all(np.asarray(state.done) == 0.0)  # terminate_on_collision is off


def test_stop_timeout_and_done_is_absorbing(env, fns, episodes):
    reset, step = fns
    state = reset(jax.random.split(jax.random.PRNGKey(3), B), episodes, ZERO_NOISE)
    stop_first = jnp.array([0, 1, 1, 1, 1, 1, 1, 1], jnp.int32)
    state = step(state, stop_first)
    done = np.asarray(state.done)
    assert done[0] == 1.0 and np.all(done[1:] == 0.0)
    assert bool(state.info.stopped[0])
    frozen = jax.tree.map(lambda x: np.asarray(x[0]), state.info.pose)
    for _ in range(env.config.max_steps):
        state = step(state, jnp.full((B,), 9, jnp.int32))
    # Episode 0 stayed put after STOP; every episode ended at the step limit.
    np.testing.assert_allclose(np.asarray(state.info.pose[0]), frozen)
    assert np.all(np.asarray(state.done) == 1.0)
    steps = np.asarray(state.info.step)
    assert steps[0] == 1 and np.all(steps[1:] == env.config.max_steps)


def test_episode_frame_and_privileged_info(env, fns, episodes):
    reset, step = fns
    state = reset(jax.random.split(jax.random.PRNGKey(4), B), episodes, ZERO_NOISE)
    state = step(state, jnp.ones((B,), jnp.int32))  # forward 3 m
    est = np.asarray(state.obs.pose_est)
    moved = np.asarray(state.info.collisions) == 0
    # In the episode frame a forward move is +x, whatever the world yaw.
    np.testing.assert_allclose(est[moved, 0], 3.0, atol=1e-4)
    np.testing.assert_allclose(est[moved, 1], 0.0, atol=1e-4)
    p = jnp.array([3.0, 4.0, 5.0, 0.5])
    np.testing.assert_allclose(to_episode_frame(p, p), 0.0, atol=1e-6)


def test_info_is_a_typed_nav_info(fns, episodes):
    """``state.info`` is a NavInfo: fields are attributes, a misspelt one is an
    AttributeError, and item access (the wrappers' keys) never reaches a field."""
    reset, step = fns
    state = reset(jax.random.split(jax.random.PRNGKey(7), B), episodes, ZERO_NOISE)
    state = step(state, jnp.ones((B,), jnp.int32))
    assert isinstance(state.info, NavInfo) and state.info.extras == {}
    chex.assert_shape(state.info.pose, (B, 4))
    with pytest.raises(AttributeError, match="postion"):
        state.info.postion  # noqa: B018
    with pytest.raises(KeyError, match=r"read info\.pose"):
        state.info["pose"]  # noqa: B018
    with pytest.raises(KeyError, match="info.replace"):
        state.info["dist"] = state.info.dist


def test_brax_training_wrappers_carry_the_info(env):
    """brax's Vmap/Episode/AutoReset wrappers (``wrap``) and its EvalWrapper keep their
    bookkeeping in ``state.info`` by item access; on a NavInfo it lands in ``extras`` and the
    env's own fields stay typed."""
    from brax.envs.wrappers import training

    n, length = 4, 3
    wrapped = training.EvalWrapper(training.wrap(env, episode_length=length))
    reset, step = jax.jit(wrapped.reset), jax.jit(wrapped.step)
    state = reset(jax.random.split(jax.random.PRNGKey(8), n))
    assert isinstance(state.info, NavInfo)
    assert {"steps", "truncation", "first_obs", "eval_metrics"} <= set(state.info.extras)
    for t in range(length + 1):
        state = step(state, jnp.ones((n,), jnp.int32))  # forward: never a STOP
        if t == length - 1:  # the episode wrapper's limit: truncated, done
            np.testing.assert_array_equal(np.asarray(state.info["truncation"]), 1.0)
            np.testing.assert_array_equal(np.asarray(state.done), 1.0)
    assert isinstance(state.info, NavInfo)
    np.testing.assert_array_equal(np.asarray(state.info["steps"]), 1.0)  # auto-reset, 1 step
    chex.assert_shape([state.info.pose, state.info.drift], (n, 4))
    np.testing.assert_array_equal(np.asarray(state.info["eval_metrics"].episode_steps), length)


def test_env_reward_is_the_shared_progress_and_goal_terms(env, fns, episodes):
    """State.reward is r_prog + r_goal at unit weights (ε_n = 1 m, ε_g = the success
    radius), by the functions the composite reward uses; STOP within the radius pays 1."""
    reset, step = fns
    near = episodes.replace(goal=episodes.start_pose[:, :3] + jnp.array([5.0, 0.0, 0.0]))
    state = reset(jax.random.split(jax.random.PRNGKey(9), B), near, ZERO_NOISE)
    for a in (1, 2, 0):  # forward, turn, STOP
        act = jnp.full((B,), a, jnp.int32)
        nxt = step(state, act)
        want = (rewards.progress_reward(state.info.dist, nxt.info.dist,
                                        state.info.d_start, 1.0, 1.0)
                + rewards.goal_reward(act == 0, nxt.info.dist, env.config.success_radius,
                                      1.0))
        np.testing.assert_allclose(np.asarray(nxt.reward), np.asarray(want), atol=1e-6)
        state = nxt
    assert np.all(np.asarray(state.reward) >= 1.0)  # every STOP within 20 m of the goal


def _assert_same_obs(a, b, when):
    """Observations a and b are equal leaf by leaf (the failing leaf is named)."""
    leaves_a = jax.tree_util.tree_leaves_with_path(a)
    leaves_b = jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for (path, x), y in zip(leaves_a, leaves_b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y),
                                      err_msg=f"obs{jax.tree_util.keystr(path)} {when}")


def test_observation_does_not_see_the_hidden_goal(env, fns, episodes):
    """Same scene, start pose, instruction tokens and mention mask (so the same rendered
    view and grounding), but another goal, route, sub-goals and target landmark: every
    observation leaf is identical after reset and after each step, with the same keys and
    noise, while the privileged ``state.info`` does see the change."""
    reset, step = fns
    s = episodes.scene.center.shape[1]
    moved = episodes.replace(
        goal=episodes.goal + jnp.array([37.0, -23.0, 11.0]),
        reference=episodes.reference[:, ::-1] + 5.0,
        reference_len=jnp.maximum(episodes.reference_len - 1, 2),
        subgoals=episodes.subgoals[:, ::-1] - 7.0,
        subgoal_valid=~episodes.subgoal_valid,
        target=(episodes.target + 1) % s)
    noisy = jax.tree.map(lambda x: jnp.full(B, x, jnp.float32), NoiseParams(0.05, 0.1, 0.1, 0.1))
    keys = jax.random.split(jax.random.PRNGKey(6), B)
    a, b = reset(keys, episodes, noisy), reset(keys, moved, noisy)
    _assert_same_obs(a.obs, b.obs, "after reset")
    # the hidden goal really changed what the simulator knows: d(s_1, g) differs everywhere
    assert np.all(np.abs(np.asarray(a.info.d_start) - np.asarray(b.info.d_start)) > 1e-3)
    rng = np.random.default_rng(6)
    for t in range(3):
        act = jnp.asarray(rng.integers(1, env.action_size, B), jnp.int32)  # no STOP
        a, b = step(a, act), step(b, act)
        _assert_same_obs(a.obs, b.obs, f"after step {t + 1}")
        np.testing.assert_array_equal(np.asarray(a.info.pose), np.asarray(b.info.pose))
        assert np.all(np.abs(np.asarray(a.info.dist) - np.asarray(b.info.dist)) > 1e-3)
    assert not np.allclose(np.asarray(a.reward), np.asarray(b.reward))


def test_bad_input_errors(env, fns, episodes):
    batched = fns[0](jax.random.split(jax.random.PRNGKey(5), B), episodes, ZERO_NOISE)
    state = jax.tree.map(lambda x: x[0], batched)
    with pytest.raises(ValueError, match="action id 10 is outside the 'openfly' preset"):
        env.step(state, 10)
    with pytest.raises(ValueError, match="action id -1"):
        env.step(state, -1)
    with pytest.raises(ValueError, match="resolution must be positive"):
        NavEnv(apply_overrides(EnvConfig(), {"camera.width": 0}))
    with pytest.raises(ValueError, match="unknown action preset"):
        NavEnv(apply_overrides(EnvConfig(), {"preset": "habitat"}))


def test_importing_the_env_prints_nothing_about_the_absent_warp_backend():
    """mujoco.mjx prints "Failed to import warp" to stdout when Warp is absent; the
    package filters those two lines (s2d_jax.envs._import_mjx_quietly)."""
    import os
    import subprocess
    import sys

    code = "import s2d_jax.envs.nav_env, sys; print('mjx' in sys.modules['mujoco'].__dict__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, JAX_PLATFORMS="cpu"), check=True).stdout
    assert out.strip().splitlines() == ["True"], out
