"""Pytrees that cross module boundaries on the simulator side.

All arrays are fixed-shape and padded; a ``valid``/``mask`` field says which
rows are real (DESIGN.md §1.3). Shapes use S = scene objects (S_max),
K = detector proposals (K_max), M = grounding outputs (M_max),
N = instruction tokens, G = sub-goals, R = reference rows, H×W = image.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Scene:
    """A city as padded axis-aligned boxes.

    center [S, 3] box centres (m, world z up); half [S, 3] half-extents;
    category [S] int32 (0 = plain building, 1.. = landmark categories of
    ``scene.CATEGORIES``); color [S] int32 index into ``scene.COLORS``;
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


@struct.dataclass
class Proposals:
    """Simulated detector output for one view (stand-in for Oriented R-CNN).

    box [K, 4] = (u0, v0, u1, v1) pixel bounds, inclusive start / exclusive
    end; desc [K, d_o] semantic descriptor (category one-hot ‖ colour one-hot,
    after label noise); valid [K] bool.
    """

    box: jnp.ndarray
    desc: jnp.ndarray
    valid: jnp.ndarray


@struct.dataclass
class Grounding:
    """Simulated open-vocabulary grounding Γ(I, L) (stand-in for Grounding DINO).

    category [M] int32 landmark category κ; color [M] int32; box [M, 4] as in
    ``Proposals``; valid [M] bool. Only objects the instruction mentions.
    """

    category: jnp.ndarray
    color: jnp.ndarray
    box: jnp.ndarray
    valid: jnp.ndarray


@struct.dataclass
class Observation:
    """What the policy may read (never privileged state).

    rgb [H, W, 3] float32 in [0, 1]; depth [H, W] planar depth in metres
    (0 = no return); pose_est [4] onboard estimate (x̂, ŷ, ẑ, ψ̂) in the
    episode frame (start at the origin); proposals, grounding of this view;
    tokens [N], token_mask [N] the instruction; step [] int32 actions taken.
    """

    rgb: jnp.ndarray
    depth: jnp.ndarray
    pose_est: jnp.ndarray
    proposals: Proposals
    grounding: Grounding
    tokens: jnp.ndarray
    token_mask: jnp.ndarray
    step: jnp.ndarray
