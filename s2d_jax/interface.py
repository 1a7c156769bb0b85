"""The contract between the simulator (``s2d_jax.envs``) and the policy (``s2d_jax.models``).

Both sides import this module and neither imports the other: the policy sees the world
only through an :class:`Observation` (never privileged state, DESIGN.md §4) and the
env's static :class:`EnvSpec`; the semantic vocabulary below is the one both use for
category and colour ids (scenes, detector descriptors, grounding outputs, instructions,
the structured prompt).

All arrays are fixed-shape and padded; a ``valid``/``mask`` field says which rows are
real (DESIGN.md §1.3). Shapes: K = detector proposals (K_max), M = grounding outputs
(M_max), N = instruction tokens, H×W = image.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from flax import struct

# ----------------------------------------------------------------------------- vocabulary

# Index 0 is a plain building; 1.. are landmark categories.
CATEGORIES: tuple[str, ...] = (
    "building", "fountain", "clock tower", "billboard", "stadium", "water tower",
    "bridge", "park", "statue", "radio tower", "church", "pagoda", "ferris wheel",
)
NUM_CATEGORIES = len(CATEGORIES)
BUILDING = 0

COLORS: tuple[str, ...] = (
    "red", "green", "blue", "yellow", "white", "black", "orange", "purple",
    "grey", "beige", "brown",
)
NUM_COLORS = len(COLORS)

# Detector descriptor: category one-hot ‖ colour one-hot.
DESC_DIM = NUM_CATEGORIES + NUM_COLORS

# ----------------------------------------------------------------------------- observation


@struct.dataclass
class Proposals:
    """Detector output for one view (stand-in for Oriented R-CNN).

    box [K, 4] = (u0, v0, u1, v1) pixel bounds, inclusive start / exclusive
    end; desc [K, DESC_DIM] semantic descriptor (category one-hot ‖ colour one-hot,
    after label noise); valid [K] bool.
    """

    box: jnp.ndarray
    desc: jnp.ndarray
    valid: jnp.ndarray


@struct.dataclass
class Grounding:
    """Open-vocabulary grounding Γ(I, L) (stand-in for Grounding DINO).

    category [M] int32 landmark category κ (index into ``CATEGORIES``); color [M] int32
    (index into ``COLORS``); box [M, 4] as in ``Proposals``; valid [M] bool. Only
    objects the instruction mentions.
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


# ----------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class EnvSpec:
    """What a policy is told about the env it acts in (static; hashed into the compile).

    Built by the env side from its configuration (``s2d_jax.envs.spec_from_config``),
    whose ``__post_init__`` rules it has already passed. The camera fields describe the
    pinhole camera behind ``Observation.depth``: φ (paper Eq. spatial_encode) and the
    topology graph's free-space test read them.
    """

    num_actions: int  # A: the action preset's table, the width of the policy's logits
    image_height: int  # H of Observation.rgb / depth
    image_width: int  # W
    fov_deg: float  # horizontal field of view
    pitch_deg: float  # camera pitch, positive looks down
    d_sens: float  # m, sensing distance: depth 0 or >= d_sens is no return
    k_max: int  # K: detector proposals per view (rows of Observation.proposals)
    m_max: int  # M: grounding outputs per view (rows of Observation.grounding)
