"""Benchmark splits: which scenes and which episode streams each split uses (DESIGN.md §3).

'train' and 'val_seen' share the training scenes (scene seeds ``0 .. num_train_scenes−1``)
and differ in their episode streams; 'val_unseen' and 'test' use disjoint scene-seed
ranges (from 1,000,000 and 2,000,000, ``num_eval_scenes`` each) never used in training.
The split names themselves are :data:`s2d_jax.configs.SPLITS` (the configs validate
against them).

:func:`split_scene_seed` is the one map from (split, scene index) to a scene seed; the
fixed evaluation episodes (:func:`make_split`), fresh training episodes
(:func:`sample_split_episodes`), the env's own reset and the image–text encoder's views
(``rl.clip``) all draw their scenes through it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from s2d_jax.configs import SPLITS, EnvConfig
from s2d_jax.envs import routes
from s2d_jax.envs import scene as scene_lib
from s2d_jax.envs.types import Episode, Scene

_SCENE_BASE = {"train": 0, "val_seen": 0, "val_unseen": 1_000_000, "test": 2_000_000}
_STREAM = {"train": 0, "val_seen": 1, "val_unseen": 2, "test": 3}
_SCENE_ROOT, _EPISODE_ROOT = 7_001, 7_002

__all__ = ["SPLITS", "check_split", "make_split", "num_split_scenes", "random_scene_seed",
           "sample_split_episode", "sample_split_episodes", "scene_from_seed", "split_keys",
           "split_scene_seed"]


def check_split(split: str) -> str:
    """``split`` if it names a split, else one ValueError listing the names."""
    if split not in SPLITS:
        raise ValueError(f"split: unknown split {split!r}; expected one of {SPLITS}")
    return split


def num_split_scenes(split: str, env_cfg: EnvConfig) -> int:
    """How many distinct scenes ``split`` draws from."""
    t = env_cfg.task
    return t.num_train_scenes if check_split(split) in ("train", "val_seen") else t.num_eval_scenes


def split_scene_seed(split: str, index, env_cfg: EnvConfig):
    """Scene seed of the split's scene ``index`` (int or int array, traced or not; taken
    modulo the split's scene count)."""
    return _SCENE_BASE[check_split(split)] + index % num_split_scenes(split, env_cfg)


def random_scene_seed(key, split: str, env_cfg: EnvConfig, shape=()):
    """Uniformly random scene seeds [*shape] of ``split`` (jittable)."""
    index = jax.random.randint(key, shape, 0, num_split_scenes(split, env_cfg))
    return split_scene_seed(split, index, env_cfg)


def scene_from_seed(seed, env_cfg: EnvConfig) -> Scene:
    """The scene of integer ``seed`` (traced or not)."""
    key = jax.random.fold_in(jax.random.PRNGKey(_SCENE_ROOT), seed)
    return scene_lib.generate_scene(key, env_cfg.scene, env_cfg.task.duplicate_landmarks)


@functools.lru_cache(maxsize=8)  # bounded: each entry holds a compiled program
def _scene_fn(env_cfg: EnvConfig):
    return jax.jit(lambda seed: scene_from_seed(seed, env_cfg))


def split_keys(split: str, num_episodes: int, env_cfg: EnvConfig):
    """Fixed scene seeds [B] and episode keys [B] of a split's first ``num_episodes``
    (episode i on the split's scene i, cycling through its scenes)."""
    check_split(split)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    idx = np.arange(num_episodes)
    root = jax.random.fold_in(jax.random.PRNGKey(_EPISODE_ROOT), _STREAM[split])
    keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.asarray(idx))
    return jnp.asarray(split_scene_seed(split, idx, env_cfg), jnp.int32), keys


def make_split(split: str, num_episodes: int, env_cfg: EnvConfig, with_valid: bool = False):
    """The split's fixed episodes, batched (leading axis B = num_episodes); with
    ``with_valid`` also [B] bool (all True: an episode without a valid route after
    MAX_ROUNDS rounds of candidates stops with one error naming the split and episode)."""
    seeds, keys = split_keys(split, num_episodes, env_cfg)
    # Each distinct scene is generated once (unbatched), then gathered per episode.
    uniq, inv = np.unique(np.asarray(seeds), return_inverse=True)
    scenes = [_scene_fn(env_cfg)(jnp.asarray(sd, jnp.int32)) for sd in uniq]
    scenes = jax.tree.map(lambda *xs: jnp.stack(xs)[jnp.asarray(inv)], *scenes)
    eps, ok = routes.sample_episodes(keys, scenes, env_cfg)
    bad = np.flatnonzero(~np.asarray(ok))
    if bad.size:
        raise ValueError(f"split {split!r}: episode(s) {bad[:8].tolist()} (scene seeds "
                         f"{np.asarray(seeds)[bad[:8]].tolist()}) have no valid route after "
                         f"{routes.MAX_ROUNDS} x {routes.num_candidates(env_cfg)} candidates; "
                         "the task config (TaskConfig, max_steps) leaves these scenes no route")
    return (eps, ok) if with_valid else eps


def sample_split_episode(key, split: str, env_cfg: EnvConfig) -> tuple[Episode, jnp.ndarray]:
    """One fresh episode on a random scene of ``split`` and its validity (bool []);
    jittable (what the env's ``reset`` draws when it is given no episode)."""
    key, key_scene = jax.random.split(key)
    scene = scene_from_seed(random_scene_seed(key_scene, split, env_cfg), env_cfg)
    return routes.sample_episode_and_valid(key, env_cfg, scene)


def sample_split_episodes(key, split: str, num_episodes: int, env_cfg: EnvConfig):
    """Random episodes [B] on the split's scenes and their validity [B] bool (jittable;
    fresh routes from ``key``; see :func:`routes.sample_episode_and_valid`)."""
    k_scene, k_ep = jax.random.split(key)
    seeds = random_scene_seed(k_scene, split, env_cfg, (num_episodes,))
    fn = lambda s, k: routes.sample_episode_and_valid(k, env_cfg, scene_from_seed(s, env_cfg))
    return jax.vmap(fn)(seeds, jax.random.split(k_ep, num_episodes))
