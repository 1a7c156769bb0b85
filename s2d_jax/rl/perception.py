"""Learned perception inside the rollout: an observation wrapper around the env.

In ``TrainConfig.perception = "learned"`` mode (every preset's default) the policy's
proposals and grounding Γ come from the frozen learned detector and grounding head
(:mod:`s2d_jax.models.detector`, trained by the ``detect`` stage) run on the rendered RGB
of each view — the stand-ins for Oriented R-CNN and Grounding DINO of paper §3.1–3.2 —
instead of from the simulator's instance buffer and the episode's mention mask. In
``"oracle"`` mode the env's exact proposals and Γ pass through (the upper bound).

:class:`PerceptionEnv` wraps the single env (Brax's wrapper contract: ``reset``/``step``
of one env, batched by ``vmap``). Its detector parameters are an argument, not state:
the trainer builds the wrapper inside each compiled step from the traced, frozen
``TrainState.perception`` (:func:`make_env_for`), so the parameters enter the program
once (never copied per env) and a new detector reuses the compiled step. The wrapper
replaces ``obs.proposals`` and ``obs.grounding`` before anything reads them; the rest of
the observation (rgb, depth, pose estimate, instruction, step) is what the env gives, so
in learned mode nothing the policy sees derives from instance ids or scene labels (the
oracle's proposals become dead code XLA removes). Rollouts record the wrapped
observation, so BC and GRPO replays see the same rows the policy acted on.

The env's traced noise knobs reach the learned detections: image noise through the
pixels; ``miss_rate`` drops each detection with that probability and ``label_noise``
replaces a kept landmark detection's category by a uniformly drawn other landmark
category (the oracle's rule, ``envs.perception.detect_with_ids``), both before grounding,
so a missed detection leaves Γ too and a relabelled one carries its new category into Γ.
Pose drift acts on ``pose_est`` only (the detector reads pixels).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper

from s2d_jax import interface
from s2d_jax.configs import PERCEPTION_MODES, DetectConfig, PerceptionConfig, TrainConfig
from s2d_jax.models import detector as det_lib
from s2d_jax.rl import batch_env

NUM_LANDMARK_CATEGORIES = interface.NUM_CATEGORIES - 1
_NOISE_SALT = 0x5EE  # folds the env's per-step key into the detector-noise key


def perturb(det: det_lib.Detections, key: jax.Array, miss_rate, label_noise
            ) -> det_lib.Detections:
    """The traced detector-noise knobs applied to one view's decoded detections [K].

    A detection is dropped with probability ``miss_rate`` (its row zeroed, as invalid rows
    are); a kept landmark detection's category is replaced with probability
    ``label_noise`` by one of the other 11 landmark categories, uniformly (shift s ∈
    [1, 11]: c' = (c − 1 + s) mod 12 + 1 ≠ c). Plain-building rows keep category 0.
    """
    k = det.score.shape[0]
    key_miss, key_flip, key_new = jax.random.split(key, 3)
    valid = det.proposals.valid & (jax.random.uniform(key_miss, (k,)) >= miss_rate)
    flip = (jax.random.uniform(key_flip, (k,)) < label_noise) & (det.category > 0)
    shift = jax.random.randint(key_new, (k,), 1, NUM_LANDMARK_CATEGORIES)
    cat = jnp.where(flip, (det.category - 1 + shift) % NUM_LANDMARK_CATEGORIES + 1,
                    det.category)
    cat, color = (jnp.where(valid, x, 0).astype(jnp.int32) for x in (cat, det.color))
    desc = jnp.concatenate([jax.nn.one_hot(cat, interface.NUM_CATEGORIES),
                            jax.nn.one_hot(color, interface.NUM_COLORS)], -1)
    props = interface.Proposals(box=jnp.where(valid[:, None], det.proposals.box, 0),
                                desc=desc * valid[:, None], valid=valid)
    return det.replace(proposals=props, score=jnp.where(valid, det.score, 0.0),
                       category=cat, color=color)


def learned_observation(params: det_lib.DetectorParams, obs: interface.Observation,
                        key: jax.Array, miss_rate, label_noise, detect_cfg: DetectConfig,
                        pcfg: PerceptionConfig) -> interface.Observation:
    """``obs`` with proposals [K_max] and Γ [M_max] from the learned models on ``obs.rgb``
    and the instruction tokens (one view; the noise knobs as in :func:`perturb`)."""
    det = det_lib.detect_view(params, obs.rgb, detect_cfg, pcfg.k_max)
    det = perturb(det, key, miss_rate, label_noise)
    gnd = det_lib.ground_view(params, det, obs.tokens, obs.token_mask, detect_cfg,
                              pcfg.m_max)
    return obs.replace(proposals=det.proposals, grounding=gnd)


class PerceptionEnv(Wrapper):
    """The env with learned proposals and Γ in its observations (module docstring).

    ``params``: the frozen :class:`~s2d_jax.models.detector.DetectorParams` (traced or
    concrete); build the wrapper inside the compiled function that owns them.
    """

    def __init__(self, env: Env, params: det_lib.DetectorParams, detect_cfg: DetectConfig,
                 pcfg: PerceptionConfig):
        super().__init__(env)
        self._params, self._dcfg, self._pcfg = params, detect_cfg, pcfg

    def _perceive(self, state: State) -> State:
        info = state.info
        key = jax.random.fold_in(info.rng, _NOISE_SALT)
        obs = learned_observation(self._params, state.obs, key, info.noise.miss_rate,
                                  info.noise.label_noise, self._dcfg, self._pcfg)
        return state.replace(obs=obs)

    def reset(self, rng: jax.Array, episode=None, noise=None) -> State:
        return self._perceive(self.env.reset(rng, episode, noise))

    def step(self, state: State, action: jax.Array) -> State:
        return self._perceive(self.env.step(state, action))


def check_perception(mode: str, params) -> None:
    """One clear error when learned mode is asked to run without detector parameters."""
    if mode == "learned" and params is None:
        raise ValueError("TrainConfig.perception is 'learned' but no detector parameters "
                         "were given (train them with the 'detect' stage, "
                         "s2d_jax.rl.detect.train_detector, and pass perception=...); "
                         "set perception=oracle for the simulator's exact labels")
    if mode not in PERCEPTION_MODES:
        raise ValueError(f"TrainConfig.perception: expected one of {PERCEPTION_MODES}, "
                         f"got {mode!r}")


class EnvFor:
    """``env_for(perception) -> (env, reset_batch)``: the env the policy acts in under
    ``config.perception`` for detector parameters ``perception`` (ignored, may be None, in
    oracle mode) and its batched reset (:func:`batch_env.make_reset_batch`); ``.plain`` is
    that pair for the unwrapped env (the scripted baselines and the expert read no
    proposals). Static configuration only; build it once per trainer."""

    def __init__(self, config: TrainConfig, env: Env, shard: Callable):
        check_perception(config.perception, ())
        self.mode = config.perception
        self._env, self._shard = env, shard
        self._dcfg, self._pcfg = config.detect, config.env.perception
        self.plain = (env, batch_env.make_reset_batch(env, shard))

    def __call__(self, perception=None):
        if self.mode == "oracle":
            return self.plain
        check_perception(self.mode, perception)
        wrapped = PerceptionEnv(self._env, perception, self._dcfg, self._pcfg)
        return wrapped, batch_env.make_reset_batch(wrapped, self._shard)


def make_env_for(config: TrainConfig, env: Env, shard: Callable) -> EnvFor:
    """The :class:`EnvFor` of ``config`` over the plain ``env``."""
    return EnvFor(config, env, shard)
