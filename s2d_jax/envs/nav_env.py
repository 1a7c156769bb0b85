"""The navigation environment: a ``brax.envs.base.Env`` over procedural cities.

Single-environment ``reset``/``step``; batch with ``jax.vmap`` or brax's
wrappers. The episode (scene, start, goal, instruction) and the traced noise
knobs enter through ``reset`` and travel in ``state.info`` so that different
episodes and noise levels batch together.

``state.obs`` is an :class:`~s2d_jax.interface.Observation` (what the policy
may read). Privileged quantities — the true pose, the goal, distances — stay in
``state.info``, a typed :class:`~s2d_jax.envs.state.NavInfo`; policy code never
reads them.

``state.reward`` is the simulator-side part of the paper's reward that needs
no learned model: r_prog + r_goal with unit weights (Eqs. r_prog, r_goal,
λ_p = λ_g = 1, ε_n = 1 m, ε_g = success radius), by the same functions
(:mod:`s2d_jax.envs.rewards`) as the composite reward. The full composite reward
(semantic and path terms with the frozen image encoder) is computed by ``s2d_jax.rl``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from s2d_jax.configs import EnvConfig, NoiseParams
from s2d_jax.envs import actions, camera, perception, rewards, scene, splits, uav
from s2d_jax.envs.state import NavInfo
from s2d_jax.envs.types import Episode
from s2d_jax.interface import Observation

MIN_ALTITUDE = 1.0  # m; a set-point below this is a collision with the ground


def goal_distance(pos: jnp.ndarray, goal: jnp.ndarray, protocol: str) -> jnp.ndarray:
    """Benchmark-consistent distance d(s, g): 3-D (openfly) or x/y only (aerialvln)."""
    diff = pos - goal
    if protocol == "aerialvln":
        diff = diff[..., :2]
    return jnp.linalg.norm(diff, axis=-1)


def to_episode_frame(pose: jnp.ndarray, start_pose: jnp.ndarray) -> jnp.ndarray:
    """World pose [4] -> episode-local pose [4]: origin at the start, x along start yaw."""
    c, s = jnp.cos(start_pose[3]), jnp.sin(start_pose[3])
    dx, dy = pose[0] - start_pose[0], pose[1] - start_pose[1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, pose[2] - start_pose[2],
                      actions.wrap_angle(pose[3] - start_pose[3])])


def _as_noise(noise: NoiseParams | None) -> NoiseParams:
    noise = NoiseParams() if noise is None else noise
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), noise)


class NavEnv(Env):
    """UAV vision-language navigation env (holds static configuration only)."""

    def __init__(self, config: EnvConfig):
        self._cfg = config  # valid by construction (EnvConfig.__post_init__)
        self._mjx_model = None
        if config.dynamics == "mjx":
            _, self._mjx_model = uav.make_mjx_model(config.uav)

    # ------------------------------------------------------------------ properties
    @property
    def config(self) -> EnvConfig:
        return self._cfg

    @property
    def observation_size(self):
        cam, per = self._cfg.camera, self._cfg.perception
        return {"rgb": (cam.height, cam.width, 3), "depth": (cam.height, cam.width),
                "pose_est": (4,), "proposals": (per.k_max,), "grounding": (per.m_max,),
                "tokens": (self._cfg.task.max_tokens,)}

    @property
    def action_size(self) -> int:
        return actions.num_actions(self._cfg.preset)

    @property
    def backend(self) -> str:
        return "mjx" if self._cfg.dynamics == "mjx" else "kinematic"

    # ------------------------------------------------------------------ api
    def reset(self, rng: jax.Array, episode: Episode | None = None,
              noise: NoiseParams | None = None) -> State:
        """Start ``episode`` (sampled from ``rng`` when None) under traced ``noise``."""
        key_episode, key_obs, key_next = jax.random.split(rng, 3)
        if episode is None:
            episode = splits.sample_split_episode(key_episode, "train", self._cfg)[0]
        noise = _as_noise(noise)
        pose = episode.start_pose.astype(jnp.float32)
        pipeline_state = (uav.mjx_reset(self._mjx_model, pose)
                          if self._mjx_model is not None else None)
        drift = jnp.zeros(4, jnp.float32)
        t = jnp.zeros((), jnp.int32)
        dist = goal_distance(pose[:3], episode.goal, self._cfg.protocol)
        obs = self._observe(key_obs, pose, drift, episode, noise, t)
        info = NavInfo(episode=episode, noise=noise, rng=key_next, pose=pose, drift=drift,
                       step=t, d_start=dist, dist=dist, collisions=jnp.zeros((), jnp.int32),
                       stopped=jnp.zeros((), bool), blocked=jnp.zeros((), bool))
        metrics = {"collisions": jnp.zeros((), jnp.float32), "dist": dist}
        return State(pipeline_state, obs, jnp.zeros((), jnp.float32),
                     jnp.zeros((), jnp.float32), metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        """Apply one preset action; a done state is returned unchanged."""
        cfg = self._cfg
        if not isinstance(action, jax.core.Tracer):
            actions.check_action_id(int(action), cfg.preset)
        action = jnp.asarray(action, jnp.int32)
        info: NavInfo = state.info
        episode = info.episode
        active = state.done < 0.5
        is_stop = action == actions.STOP
        pose = info.pose

        target = actions.target_pose(pose, action, cfg.preset)
        blocked = (~is_stop) & active & (
            scene.segment_blocked(episode.scene, pose[:3], target[:3], cfg.collision_margin)
            | (target[2] < MIN_ALTITUDE))
        moving = active & (~is_stop) & (~blocked)
        target = jnp.where(moving, target, pose)

        pipeline_state = state.pipeline_state
        if self._mjx_model is not None:
            flown, flown_pose = uav.mjx_fly(self._mjx_model, pipeline_state, target, cfg.uav)
            pipeline_state = jax.tree.map(lambda a, b: jnp.where(moving, a, b), flown,
                                          pipeline_state)
            new_pose = jnp.where(moving, flown_pose, pose)
        else:
            new_pose = uav.kinematic_fly(pose, target)

        key_drift, key_obs, key_next = jax.random.split(info.rng, 3)
        # Onboard estimate: a random walk accumulates per executed action (yaw at σ/10 rad).
        sigma = info.noise.pose_drift_sigma
        step_noise = jax.random.normal(key_drift, (4,)) * sigma * jnp.array([1, 1, 1, 0.1])
        drift = info.drift + jnp.where(moving, step_noise, 0.0)
        t = info.step + active.astype(jnp.int32)
        obs = self._observe(key_obs, new_pose, drift, episode, info.noise, t)

        dist = goal_distance(new_pose[:3], episode.goal, cfg.protocol)
        collisions = info.collisions + blocked.astype(jnp.int32)
        timeout = t >= cfg.max_steps
        hit_end = blocked & cfg.terminate_on_collision
        done = (~active) | (active & (is_stop | timeout | hit_end))

        # r_prog + r_goal with unit weights (paper Eqs. r_prog, r_goal), simulator side.
        r_prog = rewards.progress_reward(info.dist, dist, info.d_start, lam_p=1.0, eps_n=1.0)
        r_goal = rewards.goal_reward(is_stop, dist, cfg.success_radius, lam_g=1.0)
        reward = jnp.where(active, r_prog + r_goal, 0.0)

        # extras copied: brax's wrappers write their keys into it in place.
        new_info = info.replace(pose=new_pose, drift=drift, step=t, dist=dist,
                                collisions=collisions, rng=key_next, blocked=blocked,
                                stopped=info.stopped | (active & is_stop),
                                extras=dict(info.extras))
        # Keys a wrapper added (brax's EvalWrapper: 'reward') are kept, as brax's envs do.
        metrics = dict(state.metrics, collisions=collisions.astype(jnp.float32), dist=dist)
        return state.replace(pipeline_state=pipeline_state, obs=obs, reward=reward,
                             done=done.astype(jnp.float32), metrics=metrics, info=new_info)

    # ------------------------------------------------------------------ sensors
    def _observe(self, key, pose, drift, episode: Episode, noise: NoiseParams, t) -> Observation:
        cfg = self._cfg
        key_img, key_det = jax.random.split(key)
        rgb, depth, inst = camera.render(episode.scene, pose, cfg.camera, key_img,
                                         noise.image_sigma)
        proposals = perception.detect(inst, depth, episode.scene, key_det, noise,
                                      cfg.perception)
        grounding = perception.ground(inst, episode.scene, episode.mention_mask,
                                      cfg.perception)
        pose_est = to_episode_frame(pose, episode.start_pose) + drift
        return Observation(rgb=rgb, depth=depth, pose_est=pose_est, proposals=proposals,
                           grounding=grounding, tokens=episode.tokens,
                           token_mask=episode.token_mask, step=t)
