"""The env's privileged hidden state, ``State.info`` of :class:`~s2d_jax.envs.nav_env.NavEnv`.

:class:`NavInfo` is a typed pytree: the simulator and the training side read its fields
as attributes (``state.info.pose``), so a misspelt name is an ``AttributeError`` at trace
time, not a silent new dict key. Policy code never reads it (DESIGN.md §3: privileged).

Brax's wrappers (``brax.envs.wrappers.training``: ``EpisodeWrapper``,
``AutoResetWrapper``, ``EvalWrapper``) keep their own bookkeeping in ``state.info`` by item
access (``state.info['steps'] = ...``, ``'steps' in state.info``, ``state.info.update``,
``del state.info['eval_metrics']``). Item access on a NavInfo reaches only
:attr:`NavInfo.extras`, a plain dict carried as part of the pytree, so those wrappers run
unchanged while the env's own fields stay typed. Shapes below are per env; a batched
state adds the leading batch axis to every leaf.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import struct

from s2d_jax.configs import NoiseParams
from s2d_jax.envs.types import Episode


@struct.dataclass
class NavInfo:
    """Privileged per-env state of one navigation episode."""

    episode: Episode  # the episode flown: scene, start, goal, reference, instruction
    noise: NoiseParams  # traced noise levels ([] float32 leaves) of this env
    rng: jnp.ndarray  # [2] uint32 key of the next step's drift and sensor noise
    pose: jnp.ndarray  # [4] float32 true pose (x, y, z, yaw), world frame
    drift: jnp.ndarray  # [4] float32 onboard pose-estimate error accumulated so far
    step: jnp.ndarray  # [] int32 actions taken (STOP and blocked moves included)
    d_start: jnp.ndarray  # [] float32 d(s_1, g): protocol distance from the start to the goal
    dist: jnp.ndarray  # [] float32 d(s_t, g): protocol distance from the pose to the goal
    collisions: jnp.ndarray  # [] int32 blocked moves so far
    stopped: jnp.ndarray  # [] bool STOP has been executed
    blocked: jnp.ndarray  # [] bool the last action was blocked (a collision)
    # Wrapper bookkeeping by string key (brax's 'steps', 'truncation', 'first_obs', ...);
    # empty as the env leaves it. NavEnv.step copies it, so a wrapper's in-place write to
    # one state's dict never reaches another state.
    extras: dict[str, Any] = struct.field(default_factory=dict)

    # ---------------------------------------------------------------- item access: extras
    def __getitem__(self, key: str):
        if key not in self.extras and key in self.__dataclass_fields__:
            raise KeyError(f"{key!r} is a NavInfo field: read info.{key} (item access "
                           "reaches only the wrapper keys in info.extras)")
        return self.extras[key]

    def __setitem__(self, key: str, value) -> None:
        if key in self.__dataclass_fields__:
            raise KeyError(f"{key!r} is a NavInfo field: set it with info.replace({key}=...)")
        self.extras[key] = value

    def __delitem__(self, key: str) -> None:
        del self.extras[key]

    def __contains__(self, key: str) -> bool:
        return key in self.extras

    def get(self, key: str, default=None):
        return self.extras.get(key, default)

    def update(self, *args, **kwargs) -> None:
        for key, value in dict(*args, **kwargs).items():
            self[key] = value
