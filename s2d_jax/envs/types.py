"""Pytrees that cross module boundaries on the simulator side (privileged: the policy
never sees them; what it sees is ``s2d_jax.interface.Observation``).

All arrays are fixed-shape and padded; a ``valid``/``mask`` field says which
rows are real (DESIGN.md §1.3). Shapes use S = scene objects (S_max),
N = instruction tokens, G = sub-goals, R = reference rows.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Scene:
    """A city as padded axis-aligned boxes.

    center [S, 3] box centres (m, world z up); half [S, 3] half-extents;
    category [S] int32 (0 = plain building, 1.. = landmark categories of
    ``interface.CATEGORIES``); color [S] int32 index into ``interface.COLORS``;
    valid [S] bool.
    """

    center: jnp.ndarray
    half: jnp.ndarray
    category: jnp.ndarray
    color: jnp.ndarray
    valid: jnp.ndarray


@struct.dataclass
class Episode:
    """One navigation episode; enters the env through ``reset`` and ``state.info``.

    start_pose [4] (x, y, z, yaw); goal [3]; subgoals [G, 3] with
    subgoal_valid [G]; reference [R, 3] padded route polyline from the start
    (row 0) to the goal (row reference_len − 1); tokens [N] int32 with
    token_mask [N]; mention_mask [S] the objects the instruction mentions;
    target [] int32 index of the goal landmark in the scene.
    """

    scene: Scene
    start_pose: jnp.ndarray
    goal: jnp.ndarray
    subgoals: jnp.ndarray
    subgoal_valid: jnp.ndarray
    reference: jnp.ndarray
    reference_len: jnp.ndarray
    tokens: jnp.ndarray
    token_mask: jnp.ndarray
    mention_mask: jnp.ndarray
    target: jnp.ndarray
