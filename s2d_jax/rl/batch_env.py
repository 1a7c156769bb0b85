"""The batched environment as the trainer's steps see it.

Sharding of the batch axis, batched resets, training episodes, and the few fields of the
env state the trainer reads beyond the observation (distances for the composite reward,
the episode outcome for ``train/sr`` and evaluation). The env-state reads live here and
nowhere else in the trainer, so a change of the env's state record touches one file.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from s2d_jax.configs import EnvConfig, NoiseParams
from s2d_jax.envs import splits
from s2d_jax.envs.types import Episode


def make_shard(mesh: Mesh | None) -> Callable:
    """``shard(tree)``: constrain every leaf's leading (batch) axis to the mesh's ``data``
    axis; the identity without a mesh."""
    if mesh is None:
        return lambda tree: tree
    spec = NamedSharding(mesh, PartitionSpec("data"))
    return lambda tree: jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, spec), tree)


def select_slots(pick: jnp.ndarray, new, old):
    """Per slot ``pick [B]`` (bool): the leaves of ``new`` where True, of ``old`` elsewhere.

    ``new`` and ``old`` are trees of the same structure whose leaves lead with the batch
    axis B (a restarted episode's state over an ended one's; a live step's reward state
    over a finished one's)."""
    return jax.tree.map(
        lambda a, b: jnp.where(pick.reshape(pick.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def make_reset_batch(env, shard: Callable) -> Callable:
    """``reset_batch(key, episodes [B], noise=None) -> env state [B]`` (sharded).

    ``noise``: one :class:`NoiseParams` for the whole batch (traced leaves; default none).
    """
    v_reset = jax.vmap(env.reset)

    def reset_batch(key, episodes: Episode, noise: NoiseParams | None = None):
        n = episodes.start_pose.shape[0]
        noise = NoiseParams() if noise is None else noise
        noise_b = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (n,)),
                               noise)
        return shard(v_reset(jax.random.split(key, n), shard(episodes), noise_b))

    return reset_batch


def sample_train(key, n: int, env_cfg: EnvConfig) -> tuple[Episode, jnp.ndarray]:
    """``n`` fresh training episodes [n] and their route validity [n] bool (an invalid one
    is masked out of every loss)."""
    return splits.sample_split_episodes(key, "train", n, env_cfg)


class StepDistances(NamedTuple):
    """What the composite reward reads of one env transition s_t -> s_{t+1}, all [B]."""

    t: jnp.ndarray  # int32, the paper's 1-based step of the action just taken
    d_t: jnp.ndarray  # d(s_t, g)
    d_next: jnp.ndarray  # d(s_{t+1}, g)
    d_start: jnp.ndarray  # d(s_1, g)
    blocked: jnp.ndarray  # bool, the action was a blocked move (a collision)


def step_distances(state, next_state) -> StepDistances:
    """Privileged goal distances of a batched transition (simulator side, as the paper's
    progress, goal and deviation terms use them), and whether its move was blocked."""
    return StepDistances(t=state.info.step + 1, d_t=state.info.dist,
                         d_next=next_state.info.dist, d_start=state.info.d_start,
                         blocked=next_state.info.blocked)


class Outcome(NamedTuple):
    """How a batch of episodes ended, all [B]."""

    episodes: Episode  # the episodes themselves (goal, reference path)
    stopped: jnp.ndarray  # bool, STOP was executed
    dist: jnp.ndarray  # float32 final distance to the goal
    collisions: jnp.ndarray  # int32 blocked moves


def outcome(final_state) -> Outcome:
    """The :class:`Outcome` of a batched env state after the rollout."""
    info = final_state.info
    return Outcome(episodes=info.episode, stopped=info.stopped, dist=info.dist,
                   collisions=info.collisions)
